"""What the inspector sends for a change: only what changed (no browser; the headless view on the server's scope)."""

from __future__ import annotations

import numpy as np
import pytest

from tests.browser import free_port

pytestmark = pytest.mark.slow


@pytest.fixture
def view(viewer_runs):
    from vista_viewer.app import ViewerApp
    app = ViewerApp(viewer_runs["nadir"], viewer_runs["oblique"], viewer_runs["match"], port=free_port(), workers=1,
                    per_client=False)
    try:
        assert app.wait_idle(120)
        yield app.headless_view()
    finally:
        app.stop()


def test_k_sigma_rescales_the_selected_track_in_place(view):
    view.tracks.frame.value = 20
    track = next(o for o in view.tracks.track.options if o != "(none)" and int(o) in view.data.maps[0].landmark_of)
    view.tracks.track.value = track
    handles = list(view.track_layer.handles)
    ellipsoid = view.track_layer._ellipsoid[0]
    before = np.array(ellipsoid.batched_scales)
    view.landmarks.k_sigma.value = 4.0
    assert view.track_layer.handles == handles  # the track's cameras and rays are not drawn again
    assert np.allclose(np.array(ellipsoid.batched_scales), before * 2.0, rtol=1e-5)  # from k = 2 to k = 4
    view.tracks.track.value = "(none)"
    assert view.track_layer._ellipsoid is None
    view.landmarks.k_sigma.value = 3.0  # no track shown: nothing to rescale, no error


def test_the_scene_casts_no_shadows(view):
    # a casting light renders its shadow maps every frame, for nothing: no node of the inspector receives one
    import msgspec
    import zstandard
    data = view.app.server.get_scene_serializer().serialize()  # the scene as a new browser would get it
    inner = zstandard.ZstdDecompressor().decompress(data[8:], max_output_size=int.from_bytes(data[:8], "little"))
    messages = msgspec.msgpack.decode(inner[8:8 + int.from_bytes(inner[:8], "little")])["messages"]
    lights = [m for _, m in messages if m["type"] == "EnableLightsMessage"]
    assert lights and lights[-1]["enabled"] and not lights[-1]["cast_shadow"]
