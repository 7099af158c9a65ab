"""The pipeline operator's rule: one common frequency for every running station, set by a PI loop on
the delivery flow. The baseline an MPC's schedule tracking and energy are judged against."""
from __future__ import annotations

import time

import numpy as np

from ..dispatch import running_mask
from ...errors import ArgumentError, check_positive
from ...mpc.base import SolveStats, check_reference


class CommonFrequencyPI:
    """PI control of the delivery flow through one speed set point shared by the running stations.

    Velocity form, ``f_k = f_{k-1} + gain (e_k - e_{k-1} + dt / integral_time e_k)`` with ``e`` the
    flow target minus the measured delivery flow, held within the running stations' common speed
    range; the velocity form never winds up against those limits (``stats.status`` says "saturated"
    on the steps where they hold it). The first call after ``reset`` starts from the running
    stations' mean drive speed (bumpless), or from ``initial_frequency``.

    Parameters
    ----------
    line : koopoc.pipeline.Pipeline
        The line whose stations it sets.
    gain : float
        Hz per m^3/h of flow error.
    integral_time : float
        Seconds.
    dt : float, optional
        The control interval; default the line's sampling time.
    running : sequence of str, optional
        The running stations (default all); the others get 0.
    initial_frequency : float, optional
        Hz the first call after construction starts from (default the running stations' mean
        drive speed).

    Examples
    --------
    >>> import numpy as np, koopoc as kp
    >>> line = kp.pipeline.Pipeline(dt=10.0, substeps=10)
    >>> rule = kp.pipeline.CommonFrequencyPI(line)
    >>> x = line.steady_state([50.0] * 5)
    >>> target = x.copy(); target[line.flow_index] = 900.0
    >>> bool(rule(x, target)[0] > 50.0)  # below target: speed up
    True
    """

    horizon = 0

    def __init__(self, line, gain: float = 0.01, integral_time: float = 30.0, *, dt: float | None = None,
                 running=None, initial_frequency: float | None = None):
        check_positive(gain, "gain")
        check_positive(integral_time, "integral_time")
        self.line, self.nx, self.nu = line, line.nx, line.nu
        self.dt = float(line.dt if dt is None else dt)
        check_positive(self.dt, "dt")
        self.mask = running_mask(line, running)
        self.f_low = max(s.f_min for s, on in zip(line.stations, self.mask) if on)
        self.f_high = min(s.f_max for s, on in zip(line.stations, self.mask) if on)
        if initial_frequency is not None and not self.f_low <= initial_frequency <= self.f_high:
            raise ArgumentError(f"initial_frequency: expected within [{self.f_low}, {self.f_high}] Hz, got "
                                f"{initial_frequency}")
        self.gain, self.integral_time, self.initial_frequency = gain, integral_time, initial_frequency
        self.reset()

    def reset(self, frequency: float | None = None) -> None:
        """Forget the loop's memory; the next call starts from ``frequency`` (Hz) when given, else
        as after construction.

        Parameters
        ----------
        frequency : float, optional
            Hz to start from.
        """
        if frequency is not None and not self.f_low <= frequency <= self.f_high:
            raise ArgumentError(f"frequency: expected within [{self.f_low}, {self.f_high}] Hz, got {frequency}")
        self.stats, self._f, self._error = None, None, None
        self._restart = frequency

    def __call__(self, x, reference, u_reference=None) -> np.ndarray:
        """The speed set points: the common frequency for the running stations, 0 for the others.

        Parameters
        ----------
        x : array_like
            The line's state (its delivery flow is measured from it).
        reference : array_like, shape (horizon + 1, nx)
            Reference rows r_0 .. r_N, r_0 now; the flow target is read from row 0.
        u_reference : array_like, optional
            Not used (the protocol's argument).

        Returns
        -------
        ndarray, shape (nu,)
        """
        ref = check_reference(reference, self.horizon, self.nx)
        x = np.asarray(x, dtype=float).reshape(-1)
        start = time.perf_counter()
        error = ref[0, self.line.flow_index] - x[self.line.flow_index]
        if self._f is None:
            speeds = x[self.line.speed_slice][self.mask]
            first = self._restart if self._restart is not None else self.initial_frequency
            self._f = first if first is not None else float(np.clip(speeds.mean(), self.f_low, self.f_high))
            self._error = error
        step = self.gain * (error - self._error + self.dt / self.integral_time * error)
        wanted = self._f + step
        self._f, self._error = float(min(max(wanted, self.f_low), self.f_high)), error
        status = "ok" if self._f == wanted else "saturated"
        self.stats = SolveStats(time.perf_counter() - start, 0, status, True)
        return np.where(self.mask, self._f, 0.0)
