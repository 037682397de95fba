"""Every tunable of the method, one typed dataclass per stage, under the paper's names.

Each field carries metadata: the paper's symbol, its unit, a one-line description and its
valid range. Defaults follow the paper's hyperparameter table (Experiment 1 column); named
presets give the Experiment 0 column and a forest scene scaled to drone altitude.
"""

from __future__ import annotations

import dataclasses
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vista_core.errors import VistaError


class ParameterError(VistaError):
    """A parameter file or value is invalid."""


def _p(default: Any, symbol: str, unit: str, doc: str, lo: float | None = None,
       hi: float | None = None, choices: tuple[str, ...] | None = None) -> Any:
    return field(default=default, metadata={"symbol": symbol, "unit": unit, "doc": doc,
                                            "min": lo, "max": hi, "choices": choices})


@dataclass(frozen=True)
class TrackingParams:
    """Auto-segmentation tracking (paper §III-A)."""

    group_size: int = _p(50, "g", "frames", "image group batch size", 1, 100000)
    area_threshold: float = _p(0.5, "θ_a", "fraction", "re-segment when tracked masks cover less of the image than this", 0.0, 1.0)
    grid_points: int = _p(32, "", "points per side", "grid of point prompts for segment-everything", 2, 256)
    new_mask_max_overlap: float = _p(0.2, "", "fraction", "spatial filter: a new mask may overlap tracked masks by at most this share of its area", 0.0, 1.0)
    min_mask_area: int = _p(4, "", "px", "smallest region kept by the segmenter (its interior, before it takes back its edge ring)", 1, 10**7)
    max_mask_area_fraction: float = _p(0.2, "", "fraction", "largest mask kept, as a share of the image", 0.0, 1.0)
    nms_iou: float = _p(0.7, "", "IoU", "de-duplication threshold between masks", 0.0, 1.0)
    stability_threshold: float = _p(0.5, "", "IoU", "minimum stability score of a mask (IoU of its region at a strict and a loose edge threshold)", 0.0, 1.0)
    prompt: str = _p("mask", "", "", "how an object is handed to the propagator", choices=("mask", "box", "point"))
    min_track_area: int = _p(10, "", "px", "a track ends when its mask shrinks below this", 1, 10**7)
    snap_min_iou: float = _p(0.5, "", "IoU", "flow propagator: a warped mask becomes the next frame's region it overlaps this much; below it the track ends", 0.0, 1.0)
    segmenter: str = _p("classical", "", "", "segment-everything backend: embedded (no weights) or SAM in ONNX", choices=("classical", "sam"))
    propagator: str = _p("flow", "", "", "mask propagation backend: embedded optical flow or SAM 2 video in ONNX", choices=("flow", "sam2"))
    sam_encoder: str = _p("", "", "path", "segmenter sam: the image encoder .onnx file")
    sam_decoder: str = _p("", "", "path", "segmenter sam: the prompt/mask decoder .onnx file")
    sam2_models: str = _p("", "", "path", "propagator sam2: folder with image_encoder, memory_attention, memory_encoder, mask_decoder .onnx")


@dataclass(frozen=True)
class MappingParams:
    """Per-track triangulation with gtsam (paper §III-A, mapping)."""

    min_detections: int = _p(3, "n_min", "detections", "fewest detections a track needs to be triangulated", 2, 10**6)
    pixel_sigma: float = _p(2.0, "", "px", "standard deviation of a centroid detection", 1e-3, 1e3)
    min_parallax: float = _p(2.0, "", "deg", "smallest ray angle spread; below it a track is degenerate", 0.0, 90.0)
    chi2_quantile: float = _p(0.999, "", "probability", "chi-square gate on the reprojection error", 0.5, 1.0 - 1e-12)
    max_iterations: int = _p(50, "", "iterations", "Levenberg-Marquardt iteration limit", 1, 10**5)


@dataclass(frozen=True)
class SubmapParams:
    """Landmark filter and geometric submaps (paper §III-B)."""

    inlier_percentile: float = _p(85.0, "Ω", "percent", "Mahalanobis inlier percentile kept, nadir maps", 0.0, 100.0)
    inlier_percentile_oblique: float = _p(80.0, "Ω", "percent", "Mahalanobis inlier percentile kept, oblique maps", 0.0, 100.0)
    window_size: float = _p(2.0, "w", "m", "side of the square submap window", 1e-6, 1e6)
    window_step: float = _p(1.0, "α", "m", "step between submap centres", 1e-6, 1e6)
    max_landmarks: int = _p(50, "n_max", "landmarks", "most landmarks in a submap, closest to its centre", 3, 10**6)
    min_landmarks: int = _p(3, "", "landmarks", "submaps with fewer landmarks are dropped", 3, 10**6)
    oblique_tilt: float = _p(20.0, "", "deg", "a map whose mean camera tilt off nadir exceeds this counts as oblique", 0.0, 90.0)


@dataclass(frozen=True)
class ClipperParams:
    """CLIPPER pairwise-consistency data association (paper §III-B)."""

    sigma: float = _p(0.05, "σ", "m", "pairwise consistency expected noise", 1e-9, 1e6)
    epsilon: float = _p(0.1, "ε", "m", "cutoff of the weighting function s(x)", 1e-9, 1e6)
    min_pair_distance: float = _p(0.2, "γ", "m", "min. distance between two matched points within one map", 0.0, 1e6)
    rounding: str = _p("dsd_heu", "", "", "rounding of the relaxed solution", choices=("dsd_heu", "nonzero", "dsd"))


@dataclass(frozen=True)
class SearchParams:
    """All-to-all submap correspondence search (paper §III-B)."""

    min_correspondences: int = _p(4, "S_max", "correspondences", "a pair is a hypothesis when |S| exceeds this", 0, 10**6)
    max_roll_pitch: float = _p(6.0, "θ_RP", "deg", "prune transforms whose roll or pitch exceeds this", 0.0, 180.0)
    workers: int = _p(0, "", "processes", "process pool size; 0 = all cores", 0, 1024)


@dataclass(frozen=True)
class EvaluationParams:
    """Precision/recall protocol (paper §IV-B)."""

    overlap_threshold: float = _p(0.667, "θ_o", "IoU", "submap pairs overlapping more than this are relevant", 0.0, 1.0)
    max_yaw_error: float = _p(30.0, "θ_Y", "deg", "largest yaw error of a correct transform", 0.0, 180.0)
    max_translation_error: float = _p(1.5, "T_max", "m", "largest translation error of a correct transform", 0.0, 1e6)
    max_roll_pitch_error: float = _p(6.0, "θ_RP", "deg", "largest roll/pitch error of a correct transform", 0.0, 180.0)
    max_association_error: float = _p(0.3, "", "m", "an association is correct when its landmarks lie this close under the true T_AB", 0.0, 1e6)


@dataclass(frozen=True)
class VistaParams:
    """All stages' parameters."""

    tracking: TrackingParams = field(default_factory=TrackingParams)
    mapping: MappingParams = field(default_factory=MappingParams)
    submaps: SubmapParams = field(default_factory=SubmapParams)
    clipper: ClipperParams = field(default_factory=ClipperParams)
    search: SearchParams = field(default_factory=SearchParams)
    evaluation: EvaluationParams = field(default_factory=EvaluationParams)

    def __post_init__(self) -> None:
        validate(self)

    def replace(self, **sections: dict[str, Any]) -> "VistaParams":
        """A copy with some fields changed, e.g. ``replace(clipper={"sigma": 0.1})``."""
        return from_dict(_merge(to_dict(self), sections))


_SECTION_CLASSES = {
    "tracking": TrackingParams, "mapping": MappingParams, "submaps": SubmapParams,
    "clipper": ClipperParams, "search": SearchParams, "evaluation": EvaluationParams,
}


def _check_field(section: str, f: dataclasses.Field, value: Any) -> None:
    name = f"{section}.{f.name}"
    md = f.metadata
    if f.type in ("int", int):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ParameterError(f"{name} must be an integer, got {value!r}")
    elif f.type in ("float", float):
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ParameterError(f"{name} must be a finite number, got {value!r}")
    elif f.type in ("str", str):
        if not isinstance(value, str):
            raise ParameterError(f"{name} must be a string, got {value!r}")
    if md.get("choices") and value not in md["choices"]:
        raise ParameterError(f"{name} must be one of {', '.join(md['choices'])}, got {value!r}")
    if md.get("min") is not None and value < md["min"]:
        raise ParameterError(f"{name} = {value} is below its minimum {md['min']} {md['unit']}".rstrip())
    if md.get("max") is not None and value > md["max"]:
        raise ParameterError(f"{name} = {value} is above its maximum {md['max']} {md['unit']}".rstrip())


def validate(params: VistaParams) -> None:
    """Raise ParameterError when a value is of the wrong type or out of range."""
    for section, cls in _SECTION_CLASSES.items():
        obj = getattr(params, section)
        if not isinstance(obj, cls):
            raise ParameterError(f"section {section} must be {cls.__name__}")
        for f in dataclasses.fields(obj):
            _check_field(section, f, getattr(obj, f.name))
    if params.clipper.epsilon < params.clipper.sigma * 1e-3:
        raise ParameterError("clipper.epsilon is far below clipper.sigma: no pair could ever be consistent")
    if params.submaps.min_landmarks > params.submaps.max_landmarks:
        raise ParameterError("submaps.min_landmarks exceeds submaps.max_landmarks")


def to_dict(params: VistaParams) -> dict[str, dict[str, Any]]:
    return {s: dataclasses.asdict(getattr(params, s)) for s in _SECTION_CLASSES}


def _merge(base: dict, update: dict) -> dict:
    out = {k: dict(v) for k, v in base.items()}
    for section, values in update.items():
        if section not in out:
            raise ParameterError(f"unknown parameter section {section!r} (known: {', '.join(out)})")
        if not isinstance(values, dict):
            raise ParameterError(f"parameter section {section!r} must be a table")
        for key, value in values.items():
            if key not in out[section]:
                raise ParameterError(f"unknown parameter {section}.{key}")
            out[section][key] = value
    return out


def from_dict(data: dict[str, dict[str, Any]], base: VistaParams | None = None) -> VistaParams:
    """Parameters from nested dicts; missing fields keep the values of ``base`` (defaults)."""
    merged = _merge(to_dict(base or VistaParams()), data)
    sections = {}
    for s, cls in _SECTION_CLASSES.items():
        values = merged[s]
        for f in dataclasses.fields(cls):
            v = values[f.name]
            if f.type in ("float", float) and isinstance(v, int) and not isinstance(v, bool):
                values[f.name] = float(v)
            _check_field(s, f, values[f.name])
        sections[s] = cls(**values)
    return VistaParams(**sections)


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
        "evaluation": {"max_translation_error": 20.0, "max_association_error": 4.0},
    },
}


def preset(name: str) -> VistaParams:
    """A named preset: ``exp0``, ``exp1`` (the default) or ``forest``."""
    if name not in PRESETS:
        raise ParameterError(f"unknown preset {name!r} (known: {', '.join(PRESETS)})")
    return from_dict(PRESETS[name])


def load(path: str | os.PathLike, base: VistaParams | None = None) -> VistaParams:
    """Read a YAML (.yaml/.yml) or TOML (.toml) file; fields it omits keep ``base``'s values."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ParameterError(f"{path}: cannot read: {exc.strerror}") from exc
    suffix = path.suffix.lower()
    try:
        if suffix == ".toml":
            import tomllib
            data = tomllib.loads(text)
        elif suffix in (".yaml", ".yml"):
            import yaml
            data = yaml.safe_load(text) or {}
        else:
            raise ParameterError(f"{path}: unknown parameter file type (use .yaml, .yml or .toml)")
    except ParameterError:
        raise
    except Exception as exc:  # parser errors carry their own line numbers
        raise ParameterError(f"{path}: cannot parse: {exc}") from exc
    if not isinstance(data, dict):
        raise ParameterError(f"{path}: top level must be a table of sections")
    try:
        return from_dict(data, base)
    except ParameterError as exc:
        raise ParameterError(f"{path}: {exc}") from exc


def dumps(params: VistaParams, fmt: str = "yaml") -> str:
    """The parameters as YAML or TOML text, each field commented with symbol, unit and meaning."""
    lines: list[str] = ["# VISTA parameters"]
    for s, cls in _SECTION_CLASSES.items():
        obj = getattr(params, s)
        lines.append("")
        lines.append(f"[{s}]" if fmt == "toml" else f"{s}:")
        for f in dataclasses.fields(cls):
            v = getattr(obj, f.name)
            text = f'"{v}"' if isinstance(v, str) else repr(v)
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
    from vista_core.io_utils import atomic_write_text
    atomic_write_text(path, dumps(params, "toml" if suffix == ".toml" else "yaml"))


def describe(params: VistaParams) -> str:
    """A printable table of every field: name, symbol, value, unit, meaning."""
    rows = []
    for s, cls in _SECTION_CLASSES.items():
        obj = getattr(params, s)
        rows.append(f"{s}")
        for f in dataclasses.fields(cls):
            md = f.metadata
            rows.append(f"  {f.name:<26} {md['symbol']:<6} {str(getattr(obj, f.name)):<10} "
                        f"{md['unit']:<16} {md['doc']}")
    return "\n".join(rows)


__all__ = ["VistaParams", "TrackingParams", "MappingParams", "SubmapParams", "ClipperParams",
           "SearchParams", "EvaluationParams", "ParameterError", "preset", "load", "save",
           "dumps", "describe", "from_dict", "to_dict", "validate", "PRESETS"]
