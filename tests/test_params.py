import dataclasses

import pytest

from vista_core import params as P


def test_defaults_follow_the_paper_experiment_1_column():
    p = P.VistaParams()
    assert p.tracking.group_size == 50 and p.tracking.area_threshold == 0.5
    assert p.mapping.min_detections == 3
    assert (p.submaps.inlier_percentile, p.submaps.inlier_percentile_oblique) == (85.0, 80.0)
    assert (p.submaps.window_size, p.submaps.window_step, p.submaps.max_landmarks) == (2.0, 1.0, 50)
    assert (p.clipper.sigma, p.clipper.epsilon, p.clipper.min_pair_distance) == (0.05, 0.1, 0.2)
    assert p.search.min_correspondences == 4 and p.search.max_roll_pitch == 6.0
    e = p.evaluation
    assert (e.overlap_threshold, e.max_yaw_error, e.max_translation_error) == (0.667, 30.0, 1.5)


def test_experiment_0_and_forest_presets():
    p0 = P.preset("exp0")
    assert p0.submaps.inlier_percentile == 95.0 and p0.submaps.inlier_percentile_oblique == 95.0
    assert p0.clipper.min_pair_distance == 0.1 and p0.search.max_roll_pitch == 10.0
    assert P.preset("exp1") == P.VistaParams()
    f = P.preset("forest")
    assert f.submaps.window_size > 10 * P.VistaParams().submaps.window_size
    assert f.clipper.sigma > 10 * P.VistaParams().clipper.sigma
    with pytest.raises(P.ParameterError, match="unknown preset"):
        P.preset("nope")


@pytest.mark.parametrize("suffix", [".yaml", ".toml"])
def test_save_load_round_trip(tmp_path, suffix):
    p = P.preset("forest").replace(clipper={"sigma": 0.33}, tracking={"prompt": "box"})
    path = tmp_path / f"p{suffix}"
    P.save(p, path)
    assert P.load(path) == p
    assert "γ" in path.read_text(encoding="utf-8")  # fields documented with the paper's symbols


def test_partial_file_keeps_base_values(tmp_path):
    path = tmp_path / "p.yaml"
    path.write_text("clipper:\n  min_pair_distance: 0.3\n", encoding="utf-8")
    p = P.load(path, P.preset("exp0"))
    assert p.clipper.min_pair_distance == 0.3
    assert p.search.max_roll_pitch == 10.0


@pytest.mark.parametrize("text, message", [
    ("clipper:\n  sigma: -1\n", "below its minimum"),
    ("clipper:\n  sigma: abc\n", "finite number"),
    ("tracking:\n  group_size: 2.5\n", "integer"),
    ("tracking:\n  prompt: lasso\n", "one of"),
    ("clipper:\n  sigmaa: 1\n", "unknown parameter clipper.sigmaa"),
    ("nonsense:\n  a: 1\n", "unknown parameter section"),
    ("submaps:\n  inlier_percentile: 120\n", "above its maximum"),
    ("clipper: [1, 2\n", "cannot parse"),
])
def test_bad_files_are_refused_naming_the_file(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text, encoding="utf-8")
    with pytest.raises(P.ParameterError, match=message) as info:
        P.load(path)
    assert "bad.yaml" in str(info.value)


def test_every_field_is_documented_and_printable():
    text = P.describe(P.VistaParams())
    for name, section in P.VistaParams().sections().items():
        assert f"\n{name}\n" in f"\n{text}\n", name
        for f in dataclasses.fields(section):
            assert f.metadata["doc"], f.name
            assert f.name in text
    for symbol in ("g", "θ_a", "n_min", "Ω", "w", "α", "n_max", "σ", "ε", "γ", "S_max", "θ_o", "θ_RP", "θ_Y", "T_max"):
        assert f" {symbol} " in text, symbol


def test_params_are_immutable_and_validated_on_construction():
    p = P.VistaParams()
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.clipper.sigma = 1.0  # type: ignore[misc]
    with pytest.raises(P.ParameterError):
        P.VistaParams(clipper=P.ClipperParams(rounding="bogus"))
