"""The map-level answer (vista localize) and the evaluation's new figures, on small simulated maps."""

import json
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from vista_core.cli import main
from vista_core.evaluation.protocol import pair_relevance, run_evaluate, true_transform
from vista_core.localization.answer import LocalizationError, load_localization, localization_error, localize
from vista_core.mapping.runs import load_run, run_map
from vista_core.matching.match_files import load_match, run_match
from vista_core.params import VistaParams


def test_localize_recovers_the_true_transform(viewer_pair):
    ra, rb, m, params = viewer_pair
    loc = localize(m, ra.map.mu, rb.map.mu, ra.map.cov, rb.map.cov, params)
    assert loc.status == "localized" and 0 < loc.confidence <= 1
    assert len(loc.supporting_pairs) >= params.localization.min_supporting_pairs
    err = localization_error(loc.T_ab, true_transform(ra.sequence(), rb.sequence()), rb.map.mu)
    assert err["translation_m"] < 0.1 and err["yaw_deg"] < 1.0 and max(err["roll_deg"], err["pitch_deg"]) < 1.0
    # every association used lies close under the answer
    la, lb = loc.associations[:, 0], loc.associations[:, 1]
    placed = rb.map.mu[lb] @ loc.T_ab[:3, :3].T + loc.T_ab[:3, 3]
    assert np.all(np.linalg.norm(ra.map.mu[la] - placed, axis=1) < params.localization.inlier_distance)


@pytest.fixture(scope="module")
def two_worlds(viewer_runs, make_sequence, tmp_path_factory):
    """Map A of the viewer runs, a map of another world (world seed 7) and their match."""
    root = tmp_path_factory.mktemp("two-worlds")
    params = viewer_runs["params"]
    other = make_sequence(scene="highbay-1", camera="nadir", trajectory="lawnmower", frames=60, drift=0.0, world_seed=7)
    run_map(other, root / "other", params, tracker="groundtruth", workers=1, progress=False)
    run_match(viewer_runs["nadir"], root / "other", root / "match", params, workers=2, progress=False)
    return {"a": viewer_runs["nadir"], "b": root / "other", "match": root / "match", "params": params}


def test_maps_that_do_not_overlap_are_not_localized(two_worlds):
    params = two_worlds["params"]
    ra, rb, m = load_run(two_worlds["a"]), load_run(two_worlds["b"]), load_match(two_worlds["match"])
    assert m.pairs.hypotheses(params.search.min_correspondences).sum() > 50  # plenty of (wrong) hypotheses
    loc = localize(m, ra.map.mu, rb.map.mu, ra.map.cov, rb.map.cov, params)
    assert loc.status == "not_localized" and loc.T_ab is None and loc.candidate_T_ab is not None


# an answer so demanding of its margin that two worlds' strongest cluster is ambiguous, not dismissed
AMBIGUOUS = "localization:\n  min_supporting_pairs: 1\n  min_support: 0\n  min_margin: 1000000\nsubmaps:\n  max_landmarks: 15\n"


def test_two_worlds_hand_on_no_transform(two_worlds, tmp_path, capsys):
    """loc.json's T_ab is null unless localised; the strongest candidate is under candidate_T_ab."""
    (tmp_path / "p.yaml").write_text(AMBIGUOUS, encoding="utf-8")
    for extra in ([], ["--params", str(tmp_path / "p.yaml")]):
        out = tmp_path / f"loc{len(extra)}"
        assert main(["localize", str(two_worlds["a"]), str(two_worlds["b"]), "--match", str(two_worlds["match"]),
                     "--out", str(out), "--quiet", *extra]) == 0
        data = json.loads((out / "loc.json").read_text())
        assert data["status"] == ("ambiguous" if extra else "not_localized"), data["status"]
        assert data["T_ab"] is None and "roll_pitch_yaw_deg" not in data
        assert np.asarray(data["candidate_T_ab"]).shape == (4, 4)
        assert load_localization(out)["T_ab"] is None
        assert "T_AB" not in capsys.readouterr().out
    # a loc.json written before this rule hands its transform on as a candidate only
    data["T_ab"] = data.pop("candidate_T_ab")
    (out / "loc.json").write_text(json.dumps(data), encoding="utf-8")
    read = load_localization(out)
    assert read["T_ab"] is None and read["candidate_T_ab"] == data["T_ab"]


def test_cli_localize_writes_loc_json_and_refuses_bad_matches(viewer_runs, tmp_path, capsys):
    out = tmp_path / "loc"
    assert main(["localize", str(viewer_runs["nadir"]), str(viewer_runs["oblique"]), "--match",
                 str(viewer_runs["match"]), "--out", str(out), "--quiet"]) == 0
    data = json.loads((out / "loc.json").read_text())
    for key in ("status", "T_ab", "confidence", "supporting_pairs", "associations"):
        assert key in data, key
    assert data["status"] == "localized" and np.asarray(data["T_ab"]).shape == (4, 4)
    assert data["candidate_T_ab"] == data["T_ab"]
    assert load_localization(out)["status"] == "localized"
    # the README's field list is the file's: every key named, and nothing named that the file lacks
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    listed = readme[readme.index("`LOC/loc.json`: `status`"):readme.index("every\nparameter.")]
    named = set(re.findall(r"`(\w+)`", listed)) - {"localized", "ambiguous", "not_localized"}
    assert named == set(data) - {"run_a", "run_b", "match", "s_max", "params"}, named ^ set(data)
    capsys.readouterr()
    # an empty match folder, and a match of other maps (A against itself), are refused in one line
    (tmp_path / "empty").mkdir()
    assert main(["localize", str(viewer_runs["nadir"]), str(viewer_runs["oblique"]), "--match",
                 str(tmp_path / "empty"), "--out", str(tmp_path / "l2")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "match.json" in err
    assert main(["localize", str(viewer_runs["oblique"]), str(viewer_runs["nadir"]), "--match",
                 str(viewer_runs["match"]), "--out", str(tmp_path / "l3")]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "landmarks" in err
    assert not (tmp_path / "l2").exists() and not (tmp_path / "l3").exists()  # nothing half-written


@pytest.mark.parametrize("t_ab", [
    "[[1, 0], [0]]",                                   # ragged: numpy would raise on it
    "[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, " + "9" * 400 + "]]",  # overflows a float
    '[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, "1"]]',
    "[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, true]]",
    "[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, NaN]]",
    "[[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0]]",
    '"identity"',
])
def test_a_forged_loc_json_is_refused_naming_it(tmp_path, t_ab):
    path = tmp_path / "loc.json"
    path.write_text('{"status": "localized", "T_ab": ' + t_ab + "}", encoding="utf-8")
    with pytest.raises(LocalizationError, match=r"loc\.json") as info:
        load_localization(tmp_path)
    assert len(str(info.value).splitlines()) == 1


def test_relevance_protocols_on_a_map_against_itself(viewer_runs):
    run = load_run(viewer_runs["nadir"])
    seq = run.sequence()
    params = viewer_runs["params"]
    from vista_core.matching import submaps as SM
    from vista_core.matching.search import SearchResult, search
    sub = SM.build(run.map.mu, params.submaps, run.camera_tilt_deg)
    n = len(sub)
    pairs = np.array([(i, j) for i in range(n) for j in range(n) if i == j or abs(i - j) > 6])
    res = search(run.map.mu, run.map.mu, sub, sub, params, workers=2, pairs=pairs)
    diag = res.pairs.sub_a == res.pairs.sub_b
    for protocol in ("hull_iou", "shared_objects", "center_distance"):
        value, relevant = pair_relevance(res, run.map.mu, run.map.mu, seq, seq, params.evaluation, protocol)
        assert relevant[diag].all(), protocol  # a submap and itself: full overlap, the same objects, one centre
        assert relevant[~diag].mean() < 0.2, protocol
    jac, _ = pair_relevance(res, run.map.mu, run.map.mu, seq, seq, params.evaluation, "shared_objects")
    assert np.allclose(jac[diag], 1.0)
    dist, _ = pair_relevance(res, run.map.mu, run.map.mu, seq, seq, params.evaluation, "center_distance")
    assert np.allclose(dist[diag], 0.0)


def test_evaluate_reports_the_localisation_and_every_protocol(viewer_runs):
    res = run_evaluate(viewer_runs["match"])
    assert set(res["protocols"]) == {"hull_iou", "shared_objects", "center_distance"}
    assert res["protocols"][res["relevance"]]["n_relevant"] == res["n_relevant"]
    loc = res["localization"]
    assert loc["status"] == "localized" and loc["success"] and loc["error"]["translation_m"] < 0.1
    # tighter limits than the answer meets turn the same answer into a failure
    tight = viewer_runs["params"].replace(evaluation={"max_localization_translation_error": 1e-4})
    assert not run_evaluate(viewer_runs["match"], params=tight)["localization"]["success"]


def test_a_map_against_itself_is_refused_in_one_line_unless_allowed(viewer_runs, tmp_path, monkeypatch, capsys):
    from vista_core.mapping import landmark_map as LM
    a, b, match = viewer_runs["nadir"], viewer_runs["oblique"], viewer_runs["match"]
    monkeypatch.chdir(a.parent)
    (tmp_path / "link").symlink_to(a)
    copy = tmp_path / "copy"  # a second run of the same sequence and parameters
    shutil.copytree(a, copy)
    moved = tmp_path / "moved"  # the same landmarks, run.json naming another sequence
    shutil.copytree(a, moved)
    info = json.loads((moved / "run.json").read_text())
    (moved / "run.json").write_text(json.dumps({**info, "sequence": str(tmp_path / "elsewhere")}))
    cases = {(str(a), str(a)): "the same run folder", (f"./{a.name}/", str(a)): "the same run folder",
             (str(a), str(tmp_path / "link")): "the same run folder",
             (str(copy), str(a)): "two runs of the same sequence", (str(a), str(moved)): "identical landmarks"}
    for (ra, rb), why in cases.items():
        for cmd in (["match", ra, rb, "--out", str(tmp_path / "m")],
                    ["localize", ra, rb, "--out", str(tmp_path / "l")],
                    ["localize", ra, rb, "--match", str(match), "--out", str(tmp_path / "l")]):
            assert main(cmd) == 2, cmd
            out, err = capsys.readouterr()
            assert out == "" and len(err.strip().splitlines()) == 1 and why in err and "--allow-self" in err, (cmd, err)
            assert not (tmp_path / "m").exists() and not (tmp_path / "l").exists()
    # --allow-self lets it through to the next check (this match is of A x B, not A x A)
    assert main(["localize", str(a), str(a), "--match", str(match), "--out", str(tmp_path / "l"), "--allow-self"]) == 2
    err = capsys.readouterr().err
    assert "landmarks" in err and "itself" not in err
    # another run of the sequence (other parameters, other landmarks) is not the same map; A x B never was
    other = tmp_path / "other"
    shutil.copytree(a, other)
    info = json.loads((other / "run.json").read_text())
    info["params"]["mapping"]["min_detections"] += 1
    (other / "run.json").write_text(json.dumps(info))
    m = LM.load(other / "map.vmap")
    LM.save(m.subset(np.arange(len(m)) > 0), other / "map.vmap")
    assert main(["localize", str(other), str(b), "--match", str(match), "--out", str(tmp_path / "l")]) == 2
    assert "itself" not in capsys.readouterr().err
    assert main(["localize", str(a), str(b), "--match", str(match), "--out", str(tmp_path / "l"), "--quiet"]) == 0
