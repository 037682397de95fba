# The SAM 2.1 tiny image predictor segments, the SAM 2.1 tiny video modules propagate (docs/ONNX_MODELS.md).
# Paths are taken from the folder `vista map` runs in; the folders are those
# scripts/export_reference_graphs.py --out models writes.
tracking:
  segmenter: sam
  stability_threshold: 0.95      # SAM 2's automatic mask generator's default too
  propagator: sam2
  prompt: mask
  # the CPU check of docs/ONNX_MODELS.md uncommented these: 8 x 8 prompts instead of SAM's 32 x 32, and SAM 2 on every frame
  # grid_points: 8
  # stills: never
sam:
  encoder: models/sam2.1_tiny_image/sam2.1_hiera_tiny.encoder.onnx
  decoder: models/sam2.1_tiny_image/sam2.1_hiera_tiny.decoder.onnx
sam2:
  models: models/sam2.1_tiny_video/
