"""Who may move the shared thresholds: viewers on this machine, and remote ones only with ``--remote-control``.

Every threshold move re-runs the search for all viewers (minutes of CPU work). An inspector
bound beyond loopback (``--host 0.0.0.0``) is reachable by anyone who reaches its port, so a
viewer whose connection does not come from a loopback address gets the thresholds read-only,
unless the server was started with ``--remote-control``. The check is server-side: a read-only
viewer's slider messages are refused, whatever its browser sends.
"""

from __future__ import annotations

import ipaddress

READ_ONLY_NOTE = ("*read-only: you are viewing from {address}, another machine. The thresholds are shared and each "
                  "change re-runs the search for every viewer; the server's owner can allow remote changes with "
                  "`--remote-control`*")
FORWARD_HEADERS = ("forwarded", "x-forwarded-for", "x-real-ip")


def is_loopback(host: str | None) -> bool:
    """True for a loopback address (127.0.0.0/8, ::1, an IPv4-mapped 127.x) or ``localhost``; False for anything
    else, including ``0.0.0.0``, ``""`` (every interface) and host names, which may reach beyond this machine."""
    if host is None:
        return False
    host = host.strip().strip("[]").split("%", 1)[0]
    if host.lower() == "localhost":
        return True
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:
        return False
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    return ip.is_loopback


def exposure_note(host: str, port: int, remote_control: bool | None) -> str | None:
    """The one line printed when the server is bound beyond loopback (None when it is not).
    ``remote_control`` None: a view without controls (the fleet view)."""
    if is_loopback(host):
        return None
    where = f"[view] bound to {host or 'every interface'}: anyone who reaches port {port} can open this viewer"
    if remote_control is None:
        return where
    if remote_control:
        return where + " and move the shared thresholds (--remote-control; each move re-runs the search for all)"
    return where + "; viewers on other machines get read-only thresholds (--remote-control lets them change them)"


def client_address(server, client) -> tuple[str | None, bool]:
    """The client's peer address as viser's websocket server saw it, and whether the request came through a
    proxy (a Forwarded / X-Forwarded-For / X-Real-IP header). (None, False) when viser no longer exposes it.

    viser 1.1.1 has no public accessor: the websockets connection of each client id is in
    ``server._websock_server._live_connections``, set before the connect callbacks run."""
    conns = getattr(getattr(server, "_websock_server", None), "_live_connections", None)
    conn = conns.get(client.client_id) if isinstance(conns, dict) else None
    if conn is None:
        return None, False
    peer = getattr(conn, "remote_address", None)
    address = str(peer[0]) if isinstance(peer, tuple) and peer else None
    request = getattr(conn, "request", None)
    headers = getattr(request, "headers", None)
    proxied = headers is not None and any(headers.get(h) for h in FORWARD_HEADERS)
    return address, proxied


def may_control(address: str | None, proxied: bool, remote_control: bool) -> bool:
    """Whether a viewer at ``address`` may move the shared thresholds: always with ``remote_control``, otherwise
    only from a loopback address and not through a proxy (unknown addresses count as remote)."""
    return remote_control or (is_loopback(address) and not proxied)


def make_read_only(sliders: dict, note, address: str | None) -> None:
    """Disable a thresholds panel's sliders (``{"section.field": handle}``) and say why in its ``note``."""
    for handle in sliders.values():
        handle.disabled = True
    note.content = READ_ONLY_NOTE.format(address=address or "an unknown address")


def server_url(server) -> str:
    """The address to open a viser server's page at (loopback when it listens on every interface)."""
    host = server.get_host()
    return f"http://{'127.0.0.1' if host in ('0.0.0.0', '') else host}:{server.get_port()}"
