"""Evaluation of a bundle: retrieval, cadence, speed, phase truth, smoothness; and plots.

`phasematch evaluate` and `phasematch plot` (see `commands.py`); numpy, scipy,
onnxruntime and faiss only (matplotlib for the plots), never torch. The evaluate
report reads leaf to root: `queries` (held-out clips and ground truth), `playback`
(their replay against a database), `metrics`, `evaluate` (the driver), `report`
(thresholds and the table), `goals` (the product's goals checked on a report); beside
them `cadence`, `footfalls`, `tables`, `plots`.
"""
