"""Evaluation of a bundle: retrieval, cadence, speed, phase truth, smoothness; and plots.

`phasematch evaluate` and `phasematch plot` (see `commands.py`); numpy, scipy,
onnxruntime and faiss only (matplotlib for the plots), never torch.
"""
