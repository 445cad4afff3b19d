"""SB3 policies to ONNX, the deployable bundle, parity and integrity checks."""
