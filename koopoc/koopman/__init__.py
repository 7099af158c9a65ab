"""Lifted linear models: the common LiftedModel, and the learners that produce it."""
from .base import LiftedModel, load
from . import dictionaries, evaluate
from .edmd import EDMD

__all__ = ["LiftedModel", "load"]
__all__ += ["EDMD", "dictionaries", "evaluate"]
__all__ += ["DeepKoopman"]


def __getattr__(name):
    # DeepKoopman imports torch; resolve it on first use so that `import koopoc` (and serving a
    # saved model through `kp.load`) never needs torch.
    if name == "DeepKoopman":
        from .deep import DeepKoopman

        return DeepKoopman
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
