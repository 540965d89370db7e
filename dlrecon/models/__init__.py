"""Loading user-supplied model files (ONNX through onnxruntime); nothing is ever downloaded."""
