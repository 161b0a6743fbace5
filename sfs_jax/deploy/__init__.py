"""Deployment: the predictor API, traversability maps, media I/O, the predict command, and export
to StableHLO / ONNX artefacts."""
