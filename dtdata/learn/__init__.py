"""Learning: window sampling (windows), the Decision Transformer and its heads (model, heads), the baseline
registry (baselines) and the training loop (trainer).

Only `windows` is importable without torch; import the submodules directly, this package imports nothing.
"""
