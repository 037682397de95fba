import json

import cv2
import numpy as np
import pytest

from vista_core.cli import main
from vista_core.data.sequence import check_sequence, load_sequence
from vista_core.data.geometry import invert_pose, roll_pitch_yaw, wrap_angle
from vista_core.simulation.appearance import SEASONS
from vista_core.simulation.layout import build_layout
from vista_core.simulation.simulate import SimulationConfig, odometry, simulate
from vista_core.simulation.trajectories import generate

CASES = [("highbay-0", None), ("highbay-1", None)] + [("forest", s) for s in SEASONS]


@pytest.mark.parametrize("scene, season", CASES)
@pytest.mark.parametrize("camera", ["nadir", "oblique"])
def test_every_scene_and_season_writes_a_valid_sequence(make_sequence, scene, season, camera):
    path = make_sequence(scene=scene, camera=camera, season=season, frames=4)
    seq = load_sequence(path)
    check_sequence(seq)
    assert len(seq) == 4
    assert seq.meta["scene"] == scene and seq.meta["camera"] == camera
    tilt = np.degrees(np.arccos(np.clip(-seq.groundtruth_poses[:, 2, 2], -1, 1)))
    assert np.allclose(tilt, 0 if camera == "nadir" else 45, atol=0.5)
    labels = {o.label for o in seq.groundtruth.objects}
    if scene == "highbay-0":
        large = [o for o in seq.groundtruth.objects if o.label == "pad"]
        assert len(large) == 18 and labels == {"pad", "tape", "tile", "debris", "paper"}
    elif scene == "highbay-1":
        large = [o for o in seq.groundtruth.objects if o.label in ("pad", "small-tree", "pole", "box", "backpack")]
        assert len(large) == 36
    else:
        assert {"conifer", "deciduous", "bush", "rock", "stone"} <= labels
    # the small things dominate, as on the paper's real floors and fields
    assert len(seq.groundtruth.objects) > 1000
    # objects are visible: several distinct ids in every mask
    assert all(len(np.unique(seq.mask(i))) > 5 for i in range(len(seq)))


def _project(seq, i, points):
    """Pixel coordinates and depth of world points in frame i, through camera.json (with distortion)."""
    t_cw = invert_pose(seq.groundtruth_poses[i])
    pc = points @ t_cw[:3, :3].T + t_cw[:3, 3]
    c = seq.camera
    uv, _ = cv2.projectPoints(points.reshape(-1, 1, 3), cv2.Rodrigues(t_cw[:3, :3])[0], t_cw[:3, 3], c.K,
                              np.array(c.distortion) if c.distortion else None)
    return uv.reshape(-1, 2), pc[:, 2]


def _agreement(seq, allow_occlusion: bool):
    objects = seq.groundtruth.objects
    centers = seq.groundtruth.centers()
    ids = seq.groundtruth.ids()
    size = {o.id: np.linalg.norm(o.size) for o in objects}
    min_side = np.array([min(o.size[0], o.size[1]) for o in objects])
    cam_positions = seq.groundtruth_poses[:, :3, 3]
    agree = aliased = occluded = total = 0
    for i in range(len(seq)):
        mask = seq.mask(i)
        uv, z = _project(seq, i, centers)
        px = np.round(uv).astype(int)
        # skip objects that cover less than ~2 pixels: a ray grid cannot promise to sample them
        dist = np.linalg.norm(centers - cam_positions[i], axis=1)
        grazing = np.abs(centers[:, 2] - cam_positions[i, 2]) / dist
        extent_px = min_side * seq.camera.fx / np.maximum(z, 1e-6) * grazing
        inside = (extent_px >= 2) & (z > 0.1) & (px[:, 0] >= 2) & (px[:, 0] < seq.camera.width - 2) & (px[:, 1] >= 2) & (px[:, 1] < seq.camera.height - 2)
        for k in np.flatnonzero(inside):
            total += 1
            got = int(mask[px[k, 1], px[k, 0]])
            if got == ids[k]:
                agree += 1
                continue
            if allow_occlusion and got != 0:
                # the pixel shows another object: it must stand between the camera and this one
                j = int(np.flatnonzero(ids == got)[0])
                d_self = np.linalg.norm(centers[k] - cam_positions[i])
                d_other = np.linalg.norm(centers[j] - cam_positions[i])
                if d_other < d_self + size[got]:
                    occluded += 1
                    continue
            # objects thinner than a pixel (a tape seen edge-on) may fall between pixel centres
            if np.any(mask[px[k, 1] - 1:px[k, 1] + 2, px[k, 0] - 1:px[k, 0] + 2] == ids[k]):
                aliased += 1
                agree += 1
                continue
    assert aliased <= 0.01 * total
    return agree, occluded, total


def test_masks_agree_with_geometry_without_occluders(make_sequence):
    # highbay-0: flat objects only, nothing can hide an object's centre
    seq = load_sequence(make_sequence(scene="highbay-0", camera="oblique", frames=5))
    agree, _, total = _agreement(seq, allow_occlusion=False)
    assert total > 200
    assert agree == total


@pytest.mark.parametrize("scene, camera", [("highbay-1", "oblique"), ("forest", "oblique"), ("forest", "nadir")])
def test_masks_agree_with_geometry_or_are_occluded(make_sequence, scene, camera):
    seq = load_sequence(make_sequence(scene=scene, camera=camera, frames=5))
    agree, occluded, total = _agreement(seq, allow_occlusion=True)
    assert total > 200
    assert agree + occluded == total
    assert agree > 0.5 * total


def test_masks_agree_with_geometry_through_lens_distortion(make_sequence):
    seq = load_sequence(make_sequence(scene="highbay-0", camera="nadir", frames=3, distortion=(-0.25, 0.08, 0.001, -0.001, 0.0)))
    assert len(seq.camera.distortion) == 5
    agree, _, total = _agreement(seq, allow_occlusion=False)
    assert total > 100 and agree >= 0.99 * total


def test_no_drift_means_odometry_equals_ground_truth(make_sequence):
    seq = load_sequence(make_sequence(scene="highbay-1", camera="nadir", frames=20, drift=0.0))
    world = seq.groundtruth.T_world_odom[None] @ seq.poses
    assert np.allclose(world, seq.groundtruth_poses, atol=1e-5)


def test_drift_is_on_position_and_yaw_only(make_sequence):
    seq = load_sequence(make_sequence(scene="forest", camera="oblique", frames=40, drift=5.0))
    world = seq.groundtruth.T_world_odom[None] @ seq.poses
    rpy_est = roll_pitch_yaw(world[:, :3, :3])
    rpy_gt = roll_pitch_yaw(seq.groundtruth_poses[:, :3, :3])
    # gravity stays observable: the camera's tilt off vertical is exact
    assert np.allclose(world[:, 2, :3], seq.groundtruth_poses[:, 2, :3], atol=1e-6)
    yaw_err = np.abs(wrap_angle(rpy_est[:, 2] - rpy_gt[:, 2]))
    pos_err = np.linalg.norm(world[:, :3, 3] - seq.groundtruth_poses[:, :3, 3], axis=1)
    assert yaw_err[0] < 1e-9 and pos_err[0] < 1e-6
    assert yaw_err[-1] > 1e-4 and pos_err[-1] > 0.1


def test_drift_statistics_follow_the_random_walk():
    """Final error variance ≈ walk² × path length; averaged over many simulated flights."""
    rng = np.random.default_rng(3)
    layout = build_layout("highbay-1", 0)
    poses = generate("lawnmower", layout.bounds, 200, 3.5, 0.0, 4.5, rng)
    length = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum()
    walk, yaw_walk = 0.02, 0.0
    finals = np.array([odometry(poses, np.random.default_rng(s), walk, yaw_walk)[-1, :3, 3] - poses[-1, :3, 3]
                       for s in range(400)])
    var_xy = finals[:, :2].var(axis=0)
    expected = walk ** 2 * length
    assert np.all(np.abs(var_xy / expected - 1) < 0.25)
    assert abs(finals[:, 2].var() / (0.09 * expected) - 1) < 0.25
    # yaw walk alone: the yaw error's variance grows the same way
    yaw_walk = 0.2
    yaws = np.array([roll_pitch_yaw(odometry(poses, np.random.default_rng(s), 0.0, yaw_walk)[-1, :3, :3])[2]
                     - roll_pitch_yaw(poses[-1, :3, :3])[2] for s in range(400)])
    assert abs(wrap_angle(yaws).var() / (np.radians(yaw_walk) ** 2 * length) - 1) < 0.25


def test_odometry_frames_differ_between_sequences(make_sequence):
    a = load_sequence(make_sequence(scene="highbay-1", camera="nadir", frames=4))
    b = load_sequence(make_sequence(scene="highbay-1", camera="oblique", frames=4))
    c = load_sequence(make_sequence(scene="highbay-1", camera="nadir", frames=4, seed=1))
    ta, tb, tc = (s.groundtruth.T_world_odom for s in (a, b, c))
    assert not np.allclose(ta, tb) and not np.allclose(ta, tc)
    for t in (ta, tb, tc):  # gravity-aligned: a yaw and a translation only
        assert np.allclose(t[2, :3], [0, 0, 1]) and np.allclose(t[:3, 2], [0, 0, 1])
    # the nadir and oblique flights follow different paths over the same objects
    assert a.groundtruth.objects == b.groundtruth.objects
    assert np.linalg.norm(a.groundtruth_poses[:, :2, 3] - b.groundtruth_poses[:, :2, 3], axis=1).mean() > 0.5


def test_takeoff_frames_are_a_few_degrees_apart(make_sequence):
    """Flights from one pad share nearly one odometry frame; random frames are far apart; images do not change."""
    from vista_core.data.geometry import roll_pitch_yaw
    from vista_core.simulation.simulate import TAKEOFF_HEADING_SD_DEG
    flights = [("nadir", "lawnmower", 0), ("oblique", "loop", 1), ("nadir", "lawnmower", 2)]
    take = [load_sequence(make_sequence(scene="highbay-1", camera=c, trajectory=t, frames=3, seed=s,
                                        odom_frame="takeoff")) for c, t, s in flights]
    rand = [load_sequence(make_sequence(scene="highbay-1", camera=c, trajectory=t, frames=3, seed=s))
            for c, t, s in flights]
    yaw = lambda seq: np.degrees(roll_pitch_yaw(seq.groundtruth.T_world_odom[:3, :3])[2])
    pos = lambda seq: seq.groundtruth.T_world_odom[:2, 3]
    for a in take[1:]:
        assert abs(yaw(a) - yaw(take[0])) < 5 * TAKEOFF_HEADING_SD_DEG
        assert np.linalg.norm(pos(a) - pos(take[0])) < 0.5
    assert max(abs((yaw(a) - yaw(rand[0]) + 180) % 360 - 180) for a in rand[1:]) > 20
    # the same flight in both frames: the same images, the same true poses, other odometry
    assert take[0].image_paths[0].read_bytes() == rand[0].image_paths[0].read_bytes()
    assert np.allclose(take[0].groundtruth_poses, rand[0].groundtruth_poses)
    assert not np.allclose(take[0].poses, rand[0].poses)


def test_simulation_is_deterministic(make_sequence, tmp_path):
    path = make_sequence(scene="highbay-1", camera="nadir", frames=4)
    again = tmp_path / "again"
    simulate(SimulationConfig(scene="highbay-1", camera="nadir", frames=4), again, progress=False)
    for name in ("poses.txt", "groundtruth.json", "groundtruth_poses.txt", "camera.json"):
        assert (path / name).read_bytes() == (again / name).read_bytes()
    for sub in ("images", "masks"):
        for f in sorted((path / sub).iterdir()):
            assert f.read_bytes() == (again / sub / f.name).read_bytes()


def _ground_stats(seq, frames=range(4)):
    imgs = np.stack([seq.image(i).astype(float) for i in frames])
    return imgs


def test_seasons_differ_the_way_the_real_flights_do(make_sequence):
    seqs = {s: load_sequence(make_sequence(scene="forest", camera="nadir", season=s, frames=4)) for s in SEASONS}
    base = seqs["summer-1"]
    for s, seq in seqs.items():
        # same objects, same flight: the masks are identical, only the appearance changes
        assert seq.groundtruth.objects == base.groundtruth.objects
        assert all(np.array_equal(seq.mask(i), base.mask(i)) for i in range(4))
    img = {s: _ground_stats(q) for s, q in seqs.items()}
    mean = {s: v.mean() for s, v in img.items()}
    green = {s: (v[..., 1] - (v[..., 0] + v[..., 2]) / 2).mean() for s, v in img.items()}
    # snow makes winter bright and colourless, summer foliage is green
    assert min(mean["winter-1"], mean["winter-2"]) > max(mean["summer-1"], mean["summer-2"], mean["late-spring"]) + 50
    assert min(green["summer-1"], green["summer-2"], green["late-spring"]) > 15
    assert max(abs(green["winter-1"]), abs(green["winter-2"])) < 8
    # early spring lies between: patchy snow, bare ground
    assert mean["summer-1"] < mean["early-spring"] < mean["winter-1"]
    # the sun moves between the two summer flights: shadows fall elsewhere
    diff_summer = np.abs(img["summer-1"] - img["summer-2"]).mean()
    assert diff_summer > 8
    assert np.abs(img["summer-1"] - img["winter-1"]).mean() > 2.5 * diff_summer
    # the spring pair (snow patches and bare trees against fresh foliage) differs more than the summer pair
    assert np.abs(img["early-spring"] - img["late-spring"]).mean() > 1.3 * diff_summer
    # overcast winter-2 has soft shadows: less edge energy on the open ground than sunny winter-1
    def ground_edges(seq, v):
        lap = np.stack([np.abs(cv2.Laplacian(cv2.GaussianBlur(x.mean(-1), (0, 0), 2), cv2.CV_64F)) for x in v])
        ground = np.stack([seq.mask(i) == 0 for i in range(4)])
        return lap[ground].mean()
    assert ground_edges(seqs["winter-2"], img["winter-2"]) < 0.7 * ground_edges(seqs["winter-1"], img["winter-1"])


def test_cli_simulate_and_check(tmp_path, capsys):
    out = tmp_path / "cli-seq"
    assert main(["simulate", "--scene", "highbay-0", "--camera", "oblique", "--frames", "3", "--out", str(out), "--quiet"]) == 0
    assert "3 frames" in capsys.readouterr().out
    assert main(["check", str(out), "--quiet"]) == 0
    assert "ok" in capsys.readouterr().out
    # refuses to overwrite, and leaves the sequence as it was
    before = (out / "poses.txt").read_bytes()
    assert main(["simulate", "--scene", "highbay-0", "--frames", "3", "--out", str(out), "--quiet"]) == 2
    assert "already exists" in capsys.readouterr().err
    assert (out / "poses.txt").read_bytes() == before
    assert main(["simulate", "--scene", "highbay-0", "--season", "winter-1", "--frames", "3", "--out", str(tmp_path / "x")]) == 2
    assert "indoors" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    meta = json.loads((out / "simulation.json").read_text())
    assert meta["trajectory"] == "loop" and meta["tilt"] == 45.0
