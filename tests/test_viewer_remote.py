"""An inspector bound beyond loopback: remote viewers get read-only thresholds unless ``--remote-control``.

The remote viewer is a real client on another host: a network namespace this test creates, joined
to the machine by a veth pair on a private /30 of its own (10.213.x.x), removed in a finally. The
only traffic is on loopback and on that veth pair.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Iterator

import pytest

from tests.browser import free_port
from vista_viewer import access

CLIENT = Path(__file__).with_name("viser_wire_client.py")
REPO = Path(__file__).resolve().parents[1]


def test_loopback_and_exposure_line():
    assert all(access.is_loopback(h) for h in ("127.0.0.1", "127.3.4.5", "::1", "[::1]", "localhost",
                                                  "::ffff:127.0.0.1"))
    assert not any(access.is_loopback(h) for h in ("0.0.0.0", "", "::", "10.213.0.1", "example.org", None))
    assert access.exposure_note("127.0.0.1", 8080, False) is None
    line = access.exposure_note("0.0.0.0", 8080, False)
    assert "\n" not in line and "port 8080" in line and "read-only" in line and "--remote-control" in line
    assert "move the shared thresholds" in access.exposure_note("0.0.0.0", 8080, True)
    assert access.may_control("127.0.0.1", False, False) and not access.may_control("127.0.0.1", True, False)
    assert not access.may_control("10.213.0.2", False, False) and not access.may_control(None, False, False)
    assert access.may_control("10.213.0.2", False, True)


def test_the_cli_says_in_one_line_that_the_inspector_is_exposed(viewer_runs):
    port = free_port()
    cmd = [sys.executable, "-m", "vista_core.cli", "view", str(viewer_runs["nadir"]), str(viewer_runs["oblique"]),
           "--match", str(viewer_runs["match"]), "--host", "0.0.0.0", "--port", str(port), "--workers", "1"]
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        lines = []
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not any("inspector at" in line for line in lines):
            lines.append(proc.stdout.readline())
        exposed = [line for line in lines if "anyone who reaches port" in line]
        assert len(exposed) == 1 and "read-only" in exposed[0], lines
    finally:
        proc.terminate()
        proc.wait(30)


@contextlib.contextmanager
def network_namespace() -> Iterator[tuple[str, str, str]]:
    """A fresh namespace with a veth pair to this host on a private /30: yields (namespace, host ip, its ip)."""
    if os.geteuid() != 0:
        pytest.skip("needs root to create a network namespace")
    if shutil.which("ip") is None:
        pytest.skip("needs iproute2's `ip` to create a network namespace")
    tag = os.getpid() % 10_000
    ns, veth_host, veth_ns = f"vista-t{tag}", f"vt{tag}h", f"vt{tag}n"
    third, fourth = (os.getpid() // 64) % 256, 4 * (os.getpid() % 64)
    host_ip, ns_ip = f"10.213.{third}.{fourth + 1}", f"10.213.{third}.{fourth + 2}"

    def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
        return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=30)

    made = ip("netns", "add", ns, check=False)
    if made.returncode != 0:
        pytest.skip(f"`ip netns add` is unavailable here: {made.stderr.strip()}")
    try:
        ip("link", "add", veth_host, "type", "veth", "peer", "name", veth_ns)
        ip("link", "set", veth_ns, "netns", ns)
        ip("addr", "add", f"{host_ip}/30", "dev", veth_host)
        ip("link", "set", veth_host, "up")
        ip("netns", "exec", ns, "ip", "addr", "add", f"{ns_ip}/30", "dev", veth_ns)
        ip("netns", "exec", ns, "ip", "link", "set", veth_ns, "up")
        ip("netns", "exec", ns, "ip", "link", "set", "lo", "up")
        yield ns, host_ip, ns_ip
    finally:
        ip("link", "del", veth_host, check=False)  # takes its peer with it
        ip("netns", "del", ns, check=False)


def _client(url: str, label: str, value: float, ready: str, ns: str | None = None) -> dict:
    cmd = [sys.executable, str(CLIENT), url, label, repr(value), ready]
    if ns is not None:
        cmd = ["ip", "netns", "exec", ns] + cmd
    done = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": str(REPO)})
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout.strip().splitlines()[-1])


def _s_max(app) -> tuple[str, int]:
    from vista_core.params import gui_label, live_thresholds
    f = next(f for section, f in live_thresholds() if f.name == "min_correspondences")
    return gui_label(f), app.params.search.min_correspondences


def test_a_remote_viewer_cannot_move_the_thresholds_unless_allowed(viewer_runs):
    from vista_viewer import state as ST
    from vista_viewer.app import ViewerApp
    with network_namespace() as (ns, host_ip, ns_ip):
        for remote_control in (False, True):
            app = ViewerApp(viewer_runs["nadir"], viewer_runs["oblique"], viewer_runs["match"], host="0.0.0.0",
                            port=free_port(), workers=1, remote_control=remote_control)
            try:
                assert app.wait_idle(120)
                label, before = _s_max(app)
                ready = ST.status_text(app.snapshot)  # the status line a viewer's panels end with
                remote = _client(f"ws://{host_ip}:{app.port}/", label, before + 1, ready, ns=ns)
                assert remote["found"], remote
                if not remote_control:
                    assert remote["before"]["disabled"] is True, remote
                    assert any(f"viewing from {ns_ip}" in m and "--remote-control" in m for m in remote["markdown"])
                    assert remote["echo"] and remote["echo"][-1] == before, remote  # put back by the server
                    assert app.params.search.min_correspondences == before
                    local = _client(f"ws://127.0.0.1:{app.port}/", label, before + 1, ready)
                    assert local["before"]["disabled"] is False, local
                    assert not any("read-only" in m for m in local["markdown"])
                else:
                    assert remote["before"]["disabled"] is False, remote
                    assert not any("read-only" in m for m in remote["markdown"])
                deadline = time.monotonic() + 30
                while app.params.search.min_correspondences != before + 1 and time.monotonic() < deadline:
                    time.sleep(0.1)
                assert app.params.search.min_correspondences == before + 1  # the permitted viewer moved S_max
            finally:
                app.stop()
