"""One module per CLI verb; each exposes `run(config) -> result` and does the verb's work. `train` is a package:
the verb (its `__init__`) with its config, its stages and the loaders of its training data."""
