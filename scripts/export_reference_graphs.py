"""Export reference ONNX graphs of SAM and SAM 2.1 with random weights (issue 22).

Builds, with a fixed seed and random weights (no checkpoint can be downloaded), and exports
with each project's own export path into ``--out``:

- ``sam_vit_b/``: SAM ViT-B, encoder and decoder by samexporter (``export_encoder.run_export``
  and ``export_decoder.run_export``, as ``python -m samexporter.export_encoder/decoder`` runs them);
- ``sam_vit_b4/``: the small variant, SAM ViT-B with 4 of its 12 encoder blocks (global
  attention in blocks 1 and 3), built by segment-anything's own ``_build_sam``; the decoder is
  ViT-B's (same prompt encoder and mask decoder);
- ``sam2.1_tiny_image/``: SAM 2.1 Hiera-tiny image encoder + decoder by
  ``python -m samexporter.export_sam2`` (the ``sam`` segmenter's sam2 family);
- ``sam2.1_tiny_video/``: SAM 2.1 Hiera-tiny's four video modules in the split and with the
  tensor names of sam2-onnx-cpp's ``export/onnx_export.py`` (image_encoder, image_decoder,
  memory_attention, memory_encoder; its "legacy" set, the one the ``sam2`` propagator reads),
  wrapped around SAM 2's own ``SAM2Base`` methods as that exporter wraps them.

Each folder gets ``contract.json`` (every file's inputs and outputs: name, dtype, shape with
the symbolic axis names, as onnxruntime reports them) and ``--out`` a ``provenance.json``.

Not part of the test suite: heavy (torch), run by hand in its own environment::

    python3 -m venv /work/torchenv
    /work/torchenv/bin/pip install torch==2.13.0            # CPU build first, pinned
    /work/torchenv/bin/pip install -c constraints.txt '.[export]'   # constraints.txt: torch==2.13.0
    nice -n 10 /work/torchenv/bin/python scripts/export_reference_graphs.py --out /work/graphs

samexporter 0.5.0 pins torch 2.10 / torchvision 0.25; it runs with torch 2.13 (install it with
``--no-deps``). Where torchvision cannot be imported (PyPI's build needs a CUDA torch), the
packages are entered without the parts that need it: segment-anything's predictor and
automatic mask generator, and samexporter's MobileSAM encoder (TinyViT needs timm, which needs
torchvision). Those parts are not used by these exports.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import shutil
import subprocess
import sys
import tempfile
import time
import types
from functools import partial
from pathlib import Path

SEED = 22
OPSET = 18


# ------------------------------------------------------------------------ imports
def _importable(name: str) -> bool:
    try:
        importlib.import_module(name)
        return True
    except (ImportError, RuntimeError, OSError):
        return False


def _enter_package(name: str) -> types.ModuleType:
    """Register package ``name`` without running its ``__init__`` (its submodules import as usual)."""
    spec = importlib.util.find_spec(name)
    if spec is None or spec.submodule_search_locations is None:
        raise SystemExit(f"{name} is not installed (pip install '.[export]')")
    pkg = types.ModuleType(name)
    pkg.__path__ = list(spec.submodule_search_locations)
    pkg.__spec__ = spec
    sys.modules[name] = pkg
    return pkg


def prepare_imports() -> dict[str, str]:
    """Make segment-anything and samexporter importable; says what was entered without torchvision."""
    notes = {}
    if not _importable("torchvision"):
        for mod in [m for m in sys.modules if m.split(".")[0] in ("segment_anything", "samexporter", "torchvision")]:
            del sys.modules[mod]
        sam_pkg = _enter_package("segment_anything")
        build = importlib.import_module("segment_anything.build_sam")
        sam_pkg.sam_model_registry = build.sam_model_registry
        sam_pkg.build_sam_vit_b = build.build_sam_vit_b
        notes["segment_anything"] = "entered without __init__ (predictor, automatic mask generator need torchvision)"
        if not _importable("timm"):
            importlib.import_module("samexporter")
            mobile = types.ModuleType("samexporter.mobile_encoder.setup_mobile_sam")

            def setup_model():
                raise SystemExit("MobileSAM (TinyViT) needs timm, which needs torchvision: not available here")

            mobile.setup_model = setup_model
            importlib.import_module("samexporter.mobile_encoder")
            sys.modules[mobile.__name__] = mobile
            notes["samexporter"] = "MobileSAM encoder unavailable (timm needs torchvision); SAM ViT paths unchanged"
    return notes


# ------------------------------------------------------------------------ contracts
def contract(path: Path) -> dict:
    """Inputs and outputs of an ONNX file as onnxruntime reports them, and its size."""
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.log_severity_level = 3
    sess = ort.InferenceSession(str(path), sess_options=so, providers=["CPUExecutionProvider"])

    def rows(items):
        return [{"name": t.name, "dtype": t.type, "shape": list(t.shape)} for t in items]

    size = path.stat().st_size + sum(p.stat().st_size for p in path.parent.glob(path.name + ".data"))
    return {"inputs": rows(sess.get_inputs()), "outputs": rows(sess.get_outputs()), "bytes": size}


def write_contracts(folder: Path) -> None:
    files = sorted(folder.glob("*.onnx"))
    (folder / "contract.json").write_text(json.dumps({p.name: contract(p) for p in files}, indent=1) + "\n")


# ------------------------------------------------------------------------ SAM (samexporter)
def export_sam1(out: Path, tmp: Path, name: str, depth: int, global_attn: list[int], log,
                checkpoint: Path | None = None) -> None:
    import torch
    from segment_anything import build_sam as sa_build
    from segment_anything import sam_model_registry
    model_type = "vit_b" if depth == 12 else f"vit_b_{depth}blocks"
    if model_type not in sam_model_registry:   # the official builder, fewer blocks
        sam_model_registry[model_type] = partial(sa_build._build_sam, encoder_embed_dim=768, encoder_depth=depth,
                                                 encoder_num_heads=12, encoder_global_attn_indexes=global_attn)
    ckpt = checkpoint
    if ckpt is None:   # random weights, saved as a checkpoint the exporter loads like a real one
        torch.manual_seed(SEED)
        sam = sam_model_registry[model_type](checkpoint=None)
        ckpt = tmp / f"{name}.pth"
        torch.save(sam.state_dict(), ckpt)
    from samexporter import export_decoder, export_encoder
    folder = out / name
    folder.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    export_encoder.run_export(model_type=model_type, checkpoint=str(ckpt), output=str(folder / f"{name}.encoder.onnx"),
                              use_preprocess=False, opset=OPSET)
    export_decoder.run_export(model_type=model_type, checkpoint=str(ckpt), output=str(folder / f"{name}.decoder.onnx"),
                              opset=OPSET, return_single_mask=False)
    log(f"{name}: exported in {time.time() - t0:.0f} s")
    write_contracts(folder)


# ------------------------------------------------------------------------ SAM 2.1
SAM2_CONFIG = "configs/sam2.1/sam2.1_hiera_t.yaml"


def build_sam2_tiny(checkpoint: Path | None = None):
    """SAM 2.1 Hiera-tiny: random weights (seeded), or those of ``checkpoint``."""
    import torch
    from sam2.build_sam import build_sam2
    torch.manual_seed(SEED)
    return build_sam2(SAM2_CONFIG, ckpt_path=str(checkpoint) if checkpoint else None, device="cpu", mode="eval")


def export_sam2_image(out: Path, tmp: Path, log, checkpoint: Path | None = None) -> None:
    """samexporter's own command, on ``checkpoint`` or a checkpoint of random weights."""
    import torch
    ckpt = checkpoint
    if ckpt is None:
        ckpt = tmp / "sam2.1_hiera_tiny.pt"
        torch.save({"model": build_sam2_tiny().state_dict()}, ckpt)
    folder = out / "sam2.1_tiny_image"
    folder.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "samexporter.export_sam2", "--checkpoint", str(ckpt), "--model_type",
           "sam2.1_hiera_tiny", "--output_encoder", str(folder / "sam2.1_hiera_tiny.encoder.onnx"),
           "--output_decoder", str(folder / "sam2.1_hiera_tiny.decoder.onnx")]
    t0 = time.time()
    subprocess.run(cmd, check=True)
    log(f"sam2.1_tiny_image: exported in {time.time() - t0:.0f} s ({' '.join(cmd[1:4])} ...)")
    write_contracts(folder)


def video_modules(model):
    """The four SAM 2 video modules with sam2-onnx-cpp's inputs and outputs (its legacy set)."""
    import torch
    from torch import nn

    class ImageEncoder(nn.Module):
        """image -> raw top-level features, the two projected high-res levels, the top level with
        no_mem_embed (SAM 2's conditioning-frame features) and its positional encoding."""

        def __init__(self, m):
            super().__init__()
            self.m = m

        @torch.no_grad()
        def forward(self, image):
            out = self.m.forward_image(image)
            _, feats, pos, sizes = self.m._prepare_backbone_features(out)
            grid = [f.permute(1, 2, 0).reshape(1, f.shape[-1], *hw) for f, hw in zip(feats, sizes)]
            curr = (feats[-1] + self.m.no_mem_embed).permute(1, 2, 0).reshape(1, feats[-1].shape[-1], *sizes[-1])
            return out["vision_features"], grid[0], grid[1], curr, pos[-1]

    class ImageDecoder(nn.Module):
        """points + features -> object pointer, mask for the memory encoder, best low-res mask."""

        def __init__(self, m):
            super().__init__()
            self.m = m

        @torch.no_grad()
        def forward(self, point_coords, point_labels, image_embed, high_res_feats_0, high_res_feats_1):
            heads = self.m._forward_sam_heads(backbone_features=image_embed,
                                              point_inputs={"point_coords": point_coords, "point_labels": point_labels},
                                              mask_inputs=None, high_res_features=[high_res_feats_0, high_res_feats_1],
                                              multimask_output=True)
            low_res, high_res, obj_ptr = heads[3], heads[4], heads[5]
            mask_for_mem = torch.sigmoid(high_res) * self.m.sigmoid_scale_for_mem_enc + self.m.sigmoid_bias_for_mem_enc
            return obj_ptr, mask_for_mem, low_res

    class MemoryAttention(nn.Module):
        """current features (with no_mem_embed) conditioned on memory frames and object pointers."""

        def __init__(self, m):
            super().__init__()
            self.m = m

        @torch.no_grad()
        def forward(self, current_vision_feat, current_vision_pos_embed, memory_0, memory_1, memory_pos_embed):
            b, c, h, w = current_vision_feat.shape
            mem_dim = memory_1.shape[1]
            curr = current_vision_feat.flatten(2).permute(2, 0, 1) - self.m.no_mem_embed
            frames = memory_1.flatten(2).permute(0, 2, 1).reshape(-1, 1, mem_dim)
            ptrs = memory_0.reshape(-1, 1, mem_dim)        # each pointer split into c // mem_dim tokens, as SAM 2
            fused = self.m.memory_attention(curr=curr, curr_pos=current_vision_pos_embed,
                                            memory=torch.cat([frames, ptrs], 0), memory_pos=memory_pos_embed,
                                            num_obj_ptr_tokens=ptrs.shape[0])
            return fused.permute(1, 2, 0).reshape(b, c, h, w)

    class MemoryEncoder(nn.Module):
        """mask + raw features -> memory features, their positional encoding, SAM 2's temporal codes.
        The object score is 0, as sam2-onnx-cpp passes it."""

        def __init__(self, m):
            super().__init__()
            self.m = m

        @torch.no_grad()
        def forward(self, mask_for_mem, pix_feat):
            b, c, h, w = pix_feat.shape
            feats, pos = self.m._encode_new_memory(current_vision_feats=[pix_feat.flatten(2).permute(2, 0, 1)],
                                                   feat_sizes=[(h, w)], pred_masks_high_res=mask_for_mem,
                                                   object_score_logits=torch.zeros(1, 1), is_mask_from_pts=True)
            return feats, pos[-1].flatten(2).permute(2, 0, 1), self.m.maskmem_tpos_enc

    return ImageEncoder(model), ImageDecoder(model), MemoryAttention(model), MemoryEncoder(model)


def _rotate(x, cos, sin):
    """SAM 2's rotary encoding of (..., L, D) by angles (L, D/2), on real pairs instead of complex numbers."""
    import torch
    pairs = x.float().reshape(*x.shape[:-1], -1, 2)
    a, b = pairs[..., 0], pairs[..., 1]
    return torch.stack([a * cos - b * sin, a * sin + b * cos], -1).flatten(-2).type_as(x)


def _rope_forward_real(self, q, k, v, num_k_exclude_rope=0):
    """``RoPEAttention.forward`` with the same arithmetic in real numbers: torch.export's ONNX
    translation has no complex ``unsqueeze`` (the CPU branch of SAM 2's ``apply_rotary_enc``)."""
    import torch
    from torch.nn import functional as F
    q = self._separate_heads(self.q_proj(q), self.num_heads)
    k = self._separate_heads(self.k_proj(k), self.num_heads)
    v = self._separate_heads(self.v_proj(v), self.num_heads)
    cos, sin = self.rope_cos, self.rope_sin
    n_rope = k.shape[-2] - num_k_exclude_rope
    q = _rotate(q, cos, sin)
    if self.rope_k_repeat:   # keys of several memory frames: the angles repeat per frame
        reps = n_rope // cos.shape[0]
        cos, sin = cos.repeat(reps, 1), sin.repeat(reps, 1)
    k = torch.cat([_rotate(k[:, :, :n_rope], cos, sin), k[:, :, n_rope:]], dim=-2)
    out = F.scaled_dot_product_attention(q, k, v, dropout_p=0.0)
    return self.out_proj(self._recombine_heads(out))


def real_rope(model) -> None:
    """Give every RoPEAttention of ``model`` real cos/sin tables and the real-valued forward."""
    import types as _types
    from sam2.modeling.sam.transformer import RoPEAttention
    for m in model.modules():
        if isinstance(m, RoPEAttention):
            m.rope_cos = m.freqs_cis.real.float().contiguous()
            m.rope_sin = m.freqs_cis.imag.float().contiguous()
            m.forward = _types.MethodType(_rope_forward_real, m)


def export_sam2_video(out: Path, log, only: tuple[str, ...] = (), checkpoint: Path | None = None) -> None:
    import torch
    from torch.export import Dim
    model = build_sam2_tiny(checkpoint)
    enc, dec, att, menc = (m.eval() for m in video_modules(model))
    if not only or "memory_attention" in only:   # check the real-valued rotary encoding against SAM 2's own
        torch.manual_seed(SEED)
        probe = (torch.randn(1, 256, 64, 64), torch.randn(4096, 1, 256), torch.randn(3, 256),
                 torch.randn(2, 64, 64, 64), torch.randn(2 * 4096 + 12, 1, 64))
        ref = att(*probe)
        real_rope(model)
        diff = float((att(*probe) - ref).abs().max())
        log(f"memory attention, real-valued rotary encoding vs SAM 2's complex one: max |diff| {diff:.2e}")
        if not diff < 1e-3:
            raise SystemExit("the real-valued rotary encoding does not reproduce SAM 2's")
    folder = out / "sam2.1_tiny_video"
    folder.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(SEED)
    img = torch.randn(1, 3, 1024, 1024)
    embed, hr0, hr1, curr, pos = enc(img)
    box = (torch.tensor([[[128.0, 128.0], [896.0, 896.0]]]), torch.tensor([[2.0, 3.0]]))
    specs = [
        ("image_encoder", enc, (img,), ["input"],
         ["image_embeddings", "high_res_features1", "high_res_features2", "current_vision_feat", "vision_pos_embed"],
         None),
        ("image_decoder", dec, (*box, embed, hr0, hr1),
         ["point_coords", "point_labels", "image_embed", "high_res_feats_0", "high_res_feats_1"],
         ["obj_ptr", "mask_for_mem", "pred_mask"],
         {"point_coords": {0: "num_labels", 1: "num_points"}, "point_labels": {0: "num_labels", 1: "num_points"}}),
        ("memory_attention", att, (curr, pos, torch.randn(16, 256), torch.randn(7, 64, 64, 64),
                                   torch.randn(7 * 4096 + 64, 1, 64)),
         ["current_vision_feat", "current_vision_pos_embed", "memory_0", "memory_1", "memory_pos_embed"],
         ["fused_feat"],
         {"memory_0": {0: "num_object_ptrs"}, "memory_1": {0: "num_mem_frames"}, "memory_pos_embed": {0: "buff_size"}}),
        ("memory_encoder", menc, (torch.randn(1, 1, 1024, 1024), embed), ["mask_for_mem", "pix_feat"],
         ["maskmem_features", "maskmem_pos_enc", "temporal_code"], None),
    ]
    for name, module, args, ins, outs, axes in specs:
        if only and name not in only:
            continue
        t0 = time.time()
        module(*args)
        path = str(folder / f"{name}.onnx")
        if name.startswith("memory_"):
            # torch.export (dynamo, sam2-onnx-cpp's exporter; optimize=False as it sets): the TorchScript
            # exporter cannot export memory attention's rotary encoding
            shapes = tuple({k: Dim(v) for k, v in axes[n].items()} if axes and n in axes else None for n in ins)
            torch.onnx.export(module, args, path, dynamo=True, optimize=False, external_data=False,
                              opset_version=OPSET, input_names=ins, output_names=outs, dynamic_shapes=shapes)
        else:   # the TorchScript exporter, as samexporter exports SAM 2's image encoder and decoder
            torch.onnx.export(module, args, path, dynamo=False, export_params=True, opset_version=OPSET,
                              do_constant_folding=True, input_names=ins, output_names=outs, dynamic_axes=axes)
        log(f"sam2.1_tiny_video/{name}.onnx: exported in {time.time() - t0:.0f} s")
    write_contracts(folder)


# ------------------------------------------------------------------------ main
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, type=Path, help="folder for the graph sets (outside the repository)")
    ap.add_argument("--only", nargs="*", choices=["sam_vit_b", "sam_vit_b4", "sam2_image", "sam2_video"],
                    help="export only these sets (default: all)")
    ap.add_argument("--sam-checkpoint", type=Path, help="SAM ViT-B weights (sam_vit_b_01ec64.pth) instead of random "
                                                        "ones, for sam_vit_b")
    ap.add_argument("--sam2-checkpoint", type=Path, help="SAM 2.1 Hiera-tiny weights (sam2.1_hiera_tiny.pt) instead "
                                                         "of random ones, for sam2_image and sam2_video")
    args = ap.parse_args(argv)
    out = args.out.expanduser().resolve()
    out.mkdir(parents=True, exist_ok=True)
    import torch
    torch.set_num_threads(max(1, torch.get_num_threads()))
    notes = prepare_imports()
    todo = args.only or ["sam_vit_b", "sam_vit_b4", "sam2_image", "sam2_video"]

    def log(msg: str) -> None:
        print(msg, flush=True)

    tmp = Path(tempfile.mkdtemp(prefix="vista-export-"))
    try:
        if "sam_vit_b" in todo:
            export_sam1(out, tmp, "sam_vit_b", 12, [2, 5, 8, 11], log, args.sam_checkpoint)
        if "sam_vit_b4" in todo:
            export_sam1(out, tmp, "sam_vit_b4", 4, [1, 3], log)
        if "sam2_image" in todo:
            export_sam2_image(out, tmp, log, args.sam2_checkpoint)
        if "sam2_video" in todo:
            export_sam2_video(out, log, checkpoint=args.sam2_checkpoint)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    versions = {}
    for dist in ("torch", "onnx", "onnxruntime", "samexporter", "segment-anything", "sam2"):
        try:
            from importlib.metadata import version
            versions[dist] = version(dist)
        except Exception as exc:   # a missing distribution is recorded, not fatal
            versions[dist] = f"unknown ({type(exc).__name__})"
    prov_path = out / "provenance.json"
    prov = json.loads(prov_path.read_text()) if prov_path.exists() else {}
    prov.update({"command": " ".join([Path(sys.executable).name, *sys.argv]), "opset": OPSET,
                 "weights": {"sam_vit_b": str(args.sam_checkpoint or "random"),
                             "sam2.1": str(args.sam2_checkpoint or "random"), "seed of random weights": SEED}, "python": platform.python_version(),
                 "versions": versions, "import_notes": notes,
                 "sets": sorted(p.name for p in out.iterdir() if (p / "contract.json").exists())})
    prov_path.write_text(json.dumps(prov, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
