"""Segment-everything with SAM or SAM 2 in ONNX (the ``sam`` segmenter), run by onnxruntime.

An image encoder and a prompt/mask decoder, exported separately. The layout of each file is
detected from the inputs and outputs the session reports; encoder and decoder must be of
the same family. Supported layouts (input names exact unless marked *any name*):

``sam1`` - SAM (ViT-B/L/H, also MobileSAM / SAM-HQ exports of the same interface)
  encoder, either
    - ``sam1-encoder``: *any name* (``x`` in segment-anything's ``scripts/export_onnx_model.py``,
      ``input_image`` in samexporter) [1, 3, 1024, 1024] float32, normalised and padded
      -> ``image_embeddings`` [1, 256, 64, 64];
    - ``sam1-encoder-hwc`` (samexporter ``--use-preprocess``): *any name* (``input_image``)
      [image_height, image_width, 3] float32 RGB 0-255, resized so its longest side is 1024,
      not padded (the model normalises and pads) -> ``image_embeddings``.
  decoder ``sam1-decoder`` (segment-anything ``SamOnnxModel``): ``image_embeddings`` [1, 256, 64, 64],
  ``point_coords`` [1, num_points, 2], ``point_labels`` [1, num_points], ``mask_input``
  [1, 1, 256, 256], ``has_mask_input`` [1], ``orig_im_size`` [2], all float32 -> ``masks``,
  ``iou_predictions`` [1, M], ``low_res_masks`` [1, M, 256, 256] (M = 4, or 1 with
  ``--return-single-mask``). Prompts are in the 1024 frame of the resized image and get the
  padding point (0, 0) labelled -1, as SAM's predictor adds it. The masks come from
  ``low_res_masks`` when present: the export bakes the crop of ``masks`` to the dummy image's
  aspect ratio (as samexporter notes), so the upsampling is done here. With M = 4 the three
  multimask outputs (1..3) are used, as SAM's automatic mask generator does.

``sam2`` - SAM 2 / 2.1 image predictor (samexporter ``export_sam2.py``, ibaiGorordo ONNX-SAM2)
  encoder ``sam2-encoder``: *any name* (``image``) [1, 3, 1024, 1024] float32 (image resized to
  the square, not padded, ImageNet mean/std) -> ``high_res_feats_0`` [1, 32, 256, 256],
  ``high_res_feats_1`` [1, 64, 128, 128], ``image_embed`` [1, 256, 64, 64].
  decoder ``sam2-decoder``: those three, ``point_coords`` [num_labels, num_points, 2],
  ``point_labels`` [num_labels, num_points], ``mask_input`` [num_labels, 1, 256, 256],
  ``has_mask_input`` [num_labels], optional ``orig_im_size`` [2] (ibaiGorordo, int32) ->
  ``masks`` [num_labels, 3, 256, 256] (or at ``orig_im_size``), ``iou_predictions``
  [num_labels, 3]. The model appends the padding point itself.

The decoder runs in batches of prompts (SAM's 64 points per batch, fewer if a batch's
masks would exceed ~512 MB) when the first axis of ``point_coords`` is symbolic and a batch of
two prompts runs when the segmenter loads (samexporter's traced SAM 2 decoder declares a free
``num_labels`` but fixes batch 1 inside), else one prompt per run. Post-processing follows SAM's automatic mask generator: a grid of point
prompts (``segmentation.grid_prompts``), masks kept when the predicted IoU is at least
0.88 (SAM; 0.8 for SAM 2, their generators' defaults) and the stability score - the IoU of
the mask thresholded at logit +1 and at -1 - reaches ``prm.stability_threshold``, area
limits ``prm.min_mask_area`` and ``prm.max_mask_area_fraction``, then greedy NMS by mask IoU
at ``prm.nms_iou`` ordered by predicted IoU (SAM uses box IoU; mask IoU also separates
nested objects). Low-resolution logits are brought to the image as the models' own
post-processing does (SAM: bilinear to the 1024 square, crop, bilinear to the image; SAM 2:
bilinear to the image). Kept masks are painted largest first, so a
smaller mask lying on a larger one keeps its pixels; masks left with fewer than
``prm.min_mask_area`` pixels are dropped.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import cv2
import numpy as np

from vista_core.frontend.classical import grid_prompts
from vista_core.frontend.frames import Frame, Segmentation
from vista_core.frontend.onnx_models import (Layout, ModelError, Tensor, _ort_errors, is_symbolic, normalise,
                                             open_bound, resize_rgb, resize_rgb_pil, rgb_uint8, static_dim)
from vista_core.params import SamParams, TrackingParams, VistaParams

PRED_IOU_THRESHOLD = {"sam1": 0.88, "sam2": 0.8}   # SamAutomaticMaskGenerator / SAM2AutomaticMaskGenerator
STABILITY_OFFSET = 1.0
MASK_THRESHOLD = 0.0
POINTS_PER_BATCH = 64
BATCH_MEMORY = 512 * 2**20       # bytes of decoder output (and its internal upsampling) per batch
UPSAMPLE_MEMORY = 64 * 2**20     # bytes of full-resolution logits handled at once
FLOAT_IDS = ("float32", "int32", "int64")

ENCODER_LAYOUTS = [
    Layout("sam2-encoder", "SAM 2 image encoder: samexporter export_sam2.py, ibaiGorordo ONNX-SAM2",
           {"image": Tensor((), (1, 3, 1024, 1024))},
           {"hr0": Tensor(("high_res_feats_0",), (1, 32, 256, 256)),
            "hr1": Tensor(("high_res_feats_1",), (1, 64, 128, 128)),
            "embed": Tensor(("image_embed",), (1, 256, 64, 64))}, family="sam2"),
    Layout("sam1-encoder", "SAM image encoder: segment-anything export_onnx_model.py (x), samexporter (input_image)",
           {"image": Tensor((), (1, 3, 1024, 1024))},
           {"embed": Tensor(("image_embeddings",), (1, 256, 64, 64))}, family="sam1"),
    Layout("sam1-encoder-hwc", "SAM image encoder with pre-processing: samexporter --use-preprocess",
           {"image": Tensor((), ("image_height", "image_width", 3))},
           {"embed": Tensor(("image_embeddings",), (1, 256, 64, 64))}, family="sam1"),
]

DECODER_LAYOUTS = [
    Layout("sam1-decoder", "segment-anything scripts/export_onnx_model.py (SamOnnxModel)",
           {"embed": Tensor(("image_embeddings",), (1, 256, 64, 64)),
            "coords": Tensor(("point_coords",), (1, "num_points", 2)),
            "labels": Tensor(("point_labels",), (1, "num_points")),
            "mask_input": Tensor(("mask_input",), (1, 1, 256, 256)),
            "has_mask": Tensor(("has_mask_input",), (1,)),
            "orig_size": Tensor(("orig_im_size",), (2,), FLOAT_IDS)},
           {"masks": Tensor(("masks",), (1, "M", "H", "W")),
            "iou": Tensor(("iou_predictions",), (1, "M"))},
           optional_outputs={"low_res": Tensor(("low_res_masks",), (1, "M", 256, 256))}, family="sam1"),
    Layout("sam2-decoder", "SAM 2 image decoder: samexporter export_sam2.py, ibaiGorordo ONNX-SAM2",
           {"embed": Tensor(("image_embed",), (1, 256, 64, 64)),
            "hr0": Tensor(("high_res_feats_0",), (1, 32, 256, 256)),
            "hr1": Tensor(("high_res_feats_1",), (1, 64, 128, 128)),
            "coords": Tensor(("point_coords",), ("num_labels", "num_points", 2)),
            "labels": Tensor(("point_labels",), ("num_labels", "num_points")),
            "mask_input": Tensor(("mask_input",), ("num_labels", 1, 256, 256)),
            "has_mask": Tensor(("has_mask_input",), ("num_labels",))},
           {"masks": Tensor(("masks",), ("num_labels", 3, "H", "W")),
            "iou": Tensor(("iou_predictions",), ("num_labels", 3))},
           optional_inputs={"orig_size": Tensor(("orig_im_size",), (2,), FLOAT_IDS)}, family="sam2"),
]


@dataclass
class CroppedMasks:
    """Binary masks of one image, each kept as its bounding box and the bit-packed crop."""

    height: int
    width: int
    boxes: list[tuple[int, int, int, int]] = field(default_factory=list)   # x0, y0, x1, y1 (exclusive)
    packed: list[np.ndarray] = field(default_factory=list)
    areas: list[int] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.boxes)

    def add(self, mask: np.ndarray) -> None:
        """Store a non-empty (H, W) bool mask."""
        rows = np.flatnonzero(mask.any(1))
        cols = np.flatnonzero(mask.any(0))
        y0, y1, x0, x1 = int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1
        crop = mask[y0:y1, x0:x1]
        self.boxes.append((x0, y0, x1, y1))
        self.packed.append(np.packbits(crop, axis=None))
        self.areas.append(int(crop.sum()))

    def crop(self, k: int) -> np.ndarray:
        x0, y0, x1, y1 = self.boxes[k]
        n = (y1 - y0) * (x1 - x0)
        return np.unpackbits(self.packed[k], count=n).reshape(y1 - y0, x1 - x0).astype(bool)

    def intersections(self, i: int, others: np.ndarray) -> np.ndarray:
        """Pixels mask ``i`` shares with each of ``others``."""
        bi = self.boxes[i]
        ci = self.crop(i)
        out = np.zeros(len(others), np.int64)
        for n, j in enumerate(others):   # per mask pair, not per pixel
            bj = self.boxes[j]
            x0, y0, x1, y1 = max(bi[0], bj[0]), max(bi[1], bj[1]), min(bi[2], bj[2]), min(bi[3], bj[3])
            if x1 <= x0 or y1 <= y0:
                continue
            cj = self.crop(j)
            out[n] = np.count_nonzero(ci[y0 - bi[1]:y1 - bi[1], x0 - bi[0]:x1 - bi[0]]
                                      & cj[y0 - bj[1]:y1 - bj[1], x0 - bj[0]:x1 - bj[0]])
        return out

    def paint(self, order: np.ndarray) -> np.ndarray:
        """(H, W) int32 label image: mask ``order[n]`` gets label n + 1; later masks overwrite."""
        labels = np.zeros((self.height, self.width), np.int32)
        for n, k in enumerate(order, 1):
            x0, y0, x1, y1 = self.boxes[k]
            labels[y0:y1, x0:x1][self.crop(k)] = n
        return labels


def low_res_to_image(low: np.ndarray, family: str, size: int, image_hw: tuple[int, int],
                     resized_hw: tuple[int, int]) -> np.ndarray:
    """(n, hl, wl) low-resolution logits covering the model's ``size`` square -> (h, w, n) logits at the
    image, as the models' own post-processing does it: SAM (``Sam.postprocess_masks``) upsamples to the
    square, crops the image's ``resized_hw`` part and resizes that, two bilinear steps; SAM 2
    (``SAM2Transforms.postprocess_masks``) resizes once. Bilinear with half-pixel centres, as torch's
    ``interpolate(align_corners=False)``."""
    (h, w), (rh, rw) = image_hw, resized_hw
    src = np.ascontiguousarray(np.moveaxis(low.astype(np.float32, copy=False), 0, -1))
    if family == "sam1":
        src = cv2.resize(src, (size, size), interpolation=cv2.INTER_LINEAR)[:rh, :rw]
    return cv2.resize(src, (w, h), interpolation=cv2.INTER_LINEAR).reshape(h, w, len(low))


def mask_nms(masks: CroppedMasks, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy non-maximum suppression by mask IoU; the kept masks, best score first.

    Box overlaps and areas (vectorised) bound each pair's IoU; only pairs whose bound
    exceeds the threshold are intersected.
    """
    k = len(masks)
    if k == 0:
        return np.zeros(0, np.int64)
    boxes = np.asarray(masks.boxes, np.int64).reshape(-1, 4)
    areas = np.asarray(masks.areas, np.int64)
    order = np.argsort(-np.asarray(scores, np.float64), kind="stable")
    alive = np.ones(k, bool)
    keep = []
    for i in order:
        if not alive[i]:
            continue
        keep.append(i)
        alive[i] = False
        iw = np.clip(np.minimum(boxes[i, 2], boxes[:, 2]) - np.maximum(boxes[i, 0], boxes[:, 0]), 0, None)
        ih = np.clip(np.minimum(boxes[i, 3], boxes[:, 3]) - np.maximum(boxes[i, 1], boxes[:, 1]), 0, None)
        bound = np.minimum(iw * ih, np.minimum(areas, areas[i]))
        upper = bound / np.maximum(areas + areas[i] - bound, 1)
        cand = np.flatnonzero(alive & (upper > iou_threshold))
        if len(cand) == 0:
            continue
        inter = masks.intersections(i, cand)
        iou = inter / np.maximum(areas[cand] + areas[i] - inter, 1)
        alive[cand[iou > iou_threshold]] = False
    return np.asarray(keep, np.int64)


class SamSegmenter:
    """SAM / SAM 2 automatic mask generation from an ONNX encoder and decoder."""

    name: ClassVar[str] = "sam"
    Params: ClassVar[type] = SamParams

    def __init__(self, encoder_path: str, decoder_path: str, prm: TrackingParams, *,
                 pred_iou_threshold: float | None = None, batch_size: int | None = None,
                 family_thresholds: dict[str, float] | None = None, provider: str = "cpu", **session_options):
        self.prm = prm
        self.encoder = open_bound(encoder_path, ENCODER_LAYOUTS, "SAM image encoder", "sam.encoder", provider,
                                  **session_options)
        self.decoder = open_bound(decoder_path, DECODER_LAYOUTS, "SAM prompt/mask decoder", "sam.decoder", provider,
                                  **session_options)
        fe, fd = self.encoder.layout.family, self.decoder.layout.family
        if fe != fd:
            raise ModelError(f"sam.encoder {encoder_path} is a {fe} encoder ({self.encoder.layout.name}) but "
                             f"sam.decoder {decoder_path} is a {fd} decoder ({self.decoder.layout.name}): "
                             "pass the encoder and decoder of one model")
        self.family = fe
        self.layout = f"{self.encoder.layout.name}+{self.decoder.layout.name}"
        embed_shape = self.decoder.input_shapes["embed"]
        if self.encoder.layout.name == "sam1-encoder-hwc":
            self.input_size = 16 * static_dim(embed_shape, 2, 64)
        else:
            self.input_size = static_dim(self.encoder.input_shapes["image"], 2, 1024)
        thresholds = {**PRED_IOU_THRESHOLD, **(family_thresholds or {})}
        self.pred_iou_threshold = thresholds[fe] if pred_iou_threshold is None else float(pred_iou_threshold)
        # a free batch axis is only a declaration: samexporter's traced SAM 2 decoder declares
        # num_labels but fixes batch 1 in its reshapes, so two prompts are tried once here
        self.batched = is_symbolic(self.decoder.input_shapes["coords"], 0) and self._runs_batches()
        self.batch_size = max(1, int(batch_size or POINTS_PER_BATCH)) if self.batched else 1
        self.last_stats: dict[str, int] = {}

    @classmethod
    def from_params(cls, params: VistaParams) -> "SamSegmenter":
        own = params.backend("sam")
        return cls(own.encoder, own.decoder, params.tracking,
                   family_thresholds={"sam1": own.pred_iou_threshold, "sam2": own.pred_iou_threshold_sam2},
                   provider=own.execution_provider)

    def _runs_batches(self) -> bool:
        """True when the decoder runs a batch of two prompts (on zero features)."""
        feats = {r: np.zeros(tuple(static_dim(self.decoder.input_shapes[r], i, 1)
                                   for i in range(len(self.decoder.input_shapes[r]))), np.float32)
                 for r in ("embed", "hr0", "hr1") if r in self.decoder.inputs}
        try:
            iou, _ = self._decode(feats, np.full((2, 2), self.input_size / 2), self.input_size, self.input_size, quiet=True)
        except _ort_errors():
            return False
        return iou.shape[0] == 2

    # ---------------------------------------------------------------- encoder
    def _encode(self, rgb: np.ndarray) -> tuple[dict[str, np.ndarray], int, int]:
        """Encoder outputs by role and the size (rh, rw) the image takes in the model's square."""
        s = self.input_size
        h, w = rgb.shape[:2]
        if self.family == "sam2":   # as SAM2ImagePredictor: the float image, not rounded
            x = normalise(resize_rgb(rgb.astype(np.float32), s, s))
            rh, rw = s, s
        else:
            scale = s / max(h, w)
            rh, rw = int(h * scale + 0.5), int(w * scale + 0.5)
            img = resize_rgb_pil(rgb, rw, rh)   # as SamPredictor (ResizeLongestSide)
            if self.encoder.layout.name == "sam1-encoder-hwc":
                x = img.astype(np.float32)
            else:
                x = np.zeros((1, 3, s, s), np.float32)
                x[:, :, :rh, :rw] = normalise(img)
        return self.encoder.run({"image": x}), rh, rw

    # ---------------------------------------------------------------- decoder
    def _batch_limit(self, h: int, w: int, n_masks: int = 4) -> int:
        if not self.batched:
            return 1
        if self.family == "sam1" or self.decoder.has("orig_size"):
            per_prompt = 4 * n_masks * (self.input_size ** 2 + h * w)   # SAM upsamples inside the model
        else:
            per_prompt = 4 * n_masks * (self.input_size // 4) ** 2
        return int(max(1, min(self.batch_size, BATCH_MEMORY // max(per_prompt, 1))))

    def _decode(self, feats: dict[str, np.ndarray], pts: np.ndarray, h: int, w: int,
                quiet: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """(iou (B, M), mask logits (B, M, h', w')) for prompts ``pts`` (B, 2) in model coordinates."""
        b = len(pts)
        if self.family == "sam1":   # SamOnnxModel does not pad: add SAM's padding point
            coords = np.concatenate([pts[:, None, :], np.zeros((b, 1, 2))], 1)
            labels = np.tile(np.array([[1.0, -1.0]]), (b, 1))
        else:
            coords = pts[:, None, :]
            labels = np.ones((b, 1))
        mi_shape = self.decoder.input_shapes["mask_input"]
        mb = b if is_symbolic(mi_shape, 0) else static_dim(mi_shape, 0, 1)
        low = 4 * static_dim(self.decoder.input_shapes["embed"], 2, 64)
        feeds = {"coords": coords, "labels": labels,
                 "mask_input": np.zeros((mb, 1, static_dim(mi_shape, 2, low), static_dim(mi_shape, 3, low))),
                 "has_mask": np.zeros(b if is_symbolic(self.decoder.input_shapes["has_mask"], 0) else 1),
                 "orig_size": np.array([h, w])}
        feeds.update({r: feats[r] for r in ("embed", "hr0", "hr1") if r in feats})
        out = self.decoder.run(feeds, ["iou", "low_res" if self.decoder.has("low_res") else "masks"], quiet)
        iou = out["iou"]
        masks = out.get("low_res", out.get("masks"))
        iou = iou.reshape(b, -1)
        masks = masks.reshape(b, iou.shape[1], *masks.shape[-2:])
        if self.family == "sam1" and iou.shape[1] == 4:   # the three multimask outputs, as the AMG uses
            masks, iou = masks[:, 1:], iou[:, 1:]
        return iou, masks

    # ---------------------------------------------------------------- segment
    def segment(self, frame: Frame) -> Segmentation:
        rgb = rgb_uint8(frame.rgb)
        prm = self.prm
        h, w = rgb.shape[:2]
        feats, rh, rw = self._encode(rgb)
        pts = grid_prompts(w, h, prm.grid_points).astype(np.float64)
        pts_model = pts * np.array([rw / w, rh / h])
        store = CroppedMasks(h, w)
        ious: list[float] = []
        stabs: list[float] = []
        max_area = prm.max_mask_area_fraction * h * w
        step = self._batch_limit(h, w)
        runs = n_masks = low_iou = unstable = bad_area = 0
        best_iou, best_stab = -np.inf, 0.0
        for start in range(0, len(pts_model), step):
            iou, logits = self._decode(feats, pts_model[start:start + step], h, w)
            runs += 1
            n_masks += iou.size
            flat_iou = iou.reshape(-1)
            flat = logits.reshape(-1, *logits.shape[-2:])
            best_iou = max(best_iou, float(flat_iou.max(initial=-np.inf)))
            sel = np.flatnonzero(flat_iou >= self.pred_iou_threshold)
            low_iou += flat_iou.size - len(sel)
            full = flat.shape[-2:] == (h, w)
            upsampled = max(h * w, self.input_size ** 2 if self.family == "sam1" else 0)   # px per mask on the way
            chunk = max(1, min(128, UPSAMPLE_MEMORY // (4 * upsampled)))
            for c0 in range(0, len(sel), chunk):
                idx = sel[c0:c0 + chunk]
                up = np.moveaxis(flat[idx], 0, -1) if full else \
                    low_res_to_image(flat[idx], self.family, self.input_size, (h, w), (rh, rw))
                area = np.count_nonzero(up > MASK_THRESHOLD, axis=(0, 1))
                strict = np.count_nonzero(up > MASK_THRESHOLD + STABILITY_OFFSET, axis=(0, 1))
                loose = np.count_nonzero(up > MASK_THRESHOLD - STABILITY_OFFSET, axis=(0, 1))
                stab = strict / np.maximum(loose, 1)
                stable = stab >= prm.stability_threshold
                ok = stable & (area >= prm.min_mask_area) & (area <= max_area) & (area > 0)
                best_stab = max(best_stab, float(stab.max(initial=0.0)))
                unstable += int(np.count_nonzero(~stable))
                bad_area += int(np.count_nonzero(stable & ~ok))
                for k in np.flatnonzero(ok):   # per kept mask, not per pixel
                    store.add(up[..., k] > MASK_THRESHOLD)
                    ious.append(float(flat_iou[idx[k]]))
                    stabs.append(float(stab[k]))
        keep = mask_nms(store, np.asarray(ious), prm.nms_iou)
        # masks by the first filter they fail (predicted IoU, then stability, then area), and the best
        # predicted IoU and stability met: why a frame has no masks (e.g. untrained weights)
        self.last_stats = {"prompts": len(pts), "decoder_runs": runs, "masks": n_masks,
                           "below_pred_iou": low_iou, "below_stability": unstable, "outside_area": bad_area,
                           "after_filters": len(store), "after_nms": len(keep),
                           "max_pred_iou": round(best_iou, 4) if np.isfinite(best_iou) else None,
                           "max_stability": round(best_stab, 4)}
        if len(keep) == 0:
            self.last_stats["painted"] = 0
            return Segmentation(np.zeros((h, w), np.int32), np.zeros(1), np.zeros(1, np.int64))
        areas = np.asarray(store.areas)[keep]
        order = keep[np.argsort(-areas, kind="stable")]          # largest first: smaller masks stay on top
        labels = store.paint(order)
        counts = np.bincount(labels.ravel(), minlength=len(order) + 1)
        alive = counts >= prm.min_mask_area
        alive[0] = False
        lut = np.zeros(len(order) + 1, np.int32)
        lut[alive] = np.arange(1, int(alive.sum()) + 1)
        labels = lut[labels]
        stab_kept = np.asarray(stabs)[order][alive[1:]]
        self.last_stats["painted"] = int(alive.sum())
        return Segmentation(labels, np.concatenate([[0.0], stab_kept]),
                            np.bincount(labels.ravel(), minlength=int(alive.sum()) + 1).astype(np.int64))


__all__ = ["SamSegmenter", "CroppedMasks", "mask_nms", "low_res_to_image", "ENCODER_LAYOUTS", "DECODER_LAYOUTS", "ModelError"]
