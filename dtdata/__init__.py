"""dtdata: robomimic demonstrations as a Parquet store, relabelled, ranked, trained on and inspected."""

__version__ = "0.1.0"
