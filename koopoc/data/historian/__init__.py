"""Historian data: a synthesized pipeline historian and the reader that turns any historian export
(timestamped CSV or Parquet) into Trajectories."""
from .reading import by_lineup, read
from .synthesis import Historian, pipeline_tags, synthesize

__all__ = ["Historian", "by_lineup", "pipeline_tags", "read", "synthesize"]
