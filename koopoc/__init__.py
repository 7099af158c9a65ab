"""koopoc: learn linear models of controlled nonlinear plants in a lifted space, control with convex MPC."""
from . import data, plants
from .data import Trajectories
from .errors import KoopocError
from .plant import Plant

__version__ = "0.1.0"
