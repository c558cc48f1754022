"""Torch -> ONNX export of the VFE and 3DNet graphs and the bundle manifest (export issue)."""
