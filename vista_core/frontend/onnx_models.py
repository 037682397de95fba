"""Shared helpers of the ONNX model backends (``sam``, ``sam2``): sessions and layouts.

``open_session`` opens an onnxruntime CPU session and turns every way a model path can be
wrong (empty, missing, a folder, not an ONNX file) into a ``ModelError`` naming the
parameter and the file. ``bind`` matches a session's inputs and outputs, as the session
reports them (names, shapes, dtypes), against the layouts a backend supports and returns
the matched layout with the file's tensor name for every role; a file that fits none
raises a ``ModelError`` listing what each supported layout expects and what the file has.

Layout shapes: an int is a fixed size (a file may still declare that axis symbolic); a
string is an axis the real exports declare symbolic (any size, the name is documentation);
``None`` is any size.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vista_core.errors import VistaError

Dim = int | str | None

_ORT_DTYPES = {
    "tensor(float)": "float32", "tensor(float16)": "float16", "tensor(double)": "float64",
    "tensor(int64)": "int64", "tensor(int32)": "int32", "tensor(uint8)": "uint8",
    "tensor(int8)": "int8", "tensor(bool)": "bool",
}


class ModelError(VistaError):
    """A model file is missing, unreadable or of an unsupported layout; the message names the file."""


def _ort_errors() -> tuple[type[BaseException], ...]:
    from onnxruntime.capi import onnxruntime_pybind11_state as st
    names = ("Fail", "InvalidArgument", "InvalidGraph", "InvalidProtobuf", "NoSuchFile", "NoModel",
             "NotImplemented", "RuntimeException", "EPFail", "ModelLoadCanceled")
    return tuple(getattr(st, n) for n in names if isinstance(getattr(st, n, None), type))


def default_threads() -> int:
    """Intra-op threads: ``VISTA_ORT_THREADS`` if set, else the cores this process may use."""
    env = os.environ.get("VISTA_ORT_THREADS", "").strip()
    if env.isdigit() and int(env) > 0:
        return int(env)
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


# ``execution_provider`` values -> onnxruntime providers (CPU is always the fallback)
PROVIDERS = {"cpu": ["CPUExecutionProvider"],
             "cuda": ["CUDAExecutionProvider", "CPUExecutionProvider"],            # pip install onnxruntime-gpu
             "tensorrt": ["TensorrtExecutionProvider", "CUDAExecutionProvider", "CPUExecutionProvider"],
             "directml": ["DmlExecutionProvider", "CPUExecutionProvider"],         # onnxruntime-directml
             "coreml": ["CoreMLExecutionProvider", "CPUExecutionProvider"],
             "openvino": ["OpenVINOExecutionProvider", "CPUExecutionProvider"]}   # onnxruntime-openvino
OPTIMIZATION_LEVELS = ("disabled", "basic", "extended", "all")


def open_session(path: str | os.PathLike, param: str, what: str, provider: str = "cpu", *,
                 threads: int | None = None, optimization: str = "all",
                 mem_arena: bool = True) -> "onnxruntime.InferenceSession":
    """An inference session for ``path``; ``param`` names the setting, ``what`` the model.

    ``provider`` is a key of ``PROVIDERS`` (CPU by default); ``threads`` the intra-op threads
    (default ``default_threads()``), ``optimization`` onnxruntime's graph optimisation level and
    ``mem_arena`` its CPU memory arena (``benchmarks/sam_cost.py`` measures them)."""
    if path is None or str(path).strip() == "":
        raise ModelError(f"{param} is empty: pass the {what} .onnx")
    p = Path(path).expanduser()
    if not p.exists():
        raise ModelError(f"{param}: {p} does not exist (expected the {what} .onnx)")
    if p.is_dir():
        raise ModelError(f"{param}: {p} is a folder, not the {what} .onnx file")
    if provider not in PROVIDERS:
        raise ModelError(f"{param}: execution provider {provider!r} is not one of {', '.join(PROVIDERS)}")
    import onnxruntime as ort  # here, not at import: it takes a while to load and only the ONNX backends need it
    wanted = PROVIDERS[provider]
    if wanted[0] not in ort.get_available_providers():
        raise ModelError(f"{param}: execution provider {provider!r} ({wanted[0]}) is not in this onnxruntime "
                         f"(it has {', '.join(ort.get_available_providers())}); install the matching onnxruntime "
                         "package or use cpu")
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads or default_threads()
    so.inter_op_num_threads = 1
    so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    so.graph_optimization_level = {"disabled": ort.GraphOptimizationLevel.ORT_DISABLE_ALL,
                                   "basic": ort.GraphOptimizationLevel.ORT_ENABLE_BASIC,
                                   "extended": ort.GraphOptimizationLevel.ORT_ENABLE_EXTENDED,
                                   "all": ort.GraphOptimizationLevel.ORT_ENABLE_ALL}[optimization]
    so.enable_cpu_mem_arena = bool(mem_arena)
    so.log_severity_level = 3  # errors only: exporters' graphs warn a lot
    try:
        return ort.InferenceSession(str(p), sess_options=so, providers=wanted)
    except _ort_errors() as exc:
        msg = str(exc).split("failed:", 1)[-1].strip() or type(exc).__name__
        raise ModelError(f"{param}: {p} is not a loadable ONNX model (expected the {what}): {msg}") from exc


@dataclass(frozen=True)
class Tensor:
    """An expected input or output: accepted names (empty = any name), shape and dtype."""

    names: tuple[str, ...]
    shape: tuple[Dim, ...] | None = None   # None = any rank
    dtype: str | tuple[str, ...] = "float32"

    @property
    def dtypes(self) -> tuple[str, ...]:
        return (self.dtype,) if isinstance(self.dtype, str) else self.dtype

    def shape_text(self) -> str:
        return "[any shape]" if self.shape is None else _fmt_shape(list(self.shape))

    def describe(self, role: str = "") -> str:
        name = "|".join(self.names) if self.names else f"<any name: {role}>"
        return f"{name} {self.shape_text()} {'|'.join(self.dtypes)}"

    def fits(self, name: str, shape: list[Any], dtype: str) -> str | None:
        """None when a tensor of that name/shape/dtype fits, else why not."""
        if self.names and name not in self.names:
            return f"name {name}"
        if dtype not in self.dtypes:
            return f"{name} is {dtype}, expected {'|'.join(self.dtypes)}"
        if self.shape is not None:
            if len(shape) != len(self.shape):
                return f"{name} has rank {len(shape)}, expected {len(self.shape)}"
            for want, got in zip(self.shape, shape):
                if isinstance(want, int) and isinstance(got, int) and want != got:
                    return f"{name} has shape {_fmt_shape(shape)}, expected {self.shape_text()}"
        return None


@dataclass(frozen=True)
class Layout:
    """A supported model layout: required and optional inputs/outputs by role."""

    name: str
    source: str
    inputs: dict[str, Tensor]
    outputs: dict[str, Tensor]
    optional_inputs: dict[str, Tensor] = field(default_factory=dict)
    optional_outputs: dict[str, Tensor] = field(default_factory=dict)
    family: str = ""

    def describe(self) -> str:
        ins = ", ".join(t.describe(r) for r, t in self.inputs.items())
        opt = ", ".join(t.describe(r) for r, t in self.optional_inputs.items())
        outs = ", ".join(t.describe(r) for r, t in self.outputs.items())
        opt_out = ", ".join(t.describe(r) for r, t in self.optional_outputs.items())
        text = f"{self.name} ({self.source}): inputs {ins}"
        if opt:
            text += f"; optional inputs {opt}"
        text += f"; outputs {outs}"
        return text + (f"; optional outputs {opt_out}" if opt_out else "")


@dataclass
class Bound:
    """A session matched to a layout: the file's tensor name and shape for every role."""

    layout: Layout
    session: "onnxruntime.InferenceSession"
    path: str
    inputs: dict[str, str]
    outputs: dict[str, str]
    input_shapes: dict[str, tuple]
    input_dtypes: dict[str, str]

    def has(self, role: str) -> bool:
        return role in self.inputs or role in self.outputs

    def run(self, feeds: dict[str, np.ndarray], outputs: list[str] | None = None,
            quiet: bool = False) -> dict[str, np.ndarray]:
        """Run with feeds by role; returns the requested output roles (default: all matched).
        ``quiet``: onnxruntime logs nothing, not even a failing run (for probes)."""
        roles = [r for r in (outputs or list(self.outputs)) if r in self.outputs]
        feed = {self.inputs[r]: np.ascontiguousarray(v, dtype=self.input_dtypes[r]) for r, v in feeds.items()
                if r in self.inputs}
        options = None
        if quiet:
            import onnxruntime as ort
            options = ort.RunOptions()
            options.log_severity_level = 4
        vals = self.session.run([self.outputs[r] for r in roles], feed, options)
        return dict(zip(roles, vals))


def tensors(items: list[Any]) -> list[tuple[str, list[Any], str]]:
    """(name, shape, dtype) of session inputs or outputs."""
    return [(t.name, list(t.shape) if t.shape is not None else [], _ORT_DTYPES.get(t.type, t.type)) for t in items]


def _fmt_shape(shape: list[Any]) -> str:
    return "[" + ", ".join("?" if d is None else str(d) for d in shape) + "]"


def describe_session(session: "onnxruntime.InferenceSession") -> str:
    """The file's inputs and outputs, as a one-line text."""
    ins = ", ".join(f"{n} {_fmt_shape(s)} {d}" for n, s, d in tensors(session.get_inputs()))
    outs = ", ".join(f"{n} {_fmt_shape(s)} {d}" for n, s, d in tensors(session.get_outputs()))
    return f"inputs {ins}; outputs {outs}"


def _match(layout: Layout, ins: list[tuple[str, list[Any], str]],
           outs: list[tuple[str, list[Any], str]]) -> tuple[dict[str, str], dict[str, str], str | None]:
    used: set[str] = set()
    in_map: dict[str, str] = {}
    for roles, required in ((layout.inputs, True), (layout.optional_inputs, False)):
        for role, spec in roles.items():
            reasons = []
            for name, shape, dtype in ins:
                if name in used:
                    continue
                why = spec.fits(name, shape, dtype)
                if why is None:
                    in_map[role] = name
                    used.add(name)
                    break
                if spec.names and not why.startswith("name "):
                    reasons.append(why)
            else:
                if required:
                    return {}, {}, reasons[0] if reasons else f"no input fits {spec.describe(role)}"
    extra = [n for n, _, _ in ins if n not in used]
    if extra:
        return {}, {}, f"unexpected input(s) {', '.join(extra)}"
    out_map: dict[str, str] = {}
    for roles, required in ((layout.outputs, True), (layout.optional_outputs, False)):
        for role, spec in roles.items():
            hit = [n for n, s, d in outs if spec.fits(n, s, d) is None and n not in out_map.values()]
            if hit:
                out_map[role] = hit[0]
            elif required:
                return {}, {}, f"no output {spec.describe(role)}"
    return in_map, out_map, None


def bind(session: "onnxruntime.InferenceSession", path: str | os.PathLike, layouts: list[Layout], what: str,
         param: str) -> Bound:
    """Match ``session`` to the first fitting layout, else raise a ModelError explaining why."""
    ins = tensors(session.get_inputs())
    outs = tensors(session.get_outputs())
    reasons = []
    for layout in layouts:
        in_map, out_map, why = _match(layout, ins, outs)
        if why is None:
            shapes = {r: tuple(next(s for n, s, _ in ins if n == name)) for r, name in in_map.items()}
            dtypes = {r: next(d for n, _, d in ins if n == name) for r, name in in_map.items()}
            return Bound(layout, session, str(path), in_map, out_map, shapes, dtypes)
        reasons.append(f"  - {layout.describe()}\n      (does not fit: {why})")
    raise ModelError(f"{param}: {path} is not a supported {what}.\n"
                     f"  The file has {describe_session(session)}.\n"
                     f"  Supported layouts (expected inputs name [shape] dtype):\n" + "\n".join(reasons))


def open_bound(path: str | os.PathLike, layouts: list[Layout], what: str, param: str, provider: str = "cpu",
               **session_options: Any) -> Bound:
    """``open_session`` then ``bind``."""
    return bind(open_session(path, param, what, provider, **session_options), path, layouts, what, param)


def static_dim(shape: tuple, axis: int, default: int) -> int:
    """The size of an axis when the file fixes it, else ``default``."""
    d = shape[axis] if -len(shape) <= axis < len(shape) else None
    return d if isinstance(d, int) and d > 0 else default


def is_symbolic(shape: tuple, axis: int) -> bool:
    """True when the file leaves this axis free (a name, or unknown)."""
    d = shape[axis] if -len(shape) <= axis < len(shape) else None
    return not (isinstance(d, int) and d > 0)


# SAM's pixel normalisation (RGB, 0-255): the ImageNet mean/std both SAM and SAM 2 use.
PIXEL_MEAN = np.array([123.675, 116.28, 103.53], np.float32)
PIXEL_STD = np.array([58.395, 57.12, 57.375], np.float32)


def rgb_uint8(rgb: np.ndarray) -> np.ndarray:
    """The frame as (H, W, 3) uint8 RGB; a clear error for anything else."""
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) RGB image, got shape {rgb.shape}")
    return rgb if rgb.dtype == np.uint8 else np.clip(rgb, 0, 255).astype(np.uint8)


def resize_rgb(rgb: np.ndarray, width: int, height: int) -> np.ndarray:
    """Bilinear resize; area averaging when shrinking (close to the PIL resize SAM uses)."""
    if (width, height) == (rgb.shape[1], rgb.shape[0]):
        return rgb
    shrink = width < rgb.shape[1] and height < rgb.shape[0]
    return cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)


def resize_rgb_pil(rgb: np.ndarray, width: int, height: int, resample: str = "bilinear") -> np.ndarray:
    """(H, W, 3) uint8 resized by PIL (its filters are antialiased when shrinking): ``bilinear`` as
    segment-anything's ``ResizeLongestSide.apply_image``, ``bicubic`` (PIL's default) as SAM 2's video
    predictor loads frames (``sam2.utils.misc._load_img_as_tensor``)."""
    if (width, height) == (rgb.shape[1], rgb.shape[0]):
        return rgb
    from PIL import Image
    filters = {"bilinear": Image.Resampling.BILINEAR, "bicubic": Image.Resampling.BICUBIC}
    return np.asarray(Image.fromarray(rgb).resize((width, height), filters[resample]))


def normalise(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) RGB 0-255 (uint8, or float32 not rounded) -> (1, 3, H, W) float32 with SAM's pixel mean/std."""
    h, w = rgb.shape[:2]
    out = np.empty((1, 3, h, w), np.float32)
    for c in range(3):   # per channel, into the planar layout directly
        np.subtract(rgb[..., c], PIXEL_MEAN[c], out=out[0, c], dtype=np.float32)
        out[0, c] *= np.float32(1.0 / PIXEL_STD[c])
    return out


__all__ = ["ModelError", "Tensor", "Layout", "Bound", "PROVIDERS", "OPTIMIZATION_LEVELS", "open_session", "bind", "open_bound", "describe_session",
           "default_threads", "static_dim", "is_symbolic", "resize_rgb", "resize_rgb_pil", "normalise", "PIXEL_MEAN", "PIXEL_STD"]
