"""``vista view FLEET``: every placed map of a fleet in the common frame, in its own colour, with the
pairwise links between map centroids coloured by what the pose graph made of them (used, rejected,
not localised) and a panel listing the pairs.

``fleet_scene`` computes what is drawn as plain arrays (testable without a server);
``FleetViewer`` puts it on a viser server (``per_client=False`` draws on the server's own scene,
for use without a browser).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from vista_viewer import scene as S
from vista_viewer.access import server_url

# the links' colours by verdict: the inspector's correct / wrong / unknown
VERDICT_COLORS = {"used": S.CORRECT, "rejected": S.WRONG, "not_localized": S.UNKNOWN}
VERDICT_LABELS = {"used": "used", "rejected": "rejected", "not_localized": "not localised"}
MAX_POINTS_PER_MAP = 50_000


@dataclass
class FleetScene:
    folder: Path
    data: dict                          # fleet.json
    points: dict[int, np.ndarray]       # placed map -> (N, 3) landmarks in the common frame
    colors: dict[int, np.ndarray]       # map -> (3,) uint8
    centroids: dict[int, np.ndarray]    # placed map -> (3,) common frame
    links: dict[str, np.ndarray]        # verdict -> (K, 2, 3) centroid-to-centroid segments (both maps placed)
    unit: float                         # a length for point sizes: the maps' extent / 100


def fleet_scene(folder: str | Path, max_points: int = MAX_POINTS_PER_MAP) -> FleetScene:
    """What ``vista view FLEET`` draws, from FLEET/fleet.json and the runs' maps."""
    from vista_core.localization.fleet import load_fleet
    from vista_core.mapping.runs import load_run
    folder = Path(folder)
    data = load_fleet(folder)
    points, colors, centroids = {}, {}, {}
    for k, m in enumerate(data["maps"]):
        colors[k] = np.asarray(m.get("color", (200, 200, 200)), np.uint8)
        if m["T_common_odom"] is None:
            continue
        mu = load_run(m.get("run_resolved") or m["run"]).map.mu
        T = np.asarray(m["T_common_odom"], float)
        placed = S.transform_points(T, mu[S.subsample(len(mu), max_points)])
        points[k] = placed
        centroids[k] = S.transform_points(T, mu.mean(0, keepdims=True))[0] if len(mu) else T[:3, 3]
    links: dict[str, list] = {v: [] for v in VERDICT_COLORS}
    for p in data["pairs"]:
        if p["i"] in centroids and p["j"] in centroids:
            links[p["verdict"]].append(np.stack([centroids[p["i"]], centroids[p["j"]]]))
    segs = {v: np.asarray(s, float).reshape(-1, 2, 3) for v, s in links.items()}
    allp = np.concatenate(list(points.values())) if points else np.zeros((1, 3))
    unit = float(max(np.ptp(allp[:, :2], axis=0).max(), 1e-3)) / 100
    return FleetScene(folder, data, points, colors, centroids, segs, unit)


def pairs_markdown(data: dict) -> str:
    """The panel's list of pairs: verdict, status, support, residual, and why a pair is not used."""
    lines = ["| pair | verdict | support | residual | why |", "|---|---|---|---|---|"]
    for p in data["pairs"]:
        r = p.get("residual")
        res = "" if not r else f"{r['translation_m']:.3f} m, {r['rotation_deg']:.2f}°"
        lines.append(f"| {p['i']}-{p['j']} | {VERDICT_LABELS[p['verdict']]} | {p['support']:.0f} | {res} | "
                     f"{(p.get('reason') or '').replace('|', '/')} |")
    return "\n".join(lines)


def maps_markdown(data: dict) -> str:
    """The panel's list of maps: colour, run, placed or not."""
    lines = []
    for k, m in enumerate(data["maps"]):
        c = "#%02x%02x%02x" % tuple(int(x) for x in m.get("color", (200, 200, 200)))
        where = "the common frame" if k == data.get("reference") else ("placed" if m["T_common_odom"] else "**not placed**")
        lines.append(f"- map {k} ({c}): `{Path(m['run']).name}` · {m.get('landmarks', '?')} landmarks · {where}")
    return "\n".join(lines)


class FleetViewer:
    """A fleet on a viser server: one point cloud per placed map, the links by verdict, a panel of pairs."""

    def __init__(self, folder: str | Path, host: str = "127.0.0.1", port: int = 8080, verbose: bool = False):
        import viser
        self.scene_data = fleet_scene(folder)
        self.server = viser.ViserServer(host=host, port=port, label="VISTA fleet", verbose=verbose)
        self.server.gui.configure_theme(control_width="large")
        self.maps: dict[int, object] = {}
        self.links: dict[str, object] = {}
        self.toggles: dict[str, object] = {}
        self._build(self.server.scene, self.server.gui)

    def _build(self, scene, gui) -> None:
        fs = self.scene_data
        d = fs.data
        for k, pts in fs.points.items():
            self.maps[k] = scene.add_point_cloud(f"/fleet/map_{k}", pts.astype(np.float32),
                                                 np.tile(fs.colors[k], (len(pts), 1)), point_size=0.4 * fs.unit,
                                                 point_shape="circle")
        for verdict, segs in fs.links.items():
            self.links[verdict] = scene.add_line_segments(f"/fleet/links/{verdict}", S.viser_segments(segs),
                                                          VERDICT_COLORS[verdict], thickness=3.0,
                                                          thickness_units="screen", visible=len(segs) > 0)
        gui.add_markdown(f"**VISTA fleet** · {fs.folder.name}")
        self.summary = gui.add_markdown(
            f"{d['placed']} of {d['n_maps']} maps placed in map {d['reference']}'s frame; links between map "
            f"centroids: green used, red rejected, yellow not localised")
        with gui.add_folder("Maps"):
            self.maps_text = gui.add_markdown(maps_markdown(d))
        with gui.add_folder("Links"):
            for verdict in VERDICT_COLORS:
                n = sum(p["verdict"] == verdict for p in d["pairs"])
                box = gui.add_checkbox(f"{VERDICT_LABELS[verdict]} ({n})", initial_value=True)
                box.on_update(lambda _e, v=verdict, b=box: self._toggle(v, b.value))
                self.toggles[verdict] = box
        with gui.add_folder("Pairs"):
            self.pairs_text = gui.add_markdown(pairs_markdown(d))

    def _toggle(self, verdict: str, on: bool) -> None:
        self.links[verdict].visible = on and len(self.scene_data.links[verdict]) > 0

    @property
    def url(self) -> str:
        return server_url(self.server)

    def stop(self) -> None:
        self.server.stop()


def serve_fleet(folder: str | Path, host: str = "127.0.0.1", port: int = 8080, verbose: bool = False) -> None:
    """Show a fleet and block until interrupted."""
    from vista_viewer.app import serve_until_interrupted
    viewer = FleetViewer(folder, host, port, verbose)
    serve_until_interrupted("fleet", viewer.url, viewer.stop)
