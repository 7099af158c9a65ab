"""koopoc: learn linear models of controlled nonlinear plants in a lifted space, control with convex MPC."""
from . import data, plants
from .data import Trajectories
from .errors import KoopocError
from .koopman import LiftedModel, load
from .koopman import EDMD, dictionaries
from . import analysis
from .mpc import KoopmanMPC, NMPC
from .plant import Plant
from .problem import DataSpec, ModelSpec, MPCSpec, Problem, SetpointTask, TrackingTask
from .simulate import ClosedLoopResult, simulate

__version__ = "0.1.0"
__all__ = ["ClosedLoopResult", "KoopmanMPC", "KoopocError", "LiftedModel", "NMPC", "Plant", "Trajectories", "data", "load", "plants", "simulate"]
__all__ += ["EDMD", "analysis", "dictionaries"]
__all__ += ["DataSpec", "ModelSpec", "MPCSpec", "Problem", "SetpointTask", "TrackingTask"]
__all__ += ["DeepKoopman"]


def __getattr__(name):
    # kp.DeepKoopman imports torch on first use only: `import koopoc` stays torch-free.
    if name == "DeepKoopman":
        from .koopman.deep import DeepKoopman

        return DeepKoopman
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
