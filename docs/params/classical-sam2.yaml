# The embedded (weight-free) segmenter, SAM 2.1 tiny propagates (docs/ONNX_MODELS.md).
tracking:
  segmenter: classical
  propagator: sam2
  prompt: mask
  # the CPU check of docs/ONNX_MODELS.md uncommented these: SAM 2 on every frame
  # stills: never
sam2:
  models: models/sam2.1_tiny_video/
