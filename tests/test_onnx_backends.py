"""The ONNX backends (SAM segmenter, SAM 2 propagator) on tiny stand-in models.

Model weights cannot be downloaded, so the tests build small ONNX graphs with the exact
input/output names, shapes (symbolic where the real exports are) and dtypes of the real
exports. The graphs of the real exports (SAM ViT-B by samexporter, SAM 2.1 tiny's image
predictor by samexporter, its four video modules in sam2-onnx-cpp's split) are declared with
exactly the inputs and outputs recorded from those exports (tests/data/onnx_contracts.json,
written from the contract.json files of scripts/export_reference_graphs.py): names, order,
dtypes, fixed sizes and the exporters' symbolic axis names. Where the real graph is stricter
than its declaration, the stand-in is too: samexporter's SAM 2 decoder declares a free
num_labels axis but runs one prompt per call, and the real memory attention needs one
memory_pos_embed row per memory token, object-pointer tokens included. They compute something real: the encoders average the normalised colour over
16 (4, 8) px patches; the decoders' logits say "same colour as around the prompt, within a
disc (or box) around it", their IoU prediction is how much of that colour region the disc
keeps; the SAM 2 memory encoder stores the object's colour and where its mask was, the
memory attention marks the cells of that colour near where the object last was, and the
video decoder, without a prompt, segments them. Real onnxruntime sessions run them.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from vista_core.frontend.onnx_models import ModelError, PIXEL_MEAN, PIXEL_STD
from vista_core.params import TrackingParams
from vista_core.frontend.classical import Frame

F32 = TensorProto.FLOAT
CONTRACTS = json.loads((Path(__file__).parent / "data" / "onnx_contracts.json").read_text())["graphs"]
_ONNX_TYPES = {"tensor(float)": F32, "tensor(int32)": TensorProto.INT32, "tensor(int64)": TensorProto.INT64}
S = 1024                 # the models' input square
H, W = 96, 128           # test images

# ---------------------------------------------------------------------------------------
# a small graph builder


class G:
    """Builds one ONNX graph node by node."""

    def __init__(self, name: str):
        self.name, self.nodes, self.inits, self.inputs, self.outputs, self.n = name, [], [], [], [], 0

    def _fresh(self, hint: str) -> str:
        self.n += 1
        return f"{hint}_{self.n}"

    def input(self, name: str, shape, dtype=F32) -> str:
        self.inputs.append(helper.make_tensor_value_info(name, dtype, shape))
        return name

    def const(self, value, dtype=np.float32) -> str:
        name = self._fresh("c")
        self.inits.append(numpy_helper.from_array(np.asarray(value, dtype), name))
        return name

    def i64(self, value) -> str:
        return self.const(value, np.int64)

    def op(self, op_type: str, *inputs: str, **attrs) -> str:
        out = self._fresh(op_type.lower())
        self.nodes.append(helper.make_node(op_type, list(inputs), [out], **attrs))
        return out

    def output(self, src: str, name: str, shape, dtype=F32) -> None:
        self.nodes.append(helper.make_node("Identity", [src], [name]))
        self.outputs.append(helper.make_tensor_value_info(name, dtype, shape))

    def declare_as(self, contract: dict) -> None:
        """Declare the inputs and outputs exactly as a real export's recorded ``contract``."""
        for kind in ("inputs", "outputs"):
            have = [v.name for v in getattr(self, kind)]
            want = [t["name"] for t in contract[kind]]
            assert sorted(have) == sorted(want), f"{self.name} {kind} {have} are not the export's {want}"
            setattr(self, kind, [helper.make_tensor_value_info(t["name"], _ONNX_TYPES[t["dtype"]], t["shape"])
                                 for t in contract[kind]])

    def save(self, path: Path, contract: dict | None = None) -> Path:
        if contract is not None:
            self.declare_as(contract)
        graph = helper.make_graph(self.nodes, self.name, self.inputs, self.outputs, self.inits)
        model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
        model.ir_version = 8
        onnx.checker.check_model(model)
        onnx.save(model, str(path))
        return path

    # shorthands
    def add(self, a, b): return self.op("Add", a, b)
    def sub(self, a, b): return self.op("Sub", a, b)
    def mul(self, a, b): return self.op("Mul", a, b)
    def div(self, a, b): return self.op("Div", a, b)
    def f(self, v): return self.const(v)

    def rsum(self, x, axes, keepdims=1):
        return self.op("ReduceSum", x, self.i64(axes), keepdims=keepdims)

    def slice(self, x, starts, ends, axes):
        return self.op("Slice", x, self.i64(starts), self.i64(ends), self.i64(axes))

    def reshape(self, x, shape):
        return self.op("Reshape", x, self.i64(shape))

    def pool(self, x, k):
        return self.op("AveragePool", x, kernel_shape=[k, k], strides=[k, k])

    def conv_colour(self, x, channels):
        """(1, 3, g, g) -> (1, channels, g, g): the colour in channels 0-2, zeros elsewhere."""
        w = np.zeros((channels, 3, 1, 1), np.float32)
        w[0, 0] = w[1, 1] = w[2, 2] = 1
        return self.op("Conv", x, self.const(w))

    def pad_channels(self, x, have, want):
        return self.op("Pad", x, self.i64([0, 0, 0, 0, 0, want - have, 0, 0]))


def grid_xy(g: int) -> tuple[np.ndarray, np.ndarray]:
    """Cell centres of a g x g grid over the model square, (1, g*g) each, row-major."""
    c = (np.arange(g) + 0.5) * S / g
    gx, gy = np.meshgrid(c, c)
    return gx.reshape(1, -1).astype(np.float32), gy.reshape(1, -1).astype(np.float32)


# the stand-ins' constants
TAU, SHARP = 1.5, 8.0        # same colour: squared normalised colour distance below TAU
SLOPE = 0.1                  # spatial logits per model px
MARGIN = 24.0                # box prompts reach this far past the box (model px)
SIGMA_PROMPT = 1.5           # grid cells: colour sampled around a prompt


def colour_tokens(g: G, fmap: str, cells: int) -> str:
    """(cells², 3) colour of each cell from a (1, C, cells, cells) map."""
    c = g.slice(fmap, [0], [3], [1])
    return g.op("Transpose", g.reshape(c, [3, cells * cells]), perm=[1, 0])


def prompt_logits(g: G, coords: str, labels: str, tok: str, cells: int, radii: list[float]):
    """Logits (B, M, cells²) of 'same colour as at the prompt, inside its disc or box', the
    predicted IoU (B, M), the prompt colour (B, 3) and has_prompt (B, 1)."""
    gx, gy = (g.const(a) for a in grid_xy(cells))
    xs = g.op("Squeeze", g.slice(coords, [0], [1], [2]), g.i64([2]))
    ys = g.op("Squeeze", g.slice(coords, [1], [2], [2]), g.i64([2]))
    pos = g.op("Cast", g.op("GreaterOrEqual", labels, g.f(1.0)), to=F32)
    cnt = g.rsum(pos, [1])
    has = g.op("Min", cnt, g.f(1.0))
    safe = g.op("Max", cnt, g.f(1e-6))
    px = g.div(g.rsum(g.mul(xs, pos), [1]), safe)
    py = g.div(g.rsum(g.mul(ys, pos), [1]), safe)
    d2 = g.add(g.op("Pow", g.sub(gx, px), g.f(2.0)), g.op("Pow", g.sub(gy, py), g.f(2.0)))   # (B, cells²)
    sig = SIGMA_PROMPT * S / cells
    wgt = g.op("Exp", g.mul(d2, g.f(-0.5 / sig ** 2)))
    wn = g.div(wgt, g.op("Max", g.rsum(wgt, [1]), g.f(1e-30)))
    cp = g.op("MatMul", wn, tok)                                                             # (B, 3)
    tok_t = g.op("Transpose", tok, perm=[1, 0])
    f2 = g.rsum(g.mul(tok_t, tok_t), [0])                                                     # (1, cells²)
    cp2 = g.rsum(g.mul(cp, cp), [1])
    dist = g.add(g.sub(f2, g.mul(g.f(2.0), g.op("MatMul", cp, tok_t))), cp2)
    colour = g.op("Unsqueeze", g.mul(g.f(SHARP), g.sub(g.f(TAU), dist)), g.i64([1]))          # (B, 1, cells²)
    r = g.op("Unsqueeze", g.op("Sqrt", d2), g.i64([1]))
    disc = g.mul(g.f(SLOPE), g.sub(g.const(np.array(radii, np.float32).reshape(1, -1, 1)), r))  # (B, M, cells²)
    tl = g.op("Cast", g.op("Equal", labels, g.f(2.0)), to=F32)
    br = g.op("Cast", g.op("Equal", labels, g.f(3.0)), to=F32)
    ntl, nbr = g.rsum(tl, [1]), g.rsum(br, [1])
    has_box = g.op("Unsqueeze", g.op("Min", ntl, g.f(1.0)), g.i64([2]))                      # (B, 1, 1)
    x0 = g.div(g.rsum(g.mul(xs, tl), [1]), g.op("Max", ntl, g.f(1e-6)))
    y0 = g.div(g.rsum(g.mul(ys, tl), [1]), g.op("Max", ntl, g.f(1e-6)))
    x1 = g.div(g.rsum(g.mul(xs, br), [1]), g.op("Max", nbr, g.f(1e-6)))
    y1 = g.div(g.rsum(g.mul(ys, br), [1]), g.op("Max", nbr, g.f(1e-6)))
    m = g.f(MARGIN)
    inside = g.op("Min", g.op("Min", g.add(g.sub(gx, x0), m), g.add(g.sub(x1, gx), m)),
                  g.op("Min", g.add(g.sub(gy, y0), m), g.add(g.sub(y1, gy), m)))
    box = g.op("Unsqueeze", g.mul(g.f(SLOPE), inside), g.i64([1]))
    spatial = g.add(g.mul(has_box, box), g.mul(g.sub(g.f(1.0), has_box), disc))
    logits = g.op("Min", colour, spatial)
    sc = g.op("Sigmoid", colour)
    iou = g.div(g.rsum(g.mul(sc, g.op("Sigmoid", spatial)), [2], 0), g.add(g.rsum(sc, [2], 0), g.f(1.0)))
    return logits, iou, cp, has


def dense_mask_term(g: G, logits: str, mask_input: str, has_mask: str, cells: int, batch_axis_has: bool) -> str:
    """Add the mask prompt (when has_mask_input) to the logits, as a dense prompt would."""
    mi = mask_input if cells == 256 else g.pool(mask_input, 256 // cells)
    mi = g.reshape(mi, [-1, 1, cells * cells])
    hm = g.reshape(has_mask, [-1, 1, 1]) if batch_axis_has else has_mask
    return g.add(logits, g.mul(hm, mi))


# ---------------------------------------------------------------------------------------
# SAM (segment-anything) stand-ins


def sam1_encoder(path: Path, hwc: bool = False, contract: dict | None = None) -> Path:
    g = G("sam1_encoder")
    if hwc:   # samexporter --use-preprocess: HWC RGB 0-255, model normalises and pads
        x = g.input("input_image", ["image_height", "image_width", 3])
        x = g.div(g.sub(x, g.const(PIXEL_MEAN)), g.const(PIXEL_STD))
        x = g.op("Transpose", x, perm=[2, 0, 1])
        shp = g.op("Shape", x)
        pad_hw = g.sub(g.i64([S, S]), g.slice(shp, [1], [3], [0]))
        x = g.op("Pad", x, g.op("Concat", g.i64([0, 0, 0, 0]), pad_hw, axis=0))
        x = g.op("Unsqueeze", x, g.i64([0]))
    elif contract is not None:   # samexporter: "input_image" [1, 3, 1024, 1024]
        x = g.input("input_image", [1, 3, S, S])
    else:     # segment-anything export_onnx_model.py: "x" with a dynamic batch
        x = g.input("x", ["batch", 3, S, S])
    g.output(g.conv_colour(g.pool(x, 16), 256), "image_embeddings", ["batch", 256, 64, 64] if not hwc else [1, 256, 64, 64])
    return g.save(path, contract)


def sam1_decoder(path: Path, batch_symbolic: bool = False, contract: dict | None = None) -> Path:
    """SamOnnxModel: 4 masks (token 0 single-mask, 1-3 multimask), SAM's mask post-processing."""
    g = G("sam1_decoder")
    b = "num_labels" if batch_symbolic else 1
    emb = g.input("image_embeddings", [1, 256, 64, 64])
    coords = g.input("point_coords", [b, "num_points", 2])
    labels = g.input("point_labels", [b, "num_points"])
    mask_input = g.input("mask_input", [1, 1, 256, 256])
    has_mask = g.input("has_mask_input", [1])
    orig = g.input("orig_im_size", [2])
    logits, iou, _, _ = prompt_logits(g, coords, labels, colour_tokens(g, emb, 64), 64, [120.0, 48.0, 120.0, 1e4])
    logits = dense_mask_term(g, logits, mask_input, has_mask, 64, False)
    low = g.op("Resize", g.reshape(logits, [-1, 4, 64, 64]), "", g.f([1, 1, 4, 4]), mode="linear")
    # SAM's post-processing (upsample to 1024, crop the image, resize to orig_im_size), with
    # the crop taken on the low-res grid to keep the stand-in cheap
    scale = g.div(g.f(float(S)), g.op("ReduceMax", orig, keepdims=1))
    pre = g.op("Ceil", g.div(g.op("Floor", g.add(g.mul(orig, scale), g.f(0.5))), g.f(4.0)))
    crop = g.op("Slice", low, g.i64([0, 0]), g.op("Cast", pre, to=TensorProto.INT64), g.i64([2, 3]))
    sizes = g.op("Concat", g.slice(g.op("Shape", crop), [0], [2], [0]),
                 g.op("Cast", orig, to=TensorProto.INT64), axis=0)
    masks = g.op("Resize", crop, "", "", sizes, mode="linear")
    g.output(masks, "masks", [b, 4, "H", "W"])
    g.output(iou, "iou_predictions", [b, 4])
    g.output(low, "low_res_masks", [b, 4, 256, 256])
    return g.save(path, contract)


# ---------------------------------------------------------------------------------------
# SAM 2 image predictor stand-ins (samexporter export_sam2.py)


def sam2_image_encoder(path: Path, contract: dict | None = None) -> Path:
    g = G("sam2_encoder")
    x = g.input("image", [1, 3, S, S])
    emb = g.add(g.conv_colour(g.pool(x, 16), 256), g.const(_no_mem_embed()))
    g.output(g.conv_colour(g.pool(x, 4), 32), "high_res_feats_0", [1, 32, 256, 256])
    g.output(g.conv_colour(g.pool(x, 8), 64), "high_res_feats_1", [1, 64, 128, 128])
    g.output(emb, "image_embed", [1, 256, 64, 64])
    return g.save(path, contract)


def _no_mem_embed() -> np.ndarray:
    e = np.zeros((1, 256, 1, 1), np.float32)
    e[0, 3] = 1.0
    return e


def sam2_image_decoder(path: Path, contract: dict | None = None) -> Path:
    """With ``contract`` (samexporter's traced decoder): one prompt per run, whatever num_labels says."""
    g = G("sam2_decoder")
    emb = g.input("image_embed", [1, 256, 64, 64])
    g.input("high_res_feats_0", [1, 32, 256, 256])
    g.input("high_res_feats_1", [1, 64, 128, 128])
    coords = g.input("point_coords", ["num_labels", "num_points", 2])
    labels = g.input("point_labels", ["num_labels", "num_points"])
    mask_input = g.input("mask_input", ["num_labels", 1, 256, 256])
    has_mask = g.input("has_mask_input", ["num_labels"])
    hr1 = "high_res_feats_1"
    logits, iou, _, _ = prompt_logits(g, coords, labels, colour_tokens(g, hr1, 128), 128, [48.0, 120.0, 1e4])
    logits = dense_mask_term(g, logits, mask_input, has_mask, 128, True)
    # the no_mem_embed channel of the embedding scales the logits (1 for an encoded image)
    gain = g.op("ReduceMean", g.slice(emb, [3], [4], [1]), axes=[1, 2, 3], keepdims=0)
    masks = g.op("Resize", g.reshape(logits, [1 if contract else -1, 3, 128, 128]), "", g.f([1, 1, 2, 2]), mode="linear")
    g.output(g.mul(masks, gain), "masks", ["num_labels", 3, 256, 256])
    g.output(iou, "iou_predictions", ["num_labels", 3])
    return g.save(path, contract)


# ---------------------------------------------------------------------------------------
# SAM 2 video stand-ins (sam2-onnx-cpp legacy exports; Aimol-l/SAM2Export names)

TC_RECENCY = 10          # temporal-code channel the stand-in attention reads as recency
POINTER_CHANNEL = 9      # fused-feature channel where the stand-in attention writes how many pointers it got
SIGMA_MOVE = 0.25        # spatial prior of the attention (fraction of the image)
GATE = 20.0


def _pos_grid(channels: int) -> np.ndarray:
    """(4096, 1, channels): channel 0/1 = x/y of each 64-grid cell in [0, 1]."""
    c = (np.arange(64) + 0.5) / 64
    gx, gy = np.meshgrid(c, c)
    p = np.zeros((4096, 1, channels), np.float32)
    p[:, 0, 0], p[:, 0, 1] = gx.ravel(), gy.ravel()
    return p


def video_encoder(path: Path, aimol: bool = False, contract: dict | None = None) -> Path:
    g = G("sam2_video_encoder")
    x = g.input("image" if aimol else "input", [1, 3, S, S])
    pix = g.conv_colour(g.pool(x, 16), 256)
    names = (["pix_feat", "high_res_feat0", "high_res_feat1", "vision_feats", "vision_pos_embed"] if aimol else
             ["image_embeddings", "high_res_features1", "high_res_features2", "current_vision_feat", "vision_pos_embed"])
    g.output(pix, names[0], [1, 256, 64, 64])
    g.output(g.conv_colour(g.pool(x, 4), 32), names[1], [1, 32, 256, 256])
    g.output(g.conv_colour(g.pool(x, 8), 64), names[2], [1, 64, 128, 128])
    g.output(g.add(pix, g.const(_no_mem_embed())), names[3], [1, 256, 64, 64])
    g.output(g.op("Identity", g.const(_pos_grid(256))), names[4], [4096, 1, 256])
    return g.save(path, contract)


def video_decoder(path: Path, aimol: bool = False, contract: dict | None = None) -> Path:
    """Prompted: same colour as at the prompt within its disc/box. Unprompted: the cells the
    memory attention marked (channel 4 of image_embed) that have the remembered colour."""
    g = G("sam2_video_decoder")
    coords = g.input("point_coords", ["num_labels", "num_points", 2])
    labels = g.input("point_labels", ["num_labels", "num_points"])
    if aimol:
        g.input("frame_size", [2], TensorProto.INT32)
    emb = g.input("image_embed", [1, 256, 64, 64])
    hr0 = g.input("high_res_feats_0", [1, 32, 256, 256])
    g.input("high_res_feats_1", [1, 64, 128, 128])
    tok = colour_tokens(g, hr0, 256)
    logits, _, cp, has = prompt_logits(g, coords, labels, tok, 256, [200.0])          # (B, 1, 65536)
    c_obj = g.reshape(g.op("ReduceMean", g.slice(emb, [5], [8], [1]), axes=[2, 3], keepdims=0), [1, 3])
    tok_t = g.op("Transpose", tok, perm=[1, 0])
    dist = g.add(g.sub(g.rsum(g.mul(tok_t, tok_t), [0]), g.mul(g.f(2.0), g.op("MatMul", c_obj, tok_t))),
                 g.rsum(g.mul(c_obj, c_obj), [1]))
    lmap = g.op("Resize", g.slice(emb, [4], [5], [1]), "", g.f([1, 1, 4, 4]), mode="linear")
    gate = g.mul(g.f(GATE), g.sub(g.reshape(lmap, [1, 1, 65536]), g.f(0.5)))
    mem = g.op("Min", g.mul(g.f(SHARP), g.sub(g.f(TAU), g.op("Unsqueeze", dist, g.i64([1])))), gate)
    h = g.op("Unsqueeze", has, g.i64([2]))
    out = g.add(g.mul(h, logits), g.mul(g.sub(g.f(1.0), h), mem))
    pred = g.reshape(out, [-1, 1, 256, 256])
    mfm = g.add(g.mul(g.op("Sigmoid", g.op("Resize", pred, "", g.f([1, 1, 4, 4]), mode="linear")), g.f(20.0)),
                g.f(-10.0))
    g.output(g.op("Pad", cp, g.i64([0, 0, 0, 253])), "obj_ptr", ["num_labels", 256])
    g.output(mfm, "mask_for_mem", ["num_labels", 1, S, S])
    g.output(pred, "pred_mask", ["num_labels", 1, 256, 256])
    return g.save(path, contract)


def video_memory_encoder(path: Path, contract: dict | None = None) -> Path:
    """Memory: the colour where the mask is (channels 0-2) and the mask (channel 3)."""
    g = G("sam2_memory_encoder")
    mfm = g.input("mask_for_mem", [1, 1, S, S])
    pix = g.input("pix_feat", [1, 256, 64, 64])
    m = g.pool(g.op("Sigmoid", mfm), 16)
    feat = g.op("Concat", g.mul(g.slice(pix, [0], [3], [1]), m), m, axis=1)
    g.output(g.pad_channels(feat, 4, 64), "maskmem_features", [1, 64, 64, 64])
    g.output(g.op("Identity", g.const(_pos_grid(64))), "maskmem_pos_enc", [4096, 1, 64])
    tc = np.zeros((7, 1, 1, 64), np.float32)
    tc[:6, 0, 0, TC_RECENCY] = np.arange(6)   # index 5 = the previous frame (t = 1); 6 = conditioning
    g.output(g.op("Identity", g.const(tc)), "temporal_code", [7, 1, 1, 64])
    return g.save(path, contract)


def video_memory_attention(path: Path, aimol: bool = False, contract: dict | None = None) -> Path:
    """Marks the cells of the remembered colour near where the object last was (channel 4),
    and writes the remembered colour (channels 5-7)."""
    g = G("sam2_memory_attention")
    if aimol:
        g.input("num_obj_ptr", [1], TensorProto.INT32)
    curr = g.input("current_vision_feat", [1, 256, 64, 64])
    cpos = g.input("current_vision_pos_embed", [4096, 1, 256])
    if aimol:
        tokens = g.reshape(g.input("memory", ["buff", 1, 64]), [-1, 64])
    else:
        ptrs = g.input("memory_0", ["num_object_ptrs", 256])
        mem = g.input("memory_1", ["num_mem_frames", 64, 64, 64])
        tokens = g.reshape(g.op("Transpose", g.reshape(mem, [-1, 64, 4096]), perm=[0, 2, 1]), [-1, 64])
    mpos = g.reshape(g.input("memory_pos_embed", ["buff" if aimol else "buff_size", 1, 64]), [-1, 64])
    n = g.slice(g.op("Shape", tokens), [0], [1], [0])
    mpos = g.op("Slice", mpos, g.i64([0]), n, g.i64([0]))
    m = g.slice(tokens, [3], [4], [1])
    mass = g.rsum(m, [0])
    c_obj = g.div(g.rsum(g.slice(tokens, [0], [3], [1]), [0]), g.op("Max", mass, g.f(1e-6)))      # (1, 3)
    wgt = g.mul(m, g.op("Exp", g.mul(g.f(2.0), g.slice(mpos, [TC_RECENCY], [TC_RECENCY + 1], [1]))))
    centre = g.div(g.rsum(g.mul(wgt, g.slice(mpos, [0], [2], [1])), [0]), g.op("Max", g.rsum(wgt, [0]), g.f(1e-12)))
    colour = g.op("Transpose", g.reshape(g.slice(curr, [0], [3], [1]), [3, 4096]), perm=[1, 0])  # (4096, 3)
    here = g.slice(g.reshape(cpos, [4096, 256]), [0], [2], [1])
    dc = g.rsum(g.op("Pow", g.sub(colour, c_obj), g.f(2.0)), [1])
    dp = g.rsum(g.op("Pow", g.sub(here, centre), g.f(2.0)), [1])
    lik = g.mul(g.op("Exp", g.mul(dc, g.f(-1.0))), g.op("Exp", g.mul(dp, g.f(-0.5 / SIGMA_MOVE ** 2))))
    lik = g.mul(lik, g.op("Min", g.mul(mass, g.f(1e3)), g.f(1.0)))
    lmap = g.reshape(lik, [1, 1, 64, 64])
    cmap = g.op("Expand", g.reshape(c_obj, [1, 3, 1, 1]), g.i64([1, 3, 64, 64]))
    zero = g.mul(g.slice(curr, [3], [4], [1]), g.f(0.0))
    fused = g.pad_channels(g.op("Concat", g.slice(curr, [0], [3], [1]), zero, lmap, cmap, axis=1), 8, 256)
    if not aimol:
        # as the real graph: the memory is the frames' tokens then 4 tokens of 64 per object pointer,
        # and memory_pos_embed has one row per memory token (else the Add below fails to broadcast)
        everything = g.op("Concat", tokens, g.reshape(ptrs, [-1, 64]), axis=0)
        check = g.add(everything, g.reshape("memory_pos_embed", [-1, 64]))
        fused = g.add(fused, g.mul(g.op("ReduceSum", check, keepdims=0), g.f(0.0)))
        # the pointers reach the output: the number of pointers is written to fused channel
        # POINTER_CHANNEL (no stand-in reads it; the test does)
        count = g.reshape(g.op("Cast", g.slice(g.op("Shape", ptrs), [0], [1], [0]), to=F32), [1, 1, 1, 1])
        onehot = np.zeros((1, 256, 1, 1), np.float32)
        onehot[0, POINTER_CHANNEL] = 1.0
        fused = g.add(fused, g.mul(count, g.const(onehot)))
    g.output(fused, "image_embed" if aimol else "fused_feat", [1, 256, 64, 64])
    return g.save(path, contract)


def sam2_video_models(folder: Path, aimol: bool = False, suffix: str = "") -> Path:
    """The four modules; sam2-onnx-cpp's are declared as the recorded SAM 2.1 tiny export."""
    folder.mkdir(parents=True, exist_ok=True)
    real = {} if aimol else CONTRACTS["sam2.1_tiny_video"]
    video_encoder(folder / f"image_encoder{suffix}.onnx", aimol, real.get("image_encoder.onnx"))
    video_decoder(folder / f"image_decoder{suffix}.onnx", aimol, real.get("image_decoder.onnx"))
    video_memory_attention(folder / (f"mem_attrntion{suffix}.onnx" if aimol else f"memory_attention{suffix}.onnx"),
                           aimol, real.get("memory_attention.onnx"))
    video_memory_encoder(folder / f"memory_encoder{suffix}.onnx", real.get("memory_encoder.onnx"))
    return folder


# ---------------------------------------------------------------------------------------
# synthetic images

BG, RED, BLUE, GREEN = (128, 128, 128), (220, 40, 40), (40, 60, 220), (40, 200, 60)


def disc(cx: float, cy: float, r: float) -> np.ndarray:
    yy, xx = np.mgrid[:H, :W]
    return (xx - cx) ** 2 + (yy - cy) ** 2 <= r * r


def image(*objects: tuple[np.ndarray, tuple[int, int, int]]) -> np.ndarray:
    rgb = np.empty((H, W, 3), np.uint8)
    rgb[:] = BG
    for mask, colour in objects:
        rgb[mask] = colour
    return rgb


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


@pytest.fixture(scope="module")
def models(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("onnx")
    sam1, sam2 = CONTRACTS["sam_vit_b"], CONTRACTS["sam2.1_tiny_image"]
    return {
        "sam1_enc": sam1_encoder(d / "sam_vit_b_encoder.onnx", contract=sam1["sam_vit_b.encoder.onnx"]),
        "sam1_enc_x": sam1_encoder(d / "sam_vit_b_encoder_x.onnx"),
        "sam1_enc_hwc": sam1_encoder(d / "sam_vit_b_encoder_preprocess.onnx", hwc=True),
        "sam1_dec": sam1_decoder(d / "sam_vit_b_decoder.onnx", contract=sam1["sam_vit_b.decoder.onnx"]),
        "sam1_dec_batch": sam1_decoder(d / "sam_vit_b_decoder_batched.onnx", batch_symbolic=True),
        "sam2_enc": sam2_image_encoder(d / "sam2_hiera_tiny.encoder.onnx", sam2["sam2.1_hiera_tiny.encoder.onnx"]),
        "sam2_dec": sam2_image_decoder(d / "sam2_hiera_tiny.decoder.onnx", sam2["sam2.1_hiera_tiny.decoder.onnx"]),
        "sam2_dec_batch": sam2_image_decoder(d / "sam2_hiera_tiny_batched.decoder.onnx"),
        "video": sam2_video_models(d / "sam2_tiny"),
        "video_aimol": sam2_video_models(d / "sam2_aimol", aimol=True),
        "dir": d,
    }


def two_discs() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    a, b = disc(40, 42, 14), disc(90, 58, 13)
    return image((a, RED), (b, BLUE)), a, b


def prm(**kw) -> TrackingParams:
    kw.setdefault("grid_points", 8)
    return TrackingParams(**kw)


# ---------------------------------------------------------------------------------------
# SAM segmenter


def check_two_discs(seg, a, b) -> None:
    assert seg.count == 2, seg.count
    assert seg.labels.dtype == np.int32 and seg.labels.shape == (H, W)
    found = sorted(((seg.labels == k) for k in (1, 2)), key=lambda m: -iou(m, a))
    assert iou(found[0], a) > 0.85 and iou(found[1], b) > 0.85
    assert len(seg.scores) == len(seg.areas) == 3
    assert (seg.scores[1:] >= 0.5).all() and seg.areas[1:].tolist() == [int((seg.labels == k).sum()) for k in (1, 2)]


@pytest.mark.parametrize("layout", ["sam1", "sam1_x", "sam1_hwc", "sam2", "sam2_batch"])
def test_segmenter_finds_the_discs(models, layout):
    from vista_core.frontend.sam import SamSegmenter
    enc, dec, name, batched = {
        "sam1": ("sam1_enc", "sam1_dec", "sam1-encoder+sam1-decoder", False),
        "sam1_x": ("sam1_enc_x", "sam1_dec", "sam1-encoder+sam1-decoder", False),
        "sam1_hwc": ("sam1_enc_hwc", "sam1_dec", "sam1-encoder-hwc+sam1-decoder", False),
        "sam2": ("sam2_enc", "sam2_dec", "sam2-encoder+sam2-decoder", False),   # samexporter: one prompt per run
        "sam2_batch": ("sam2_enc", "sam2_dec_batch", "sam2-encoder+sam2-decoder", True),
    }[layout]
    s = SamSegmenter(str(models[enc]), str(models[dec]), prm())
    assert s.layout == name and s.batched == batched and s.family == layout[:4]
    rgb, a, b = two_discs()
    before = rgb.copy()
    seg = s.segment(Frame(rgb))
    assert np.array_equal(rgb, before)
    check_two_discs(seg, a, b)
    st = s.last_stats
    assert st["prompts"] == 64 and st["decoder_runs"] == (1 if batched else 64)
    # every decoder mask is counted once: by the first filter it fails, or as kept
    assert st["below_pred_iou"] + st["below_stability"] + st["outside_area"] + st["after_filters"] == st["masks"]
    assert st["max_pred_iou"] >= s.pred_iou_threshold and st["max_stability"] >= 0.95
    # duplicates (several prompts per disc, several multimask outputs) were suppressed
    assert st["after_filters"] > st["after_nms"] >= 2


def _bilinear(n_out: int, n_in: int) -> np.ndarray:
    """(n_out, n_in) matrix of 1-D bilinear resampling with half-pixel centres (torch's align_corners=False)."""
    x = np.clip((np.arange(n_out) + 0.5) * n_in / n_out - 0.5, 0, n_in - 1)
    lo = np.floor(x).astype(int)
    hi = np.minimum(lo + 1, n_in - 1)
    m = np.zeros((n_out, n_in))
    np.add.at(m, (np.arange(n_out), lo), 1 - (x - lo))
    np.add.at(m, (np.arange(n_out), hi), x - lo)
    return m


@pytest.mark.parametrize("family", ["sam1", "sam2"])
def test_low_res_logits_reach_the_image_as_the_models_post_process_them(family):
    """SAM: bilinear to the square, crop the resized image's part, bilinear to the image (Sam.postprocess_masks);
    SAM 2: bilinear to the image. Checked against the products of the 1-D resampling matrices."""
    from vista_core.frontend.sam import low_res_to_image
    rng = np.random.default_rng(0)
    low = rng.normal(size=(2, 16, 16)).astype(np.float32)
    size, (h, w), (rh, rw) = 64, (30, 40), ((48, 64) if family == "sam1" else (64, 64))
    if family == "sam1":
        ys, xs = _bilinear(h, rh) @ _bilinear(size, 16)[:rh], _bilinear(w, rw) @ _bilinear(size, 16)[:rw]
    else:
        ys, xs = _bilinear(h, 16), _bilinear(w, 16)
    want = np.einsum("yi,nij,xj->yxn", ys, low.astype(float), xs)
    got = low_res_to_image(low, family, size, (h, w), (rh, rw))
    assert got.shape == (h, w, 2)
    np.testing.assert_allclose(got, want, atol=2e-3)


def test_segmenter_area_limits(models):
    from vista_core.frontend.sam import SamSegmenter
    rgb, a, b = two_discs()
    frame = Frame(rgb)
    s2 = SamSegmenter(str(models["sam2_enc"]), str(models["sam2_dec"]), prm())

    def mk(**kw):
        s2.prm = prm(**kw)
        return s2.segment(frame)

    # the background (90 % of the image) is above the default 20 % limit: only the discs (tested above)
    big = mk(min_mask_area=int(b.sum()) + 20)                      # the smaller disc goes
    assert big.count == 1 and iou(big.labels == 1, a) > 0.85
    assert mk(min_mask_area=int(a.sum()) + 50).count == 0
    assert mk(max_mask_area_fraction=0.9 * b.sum() / (H * W)).count == 0
    everything = mk(max_mask_area_fraction=0.95)                   # now the background too
    assert everything.count == 3 and iou(everything.labels == 1, ~(a | b)) > 0.95
    # the stability score (IoU of the mask at logit +1 and -1) against prm.stability_threshold
    s1 = SamSegmenter(str(models["sam1_enc"]), str(models["sam1_dec"]), prm())

    def mk1(**kw):
        s1.prm = prm(**kw)
        return s1.segment(frame)

    loose = mk1(stability_threshold=0.0)
    assert loose.count == 2 and (loose.scores[1:] < 1).all()
    lo, hi = sorted(loose.scores[1:])
    mid = mk1(stability_threshold=(lo + hi) / 2)
    assert mid.count == 1 and mid.scores[1] == pytest.approx(hi)
    assert mk1(stability_threshold=min(1.0, hi + 1e-3)).count == 0


def test_mask_nms_and_painting():
    from vista_core.frontend.sam import CroppedMasks, mask_nms
    big, shifted, nested, apart = disc(50, 50, 20), disc(52, 50, 20), disc(50, 50, 6), disc(110, 20, 8)
    m = CroppedMasks(H, W)
    for mask in (big, shifted, nested, apart):
        m.add(mask)
    assert m.areas == [int(x.sum()) for x in (big, shifted, nested, apart)]
    assert np.array_equal(m.crop(1), shifted[30:71, 32:73])
    # big and shifted overlap by IoU ~0.94: the better scored one stays; nested and apart stay
    assert mask_nms(m, np.array([0.9, 0.95, 0.8, 0.7]), 0.7).tolist() == [1, 2, 3]
    assert mask_nms(m, np.array([0.9, 0.95, 0.8, 0.7]), 0.99).tolist() == [1, 0, 2, 3]
    labels = m.paint(np.array([1, 2]))            # the smaller painted last keeps its pixels
    assert (labels == 2).sum() == nested.sum() and (labels == 1).sum() == shifted.sum() - nested.sum()


def test_batched_decoding_matches_one_prompt_per_run(models):
    from vista_core.frontend.sam import SamSegmenter
    rgb, a, b = two_discs()
    frame = Frame(rgb)
    batched = SamSegmenter(str(models["sam1_enc"]), str(models["sam1_dec_batch"]), prm())
    single = SamSegmenter(str(models["sam1_enc"]), str(models["sam1_dec_batch"]), prm(), batch_size=1)
    fixed = SamSegmenter(str(models["sam1_enc"]), str(models["sam1_dec"]), prm())
    assert batched.batched and not fixed.batched
    sb, s1, sf = batched.segment(frame), single.segment(frame), fixed.segment(frame)
    assert batched.last_stats["decoder_runs"] < single.last_stats["decoder_runs"] == 64
    for other in (s1, sf):
        assert np.array_equal(sb.labels, other.labels)
        np.testing.assert_allclose(sb.scores, other.scores, atol=1e-6)
        assert np.array_equal(sb.areas, other.areas)
    check_two_discs(sb, a, b)


def test_segmenter_model_errors(models, tmp_path):
    from vista_core.frontend.sam import SamSegmenter
    enc, dec = str(models["sam1_enc"]), str(models["sam1_dec"])
    with pytest.raises(ModelError, match="^sam.encoder is empty: pass the SAM image encoder .onnx$"):
        SamSegmenter("", dec, prm())
    with pytest.raises(ModelError, match="sam.decoder is empty"):
        SamSegmenter(enc, "", prm())
    missing = tmp_path / "nope.onnx"
    with pytest.raises(ModelError, match=f"sam.encoder: {missing} does not exist"):
        SamSegmenter(str(missing), dec, prm())
    corrupt = tmp_path / "corrupt.onnx"
    corrupt.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(ModelError, match=f"sam.decoder: {corrupt} is not a loadable ONNX model"):
        SamSegmenter(enc, str(corrupt), prm())
    with pytest.raises(ModelError, match="is a folder"):
        SamSegmenter(str(tmp_path), dec, prm())
    # the decoder given as the encoder: the message names the file, the expected and the actual inputs
    with pytest.raises(ModelError) as err:
        SamSegmenter(dec, dec, prm())
    text = str(err.value)
    assert text.startswith(f"sam.encoder: {dec} is not a supported SAM image encoder")
    assert "image_embeddings [1, 256, 64, 64] float32" in text        # what the file has
    assert "point_coords [1, num_points, 2] float32" in text
    assert "[1, 3, 1024, 1024] float32" in text                      # what an encoder takes
    assert "image_height, image_width, 3" in text and "sam2-encoder" in text
    # encoder given as the decoder
    with pytest.raises(ModelError, match="is not a supported SAM prompt/mask decoder"):
        SamSegmenter(enc, enc, prm())
    # SAM encoder with a SAM 2 decoder
    with pytest.raises(ModelError, match="sam1 encoder .* but .* sam2 decoder"):
        SamSegmenter(enc, str(models["sam2_dec"]), prm())


# ---------------------------------------------------------------------------------------
# SAM 2 propagator

RED_PATH = [(30 + 9 * k, 40 + 2 * k) for k in range(6)]       # a red disc moving right
BLUE_PATH = [(100 + 22 * k, 70) for k in range(6)]           # a blue disc leaving on the right


def moving_frames(n: int = 6):
    out = []
    for k in range(n):
        red = disc(*RED_PATH[k], 12)
        blue = disc(*BLUE_PATH[k], 10)
        out.append((image((red, RED), (blue, BLUE)), red, blue))
    return out


@pytest.mark.parametrize("prompt", ["mask", "box", "point"])
def test_propagator_follows_a_moving_disc_and_ends_one_that_leaves(models, prompt):
    from vista_core.frontend.sam2 import Sam2Propagator
    p = Sam2Propagator(str(models["video"]), prm(prompt=prompt))
    frames = moving_frames()
    rgb0, red0, blue0 = frames[0]
    labels = np.where(red0, 5, np.where(blue0, 9, 0)).astype(np.int32)
    given = labels.copy()
    p.start(Frame(rgb0), labels)
    assert np.array_equal(labels, given) and p.tracked_ids == [5, 9]
    seen_blue = []
    for rgb, red, blue in frames[1:]:
        labels = p.step(Frame(rgb), labels)
        assert labels.dtype == np.int32 and labels.shape == (H, W)
        assert set(np.unique(labels)) <= {0, 5, 9}
        assert iou(labels == 5, red) > 0.75, (prompt, iou(labels == 5, red))
        seen_blue.append(bool((labels == 9).any()))
        if blue.sum() >= 30:
            assert iou(labels == 9, blue) > 0.5
    # the blue disc is tracked while visible, then its id disappears for good
    assert seen_blue[0] and not seen_blue[-1]
    assert seen_blue == sorted(seen_blue, reverse=True)
    assert p.tracked_ids == [5]


def test_point_prompt_of_a_ring_lands_on_the_ring(models):
    from vista_core.frontend.sam2 import Sam2Propagator
    yy, xx = np.mgrid[:H, :W]
    r = np.hypot(xx - 60, yy - 48)
    ring = (r >= 10) & (r <= 20)                  # its centroid lies in the hole
    rgb = image((ring, GREEN))
    p = Sam2Propagator(str(models["video"]), prm(prompt="point"))
    labels = np.where(ring, 2, 0).astype(np.int32)
    p.start(Frame(rgb), labels)
    out = p.step(Frame(rgb.copy()), labels)
    assert iou(out == 2, ring) > 0.75


def test_propagator_add_and_interface(models):
    from vista_core.frontend.sam2 import Sam2Propagator, find_models
    p = Sam2Propagator(str(models["video"]), prm())
    assert {k: v.name for k, v in find_models(str(models["video"])).items()} == {
        "image_encoder": "image_encoder.onnx", "mask_decoder": "image_decoder.onnx",
        "memory_attention": "memory_attention.onnx", "memory_encoder": "memory_encoder.onnx"}
    with pytest.raises(RuntimeError, match="before start"):
        p.step(Frame(moving_frames(1)[0][0]), np.zeros((H, W), np.int32))
    red = [disc(30 + 9 * k, 40, 12) for k in range(3)]
    green = disc(100, 70, 11)           # appears on frame 1
    frames = [Frame(image((red[0], RED))), Frame(image((red[1], RED), (green, GREEN))),
              Frame(image((red[2], RED), (green, GREEN)))]
    p.start(frames[0], np.where(red[0], 3, 0).astype(np.int32))
    labels = p.step(frames[1], np.where(red[0], 3, 0).astype(np.int32))
    assert p.tracked_ids == [3] and iou(labels == 3, red[1]) > 0.75
    # a new object handed over on the current frame is tracked from the next one
    labels = np.where(green, 4, labels).astype(np.int32)
    p.add(frames[1], labels)
    assert p.tracked_ids == [3, 4]
    labels = p.step(frames[2], labels)
    assert iou(labels == 3, red[2]) > 0.75 and iou(labels == 4, green) > 0.75
    # an id the tracker dropped is forgotten
    labels = p.step(frames[2], np.where(labels == 4, 0, labels))
    assert p.tracked_ids == [3] and not (labels == 4).any()
    # an id the propagator was not given is prompted on the previous frame
    labels = p.step(frames[2], np.where(green, 7, labels).astype(np.int32))
    assert p.tracked_ids == [3, 7] and iou(labels == 7, green) > 0.75


def test_propagator_aimol_layout_and_suffixed_names(models, tmp_path):
    from vista_core.frontend.sam2 import Sam2Propagator, find_models
    p = Sam2Propagator(str(models["video_aimol"]), prm())
    assert p.attention.layout.name == "SAM2Export mem_attention" and p.decoder.has("frame_size")
    frames = moving_frames(3)
    labels = np.where(frames[0][1], 1, 0).astype(np.int32)
    p.start(Frame(frames[0][0]), labels)
    for rgb, red, _ in frames[1:]:
        labels = p.step(Frame(rgb), labels)
        assert iou(labels == 1, red) > 0.75
    suffixed = sam2_video_models(tmp_path / "tiny", suffix="_tiny")
    assert find_models(str(suffixed))["memory_attention"].name == "memory_attention_tiny.onnx"


def test_propagator_model_errors(models, tmp_path):
    from vista_core.frontend.sam2 import Sam2Propagator
    with pytest.raises(ModelError, match="^sam2.models is empty: pass the folder"):
        Sam2Propagator("", prm())
    with pytest.raises(ModelError, match="is not a folder"):
        Sam2Propagator(str(tmp_path / "none"), prm())
    d = tmp_path / "partial"
    d.mkdir()
    for name in ("image_encoder.onnx", "image_decoder.onnx", "memory_encoder.onnx"):
        (d / name).write_bytes((models["video"] / name).read_bytes())
    with pytest.raises(ModelError, match="has no memory_attention file"):
        Sam2Propagator(str(d), prm())
    (d / "memory_attention.onnx").write_bytes((models["video"] / "memory_encoder.onnx").read_bytes())
    with pytest.raises(ModelError) as err:
        Sam2Propagator(str(d), prm())
    text = str(err.value)
    assert str(d / "memory_attention.onnx") in text and "not a supported SAM 2 memory attention" in text
    assert "memory_1 [num_mem_frames, 64, 64, 64] float32" in text and "mask_for_mem [1, 1, 1024, 1024]" in text
    (d / "memory_attention.onnx").write_bytes(b"\x00garbage" * 100)
    with pytest.raises(ModelError, match="not a loadable ONNX model"):
        Sam2Propagator(str(d), prm())
    (d / "memory_attention.onnx").write_bytes((models["video"] / "memory_attention.onnx").read_bytes())
    (d / "memory_attention_small.onnx").write_bytes(b"x")
    assert Sam2Propagator(str(d), prm()).paths["memory_attention"].name == "memory_attention.onnx"
    (d / "image_decoder_tiny.onnx").write_bytes(b"x")
    (d / "image_decoder.onnx").unlink()
    (d / "image_decoder_small.onnx").write_bytes(b"x")
    with pytest.raises(ModelError, match="several mask_decoder files"):
        Sam2Propagator(str(d), prm())


# ---------------------------------------------------------------------------------------
# end to end through the tracker


def test_tracker_end_to_end(models):
    from vista_core.frontend.tracker import Tracker
    from vista_core.params import VistaParams
    params = VistaParams().replace(tracking={"segmenter": "sam", "propagator": "sam2", "grid_points": 8},
                                   sam={"encoder": str(models["sam2_enc"]), "decoder": str(models["sam2_dec"])},
                                   sam2={"models": str(models["video"])})
    frames, truth = [], []
    for k in range(5):
        red = disc(30 + 10 * k, 40, 12)
        green = disc(100, 70, 11)
        frames.append(image((red, RED), (green, GREEN)))
        truth.append((red, green))
    tracker = Tracker(params)
    assert tracker.segmenter.name == "sam" and tracker.propagator.name == "sam2"
    out = list(tracker.run(frames))
    assert [k for k, _ in out] == list(range(5))
    red_ids = set()
    green_ids = set()
    for (k, labels), (red, green) in zip(out, truth):
        assert labels.dtype == np.int32
        ids, counts = np.unique(labels[red], return_counts=True)
        rid = int(ids[np.argmax(counts)])
        assert rid > 0 and iou(labels == rid, red) > 0.75
        red_ids.add(rid)
        gid = int(np.bincount(labels[green]).argmax())
        assert gid > 0 and iou(labels == gid, green) > 0.75
        green_ids.add(gid)
    assert len(red_ids) == 1 and len(green_ids) == 1 and red_ids != green_ids
    assert tracker.timing["frames"] == 5
    # the discs cover far less than area_threshold: every frame is segmented again, no new track
    c = tracker.counts
    assert c["segmentations"] == 5 and c["segmenter"]["prompts"] == 5 * 64 and c["tracks_started"] == 2
    assert c["segments"] >= 10 and c["segmenter"]["after_nms"] >= 10
    assert tracker.propagator.counts == {"objects_prompted": 2, "prompts_without_mask": 0, "object_steps": 8,
                                         "ended_small_mask": 0, "ended_object_score": 0}


def test_tracker_counts_say_why_a_map_is_empty(models):
    """Masks the segmenter's filters reject are counted by filter, and the empty-map reason names them."""
    from vista_core.frontend.tracker import Tracker
    from vista_core.mapping.runs import why_empty
    from vista_core.params import VistaParams
    params = VistaParams().replace(tracking={"segmenter": "sam", "propagator": "sam2", "grid_points": 4,
                                             "max_mask_area_fraction": 0.001},
                                   sam={"encoder": str(models["sam1_enc"]), "decoder": str(models["sam1_dec"])},
                                   sam2={"models": str(models["video"])})
    tracker = Tracker(params)
    rgb = two_discs()[0]
    assert all(not labels.any() for _, labels in tracker.run([rgb, rgb, rgb]))
    c = tracker.counts
    seg = c["segmenter"]
    assert c["segmentations"] == 3 and c["segments"] == c["tracks_started"] == 0
    assert seg["prompts"] == 48 and seg["masks"] == 3 * 48 and seg["after_nms"] == 0 and seg["outside_area"] > 0
    assert seg["below_pred_iou"] + seg["below_stability"] + seg["outside_area"] == seg["masks"]
    text = why_empty({"discarded": {"too_few_detections": 0}},
                     {**c, "detections": 0, "masks_at_border": 0, "masks_below_min_track_area": 0})
    assert text.startswith("no tracks; 3 segmentations gave 0 masks; the segmenter kept 0 of its decoder's 144 masks: "
                           f"{seg['below_pred_iou']} below the predicted-IoU threshold (best {seg['max_pred_iou']}), "
                           f"{seg['below_stability']} of the rest below the stability threshold")
    assert f", {seg['outside_area']} of the rest outside the area limits; 0 tracks began" in text
    # masks that all fail the first filter: the later filters are not reported (they saw nothing)
    first = why_empty({"discarded": {}}, {**c, "segmenter": {"masks": 9, "below_pred_iou": 9, "max_pred_iou": 0.01},
                                          "detections": 0, "masks_at_border": 0, "masks_below_min_track_area": 0})
    assert "kept 0 of its decoder's 9 masks: 9 below the predicted-IoU threshold (best 0.01); 0 tracks" in first
    carried = why_empty({"discarded": {"too_few_detections": 4}}, {
        **c, "propagator": {"objects_prompted": 4, "prompts_without_mask": 1, "object_steps": 5, "ended_small_mask": 3,
                            "ended_object_score": 0}, "detections": 8, "masks_at_border": 2,
        "masks_below_min_track_area": 0})
    assert carried.startswith("too_few_detections 4; 3 segmentations") and "; the propagator took 4 objects (1 prompts " \
        "gave no mask), carried them 5 object-frames and ended 3 by a mask below tracking.min_track_area, 0 by a " \
        "negative object score; 0 tracks began; 8 detections kept, 2 masks touching the image border" in carried


# ---------------------------------------------------------------------------------------
# the real exports' contracts


def test_stand_ins_are_declared_as_the_real_exports(models):
    """What onnxruntime reports of each stand-in's inputs is what it reported of the real export;
    outputs: the same names, order, dtypes, ranks and fixed sizes (onnxruntime reports a size its
    shape inference finds in place of an exporter's symbolic name)."""
    import onnxruntime as ort
    files = {("sam_vit_b", "sam_vit_b.encoder.onnx"): models["sam1_enc"],
             ("sam_vit_b", "sam_vit_b.decoder.onnx"): models["sam1_dec"],
             ("sam2.1_tiny_image", "sam2.1_hiera_tiny.encoder.onnx"): models["sam2_enc"],
             ("sam2.1_tiny_image", "sam2.1_hiera_tiny.decoder.onnx"): models["sam2_dec"],
             **{("sam2.1_tiny_video", n): models["video"] / n for n in CONTRACTS["sam2.1_tiny_video"]}}
    assert len(files) == sum(len(v) for v in CONTRACTS.values())
    for (graph_set, name), path in files.items():
        sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
        want = CONTRACTS[graph_set][name]
        assert [{"name": t.name, "dtype": t.type, "shape": list(t.shape)} for t in sess.get_inputs()] == \
            want["inputs"], (graph_set, name)
        got = sess.get_outputs()
        assert [(t.name, t.type, len(t.shape)) for t in got] == \
            [(t["name"], t["dtype"], len(t["shape"])) for t in want["outputs"]], (graph_set, name)
        for t, w in zip(got, want["outputs"]):
            assert all(g == d for g, d in zip(t.shape, w["shape"]) if isinstance(d, int)), (name, t.name, t.shape)


@pytest.mark.parametrize("prompt, first", [("box", 1), ("mask", 0)])
def test_propagator_passes_object_pointers(models, prompt, first):
    """memory_0 carries the prompted frame's pointer (box, point; a mask prompt runs no decoder)
    and one per propagated frame, with their memory_pos_embed rows (the stand-in, like the real
    graph, fails without them)."""
    from vista_core.frontend.sam2 import MAX_OBJECT_POINTERS, Sam2Propagator
    p = Sam2Propagator(str(models["video"]), prm(prompt=prompt))
    assert p.use_pointers and p.pointer_dim == 256
    frames = moving_frames()
    labels = np.where(frames[0][1], 5, 0).astype(np.int32)
    p.start(Frame(frames[0][0]), labels)
    counts = []
    for rgb, red, _ in frames[1:]:
        enc = p._encoded(Frame(rgb))
        counts.append(float(p._attend(enc, p._tracks[5])[0, POINTER_CHANNEL].mean()))
        labels = p.step(Frame(rgb), labels)
        assert iou(labels == 5, red) > 0.75
    assert counts == [float(first + k) for k in range(len(frames) - 1)]
    track = p._tracks[5]
    for _ in range(2 * MAX_OBJECT_POINTERS):
        track.ptrs.appendleft(np.ones((1, 256), np.float32))
    mem0, pos = p._pointers(track, 64)   # SAM 2: the prompted frame's and up to 15 recent frames' pointers
    n = MAX_OBJECT_POINTERS - 1 + first
    assert mem0.shape == (n, 256) and pos.shape == (4 * n, 1, 64) and not pos.any()


def test_execution_provider(models):
    """CPU is the default; a provider this onnxruntime lacks is a clear ModelError, an unknown
    name a parameter error."""
    import onnxruntime as ort
    from vista_core.errors import VistaError
    from vista_core.frontend.sam import SamSegmenter
    from vista_core.frontend.sam2 import Sam2Propagator
    from vista_core.params import VistaParams
    seg = SamSegmenter(str(models["sam1_enc"]), str(models["sam1_dec"]), prm())
    assert seg.encoder.session.get_providers() == ["CPUExecutionProvider"]
    assert VistaParams().backend("sam").execution_provider == VistaParams().backend("sam2").execution_provider == "cpu"
    if "CUDAExecutionProvider" not in ort.get_available_providers():
        with pytest.raises(ModelError, match="sam.encoder: execution provider 'cuda' .* is not in this onnxruntime"):
            SamSegmenter(str(models["sam1_enc"]), str(models["sam1_dec"]), prm(), provider="cuda")
        with pytest.raises(ModelError, match="sam2.models: execution provider 'cuda'"):
            Sam2Propagator(str(models["video"]), prm(), provider="cuda")
    with pytest.raises(VistaError, match="execution_provider"):
        VistaParams().replace(sam={"execution_provider": "gpu"})


def test_the_parameter_choices_of_execution_provider_are_the_providers_the_loader_knows():
    from vista_core.frontend.onnx_models import PROVIDERS
    from vista_core.params import EXECUTION_PROVIDERS, Sam2Params, SamParams
    assert tuple(PROVIDERS) == EXECUTION_PROVIDERS
    assert SamParams().execution_provider == Sam2Params().execution_provider == "cpu"


def test_documented_parameter_files(tmp_path):
    """docs/params: each file loads and names the backends and files of its graph set, also with the CPU check's
    commented lines switched on; docs/ONNX_MODELS.md quotes sam-vit-b.yaml as it is."""
    from pathlib import Path
    from vista_core import params as P
    docs = Path(__file__).resolve().parents[1] / "docs"
    files = sorted((docs / "params").glob("*.yaml"))
    assert [f.name for f in files] == ["classical-sam2.yaml", "sam-vit-b.yaml", "sam-vit-b4.yaml", "sam2-image.yaml"]
    for f in files:
        prm = P.load(f)
        assert prm.tracking.propagator == "sam2" and prm.backend("sam2").models == "models/sam2.1_tiny_video/"
        if f.name != "classical-sam2.yaml":
            own = prm.backend("sam")
            assert prm.tracking.segmenter == "sam" and prm.tracking.stability_threshold == 0.95
            assert own.encoder.startswith("models/") and own.encoder.endswith(".encoder.onnx")
            assert own.decoder == own.encoder.replace(".encoder.", ".decoder.")
        text = f.read_text()
        check = tmp_path / f.name
        for line in ("grid_points: 8", "stills: never"):
            text = text.replace(f"  # {line}\n", f"  {line}\n")
        check.write_text(text)
        cpu = P.load(check)
        assert cpu.tracking.stills == "never"
        assert cpu.tracking.grid_points == (32 if f.name == "classical-sam2.yaml" else 8)
    quoted = (docs / "ONNX_MODELS.md").read_text().split("```yaml\n", 1)[1].split("```", 1)[0]
    assert quoted == (docs / "params" / "sam-vit-b.yaml").read_text()
