"""Scoring the networks against ground truth: depth and segmentation metrics (`metrics`),
trajectory errors and TUM files (`trajectory`), and the evaluation figures (`plots`).

Pure numpy and scipy; matplotlib is imported only inside the plotting functions. Import the
submodules directly (``from inference.evaluate.trajectory import ate``).
"""
