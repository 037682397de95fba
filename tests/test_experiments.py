"""`vista experiment quick`: every table's small version, end to end, and resuming."""

import json

import pytest

from vista_core.cli import main
from vista_core.experiments.pooling import wilson_interval

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("quick")
    assert main(["experiment", "quick", "--out", str(out), "--quiet"]) == 0
    return out


def test_quick_experiment_writes_every_table(quick):
    res = json.loads((quick / "results-quick.json").read_text())
    assert res["seeds"] == 2 and not res["pending"]
    row = res["conditions"]["highbay-1 nadir/nadir"]["methods"]
    assert set(row) == {"vista", "vista-size", "sos-match", "orb"}
    for method, r in row.items():
        assert r["flight_pairs"] == 2 and len(r["per_pair"]) == 2, method
        for protocol, pooled in r["pooled"].items():
            assert all(0.0 <= v <= 1.0 for v in pooled["recall"].values()), (method, protocol)
        # pooled relevant pairs are the flight pairs' together
        assert r["pooled"]["hull_iou"]["n_relevant"] == sum(p["n_relevant"] for p in r["per_pair"]), method
        assert r["n_pairs"] > 0 and r["time_per_pair_ms"] > 0 and r["map_mb"] > 0
    assert set(row["vista"]["pooled"]) == {"hull_iou", "shared_objects", "center_distance"}
    loc = row["vista"]["localization"]
    assert loc["n"] == 2 and 0 <= loc["success"] <= 2 and loc["wilson95"][0] <= loc["success_rate"] <= loc["wilson95"][1]
    far = res["conditions"]["highbay-1, maps that do not overlap"]
    assert not far["overlapping"] and far["methods"]["vista"]["localization"]["n"] == 2
    # the orb map stores descriptors: far larger than an object map
    assert row["orb"]["map_mb"] > 5 * row["vista"]["map_mb"]
    md = (quick / "results-quick.md").read_text()
    for heading in ("Map-level localisation", "Recall at precision, pooled", "Ablation", "Map size and search time",
                    "false localisations"):
        assert heading in md, heading
    assert (quick / "pr-quick-highbay-1_nadir-nadir.png").stat().st_size > 5000


def test_quick_experiment_resumes_without_redoing_work(quick):
    labels = next((quick / "matches").glob("*-vista")) / "labels.npz"
    stamp = labels.stat().st_mtime_ns
    assert main(["experiment", "quick", "--out", str(quick), "--quiet"]) == 0
    assert labels.stat().st_mtime_ns == stamp


def test_unknown_experiment_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["experiment", "nonsense", "--out", str(tmp_path)])


def test_wilson_interval():
    lo, hi = wilson_interval(10, 10)
    assert hi == pytest.approx(1.0) and 0.722 < lo < 0.723  # Wilson's lower bound for 10 of 10: 0.7225
    lo, hi = wilson_interval(0, 10)
    assert lo == 0.0 and 0.277 < hi < 0.278
    lo, hi = wilson_interval(5, 10)
    assert lo < 0.5 < hi and abs((0.5 - lo) - (hi - 0.5)) < 1e-12


def test_methods_option_runs_a_subset_and_reuses_the_rest(quick):
    labels = next((quick / "matches").glob("*-vista")) / "labels.npz"
    stamp = labels.stat().st_mtime_ns
    assert main(["experiment", "quick", "--out", str(quick), "--quiet", "--methods", "sos-match,vista"]) == 0
    res = json.loads((quick / "results-quick.json").read_text())
    assert set(res["conditions"]["highbay-1 nadir/nadir"]["methods"]) == {"vista", "sos-match"}
    assert set(res["conditions"]["highbay-1, maps that do not overlap"]["methods"]) == {"vista"}
    assert labels.stat().st_mtime_ns == stamp  # nothing searched again
    assert main(["experiment", "quick", "--out", str(quick), "--quiet"]) == 0  # every method's tables back
    res = json.loads((quick / "results-quick.json").read_text())
    assert set(res["conditions"]["highbay-1 nadir/nadir"]["methods"]) == {"vista", "vista-size", "sos-match", "orb"}


def test_methods_option_refuses_what_cannot_run(tmp_path):
    from vista_core.experiments.model import ExperimentError
    from vista_core.experiments.runner import run_experiment
    with pytest.raises(ExperimentError, match="unknown method.*nonsense"):
        run_experiment("quick", tmp_path, methods=("vista", "nonsense"))
    with pytest.raises(ExperimentError, match="no condition of 'quick' runs vista-topk"):
        run_experiment("quick", tmp_path, methods=("vista-topk",))
    with pytest.raises(ExperimentError, match="no methods to choose"):
        run_experiment("online-quick", tmp_path, methods=("vista",))
    assert list(tmp_path.iterdir()) == []  # refused before anything is written
    with pytest.raises(SystemExit):
        main(["experiment", "quick", "--out", str(tmp_path), "--methods", " , "])
