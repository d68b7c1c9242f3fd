"""One module per CLI verb; each exposes `run(config) -> result` and does the verb's work."""
