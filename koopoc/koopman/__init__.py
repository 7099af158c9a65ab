"""Lifted linear models: the common LiftedModel, and the learners that produce it."""
from .base import LiftedModel, load

__all__ = ["LiftedModel", "load"]
