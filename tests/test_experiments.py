"""`vista experiment quick`: every table's small version, end to end, and resuming."""

import json

import pytest

from vista_core.cli import main

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def quick(tmp_path_factory):
    out = tmp_path_factory.mktemp("quick")
    assert main(["experiment", "quick", "--out", str(out), "--quiet"]) == 0
    return out


def test_quick_experiment_writes_every_table(quick):
    res = json.loads((quick / "results-quick.json").read_text())
    row = res["comparisons"]["highbay-1 nadir/nadir"]["methods"]
    assert set(row) == {"vista", "vista-point", "id-order", "sos-match", "orb"}
    for method, r in row.items():
        assert all(0.0 <= v <= 1.0 for v in r["recall"].values()), method
        assert r["n_pairs"] > 0 and r["time_per_pair_ms"]["mean"] > 0
        assert r["map_mb"][0] > 0
    # the orb map stores descriptors: far larger than an object map
    assert row["orb"]["map_mb"][0] > 5 * row["vista"]["map_mb"][0]
    md = (quick / "results-quick.md").read_text()
    top = row["vista"]["top"]
    assert 0 <= top["correct"] <= top["k"] <= 10
    for heading in ("Recall at precision", "Ablation", "Map size and search time", "top-10 hypotheses correct"):
        assert heading in md
    assert (quick / "pr-quick-highbay-1_nadir-nadir.png").stat().st_size > 5000


def test_quick_experiment_resumes_without_redoing_work(quick):
    evaluation = next((quick / "matches").glob("*-vista")) / "evaluation.json"
    stamp = evaluation.stat().st_mtime_ns
    assert main(["experiment", "quick", "--out", str(quick), "--quiet"]) == 0
    assert evaluation.stat().st_mtime_ns == stamp


def test_unknown_experiment_is_refused(tmp_path, capsys):
    with pytest.raises(SystemExit):
        main(["experiment", "nonsense", "--out", str(tmp_path)])
