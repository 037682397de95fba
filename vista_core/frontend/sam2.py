"""Mask propagation with SAM 2 video in ONNX (the ``sam2`` propagator), run by onnxruntime.

Model layout: the four modules exported by sam2-onnx-cpp (github.com/pagarcia/sam2-onnx-cpp,
``export/onnx_export.py``, its "legacy" set), in one folder, the ``sam2.models`` parameter. File names:
``image_encoder.onnx``, ``image_decoder.onnx``, ``memory_attention.onnx``,
``memory_encoder.onnx`` (its current exporter), or with a model-size suffix such as
``image_encoder_tiny.onnx`` (its earlier README); ``mask_decoder*.onnx`` is accepted for the
decoder. Its specialised variants (``*_points``, ``*_box``, ``*_no_objptr``, ``*_1frame``,
``*_lite``, ``video_decoder_*``) are not used. Inputs and outputs (float32):

=================  ===========================================  ==========================================
file               inputs                                       outputs
=================  ===========================================  ==========================================
image_encoder      input [1, 3, 1024, 1024] (any name)          image_embeddings [1, 256, 64, 64],
                                                                high_res_features1 [1, 32, 256, 256],
                                                                high_res_features2 [1, 64, 128, 128],
                                                                current_vision_feat [1, 256, 64, 64],
                                                                vision_pos_embed [4096, 1, 256]
image_decoder      point_coords [num_labels, num_points, 2],    obj_ptr [1, 256], mask_for_mem
                   point_labels [num_labels, num_points],       [1, 1, 1024, 1024], pred_mask
                   image_embed [1, 256, 64, 64],                [1, 1, 256, 256]
                   high_res_feats_0 [1, 32, 256, 256],
                   high_res_feats_1 [1, 64, 128, 128]
memory_attention   current_vision_feat [1, 256, 64, 64],        fused_feat [1, 256, 64, 64]
                   current_vision_pos_embed [4096, 1, 256],
                   memory_0 [num_object_ptrs, 256],
                   memory_1 [num_mem_frames, 64, 64, 64],
                   memory_pos_embed [buff_size, 1, 64]
memory_encoder     mask_for_mem [1, 1, 1024, 1024],             maskmem_features [1, 64, 64, 64],
                   pix_feat [1, 256, 64, 64]                    maskmem_pos_enc [4096, 1, 64],
                                                                temporal_code [7, 1, 1, 64]
=================  ===========================================  ==========================================

Also accepted (less certain: that repository's versions disagree with each other), the names
of Aimol-l/SAM2Export (``export_onnx.py``): encoder outputs ``pix_feat``, ``high_res_feat0``,
``high_res_feat1``, ``vision_feats``, ``vision_pos_embed``; a decoder input ``frame_size`` [2]
(int32, the output size of ``pred_mask``); memory attention ``mem_attrntion.onnx`` with inputs
``num_obj_ptr``, ``current_vision_feat``, ``current_vision_pos_embed``, ``memory``
[buff, 1, 64] (the memory features flattened to tokens) and ``memory_pos_embed``, output
``image_embed``.

Per frame and object, as SAM 2's video predictor (and sam2-onnx-cpp's runtime) does: the
encoder runs once per frame (the image resized to the model's square by PIL's bicubic filter,
as SAM 2's video predictor loads frames, ImageNet mean/std);
memory attention conditions ``current_vision_feat`` on the object's memory bank; the decoder,
given one point labelled -1 (SAM 2's own placeholder for a frame without prompts), predicts
the object's mask; the memory encoder encodes ``mask_for_mem`` with the frame's raw
``image_embeddings`` into the object's next memory. The bank holds the conditioning frame's
memory plus the last ``temporal_code`` rows - 1 (6) frames, newest first; each entry's
positions get ``maskmem_pos_enc`` plus the temporal code of its distance (SAM 2's
``maskmem_tpos_enc[num_maskmem - t - 1]``, t = 0 for the conditioning frame). Memory
features are stored as float16 (SAM 2 keeps them in bfloat16).

Prompts, on the frame an object enters (``start`` / ``add``, or ``step`` meeting an unknown id):

- ``mask`` (default): the object's mask itself becomes the frame's output and is encoded
  into memory without running the decoder, as SAM 2's ``add_new_mask`` does
  (``mask_for_mem`` = 20 m - 10, SAM 2's mask-as-output scaling);
- ``box``: the mask's bounding box, as the corner points labelled 2 and 3, is decoded and
  the decoded mask is encoded into memory;
- ``point``: the mask's centroid (the mask's most interior pixel, by distance transform,
  when the centroid lies outside the mask), labelled 1, is decoded and encoded likewise.

An object ends (its id disappears) when its predicted mask is empty - the export writes
SAM 2's -1024 "no object" logits when the object score is negative - or covers fewer than
``prm.min_track_area`` pixels, or when the decoder has an object-score output and it is
negative. Masks are resolved into one label image per pixel: the object with the highest
mask logit wins (SAM 2's non-overlapping constraint).

Uncertain points, decided by the best evidence found: on a prompted frame the decoder gets
``current_vision_feat`` (backbone features + ``no_mem_embed``, as in SAM 2 and Aimol-l's
runtime; sam2-onnx-cpp's demo passes ``image_embeddings``); the memory encoder gets the raw
``image_embeddings`` (SAM 2 and sam2-onnx-cpp's C++ runtime; its Python demo passes the fused
features). Object pointers: when memory attention takes ``memory_0`` and the decoder gives
``obj_ptr``, the prompted frame's pointer (box and point prompts; a mask prompt runs no decoder)
and those of the 15 most recent frames go to ``memory_0``, newest first, as SAM 2's up to 16; the
graph appends each as 256 / 64 = 4 memory tokens, so ``memory_pos_embed`` gets 4 rows per pointer,
zeros (SAM 2.1's pointer positions come from ``obj_ptr_tpos_proj``, which no exported module holds).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import ClassVar

import cv2
import numpy as np

from vista_core.frontend.frames import Frame
from vista_core.frontend.onnx_models import (Layout, ModelError, Tensor, normalise, open_bound, resize_rgb,
                                             resize_rgb_pil, rgb_uint8, static_dim)
from vista_core.params import Sam2Params, TrackingParams, VistaParams

PARAM = "sam2.models"
ROLE_STEMS = {
    "image_encoder": ("image_encoder",),
    "mask_decoder": ("image_decoder", "mask_decoder"),
    "memory_attention": ("memory_attention", "mem_attention", "mem_attrntion"),
    "memory_encoder": ("memory_encoder", "mem_encoder"),
}
SPECIALISED = ("_points", "_box", "_no_objptr", "_1frame", "_lite", "_objptr", "_init", "_propagate")
MASK_OUT_SCALE, MASK_OUT_BIAS = 20.0, -10.0   # SAM 2: mask prompts used as output, sigmoid scale/bias for memory
MAX_RECENT = Sam2Params.max_recent              # SAM 2: num_maskmem = 7 (conditioning + 6 recent)
MAX_OBJECT_POINTERS = 16                        # SAM 2: max_obj_ptrs_in_encoder (conditioning + 15 recent)
SCORE_NAMES = ("object_score_logits", "object_score", "obj_score", "object_score_logit")

ENCODER_LAYOUT = Layout(
    "sam2-onnx-cpp image_encoder", "pagarcia/sam2-onnx-cpp export/onnx_export.py (Aimol-l/SAM2Export names accepted)",
    {"image": Tensor((), (1, 3, 1024, 1024))},
    {"pix": Tensor(("image_embeddings", "pix_feat"), (1, 256, 64, 64)),
     "hr0": Tensor(("high_res_features1", "high_res_feat0"), (1, 32, 256, 256)),
     "hr1": Tensor(("high_res_features2", "high_res_feat1"), (1, 64, 128, 128)),
     "curr": Tensor(("current_vision_feat", "vision_feats"), (1, 256, 64, 64)),
     "pos": Tensor(("vision_pos_embed",), (4096, 1, 256))}, family="sam2-video")
DECODER_LAYOUT = Layout(
    "sam2-onnx-cpp image_decoder", "pagarcia/sam2-onnx-cpp export/onnx_export.py (legacy image_decoder)",
    {"coords": Tensor(("point_coords",), ("num_labels", "num_points", 2)),
     "labels": Tensor(("point_labels",), ("num_labels", "num_points")),
     "embed": Tensor(("image_embed",), (1, 256, 64, 64)),
     "hr0": Tensor(("high_res_feats_0",), (1, 32, 256, 256)),
     "hr1": Tensor(("high_res_feats_1",), (1, 64, 128, 128))},
    {"mask_for_mem": Tensor(("mask_for_mem",), (1, 1, 1024, 1024)),
     "pred_mask": Tensor(("pred_mask",), (1, 1, 256, 256))},
    optional_inputs={"frame_size": Tensor(("frame_size",), (2,), ("int32", "int64", "float32"))},
    optional_outputs={"obj_ptr": Tensor(("obj_ptr",), (1, 256)),
                      "score": Tensor(SCORE_NAMES, None)}, family="sam2-video")
ATTENTION_LAYOUTS = [
    Layout("sam2-onnx-cpp memory_attention", "pagarcia/sam2-onnx-cpp export/onnx_export.py (legacy memory_attention)",
           {"curr": Tensor(("current_vision_feat",), (1, 256, 64, 64)),
            "pos": Tensor(("current_vision_pos_embed",), (4096, 1, 256)),
            "ptrs": Tensor(("memory_0",), ("num_object_ptrs", 256)),
            "memory": Tensor(("memory_1",), ("num_mem_frames", 64, 64, 64)),
            "memory_pos": Tensor(("memory_pos_embed",), ("buff_size", 1, 64))},
           {"fused": Tensor(("fused_feat", "image_embed"), (1, 256, 64, 64))}, family="sam2-video"),
    Layout("SAM2Export mem_attention", "Aimol-l/SAM2Export export_onnx.py (memory as flattened tokens)",
           {"n_ptrs": Tensor(("num_obj_ptr",), None, ("int32", "int64", "float32")),
            "curr": Tensor(("current_vision_feat",), (1, 256, 64, 64)),
            "pos": Tensor(("current_vision_pos_embed",), (4096, 1, 256)),
            "tokens": Tensor(("memory",), ("buff", 1, 64)),
            "memory_pos": Tensor(("memory_pos_embed",), ("buff", 1, 64))},
           {"fused": Tensor(("image_embed", "fused_feat"), (1, 256, 64, 64))}, family="sam2-video"),
]
MEMORY_ENCODER_LAYOUT = Layout(
    "sam2-onnx-cpp memory_encoder", "pagarcia/sam2-onnx-cpp export/onnx_export.py (legacy memory_encoder)",
    {"mask_for_mem": Tensor(("mask_for_mem",), (1, 1, 1024, 1024)),
     "pix": Tensor(("pix_feat",), (1, 256, 64, 64))},
    {"features": Tensor(("maskmem_features",), (1, 64, 64, 64)),
     "pos": Tensor(("maskmem_pos_enc",), (4096, 1, 64))},
    optional_outputs={"tcode": Tensor(("temporal_code",), (7, 1, 1, 64))}, family="sam2-video")


def find_models(model_dir: str) -> dict[str, Path]:
    """The four module files in ``model_dir``, by role; a ModelError says what is missing."""
    expected = "image_encoder, image_decoder (mask decoder), memory_attention and memory_encoder .onnx"
    if model_dir is None or str(model_dir).strip() == "":
        raise ModelError(f"{PARAM} is empty: pass the folder with the SAM 2 {expected} (sam2-onnx-cpp exports)")
    d = Path(model_dir).expanduser()
    if not d.is_dir():
        raise ModelError(f"{PARAM}: {d} is not a folder (expected a folder with the SAM 2 {expected})")
    found: dict[str, Path] = {}
    for role, stems in ROLE_STEMS.items():
        cands = sorted({p for s in stems for p in d.glob(f"{s}*.onnx")})
        exact = [p for p in cands if p.stem in stems]
        rest = [p for p in cands if not any(t in p.stem for t in SPECIALISED)]
        pick = exact or rest
        if not pick:
            raise ModelError(f"{PARAM}: {d} has no {role} file ({' or '.join(s + '*.onnx' for s in stems)}); "
                             f"expected the SAM 2 {expected}")
        if len(pick) > 1:
            raise ModelError(f"{PARAM}: {d} has several {role} files ({', '.join(p.name for p in pick)}): "
                             "keep one model per folder")
        found[role] = pick[0]
    return found


@dataclass
class _Encoded:
    """One frame's encoder outputs."""

    frame: Frame
    pix: np.ndarray
    curr: np.ndarray
    pos: np.ndarray
    hr0: np.ndarray
    hr1: np.ndarray


@dataclass
class _Memory:
    features: np.ndarray   # (1, 64, 64, 64) float16
    pos: np.ndarray        # (4096, 1, 64) float32


@dataclass
class _Track:
    cond: _Memory
    recent: deque = field(default_factory=deque)   # newest first
    cond_ptr: np.ndarray | None = None              # (1, 256) object pointer of the prompted frame, if decoded
    ptrs: deque = field(default_factory=deque)     # (1, 256) object pointers of the frames after it, newest first


class Sam2Propagator:
    """Masks in frame k -> masks in frame k+1 with SAM 2's memory, per object (see module doc)."""

    name: ClassVar[str] = "sam2"
    Params: ClassVar[type] = Sam2Params

    def __init__(self, model_dir: str, prm: TrackingParams, *, max_recent: int = MAX_RECENT, provider: str = "cpu",
                 **session_options):
        if prm.prompt not in ("mask", "box", "point"):
            raise ValueError(f"unknown prompt {prm.prompt!r}")
        self.prm = prm
        paths = find_models(model_dir)
        self.paths = paths

        def bound(role: str, layouts: list[Layout], what: str):
            return open_bound(paths[role], layouts, what, PARAM, provider, **session_options)

        self.encoder = bound("image_encoder", [ENCODER_LAYOUT], "SAM 2 image encoder")
        self.decoder = bound("mask_decoder", [DECODER_LAYOUT], "SAM 2 mask decoder")
        self.attention = bound("memory_attention", ATTENTION_LAYOUTS, "SAM 2 memory attention")
        self.memory_encoder = bound("memory_encoder", [MEMORY_ENCODER_LAYOUT], "SAM 2 memory encoder")
        self.input_size = static_dim(self.encoder.input_shapes["image"], 2, 1024)
        self.pointer_dim = static_dim(self.attention.input_shapes.get("ptrs", ()), 1, 256)
        # object pointers go to memory attention when it takes them (memory_0) and the decoder makes them
        self.use_pointers = self.attention.has("ptrs") and self.decoder.has("obj_ptr")
        self.max_recent = max(0, int(max_recent))
        self._tcode: np.ndarray | None = None
        self._shared_pos: np.ndarray | None = None
        self._tracks: dict[int, _Track] = {}
        self._enc: _Encoded | None = None
        self._frame: Frame | None = None   # the frame the current labels belong to
        # objects prompted, prompts that gave no mask, object-frames propagated, and objects ended by a mask
        # below min_track_area (SAM 2 writes an empty one for "no object") or by a negative object score
        self.counts = {"objects_prompted": 0, "prompts_without_mask": 0, "object_steps": 0,
                       "ended_small_mask": 0, "ended_object_score": 0}

    @classmethod
    def from_params(cls, params: VistaParams) -> "Sam2Propagator":
        own = params.backend("sam2")
        return cls(own.models, params.tracking, max_recent=own.max_recent, provider=own.execution_provider)

    # ---------------------------------------------------------------- models
    def _encoded(self, frame: Frame) -> _Encoded:
        """The frame's encoder outputs; the encoder runs once per frame (the last frame's are kept)."""
        if self._enc is not None and self._enc.frame is frame:
            return self._enc
        rgb = rgb_uint8(frame.rgb)
        s = self.input_size
        x = normalise(resize_rgb_pil(rgb, s, s, "bicubic"))   # as SAM 2's video predictor loads frames
        out = self.encoder.run({"image": x})
        self._enc = _Encoded(frame, out["pix"], out["curr"], out["pos"], out["hr0"], out["hr1"])
        return self._enc

    def _decode(self, enc: _Encoded, embed: np.ndarray, coords: np.ndarray | None = None,
                labels: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, float | None, np.ndarray | None]:
        """(mask logits at the frame's size, mask_for_mem [1, 1, S, S], object score or None, object pointer
        (1, C) or None when the decoder has no ``obj_ptr`` output)."""
        h, w = enc.frame.shape
        if coords is None:   # no prompt: SAM 2's placeholder point
            coords, labels = np.zeros((1, 1, 2)), -np.ones((1, 1))
        out = self.decoder.run({"coords": coords, "labels": labels, "embed": embed, "hr0": enc.hr0,
                                "hr1": enc.hr1, "frame_size": np.array([h, w])})
        low = out["pred_mask"].reshape(-1, *out["pred_mask"].shape[-2:])[0].astype(np.float32)
        logits = low if low.shape == (h, w) else cv2.resize(low, (w, h), interpolation=cv2.INTER_LINEAR)
        mfm = out["mask_for_mem"]
        mfm = mfm.reshape(-1, *mfm.shape[-2:])[:1][None]
        score = float(np.ravel(out["score"])[0]) if "score" in out else None
        ptr = out["obj_ptr"].reshape(-1, out["obj_ptr"].shape[-1])[:1].astype(np.float32) if "obj_ptr" in out else None
        return logits, mfm, score, ptr

    def _remember(self, mask_for_mem: np.ndarray, enc: _Encoded) -> _Memory:
        out = self.memory_encoder.run({"mask_for_mem": mask_for_mem, "pix": enc.pix})
        if self._tcode is None and "tcode" in out:
            tc = out["tcode"]
            self._tcode = tc.reshape(tc.shape[0], 1, tc.shape[-1]).astype(np.float32)
        pos = out["pos"].astype(np.float32)
        shared = self._shared_pos   # positions depend on the grid only: keep one copy
        if shared is not None and shared.shape == pos.shape and np.array_equal(shared, pos):
            pos = shared
        else:
            self._shared_pos = pos
        return _Memory(out["features"].astype(np.float16), pos)

    def _n_recent(self) -> int:
        if self._tcode is not None:
            return min(self.max_recent, self._tcode.shape[0] - 1)
        return self.max_recent

    def _pointers(self, track: _Track, mem_dim: int) -> tuple[np.ndarray, np.ndarray]:
        """``memory_0`` (n, C): the prompted frame's pointer, then the recent frames' (newest first), at
        most ``MAX_OBJECT_POINTERS``; and their rows of ``memory_pos_embed`` (C // mem_dim tokens each).

        Their positions are zero: SAM 2.1 projects a temporal sine code with ``obj_ptr_tpos_proj``,
        a layer the exported modules do not contain (SAM 2.0 uses zeros too)."""
        dim = self.pointer_dim
        ptrs = ([track.cond_ptr] if track.cond_ptr is not None else []) + list(track.ptrs)
        ptrs = ptrs[:MAX_OBJECT_POINTERS]
        mem0 = np.concatenate(ptrs, 0) if ptrs else np.zeros((0, dim), np.float32)
        return mem0, np.zeros((len(ptrs) * (dim // mem_dim), 1, mem_dim), np.float32)

    def _attend(self, enc: _Encoded, track: _Track) -> np.ndarray:
        entries = [(0, track.cond)] + [(i + 1, m) for i, m in enumerate(track.recent)]
        feats = np.concatenate([m.features.astype(np.float32) for _, m in entries], 0)
        pos = []
        for t, m in entries:
            if self._tcode is not None and t < self._tcode.shape[0]:
                pos.append(m.pos + self._tcode[self._tcode.shape[0] - t - 1])
            else:
                pos.append(m.pos)
        feeds = {"curr": enc.curr, "pos": enc.pos}
        if "memory" in self.attention.inputs:   # sam2-onnx-cpp: memory frames, then the object pointers' tokens
            mem0, ptr_pos = self._pointers(track, feats.shape[1]) if self.use_pointers else (
                np.zeros((0, self.pointer_dim), np.float32), np.zeros((0, 1, feats.shape[1]), np.float32))
            feeds.update(memory=feats, ptrs=mem0, memory_pos=np.concatenate(pos + [ptr_pos], 0))
        else:
            feeds["memory_pos"] = np.concatenate(pos, 0)   # SAM2Export: memory as (tokens, 1, C), as SAM 2 flattens it
            n, c = feats.shape[:2]
            feeds["tokens"] = feats.reshape(n, c, -1).transpose(0, 2, 1).reshape(-1, 1, c)
            rank = len(self.attention.input_shapes["n_ptrs"]) or 1
            feeds["n_ptrs"] = np.zeros((1,) * rank)
        return self.attention.run(feeds)["fused"]

    # ---------------------------------------------------------------- prompts
    def _prompt(self, enc: _Encoded, mask: np.ndarray) -> tuple[_Memory, np.ndarray | None] | None:
        """Memory and object pointer (None for a mask prompt, which runs no decoder) of a new object from
        its mask on the frame it enters, or None if it yields no mask."""
        h, w = mask.shape
        s = self.input_size
        mode = self.prm.prompt
        if mode == "mask":
            m = resize_rgb(mask.astype(np.float32), s, s) >= 0.5
            mfm = (m.astype(np.float32) * MASK_OUT_SCALE + MASK_OUT_BIAS)[None, None]
            return self._remember(mfm, enc), None
        ys, xs = np.nonzero(mask)
        scale = np.array([s / w, s / h])
        if mode == "box":
            coords = np.array([[xs.min(), ys.min()], [xs.max(), ys.max()]], float) * scale
            labels = np.array([2.0, 3.0])
        else:
            cx, cy = xs.mean(), ys.mean()
            if not mask[min(int(round(cy)), h - 1), min(int(round(cx)), w - 1)]:
                # the centroid is off the mask (a ring, a crescent): its most interior pixel instead
                depth = cv2.distanceTransform(np.pad(mask, 1).astype(np.uint8), cv2.DIST_L2, 3)[1:-1, 1:-1]
                cy, cx = np.unravel_index(int(np.argmax(depth)), depth.shape)
            coords = np.array([[cx, cy]], float) * scale
            labels = np.array([1.0])
        logits, mfm, score, ptr = self._decode(enc, enc.curr, coords[None], labels[None])
        if (score is not None and score < 0) or np.count_nonzero(logits > 0) < self.prm.min_track_area:
            return None
        return self._remember(mfm, enc), ptr

    def _add_objects(self, enc: _Encoded, labels: np.ndarray) -> None:
        ids = np.unique(labels)
        for tid in ids[ids > 0]:   # per object
            if int(tid) in self._tracks:
                continue
            prompted = self._prompt(enc, labels == tid)
            self.counts["objects_prompted"] += 1
            self.counts["prompts_without_mask"] += prompted is None
            if prompted is not None:
                mem, ptr = prompted
                self._tracks[int(tid)] = _Track(mem, deque(maxlen=self._n_recent()), ptr,
                                                deque(maxlen=MAX_OBJECT_POINTERS - 1))

    # ---------------------------------------------------------------- interface
    def start(self, frame: Frame, labels: np.ndarray) -> None:
        """Begin a group: every object of ``labels`` is prompted on ``frame``."""
        self._tracks = {}
        self._frame = frame
        if labels.any():
            self._add_objects(self._encoded(frame), labels)

    def add(self, frame: Frame, labels: np.ndarray) -> None:
        """Objects of ``labels`` (this frame's) not yet tracked are prompted on ``frame``."""
        self._frame = frame
        if labels.any():
            self._add_objects(self._encoded(frame), labels)

    def step(self, frame: Frame, labels: np.ndarray) -> np.ndarray:
        """The objects of ``labels`` (the previous frame's) in ``frame``, same ids; 0 = none.

        Without objects to carry the frame is not encoded here (``add`` encodes it if objects enter)."""
        if self._frame is None:
            raise RuntimeError("Sam2Propagator.step before start")
        present = set(int(i) for i in np.unique(labels) if i > 0)
        for tid in [t for t in self._tracks if t not in present]:   # ended or dropped by the tracker
            del self._tracks[tid]
        if present - set(self._tracks):   # ids the previous frame has but we were not given
            self._add_objects(self._encoded(self._frame), labels)
        h, w = frame.shape
        out = np.zeros((h, w), np.int32)
        self._frame = frame
        if not self._tracks:
            return out
        enc = self._encoded(frame)
        best = np.zeros((h, w), np.float32)
        for tid in list(self._tracks):
            track = self._tracks[tid]
            logits, mfm, score, ptr = self._decode(enc, self._attend(enc, track))
            fg = logits > 0
            self.counts["object_steps"] += 1
            if (score is not None and score < 0) or np.count_nonzero(fg) < self.prm.min_track_area:
                self.counts["ended_object_score" if score is not None and score < 0 else "ended_small_mask"] += 1
                del self._tracks[tid]   # the object ends
                continue
            track.recent.appendleft(self._remember(mfm, enc))
            if ptr is not None:
                track.ptrs.appendleft(ptr)
            win = fg & ((out == 0) | (logits > best))
            best[win] = logits[win]
            out[win] = tid
        return out

    @property
    def tracked_ids(self) -> list[int]:
        """Ids currently carried."""
        return sorted(self._tracks)


__all__ = ["Sam2Propagator", "find_models", "ENCODER_LAYOUT", "DECODER_LAYOUT", "ATTENTION_LAYOUTS",
           "MEMORY_ENCODER_LAYOUT", "ModelError"]
