# The embedded (weight-free) segmenter, SAM 2.1 tiny propagates (docs/ONNX_MODELS.md).
tracking:
  segmenter: classical
  propagator: sam2
  prompt: mask
  # the CPU check of docs/ONNX_MODELS.md uncommented these: SAM 2 on every frame, and segment
  # only the first frame of a group (so the objects cannot pile up)
  # stills: never
  # area_threshold: 0.0
sam2:
  models: models/sam2.1_tiny_video/
