# SAM ViT-B segments (a grid of point prompts), SAM 2.1 tiny propagates (docs/ONNX_MODELS.md).
# Paths are taken from the folder `vista map` runs in; the folders are those
# scripts/export_reference_graphs.py --out models writes.
tracking:
  segmenter: sam
  stability_threshold: 0.95      # SAM's own default; the embedded segmenter's 0.5 is lenient for SAM
  propagator: sam2
  prompt: mask
  # the CPU check of docs/ONNX_MODELS.md uncommented these: 8 x 8 prompts instead of SAM's 32 x 32, and SAM 2 on every frame
  # grid_points: 8
  # stills: never
sam:
  encoder: models/sam_vit_b/sam_vit_b.encoder.onnx
  decoder: models/sam_vit_b/sam_vit_b.decoder.onnx
  # execution_provider: cuda    # with onnxruntime-gpu and a GPU; cpu is the default
sam2:
  models: models/sam2.1_tiny_video/
  # execution_provider: cuda
