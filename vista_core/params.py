"""Every tunable of the method, one typed dataclass per stage, under the paper's names.

Each field carries metadata: the paper's symbol, its unit, a one-line description, its
valid range and, for the thresholds the inspector offers, a slider range. Defaults follow
the paper's hyperparameter table (Experiment 1 column); named presets give the
Experiment 0 column and a forest scene scaled to drone altitude.

A component declares its own parameters the same way: a frozen dataclass deriving from
``ParamSection`` with ``param(...)`` fields. The front-end backends registered in
``vista_core.frontend.registry`` each bring one such section (``classical``, ``flow``, ``sam``,
``sam2``); they travel inside ``VistaParams`` and parameter files like the stages' own.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, ClassVar, Mapping

from vista_core.errors import VistaError
from vista_core.data.files import atomic_write_text, lf_line_ends, read_bytes


class ParameterError(VistaError):
    """A parameter file or value is invalid."""


# parameter files are small; anything larger is not one
MAX_FILE_BYTES = 1 << 20
MAX_NESTING = 16


def param(default: Any, symbol: str = "", unit: str = "", doc: str = "", lo: float | None = None,
          hi: float | None = None, choices: tuple[str, ...] | Callable[[], tuple[str, ...]] | None = None,
          ui: tuple[float, float, float] | None = None, label: str = "") -> Any:
    """A documented parameter field: the paper's symbol, unit, meaning, valid range [lo, hi] or choices
    (a tuple, or a function giving it), and for live thresholds the inspector's slider (min, max, step)
    with a short ``label`` (the symbol and unit are added to it)."""
    return field(default=default, metadata={"symbol": symbol, "unit": unit, "doc": doc, "min": lo, "max": hi,
                                            "choices": choices, "ui": ui, "label": label})


def gui_label(f: dataclasses.Field) -> str:
    """A short label for a control of field ``f``: symbol, label, unit, e.g. "γ min distance (m)"."""
    md = f.metadata
    unit = {"percent": "%"}.get(md["unit"], md["unit"])
    unit = unit if unit in ("%", "m", "deg", "px") else ""
    return " ".join(x for x in (md["symbol"], md.get("label") or f.name.replace("_", " "), f"({unit})" if unit else "") if x)


def choices_of(f: dataclasses.Field) -> tuple[str, ...] | None:
    c = f.metadata.get("choices")
    return c() if callable(c) else c


def _short(value: Any, limit: int = 60) -> str:
    """repr of a value, cut short: an error message never prints a huge input."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + f"... ({len(text)} characters)"


def _name(key: Any, limit: int = 40) -> str:
    """A key as written, cut short."""
    text = str(key)
    return text if len(text) <= limit else text[:limit] + "..."


def check_field(section: str, f: dataclasses.Field, value: Any) -> None:
    """Raise ParameterError unless ``value`` suits field ``f`` of ``section``."""
    name = f"{section}.{f.name}"
    md = f.metadata
    if f.type in ("int", int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParameterError(f"{name} must be an integer, got {_short(value)}")
    elif f.type in ("float", float):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ParameterError(f"{name} must be a finite number, got {_short(value)}")
    elif f.type in ("str", str):
        if not isinstance(value, str):
            raise ParameterError(f"{name} must be a string, got {_short(value)}")
    options = choices_of(f)
    if options and value not in options:
        raise ParameterError(f"{name} must be one of {', '.join(options)}, got {_short(value)}")
    if md.get("min") is not None and value < md["min"]:
        raise ParameterError(f"{name} = {value} is below its minimum {md['min']} {md['unit']}".rstrip())
    if md.get("max") is not None and value > md["max"]:
        raise ParameterError(f"{name} = {value} is above its maximum {md['max']} {md['unit']}".rstrip())


class ParamSection:
    """Base of a stage's (or component's) frozen parameter dataclass: validated on construction."""

    section: ClassVar[str] = ""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            check_field(self.section, f, getattr(self, f.name))

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], base: "ParamSection | None" = None):
        """The section from a mapping; fields it leaves out keep ``base``'s values (or the defaults)."""
        if not isinstance(data, Mapping):
            raise ParameterError(f"parameter section {cls.section!r} must be a table")
        known = {f.name: f for f in dataclasses.fields(cls)}
        values = dataclasses.asdict(base) if base is not None else {}
        for key, value in data.items():
            if key not in known:
                raise ParameterError(f"unknown parameter {cls.section}.{_name(key)} (known: {', '.join(known)})")
            if known[key].type in ("float", float) and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            check_field(cls.section, known[key], value)
            values[key] = value
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class TrackingParams(ParamSection):
    """Auto-segmentation tracking (paper §III-A); the backends' own settings are in their sections."""

    section: ClassVar[str] = "tracking"
    group_size: int = param(50, "g", "frames", "image group batch size", 1, 100000)
    area_threshold: float = param(0.5, "θ_a", "fraction", "re-segment when tracked masks cover less of the image than this", 0.0, 1.0)
    grid_points: int = param(32, "", "points per side", "grid of point prompts for segment-everything", 2, 256)
    new_mask_max_overlap: float = param(0.2, "", "fraction", "spatial filter: a new mask may overlap tracked masks by at most this share of its area", 0.0, 1.0)
    min_mask_area: int = param(4, "", "px", "smallest mask a segmenter keeps (classical: its region's interior, before it takes back its edge ring)", 1, 10**7)
    max_mask_area_fraction: float = param(0.2, "", "fraction", "largest mask kept, as a share of the image", 0.0, 1.0)
    nms_iou: float = param(0.7, "", "IoU", "de-duplication threshold between masks", 0.0, 1.0)
    stability_threshold: float = param(0.5, "", "IoU", "minimum stability score of a mask (IoU of the mask at a strict and a loose threshold)", 0.0, 1.0)
    prompt: str = param("mask", "", "", "how an object is handed to the propagator", choices=("mask", "box", "point"))
    min_track_area: int = param(10, "", "px", "a track ends when its mask shrinks below this", 1, 10**7)
    segmenter: str = param("classical", "", "", "segment-everything backend (its settings: the section of that name)",
                           choices=lambda: tuple(BACKEND_SECTIONS["segmenter"]))
    propagator: str = param("flow", "", "", "mask propagation backend (its settings: the section of that name)",
                            choices=lambda: tuple(BACKEND_SECTIONS["propagator"]))
    stills: str = param("auto", "", "", "sparse stills: carry masks between frames far apart with the known relative "
                                        "pose (a ground-plane warp, then the flow propagator): auto, when the warp "
                                        "moves the image more than stills_min_motion; always; never (optical flow only)",
                        choices=("auto", "always", "never"))
    detection_point: str = param("centroid", "", "", "a track's detection in each frame: centroid, its mask's "
                                                    "centroid (the paper); anchored, its first centroid carried by "
                                                    "the corners tracked inside the mask, so that it follows one "
                                                    "surface point while the mask changes shape (preset desk)",
                                 choices=("centroid", "anchored"))
    stills_min_motion: float = param(150.0, "", "px", "stills auto: the pose warp's median image motion above which "
                                                     "two frames count as far apart", 0.0, 1e6)


@dataclass(frozen=True)
class MappingParams(ParamSection):
    """Per-track triangulation with gtsam (paper §III-A, mapping)."""

    section: ClassVar[str] = "mapping"
    min_detections: int = param(3, "n_min", "detections", "fewest detections a track needs to be triangulated", 2, 10**6)
    pixel_sigma: float = param(2.0, "σ_px", "px", "standard deviation of a centroid detection: the noise itself "
                                                "(noise_model fixed), else its floor, which stands for what the "
                                                "residuals cannot show (pose error, the centroid's bias)", 1e-3, 1e3)
    min_parallax: float = param(0.0, "β_min", "deg", "smallest parallax: the largest angle two camera centres "
                                                    "subtend at the triangulated point; below it a track is dropped "
                                                    "as low_parallax (presets desk and field: 2)", 0.0, 90.0)
    noise_model: str = param("track", "", "", "centroid noise of a track: fixed, σ_px; sequence, a robust figure from "
                                              "all tracks' reprojection residuals (σ_seq, at least σ_px); track, the "
                                              "track's own residuals shrunk towards σ_seq with ν_0 pseudo-degrees of "
                                              "freedom (at least σ_px)", choices=("fixed", "sequence", "track"))
    noise_prior_dof: float = param(6.0, "ν_0", "degrees of freedom", "noise_model track: weight of σ_seq in a "
                                                                     "track's σ (a track of n detections brings "
                                                                     "2n - 3)", 0.0, 1e6)
    image_timing: str = param("camera", "", "", "when each image row was seen against the poses' clock: camera, at "
                                              "the image's timestamp, with camera.json's rolling-shutter readout_s "
                                              "(absent: a global shutter); estimate, the time offset and readout "
                                              "under which the tracks reproject best, their uncertainty carried "
                                              "into the covariances (preset desk)", choices=("camera", "estimate"))
    camera_mount: str = param("pose", "", "", "the camera's pose against the poses': pose, exactly theirs; estimate, "
                                             "the mount in the camera frame (three translations, three rotations: a "
                                             "hand-eye calibration's error; a rotation also stands for a principal-"
                                             "point error) under which the tracks reproject best, each axis searched "
                                             "over the range that moves the tracks' depths by up to half, and its "
                                             "uncertainty, offset² + standard error² per axis, carried into the "
                                             "covariances; the landmarks stay where the poses put them (preset desk)",
                               choices=("pose", "estimate"))
    chi2_quantile: float = param(0.999, "", "probability", "chi-square gate on the reprojection error", 0.5, 1.0 - 1e-12)
    max_iterations: int = param(50, "", "iterations", "Levenberg-Marquardt iteration limit", 1, 10**5)


@dataclass(frozen=True)
class SubmapParams(ParamSection):
    """Landmark filter and geometric submaps (paper §III-B)."""

    section: ClassVar[str] = "submaps"
    inlier_percentile: float = param(85.0, "Ω", "percent", "Mahalanobis inlier percentile kept, nadir maps", 0.0, 100.0,
                                     ui=(0.0, 100.0, 1.0), label="inliers, nadir")
    inlier_percentile_oblique: float = param(80.0, "Ω", "percent", "Mahalanobis inlier percentile kept, oblique maps",
                                             0.0, 100.0, ui=(0.0, 100.0, 1.0), label="inliers, oblique")
    window_size: float = param(2.0, "w", "m", "side of the square submap window", 1e-6, 1e6, ui=(0.25, 10.0, 0.25), label="window")
    window_step: float = param(1.0, "α", "m", "step between submap centres", 1e-6, 1e6, ui=(0.25, 10.0, 0.25), label="step")
    max_landmarks: int = param(50, "n_max", "landmarks", "most landmarks in a submap, closest to its centre", 3, 10**6,
                               ui=(3, 200, 1), label="per submap")
    min_landmarks: int = param(3, "", "landmarks", "submaps with fewer landmarks are dropped", 3, 10**6)
    max_sigma_fraction: float = param(0.5, "", "fraction of w", "landmarks whose largest standard deviation exceeds "
                                                             "this x w are kept out of Ω and the windows (0: keep all)",
                                      0.0, 1e6)
    oblique_tilt: float = param(20.0, "", "deg", "a map whose median camera tilt off nadir exceeds this counts as oblique "
                                                 "(decided where the submaps are built)", 0.0, 90.0)
    grid_origin: str = param("extent", "", "", "where the window grid starts: extent, at the inliers' lowest x and y; "
                                               "frame, at multiples of α in the odometry frame, so maps whose odometry "
                                               "frames agree (flights from one take-off spot) get coinciding windows",
                             choices=("extent", "frame"))


@dataclass(frozen=True)
class ClipperParams(ParamSection):
    """CLIPPER pairwise-consistency data association (paper §III-B)."""

    section: ClassVar[str] = "clipper"
    sigma: float = param(0.05, "σ", "m", "pairwise consistency expected noise", 1e-9, 1e6, ui=(0.005, 1.0, 0.005), label="noise")
    epsilon: float = param(0.1, "ε", "m", "cutoff of the weighting function s(x)", 1e-9, 1e6, ui=(0.01, 2.0, 0.01), label="cutoff")
    min_pair_distance: float = param(0.2, "γ", "m", "min. distance between two matched points within one map", 0.0, 1e6,
                                     ui=(0.0, 2.0, 0.05), label="min distance")
    rounding: str = param("dsd_heu", "", "", "rounding of the relaxed solution", choices=("dsd_heu", "nonzero", "dsd"))
    size_weighting: str = param("none", "", "", "object-size term: pairwise scores times sqrt(w_p w_q), w the size ratio "
                                                "min/max of an association's two objects (geometric), or none",
                                choices=("none", "geometric"))
    min_size_ratio: float = param(0.0, "", "ratio", "object-size term: drop associations whose objects' size ratio "
                                                    "min/max is below this (0: keep all)", 0.0, 1.0)
    tolerance_scale: float = param(1.0, "", "factor", "solver option: multiplies the gradient ascent's stopping "
                                                      "tolerances (1 = the reference's iterates)", 1.0, 1e9)
    kcore_pruning: str = param("off", "", "", "solver option (CLIPPER+): before the gradient ascent, drop associations "
                                              "whose k-core number rules them out of a clique as large as a greedy one",
                               choices=("off", "on"))
    warm_start: str = param("off", "", "", "solver option, inspector only: start a pair from its solution under the "
                                           "previous σ, ε or γ instead of u0 = 1", choices=("off", "on"))


@dataclass(frozen=True)
class AssociationParams(ParamSection):
    """Descriptor-proposed associations before CLIPPER (``matching.descriptors``): top_k = 0 keeps all-to-all."""

    section: ClassVar[str] = "association"
    top_k: int = param(0, "k", "landmarks", "each landmark's k most similar landmarks (by local descriptor) in the "
                                            "other submap become its associations; 0: all-to-all, the paper's",
                       0, 10**6, ui=(0, 20, 1), label="proposals")
    mutual: str = param("off", "", "", "on: keep an association only when each of its landmarks is among the "
                                       "other's top k; off: when either is", choices=("off", "on"))
    ratio: float = param(1.0, "ρ", "ratio", "keep a proposal only when its descriptor distance is at most ρ times "
                                            "the landmark's (k+1)-th smallest (Lowe's test at k = 1); 1: off; "
                                            "in (0, 1]", 0.0, 1.0, ui=(0.05, 1.0, 0.05), label="ratio test")
    radius: float = param(1.0, "r", "m", "descriptor neighbourhood: the landmarks within r horizontally (and their "
                                         "height offsets, clamped to ±r)", 1e-6, 1e6, ui=(0.25, 5.0, 0.25),
                          label="descriptor radius")
    radial_bins: int = param(6, "B_r", "bins", "descriptor bins of horizontal distance over [0, r] (soft)", 1, 64)
    height_bins: int = param(3, "B_z", "bins", "descriptor bins of height offset over [-r, r] (soft)", 1, 64)
    size_weight: float = param(10.0, "λ_s", "per log ratio", "weight of |log(size_a / size_b)| in the descriptor "
                                                            "distance, where both sizes are known (0: geometry only)",
                               0.0, 1e6)

    prior_scale: float = param(0.0, "τ", "descriptor distance", "optional association-weight prior (ROMAN-style): "
                                                                 "each proposed association weighted by "
                                                                 "w = exp(-distance / τ), the pairwise scores s_pq "
                                                                 "times sqrt(w_p w_q); 0: off", 0.0, 1e9)

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.ratio > 0.0:
            raise ParameterError(f"association.ratio must lie in (0, 1], got {_short(self.ratio)}")

    @property
    def proposes(self) -> bool:
        """Whether associations are proposed (top_k > 0) instead of all-to-all."""
        return self.top_k > 0

    def effective(self) -> "AssociationParams":
        """The section as far as it changes a search: with top_k = 0 (all-to-all) every other field is moot, so
        the defaults stand for it (a cache key that is the same for every all-to-all setting)."""
        return self if self.proposes else AssociationParams()


@dataclass(frozen=True)
class SearchParams(ParamSection):
    """All-to-all submap correspondence search (paper §III-B)."""

    section: ClassVar[str] = "search"
    min_correspondences: int = param(4, "S_max", "correspondences", "a pair is a hypothesis when |S| exceeds this", 0, 10**6,
                                     ui=(0, 30, 1), label="min |S|")
    max_roll_pitch: float = param(6.0, "θ_RP", "deg", "prune transforms whose roll or pitch exceeds this", 0.0, 180.0,
                                  ui=(0.0, 45.0, 0.5), label="roll/pitch")
    workers: int = param(0, "", "threads", "threads matching submap pairs; 0 = all cores", 0, 1024)
    max_pairs: int = param(5_000_000, "", "pairs", "refuse a search of more submap pairs (α and w decide how many)", 1, 10**9)
    prefilter_top_k: int = param(0, "K", "submaps", "approximate prefilter: match each submap of A only with the K submaps "
                                                   "of B of most similar distance histogram (0: off, every pair)", 0, 10**6)
    max_pair_edges: int = param(50_000_000, "", "edges", "refuse a submap pair whose consistency graph would hold more "
                                                         "consistent association pairs (about 24 bytes each)", 1, 10**10)


@dataclass(frozen=True)
class EvaluationParams(ParamSection):
    """Precision/recall protocol (paper §IV-B)."""

    section: ClassVar[str] = "evaluation"
    overlap_threshold: float = param(0.667, "θ_o", "IoU", "submap pairs overlapping more than this are relevant", 0.0, 1.0)
    max_yaw_error: float = param(30.0, "θ_Y", "deg", "largest yaw error of a correct transform", 0.0, 180.0)
    max_translation_error: float = param(1.5, "T_max", "m", "largest translation error of a correct transform", 0.0, 1e6)
    max_roll_pitch_error: float = param(6.0, "θ_RP", "deg", "largest roll/pitch error of a correct transform", 0.0, 180.0)
    max_association_error: float = param(0.3, "", "m", "an association is correct when its landmarks lie this close under the true T_AB", 0.0, 1e6)
    relevance: str = param("hull_iou", "", "", "which submap pairs count as relevant: the paper's hull IoU > θ_o; "
                                               "shared_objects, their true objects' Jaccard >= θ_o; center_distance, "
                                               "true centres closer than max_center_distance (ROMAN)",
                           choices=("hull_iou", "shared_objects", "center_distance"))
    max_center_distance: float = param(1.0, "", "m", "relevance center_distance: the largest distance of the two "
                                                     "submaps' true centres", 0.0, 1e6)
    object_match_distance: float = param(0.3, "", "m", "relevance shared_objects: a landmark stands for the true object "
                                                       "whose centre lies this close", 0.0, 1e6)
    max_localization_translation_error: float = param(0.3, "", "m", "a localisation succeeds when map B's landmarks "
                                                                    "land this close to where the truth puts them "
                                                                    "(at their centroid)", 0.0, 1e6)
    max_localization_yaw_error: float = param(3.0, "", "deg", "and its yaw error is below this", 0.0, 180.0)
    max_localization_roll_pitch_error: float = param(3.0, "", "deg", "and its roll and pitch errors are below this",
                                                     0.0, 180.0)


@dataclass(frozen=True)
class LocalizationParams(ParamSection):
    """The map-level answer: the hypotheses' transforms clustered, the strongest cluster refined (vista localize)."""

    section: ClassVar[str] = "localization"
    yaw_tolerance: float = param(5.0, "", "deg", "two hypotheses agree when their yaws differ by less than this", 0.0, 180.0)
    translation_tolerance: float = param(0.5, "", "m", "... and they put map B's centroid this close to each other",
                                         0.0, 1e6)
    min_supporting_pairs: int = param(3, "", "pairs", "fewest agreeing submap pairs for an answer", 1, 10**6)
    min_support: float = param(24.0, "", "associations", "smallest support (sum of |S| over the agreeing pairs) "
                                                         "for an answer", 0.0, 1e9)
    min_margin: float = param(1.5, "", "ratio", "the answer's support over the strongest different answer's; below "
                                                "it the maps are ambiguous", 1.0, 1e9)
    inlier_distance: float = param(0.3, "", "m", "refinement: associations whose landmarks lie farther apart under "
                                                 "the cluster's transform are left out", 0.0, 1e6)
    weighting: str = param("covariance", "", "", "refinement: Arun's method weighted by the landmarks' covariances, "
                                                 "or not", choices=("covariance", "none"))


@dataclass(frozen=True)
class OnlineParams(ParamSection):
    """Online localisation: the answer re-decided while the frames come in (vista localize --online)."""

    section: ClassVar[str] = "online"
    update_every: int = param(10, "", "frames", "re-decide after this many frames (with the tracks ended by then); "
                                                "also at the end of every tracker group of g frames", 1, 10**6)
    confirm_updates: int = param(2, "", "updates", "report localized only once this many updates in a row have "
                                                   "localised in agreement (localization's yaw and translation "
                                                   "tolerances); 1: at once, as vista localize; the end of the "
                                                   "stream always reports the offline answer", 1, 100)


@dataclass(frozen=True)
class FleetParams(ParamSection):
    """Many maps in one frame: the pairwise answers as a pose graph (vista fleet)."""

    section: ClassVar[str] = "fleet"
    min_support: float = param(24.0, "", "associations", "a localised pair becomes an edge of the pose graph only with "
                                                         "at least this support", 0.0, 1e9)
    robust_kernel: str = param("huber", "", "", "M-estimator of the edges (on the whitened error): huber, cauchy, "
                                                "or none (plain least squares)", choices=("huber", "cauchy", "none"))
    kernel_scale: float = param(1.345, "k", "sigmas", "robust kernel's scale, in whitened (sigma) units", 1e-3, 1e6)
    translation_sigma: float = param(0.05, "σ_t", "m", "translation noise of an edge with the reference support", 1e-6, 1e6)
    rotation_sigma: float = param(1.0, "σ_r", "deg", "rotation noise of an edge with the reference support", 1e-6, 180.0)
    reference_support: float = param(50.0, "", "associations", "support at which an edge has the sigmas above; an "
                                                               "edge's sigmas scale with sqrt(reference / support)",
                                     1e-6, 1e9)
    cycle_translation: float = param(0.3, "", "m", "a triangle of edges is consistent when composing them moves the "
                                                   "first map's landmark centroid less than this", 0.0, 1e6)
    cycle_rotation: float = param(3.0, "", "deg", "... and rotates by less than this", 0.0, 180.0)
    residual_translation: float = param(0.3, "", "m", "after optimisation an edge is dropped (and the graph solved "
                                                      "again) when it places its second map's landmark centroid "
                                                      "farther than this from the solution", 0.0, 1e6)
    residual_rotation: float = param(3.0, "", "deg", "... or its rotation is farther than this", 0.0, 180.0)
    max_iterations: int = param(100, "", "iterations", "Levenberg-Marquardt iteration limit", 1, 10**5)


# the stages' sections, in pipeline order
STAGE_SECTIONS: dict[str, type[ParamSection]] = {
    cls.section: cls for cls in (TrackingParams, MappingParams, SubmapParams, ClipperParams, AssociationParams,
                                 SearchParams, LocalizationParams, OnlineParams, EvaluationParams, FleetParams)
}

# fields that moved; older parameter files, run.json and match.json still read
RENAMED = {("tracking", "sam_encoder"): ("sam", "encoder"), ("tracking", "sam_decoder"): ("sam", "decoder"),
           ("tracking", "sam2_models"): ("sam2", "models"), ("tracking", "snap_min_iou"): ("flow", "snap_min_iou")}


# ----------------------------------------------------------------------------- the front-end backends' sections
# Declared here, beside the stages', so that params needs no backend module; each backend class
# carries its section as ``Class.Params`` (``vista_core.frontend.registry``).

@dataclass(frozen=True)
class ClassicalParams(ParamSection):
    """The embedded segmenter's region growing (also the regions the flow propagator snaps to)."""

    section: ClassVar[str] = "classical"
    edge_threshold: float = param(30.0, "", "Lab units", "gradient magnitude (after smoothing) that separates regions", 1e-3, 1e4)
    stability_spread: float = param(1.35, "", "ratio", "the looser edge threshold of the stability score is this multiple "
                                                       "of the strict one", 1.0, 100.0)
    smoothing_sigma: float = param(1.2, "", "px", "Gaussian smoothing before the gradient", 0.0, 100.0)


# onnxruntime execution providers by name (frontend/onnx_models.PROVIDERS maps each to its provider list)
EXECUTION_PROVIDERS = ("cpu", "cuda", "tensorrt", "directml", "coreml", "openvino")


@dataclass(frozen=True)
class SamParams(ParamSection):
    """The SAM / SAM 2 segmenter (ONNX files; no weights ship with VISTA)."""

    section: ClassVar[str] = "sam"
    encoder: str = param("", "", "path", "the image encoder .onnx file")
    decoder: str = param("", "", "path", "the prompt/mask decoder .onnx file (same model as the encoder)")
    pred_iou_threshold: float = param(0.88, "", "IoU", "keep masks whose predicted IoU reaches this (SAM's automatic "
                                                      "mask generator: 0.88)", 0.0, 1.0)
    pred_iou_threshold_sam2: float = param(0.8, "", "IoU", "the same for SAM 2 image models (SAM 2's generator: 0.8)",
                                           0.0, 1.0)
    execution_provider: str = param("cpu", "", "", "onnxruntime execution provider: cpu (default), cuda "
                                                 "(onnxruntime-gpu), tensorrt, directml, coreml, openvino",
                                    choices=EXECUTION_PROVIDERS)


@dataclass(frozen=True)
class FlowParams(ParamSection):
    """The optical-flow propagator."""

    section: ClassVar[str] = "flow"
    snap_min_iou: float = param(0.5, "", "IoU", "a warped mask becomes the next frame's region it overlaps this much; "
                                               "below it the track ends", 0.0, 1.0)


@dataclass(frozen=True)
class Sam2Params(ParamSection):
    """The SAM 2 video propagator (ONNX files; no weights ship with VISTA)."""

    section: ClassVar[str] = "sam2"
    models: str = param("", "", "path", "folder with the image_encoder, memory_attention, memory_encoder and "
                                        "mask_decoder .onnx files (sam2-onnx-cpp exports)")
    max_recent: int = param(6, "", "frames", "recent frames kept in the memory bank besides the conditioning "
                                             "frame (SAM 2: num_maskmem = 7)", 0, 64)
    execution_provider: str = param("cpu", "", "", "onnxruntime execution provider: cpu (default), cuda "
                                                 "(onnxruntime-gpu), tensorrt, directml, coreml, openvino",
                                    choices=EXECUTION_PROVIDERS)


# every registered backend's section class, by kind and backend name: the built-in ones, and those
# that ``vista_core.frontend.registry.register`` adds at run time (before any VistaParams is built)
BACKEND_SECTIONS: dict[str, dict[str, type[ParamSection]]] = {
    "segmenter": {"classical": ClassicalParams, "sam": SamParams},
    "propagator": {"flow": FlowParams, "sam2": Sam2Params},
}


def register_backend_section(kind: str, name: str, cls: type[ParamSection]) -> None:
    """Give backend ``name`` (a ``"segmenter"`` or ``"propagator"``) its parameter section, checked when
    parameters are next built."""
    BACKEND_SECTIONS[kind][name] = cls


def unregister_backend_section(name: str) -> None:
    """Drop backend ``name``'s section (a backend registered at run time that is removed again)."""
    for table in BACKEND_SECTIONS.values():
        table.pop(name, None)


def backend_sections() -> dict[str, type[ParamSection]]:
    """The parameter sections of the registered front-end backends, by backend name (segmenters first)."""
    out: dict[str, type[ParamSection]] = {}
    for table in BACKEND_SECTIONS.values():
        for name, cls in table.items():
            if getattr(cls, "section", None) != name:
                raise ParameterError(f"backend {name!r} declares parameter section "
                                     f"{getattr(cls, 'section', None)!r}; they must agree")
            out[name] = cls
    return out


def _default_backends() -> tuple[ParamSection, ...]:
    return tuple(cls() for cls in backend_sections().values())


@dataclass(frozen=True)
class VistaParams:
    """All stages' parameters, and those of the front-end backends (``backend(name)``)."""

    tracking: TrackingParams = field(default_factory=TrackingParams)
    mapping: MappingParams = field(default_factory=MappingParams)
    submaps: SubmapParams = field(default_factory=SubmapParams)
    clipper: ClipperParams = field(default_factory=ClipperParams)
    association: AssociationParams = field(default_factory=AssociationParams)
    search: SearchParams = field(default_factory=SearchParams)
    localization: LocalizationParams = field(default_factory=LocalizationParams)
    online: OnlineParams = field(default_factory=OnlineParams)
    evaluation: EvaluationParams = field(default_factory=EvaluationParams)
    fleet: FleetParams = field(default_factory=FleetParams)
    backends: tuple[ParamSection, ...] = field(default_factory=_default_backends)

    def __post_init__(self) -> None:
        validate(self)

    def backend(self, name: str) -> ParamSection:
        """The parameter section of the backend ``name`` (e.g. ``"sam"``)."""
        for s in self.backends:
            if s.section == name:
                return s
        raise ParameterError(f"no parameter section for backend {name!r}")

    def sections(self) -> dict[str, ParamSection]:
        """Every section by name: the stages', then the backends'."""
        return {**{s: getattr(self, s) for s in STAGE_SECTIONS}, **{b.section: b for b in self.backends}}

    def replace(self, **sections: dict[str, Any]) -> "VistaParams":
        """A copy with some fields changed, e.g. ``replace(clipper={"sigma": 0.1})``."""
        return from_dict(sections, self)


def validate(params: VistaParams) -> None:
    """Raise ParameterError when a value is of the wrong type or out of range, or values cannot work together."""
    for section, cls in STAGE_SECTIONS.items():
        obj = getattr(params, section)
        if not isinstance(obj, cls):
            raise ParameterError(f"section {section} must be {cls.__name__}")
        for f in dataclasses.fields(obj):
            check_field(section, f, getattr(obj, f.name))
    expected = backend_sections()
    have = {type(b) for b in params.backends}
    if have != set(expected.values()) or len(params.backends) != len(expected):
        raise ParameterError(f"backend sections must be one each of {', '.join(expected)}")
    if params.clipper.epsilon < params.clipper.sigma * 1e-3:
        raise ParameterError("clipper.epsilon is far below clipper.sigma: no pair could ever be consistent")
    if params.submaps.min_landmarks > params.submaps.max_landmarks:
        raise ParameterError("submaps.min_landmarks exceeds submaps.max_landmarks")


def to_dict(params: VistaParams) -> dict[str, dict[str, Any]]:
    return {name: s.to_dict() for name, s in params.sections().items()}


def _migrated(data: Mapping) -> dict:
    out = {k: dict(v) if isinstance(v, Mapping) else v for k, v in data.items()}
    for (old_s, old_f), (new_s, new_f) in RENAMED.items():
        sec = out.get(old_s)
        if isinstance(sec, dict) and old_f in sec:
            value = sec.pop(old_f)
            target = out.setdefault(new_s, {})
            if isinstance(target, dict):
                target.setdefault(new_f, value)
    return out


def from_dict(data: Mapping[str, Any], base: VistaParams | None = None) -> VistaParams:
    """Parameters from nested mappings; missing fields keep the values of ``base`` (defaults)."""
    if not isinstance(data, Mapping):
        raise ParameterError("parameters must be a table of sections")
    base = base if base is not None else VistaParams()
    data = _migrated(data)
    current = base.sections()
    unknown = [k for k in data if k not in current]
    if unknown:
        raise ParameterError(f"unknown parameter section {_name(unknown[0])!r} (known: {', '.join(current)})")
    new = {name: type(sec).from_dict(data[name], sec) if name in data else sec for name, sec in current.items()}
    return VistaParams(**{s: new[s] for s in STAGE_SECTIONS},
                       backends=tuple(new[b.section] for b in base.backends))


def check_recorded(record: Mapping, fail: Callable[[str], Exception]) -> None:
    """Raise ``fail(message)`` unless the ``params`` a run.json or match.json recorded (if any) can be read."""
    if "params" in record:
        try:
            from_dict(record["params"])
        except ParameterError as exc:
            raise fail(f"params: {exc}") from None


PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    # Experiment 1 of the paper's hyperparameter table (the defaults).
    "exp1": {},
    # Experiment 0: 18 flat pads.
    "exp0": {
        "submaps": {"inlier_percentile": 95.0, "inlier_percentile_oblique": 95.0},
        "clipper": {"min_pair_distance": 0.1},
        "search": {"max_roll_pitch": 10.0},
        "evaluation": {"max_roll_pitch_error": 10.0},
    },
    # The simulated forest, seen from about 40 m instead of about 3 m: distances scaled ~15x.
    "forest": {
        "submaps": {"inlier_percentile": 95.0, "inlier_percentile_oblique": 90.0,
                    "window_size": 40.0, "window_step": 20.0},
        "clipper": {"sigma": 0.75, "epsilon": 1.5, "min_pair_distance": 3.0},
        "association": {"radius": 15.0},
        "localization": {"translation_tolerance": 8.0, "inlier_distance": 4.0},
        "fleet": {"translation_sigma": 0.5, "cycle_translation": 3.0, "residual_translation": 3.0},
        "evaluation": {"max_translation_error": 20.0, "max_association_error": 4.0, "max_center_distance": 15.0,
                       "object_match_distance": 4.0, "max_localization_translation_error": 3.0},
    },
}


# sections whose lengths (unit m) follow the scene's scale; the mapping and tracking sections are scale-free
SCALED_SECTIONS = ("submaps", "clipper", "association", "localization", "fleet", "evaluation")


def scaled_lengths(factor: float, base: Mapping[str, Mapping[str, Any]] | None = None) -> dict[str, dict[str, Any]]:
    """A preset table whose every length (field of unit m in SCALED_SECTIONS) is the default's (or ``base``'s)
    times ``factor``: the rule that carries the room-scale defaults to another scale."""
    base = base or {}
    out: dict[str, dict[str, Any]] = {}
    for name in SCALED_SECTIONS:
        cls = STAGE_SECTIONS[name]
        sec = cls.from_dict(base.get(name, {}))
        out[name] = {f.name: getattr(sec, f.name) * factor for f in dataclasses.fields(cls)
                     if f.metadata["unit"] == "m"}
        out[name].update({k: v for k, v in base.get(name, {}).items() if k not in out[name]})
    return out


# by scale: the defaults are for a room or hall seen from ~3 m (the simulated highbay, landmarks ~0.5-1 m apart);
# desk: objects a few cm to 0.3 m apart seen from ~1 m, every length a quarter of the room's;
# field: a park or forest seen from ~40 m, the forest preset with n_min = 2 (below).
PRESETS["room"] = {}
# the real-imagery presets gate on parallax: a hand-held camera's centroids are far noisier than the renderer's
PRESETS["desk"] = {**scaled_lengths(0.25), "mapping": {"min_parallax": 2.0, "image_timing": "estimate",
                                                        "camera_mount": "estimate"},
                   "tracking": {"detection_point": "anchored"}}
# field also takes survey photos: at 60-80 % forward overlap an object is in two consecutive photos, rarely three
PRESETS["field"] = {**PRESETS["forest"], "mapping": {"min_detections": 2, "min_parallax": 2.0}}


def preset(name: str) -> VistaParams:
    """A named preset: ``exp0``, ``exp1`` (the default), ``forest``; by scale ``desk``, ``room`` (the default), ``field``."""
    if name not in PRESETS:
        raise ParameterError(f"unknown preset {_name(name)!r} (known: {', '.join(PRESETS)})")
    return from_dict(PRESETS[name])


# ----------------------------------------------------------------------------- files

def _yaml_loader():
    """PyYAML's safe loader reading floats as YAML 1.2 does (``5e-2``, ``1e-06`` are numbers)."""
    import re
    import yaml

    class Loader(yaml.SafeLoader):
        pass

    Loader.yaml_implicit_resolvers = {k: [r for r in v if r[0] != "tag:yaml.org,2002:float"]
                                      for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()}
    Loader.add_implicit_resolver(
        "tag:yaml.org,2002:float",
        re.compile(r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
                    |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
                    |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
                    |[-+]?\.(?:inf|Inf|INF)
                    |\.(?:nan|NaN|NAN))$""", re.X),
        list("-+0123456789."))
    return Loader


def _parse_yaml(text: str, path: Path) -> Any:
    """YAML without aliases and with bounded nesting: parameter files need neither, and an alias
    bomb would expand exponentially."""
    import yaml
    loader = _yaml_loader()
    depth = 0
    for event in yaml.parse(text, Loader=loader):
        if isinstance(event, yaml.AliasEvent):
            line = event.start_mark.line + 1 if event.start_mark else "?"
            raise ParameterError(f"{path}:{line}: YAML aliases (*name) are not allowed in parameter files")
        if isinstance(event, (yaml.MappingStartEvent, yaml.SequenceStartEvent)):
            depth += 1
            if depth > MAX_NESTING:
                line = event.start_mark.line + 1 if event.start_mark else "?"
                raise ParameterError(f"{path}:{line}: nested more than {MAX_NESTING} levels deep")
        elif isinstance(event, (yaml.MappingEndEvent, yaml.SequenceEndEvent)):
            depth -= 1
    return yaml.load(text, Loader=loader)


def load(path: str | os.PathLike, base: VistaParams | None = None) -> VistaParams:
    """Read a YAML (.yaml/.yml) or TOML (.toml) file; fields it omits keep ``base``'s values."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".toml", ".yaml", ".yml"):
        raise ParameterError(f"{path}: unknown parameter file type (use .yaml, .yml or .toml)")
    raw = read_bytes(path, MAX_FILE_BYTES, lambda msg: ParameterError(f"{path}: {msg}"))
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ParameterError(f"{path}: not UTF-8 text (byte {exc.start})") from None
    text = lf_line_ends(text)  # TOML refuses a lone CR (old Mac line ends): read every file with LF
    try:
        if suffix == ".toml":
            import tomllib
            data = tomllib.loads(text)
        else:
            data = _parse_yaml(text, path)
            data = {} if data is None else data
    except ParameterError:
        raise
    except RecursionError:
        raise ParameterError(f"{path}: nested too deeply") from None
    except Exception as exc:  # parser errors carry their own line numbers
        raise ParameterError(f"{path}: cannot parse: {_short(str(exc), 300)}") from None
    if not isinstance(data, dict):
        raise ParameterError(f"{path}: top level must be a table of sections")
    try:
        return from_dict(data, base)
    except ParameterError as exc:
        raise ParameterError(f"{path}: {exc}") from None


def _format(value: Any, fmt: str) -> str:
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, float):
        text = repr(value)
        # '1e-06' is a string to YAML 1.1 readers; '1.0e-06' is a number everywhere
        if "e" in text and "." not in text:
            mantissa, exp = text.split("e")
            text = f"{mantissa}.0e{exp}"
        return text
    return repr(value)


def dumps(params: VistaParams, fmt: str = "yaml") -> str:
    """The parameters as YAML or TOML text, each field commented with symbol, unit and meaning."""
    lines: list[str] = ["# VISTA parameters"]
    for s, obj in params.sections().items():
        lines.append("")
        lines.append(f"[{s}]" if fmt == "toml" else f"{s}:")
        for f in dataclasses.fields(obj):
            text = _format(getattr(obj, f.name), fmt)
            md = f.metadata
            note = " ".join(x for x in (md["symbol"], f"[{md['unit']}]" if md["unit"] else "", md["doc"]) if x)
            if fmt == "toml":
                lines.append(f"{f.name} = {text}  # {note}")
            else:
                lines.append(f"  {f.name}: {text}  # {note}")
    return "\n".join(lines) + "\n"


def save(params: VistaParams, path: str | os.PathLike) -> None:
    """Write to a .yaml/.yml or .toml file (atomically)."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".toml", ".yaml", ".yml"):
        raise ParameterError(f"{path}: unknown parameter file type (use .yaml, .yml or .toml)")
    atomic_write_text(path, dumps(params, "toml" if suffix == ".toml" else "yaml"))


def describe(params: VistaParams) -> str:
    """A printable table of every field: name, symbol, value, unit, meaning."""
    rows = []
    sections = params.sections()
    width = max(len(f.name) for obj in sections.values() for f in dataclasses.fields(obj))
    for s, obj in sections.items():
        rows.append(f"{s}")
        for f in dataclasses.fields(obj):
            md = f.metadata
            rows.append(f"  {f.name:<{width}} {md['symbol']:<6} {str(getattr(obj, f.name)):<10} "
                        f"{md['unit']:<16} {md['doc']}")
    return "\n".join(rows)


def describe_markdown(params: VistaParams) -> str:
    """The same table in Markdown (the README's parameter table): section, field, symbol, value, unit, meaning."""
    esc = lambda text: str(text).replace("|", "\\|")  # noqa: E731
    rows = ["| section | field | symbol | value | unit | meaning |", "|---|---|---|---|---|---|"]
    for s, obj in params.sections().items():
        for f in dataclasses.fields(obj):
            md = f.metadata
            value = getattr(obj, f.name)
            rows.append(f"| {s} | `{f.name}` | {esc(md['symbol'])} | {esc(value) if value != '' else ''} | "
                        f"{esc(md['unit'])} | {esc(md['doc'])} |")
    return "\n".join(rows)


def live_thresholds() -> list[tuple[str, dataclasses.Field]]:
    """(section, field) of every threshold the inspector tunes live: those with a slider range."""
    return [(s, f) for s, cls in STAGE_SECTIONS.items() for f in dataclasses.fields(cls) if f.metadata.get("ui")]


__all__ = ["VistaParams", "TrackingParams", "MappingParams", "SubmapParams", "ClipperParams", "AssociationParams",
           "SearchParams", "OnlineParams",
           "LocalizationParams", "EvaluationParams", "FleetParams", "ParamSection", "ParameterError", "param", "check_field", "preset", "load", "save",
           "dumps", "describe", "describe_markdown", "from_dict", "to_dict", "validate", "live_thresholds", "PRESETS", "STAGE_SECTIONS"]
