"""The inference service (FastAPI + onnxruntime). Torch-free: it imports only the NumPy core of `model`."""
