"""Lifted linear models: the common LiftedModel, and the learners that produce it."""
from ..errors import MissingExtra
from . import dictionaries, estimate, evaluate
from .base import LiftedModel
from .edmd import EDMD
from .estimate import DelayObserver, KalmanFilter
from .folder import load

__all__ = ["DeepKoopman", "DelayObserver", "EDMD", "KalmanFilter", "LiftedModel", "dictionaries", "estimate", "evaluate", "load"]


def learner_class():
    """``DeepKoopman``, or :class:`~koopoc.errors.MissingExtra` naming what to install when torch is absent."""
    try:
        import torch  # noqa: F401
    except ImportError:
        raise MissingExtra("DeepKoopman needs torch, which is not installed: pip install 'koopoc[learn]' "
                           "(saved models load, predict and drive MPC without it)") from None
    from .deep import DeepKoopman

    return DeepKoopman


def __getattr__(name):
    # DeepKoopman imports torch; resolved on first use so that serving a saved model never needs it.
    if name == "DeepKoopman":
        return learner_class()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
