"""Per-frame metric depth providers (dataset sensor depth, a user's ONNX model, or none)."""
