"""Controllers: NMPC on the true plant, Koopman MPC, LQR on the lift; every controller follows the
protocol in :mod:`koopoc.mpc.base`. The pipeline's schedule controllers are in
:mod:`koopoc.pipeline.control`."""
from .base import SolveStats
from .koopman import KoopmanMPC
from .lqr import LiftedLQR
from .nmpc import NMPC
from .options import MPCOptions

__all__ = ["KoopmanMPC", "LiftedLQR", "MPCOptions", "NMPC", "SolveStats"]
