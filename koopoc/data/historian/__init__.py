"""Historian data: the reader that turns any historian export (timestamped CSV or Parquet) into
Trajectories, and the split of a record by line-up. A synthesized pipeline historian to read is
:func:`koopoc.pipeline.synthesize`."""
from .reading import by_lineup, read, timestamps

__all__ = ["by_lineup", "read", "timestamps"]
