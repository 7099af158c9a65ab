"""Controllers: NMPC on the true plant; every controller follows the protocol in :mod:`koopoc.mpc.base`."""
from .base import SolveStats
from .koopman import KoopmanMPC
from .lqr import LiftedLQR
from .nmpc import NMPC

__all__ = ["KoopmanMPC", "LiftedLQR", "NMPC", "SolveStats"]
