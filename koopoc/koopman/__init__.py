"""Lifted linear models: the common LiftedModel, and the learners that produce it."""
from . import dictionaries, evaluate
from .base import LiftedModel, load
from .edmd import EDMD

__all__ = ["DeepKoopman", "EDMD", "LiftedModel", "dictionaries", "evaluate", "load"]


def __getattr__(name):
    # DeepKoopman imports torch; resolved on first use so that serving a saved model never needs it.
    if name == "DeepKoopman":
        from ..errors import learner_class

        return learner_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
