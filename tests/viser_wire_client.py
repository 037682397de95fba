"""A minimal viser client speaking the websocket protocol directly, run as a script (e.g. inside a network
namespace): it connects like a browser, reads the GUI it is sent, tries to move one slider, and prints JSON.

    python tests/viser_wire_client.py ws://HOST:PORT/ "SLIDER LABEL" NEW_VALUE "READY TEXT" [SECONDS]

What a hostile browser could send is exactly this: a GuiUpdateMessage for a slider's uuid, whether
the page shows it disabled or not. The printed JSON holds the slider's state before the attempt
(value, disabled), the markdown texts received, and every value the server sent back for the
slider after the attempt. It sends once a markdown block reads READY TEXT exactly (the app's last
step in building a viewer's panels), so that the slider is wired by then. (viser 1.1.1's wire
format: see viser/infra/_infra.py _message_producer.)
"""

from __future__ import annotations

import json
import sys
import time


def _decode(frame: bytes) -> list[dict]:
    import msgspec
    import zstandard
    n_inner, n_comp = int.from_bytes(frame[:8], "little"), int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16:16 + n_comp], max_output_size=n_inner)
    return list(msgspec.msgpack.decode(inner)["messages"])


def _encode(message: dict) -> bytes:
    import msgspec
    return msgspec.msgpack.encode(message)


CAMERA = {"type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (0.0, 0.0, 10.0), "fov": 1.0,
          "near": 0.01, "far": 1000.0, "image_height": 480, "image_width": 640, "look_at": (0.0, 0.0, 0.0),
          "up_direction": (0.0, 0.0, 1.0)}


def run(url: str, label: str, new_value: float, ready: str, seconds: float = 60.0) -> dict:
    import viser
    from websockets.sync.client import connect
    gui: dict[str, dict] = {}        # uuid -> {"label", "value", "disabled", "markdown"}
    out: dict = {"found": False, "echo": []}
    deadline = time.monotonic() + seconds
    sent_at = None
    target = None
    with connect(url, subprotocols=[f"viser-v{viser.__version__}"], open_timeout=seconds, max_size=None) as ws:
        ws.send(_encode(CAMERA))     # viser counts a client as connected after its first camera message
        while time.monotonic() < deadline:
            try:
                frame = ws.recv(timeout=0.5)
            except TimeoutError:
                frame = None
            for m in _decode(frame) if isinstance(frame, bytes) else ():
                uuid = m.get("uuid")
                if uuid is None:
                    continue
                if m["type"] == "GuiUpdateMessage":
                    state = gui.setdefault(uuid, {})
                    updates = m["updates"]
                    state.update({k: v for k, v in updates.items() if k in ("value", "disabled")})
                    if "_markdown" in updates:
                        state["markdown"] = updates["_markdown"]
                    if sent_at is not None and uuid == target and "value" in updates:
                        out["echo"].append(updates["value"])
                elif "props" in m:
                    props = m["props"]
                    gui[uuid] = {"label": props.get("label"), "value": m.get("value"),
                                 "disabled": props.get("disabled"), "markdown": props.get("_markdown")}
            if target is None:
                target = next((u for u, s in gui.items() if s.get("label") == label), None)
            built = any(s.get("markdown") == ready for s in gui.values())
            if target is not None and sent_at is None and built:
                out.update(found=True, before=dict(gui[target]))
                ws.send(_encode({"type": "GuiUpdateMessage", "uuid": target, "updates": {"value": new_value}}))
                sent_at = time.monotonic()
                deadline = min(deadline, sent_at + 8.0)
    out["markdown"] = [s["markdown"] for s in gui.values() if s.get("markdown")]
    return out


if __name__ == "__main__":
    print(json.dumps(run(sys.argv[1], sys.argv[2], float(sys.argv[3]), sys.argv[4], *map(float, sys.argv[5:]))))
