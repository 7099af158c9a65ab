"""Controllers: NMPC on the true plant, Koopman MPC, LQR, the pipeline operator's PI rule; every controller follows the protocol in :mod:`koopoc.mpc.base`."""
from .base import SolveStats
from .koopman import KoopmanMPC
from .lqr import LiftedLQR
from .nmpc import NMPC
from .rule import CommonFrequencyPI

__all__ = ["CommonFrequencyPI", "KoopmanMPC", "LiftedLQR", "NMPC", "SolveStats"]
