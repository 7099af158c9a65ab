"""Controllers: NMPC on the true plant; every controller follows the protocol in :mod:`koopoc.mpc.base`."""
from .base import SolveStats
from .nmpc import NMPC

__all__ = ["NMPC", "SolveStats"]
