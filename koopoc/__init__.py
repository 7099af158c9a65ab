"""koopoc: learn linear models of controlled nonlinear plants in a lifted space, control with convex MPC."""
from . import data, plants
from .data import Trajectories
from .errors import KoopocError
from .koopman import LiftedModel, load
from .mpc import KoopmanMPC, NMPC
from .plant import Plant
from .simulate import ClosedLoopResult, simulate

__version__ = "0.1.0"
__all__ = ["ClosedLoopResult", "KoopmanMPC", "KoopocError", "LiftedModel", "NMPC", "Plant", "Trajectories", "data", "load", "plants", "simulate"]
