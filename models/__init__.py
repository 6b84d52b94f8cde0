"""Network definitions (torch), their ONNX exports, the trained weights and their registry."""
