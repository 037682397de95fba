"""The ``sam`` segmenter's ONNX pipeline against SAM and SAM 2 themselves, in torch (issue 22).

The reference graphs of ``scripts/export_reference_graphs.py`` hold seeded random weights; the same
seed rebuilds the same models in torch. This script runs one image and a few point prompts

- ``reference`` (in the torch environment of the export script): through segment-anything as
  ``SamPredictor`` does it (``ResizeLongestSide`` with PIL, ``preprocess``, the prompt encoder with its
  padding point, the multimask decoder, ``postprocess_masks``) for the 4-block ViT-B, and through
  SAM 2.1 tiny as ``SAM2ImagePredictor`` does it (float bilinear resize, ImageNet mean/std,
  backbone + ``no_mem_embed``, prompt encoder, multimask decoder with the high-resolution features,
  bilinear to the image); writes the inputs, features, predicted IoUs and logits to an .npz;
- ``compare`` (in VISTA's environment): through ``vista_core.frontend.sam`` on the exported graphs,
  and prints, per set, the relative differences (max |ours - torch| / max |torch|) of the encoder
  output on torch's own input (the weights), of the encoder output from VISTA's pre-processing,
  of the predicted IoUs, the low-resolution and the image-size logits, and the share of mask pixels
  that agree, as JSON.

::

    /work/torchenv/bin/python scripts/check_sam_against_torch.py reference --image FRAME.png --out ref.npz
    python scripts/check_sam_against_torch.py compare --graphs GRAPHS --image FRAME.png --ref ref.npz \
        --json benchmarks/results/sam_torch_check.json

Not part of the test suite (torch, the exported graphs).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

POINTS = np.array([[320.0, 240.0], [100.0, 50.0], [600.0, 400.0]])   # (x, y) in a 640 x 480 frame
SAM1_SET, SAM1_DEPTH, SAM1_GLOBAL = "sam_vit_b4", 4, [1, 3]          # as export_reference_graphs.py builds it
SAM2_SET = "sam2.1_tiny_image"


def reference(image: Path, out: Path) -> None:
    import torch
    import torch.nn.functional as F
    from PIL import Image
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import export_reference_graphs as E
    E.prepare_imports()
    from segment_anything import build_sam as sa_build
    rgb = np.array(Image.open(image).convert("RGB"))
    h, w = rgb.shape[:2]
    res: dict[str, np.ndarray] = {"points": POINTS}
    with torch.no_grad():
        torch.manual_seed(E.SEED)
        sam = sa_build._build_sam(encoder_embed_dim=768, encoder_depth=SAM1_DEPTH, encoder_num_heads=12,
                                  encoder_global_attn_indexes=SAM1_GLOBAL, checkpoint=None).eval()
        scale = 1024 / max(h, w)
        rh, rw = int(h * scale + 0.5), int(w * scale + 0.5)
        resized = np.array(Image.fromarray(rgb).resize((rw, rh), Image.Resampling.BILINEAR))   # ResizeLongestSide
        x = sam.preprocess(torch.from_numpy(resized).permute(2, 0, 1)[None].float())
        emb = sam.image_encoder(x)
        res.update(sam1_input=x.numpy(), sam1_embed=emb.numpy())
        for k, p in enumerate(POINTS):
            coords = torch.tensor(p * np.array([rw / w, rh / h]), dtype=torch.float32)[None, None]
            sparse, dense = sam.prompt_encoder(points=(coords, torch.ones(1, 1, dtype=torch.int)), boxes=None,
                                               masks=None)
            low, iou = sam.mask_decoder(image_embeddings=emb, image_pe=sam.prompt_encoder.get_dense_pe(),
                                        sparse_prompt_embeddings=sparse, dense_prompt_embeddings=dense,
                                        multimask_output=True)
            res[f"sam1_iou{k}"], res[f"sam1_low{k}"] = iou.numpy(), low.numpy()
            res[f"sam1_image{k}"] = sam.postprocess_masks(low, (rh, rw), (h, w)).numpy()

        m = E.build_sam2_tiny()
        x = torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255
        x = F.interpolate(x, (1024, 1024), mode="bilinear", align_corners=False, antialias=True)
        x = (x - torch.tensor([0.485, 0.456, 0.406])[:, None, None]) / torch.tensor([0.229, 0.224, 0.225])[:, None, None]
        _, feats, _, _ = m._prepare_backbone_features(m.forward_image(x))
        feats[-1] = feats[-1] + m.no_mem_embed
        grid = [f.permute(1, 2, 0).reshape(1, -1, s, s) for f, s in zip(feats, (256, 128, 64))]
        res.update(sam2_input=x.numpy(), sam2_hr0=grid[0].numpy(), sam2_hr1=grid[1].numpy(), sam2_embed=grid[2].numpy())
        for k, p in enumerate(POINTS):
            coords = torch.tensor(p / np.array([w, h]) * 1024, dtype=torch.float32)[None, None]
            sparse, dense = m.sam_prompt_encoder(points=(coords, torch.ones(1, 1, dtype=torch.int)), boxes=None,
                                                 masks=None)
            low, iou, _, _ = m.sam_mask_decoder(image_embeddings=grid[2], image_pe=m.sam_prompt_encoder.get_dense_pe(),
                                                sparse_prompt_embeddings=sparse, dense_prompt_embeddings=dense,
                                                multimask_output=True, repeat_image=False, high_res_features=grid[:2])
            res[f"sam2_iou{k}"], res[f"sam2_low{k}"] = iou.numpy(), low.numpy()
            res[f"sam2_image{k}"] = F.interpolate(low, (h, w), mode="bilinear", align_corners=False).numpy()
    np.savez(out, **res)
    print(f"wrote {out}")


def compare(graphs: Path, image: Path, ref_path: Path) -> dict:
    import cv2
    from vista_core.frontend.sam import SamSegmenter, low_res_to_image
    from vista_core.params import TrackingParams
    ref = dict(np.load(ref_path))
    rgb = cv2.cvtColor(cv2.imread(str(image)), cv2.COLOR_BGR2RGB)
    h, w = rgb.shape[:2]

    def rel(a: np.ndarray, b: np.ndarray) -> float:
        return float(f"{np.abs(a - b).max() / (np.abs(b).max() + 1e-12):.2e}")

    out = {}
    for fam, folder, stem in (("sam1", SAM1_SET, SAM1_SET), ("sam2", SAM2_SET, "sam2.1_hiera_tiny")):
        seg = SamSegmenter(str(graphs / folder / f"{stem}.encoder.onnx"), str(graphs / folder / f"{stem}.decoder.onnx"),
                           TrackingParams())
        roles = ("embed",) if fam == "sam1" else ("embed", "hr0", "hr1")
        on_theirs = seg.encoder.run({"image": ref[f"{fam}_input"]})
        feats, rh, rw = seg._encode(rgb)
        row = {"encoder_on_torch_input": {r: rel(on_theirs[r], ref[f"{fam}_{r}"]) for r in roles},
               "encoder_from_vista_preprocessing": {r: rel(feats[r], ref[f"{fam}_{r}"]) for r in roles}, "points": []}
        for k, p in enumerate(ref["points"]):
            iou, low = seg._decode(feats, p[None] * np.array([rw / w, rh / h]), h, w)
            img = np.moveaxis(low_res_to_image(low[0], seg.family, seg.input_size, (h, w), (rh, rw)), -1, 0)
            want = ref[f"{fam}_image{k}"][0]
            row["points"].append({"xy": p.tolist(), "iou": [round(float(v), 4) for v in iou[0]],
                                  "iou_torch": [round(float(v), 4) for v in ref[f"{fam}_iou{k}"][0]],
                                  "low_res_logits": rel(low[0], ref[f"{fam}_low{k}"][0]),
                                  "image_logits": rel(img, want),
                                  "mask_pixels_agreeing": round(float(((img > 0) == (want > 0)).mean()), 6)})
        out[folder] = row
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="mode", required=True)
    r = sub.add_parser("reference", help="torch environment: write the reference .npz")
    r.add_argument("--image", type=Path, required=True)
    r.add_argument("--out", type=Path, required=True)
    c = sub.add_parser("compare", help="VISTA's environment: compare the ONNX pipeline with the reference")
    c.add_argument("--graphs", type=Path, required=True)
    c.add_argument("--image", type=Path, required=True)
    c.add_argument("--ref", type=Path, required=True)
    c.add_argument("--json", type=Path, default=None, help="also write the result here")
    args = ap.parse_args()
    if args.mode == "reference":
        reference(args.image, args.out)
    else:
        text = json.dumps({"command": " ".join(["python", *sys.argv]), "image": args.image.name,
                           "sets": compare(args.graphs, args.image, args.ref)}, indent=1) + "\n"
        print(text, end="")
        if args.json:
            args.json.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
