"""NMPC on the pipeline's own equations for the delivery schedule: the same task as the schedule
MPC on a learned model (:class:`~koopoc.pipeline.ScheduleMPC`), the yardstick of what the line's
exact model buys at a solve time of about a second a step."""
from __future__ import annotations

import numpy as np

from ...mpc.nmpc import NMPC
from ..names import pressure_rows
from .schedule_mpc import running_mask_of_names


class ScheduleNMPC:
    """NMPC on the line's own model (the simulator's equations) for the same schedule task as
    :class:`ScheduleMPC`: ``Q`` on the delivery flow, ``R_delta`` on moves, ``R`` on the running
    stations' speed spread, the speed ranges, and the MAOP and minimum suction as hard bounds on
    the line's pressures; it takes over from the drive speeds in force at its first call.

    Parameters
    ----------
    line : koopoc.pipeline.Pipeline
        The line, whose equations the NMPC predicts with.
    horizon : int
        Control intervals ahead.
    dt : float, default 60.0
        Control interval in seconds.
    substeps : int, default 10
        RK4 steps per control interval.
    running : sequence of str, optional
        The running stations (default all).
    flow_weight, move_weight, spread_weight : float
        As for :class:`ScheduleMPC`.
    max_iter : int, default 100
        IPOPT's iteration limit.

    Examples
    --------
    >>> import numpy as np, koopoc as kp
    >>> line = kp.pipeline.Pipeline()
    >>> x = line.steady_state(kp.pipeline.dispatch.common_frequency(line, 800.0).f)
    >>> nmpc = kp.pipeline.ScheduleNMPC(line, 2)
    >>> reference = np.tile(x, (3, 1)); reference[:, line.flow_index] = 850.0
    >>> u = nmpc(x, reference)
    >>> bool(nmpc.stats.success and np.all(u > x[line.speed_slice]))   # more flow wanted: every station speeds up
    True
    """

    def __init__(self, line, horizon: int, *, dt: float = 60.0, substeps: int = 10, running=None,
                 flow_weight: float = 1e-2, move_weight: float = 1.0, spread_weight: float = 1.0, max_iter: int = 100):
        model = line.replaced(dt=float(dt), substeps=substeps)
        names = [s.name for s in line.stations]
        on = running_mask_of_names(names, running)
        Q = np.zeros(line.nx)
        Q[line.flow_index] = flow_weight
        share = np.diag(on.astype(float)) - np.outer(on, on) / on.sum()
        y_min = np.full(len(line.output_names), -np.inf)
        y_max = np.full(len(line.output_names), np.inf)
        discharge, suction = pressure_rows(line.output_names, origin=names[0])  # the origin's suction is its tank's
        y_max[discharge] = line.maop
        y_min[suction] = line.min_suction
        f_min = np.array([s.f_min for s in line.stations])
        f_max = np.array([s.f_max for s in line.stations])
        self.nmpc = NMPC(model, horizon, Q=Q, R=spread_weight * share, R_delta=move_weight * np.eye(line.nu),
                         u_min=np.where(on, f_min, 0.0), u_max=np.where(on, f_max, 0.0), x_min=np.full(line.nx, -np.inf),
                         x_max=np.full(line.nx, np.inf), output_bounds=(line.h, y_min, y_max), max_iter=max_iter)
        self.line, self.horizon, self.running, self.dt = line, int(horizon), on, float(dt)
        self.reset()

    def reset(self) -> None:
        """Forget the warm start; the next call takes over from the drive speeds in force."""
        self.nmpc.reset()
        self.stats, self._started = None, False

    def __call__(self, x, reference, u_reference=None) -> np.ndarray:
        """The speed set points for the next control interval.

        Parameters
        ----------
        x : array_like
            The line's state.
        reference : array_like, shape (horizon + 1, nx)
            Reference rows r_0 .. r_N, r_0 now; the flow target is read from the delivery flow's column.
        u_reference : array_like, optional
            Not used (the protocol's argument).

        Returns
        -------
        ndarray, shape (nu,)
        """
        x = np.asarray(x, dtype=float)
        if not self._started:
            self.nmpc.reset(u_previous=np.where(self.running, x[self.line.speed_slice], 0.0))
            self._started = True
        u = np.where(self.running, self.nmpc(x, reference), 0.0)
        self.stats = self.nmpc.stats
        return u
