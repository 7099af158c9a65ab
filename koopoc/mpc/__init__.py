"""Controllers: NMPC on the true plant, Koopman MPC, LQR, the pipeline operator's PI rule; every controller follows the protocol in :mod:`koopoc.mpc.base`."""
from .base import SolveStats
from .koopman import KoopmanMPC
from .lqr import LiftedLQR
from .nmpc import NMPC
from .lineups import LineupScheduleMPC, dispatch_lineups
from .rule import CommonFrequencyPI
from .schedule import ScheduleMPC, ScheduleNMPC

__all__ = ["CommonFrequencyPI", "KoopmanMPC", "LiftedLQR", "LineupScheduleMPC", "NMPC", "ScheduleMPC", "ScheduleNMPC",
           "SolveStats", "dispatch_lineups"]
