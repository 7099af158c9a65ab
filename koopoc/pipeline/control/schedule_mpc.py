"""Koopman MPC for a pipeline's delivery schedule, on a model learned from the historian.

The model's state is what the historian measures (delivery flow, suction and discharge pressures,
power), so the schedule, the MAOP and the minimum suction are a quadratic cost and linear bounds
on x = C y: one QP per control step (:class:`koopoc.KoopmanMPC`). Stopped stations are held at 0.
"""
from __future__ import annotations

import numpy as np

from ...defaults import QP_SOLVER
from ...errors import ArgumentError, as_array, check_positive
from ...mpc.base import as_lifted
from ...mpc.koopman import KoopmanMPC
from ..names import pressure_rows, stations_of


class ScheduleMPC:
    """Track the delivery-flow schedule within the pressure limits on a learned model.

    Solves the :class:`~koopoc.KoopmanMPC` QP with ``Q`` on the delivery flow only (per
    (m^3/h)^2), ``R_delta`` on set-point moves and ``R`` on the speeds' spread (per Hz^2); the running stations' set points
    within [f_min, f_max], stopped ones at 0; ``Pd <= maop`` and ``Ps >= min_suction`` as soft
    bounds on the model's pressure states.

    Parameters
    ----------
    model : LiftedModel or learner
        States named ``delivery_flow``, ``Ps_<station>``, ``Pd_<station>`` (any subset of the
        pressures) and optionally ``power``; inputs ``f_<station>``.
    horizon : int
        Control intervals ahead (the model's dt each).
    f_min, f_max : array_like (nu,)
        Speed ranges of the stations; ``running`` says which run (default all).
    maop, min_suction : float
        kPa.
    running : sequence of str, optional
        The running stations (default all); the others' set points are 0.
    flow_weight, move_weight, spread_weight : float
        Q on the flow error, R_delta on set-point moves, and R on the running stations' spread about
        their mean speed: the operators' common frequency is where the split starts from, and the
        MPC leaves it where the schedule or a pressure limit gains from it (a linear model's power
        is linear in the speeds, so it cannot itself say which split is cheaper).
    du_max : float, optional
        Largest set-point move per control interval, Hz.
    measure : callable, optional
        x -> (model state, set points in force); default: ``x`` is the model state itself and the
        set points in force are those applied at the previous call.
    flow_column : int, optional
        The reference column holding the flow target; default the model's delivery flow index.
    bias_gain : float
        What the model mispredicts in each state is estimated as a constant output disturbance,
        updated each call by this fraction of the latest one-step residual, and added to every
        predicted state (:class:`~koopoc.KoopmanMPC` ``offset``), so the pressure bounds hold on
        the line, not only in the model (0 turns it off), and the flow comes near its target
        (``integral_time`` takes it the rest of the way).
    move_blocks : int or sequence of int, optional
        Move blocking over the horizon (see :class:`~koopoc.KoopmanMPC`); the pressure bounds take
        one slack each over the horizon.
    pressure_margin : float
        kPa kept inside the MAOP and the minimum suction: the back-off a model's pressure error
        asks for (its discharge RMS error on held-out days says how much).
    integral_time, integral_band : float, optional
        Integral action on the flow: while the delivery flow is within ``integral_band`` (relative)
        of its target, the target the QP sees moves by the flow error times ``dt / integral_time``
        each call (None: off). The offset above corrects the next step, but a lifted model
        re-lifted each step drifts from it over the horizon, and where a pressure limit or the
        spread term binds the QP trades the flow against them: the flow then settles off its
        target (1.5 % on a learned line-up model) unless the integral takes it there. Outside the
        band it holds, and the correction itself never leaves the band (no wind-up through a
        transient or against a target the line cannot reach).
    solver : str, default "daqp"
        The QP solver (:class:`~koopoc.KoopmanMPC` ``solver``).
    """

    def __init__(self, model, horizon: int, *, f_min, f_max, maop: float, min_suction: float, running=None,
                 flow_weight: float = 1e-2, move_weight: float = 1.0, spread_weight: float = 1.0, du_max=None, measure=None,
                 flow_column: int | None = None, move_blocks=None, bias_gain: float = 0.3,
                 pressure_margin: float = 0.0, integral_time: float | None = None, integral_band: float = 0.05,
                 solver: str = QP_SOLVER):
        model = as_lifted(model)
        names = list(model.state_names)
        if "delivery_flow" not in names:
            raise ArgumentError(f"model: expected a state named 'delivery_flow', got states {names}")
        check_positive(flow_weight, "flow_weight")
        check_positive(move_weight, "move_weight")
        if spread_weight < 0:
            raise ArgumentError(f"spread_weight: expected a weight >= 0, got {spread_weight}")
        stations = [s.station for s in stations_of(model.input_names, "model")]
        self.model, self.names, self.measure = model, names, measure
        self.flow = names.index("delivery_flow")
        self.flow_column = self.flow if flow_column is None else int(flow_column)
        nu = model.nu
        f_min, f_max = as_array(f_min, "f_min", (nu,)), as_array(f_max, "f_max", (nu,))
        on = running_mask_of_names(stations, running)
        x_min = np.full(model.nx, -np.inf)
        x_max = np.full(model.nx, np.inf)
        if pressure_margin < 0:
            raise ArgumentError(f"pressure_margin: expected kPa >= 0, got {pressure_margin}")
        discharge, suction = pressure_rows(names, origin=stations[0])     # the origin's suction is its tank's
        x_max[discharge] = maop - pressure_margin
        x_min[suction] = min_suction + pressure_margin
        Q = np.zeros(model.nx)
        Q[self.flow] = flow_weight
        # spread: sum over running stations of (f_i - their mean)^2, a PSD form in u
        share = np.diag(on.astype(float)) - np.outer(on, on) / on.sum()
        self.mpc = KoopmanMPC(model, horizon, Q=Q, R=spread_weight * share, R_delta=move_weight * np.eye(nu),
                              u_min=np.where(on, f_min, 0.0), u_max=np.where(on, f_max, 0.0),
                              du_max=du_max, x_min=x_min, x_max=x_max, move_blocks=move_blocks,
                              slack="per_bound", solver=solver)
        if not 0 <= bias_gain <= 1:
            raise ArgumentError(f"bias_gain: expected a value in [0, 1], got {bias_gain}")
        self.horizon, self.nu, self.running, self.bias_gain = int(horizon), nu, on, float(bias_gain)
        if integral_time is not None:
            check_positive(integral_time, "integral_time")
        check_positive(integral_band, "integral_band")
        self.integral_time, self.integral_band = integral_time, float(integral_band)
        self.dt = model.dt
        self.reset()

    @classmethod
    def for_line(cls, model, line, horizon: int, **options) -> "ScheduleMPC":
        """The controller for a simulated ``line``: its stations' speed ranges, its MAOP and minimum
        suction, measurements taken from its state (:func:`line_measurement`), and the flow target
        read from the delivery flow's column of the line's state-shaped reference rows.

        Parameters
        ----------
        model : LiftedModel or learner
            The learned model, as for :class:`ScheduleMPC`.
        line : Pipeline
            The simulated line.
        horizon : int
            Control intervals ahead.
        **options
            More options of :class:`ScheduleMPC`.

        Returns
        -------
        ScheduleMPC
        """
        return cls(model, horizon, **line_options(line, model.state_names), **options)

    def reset(self, setpoints=None) -> None:
        """Forget the warm start, the offset estimate and the flow integral; ``setpoints`` (nu,) are
        those in force when taking over (else read through ``measure`` at the first call, or zeros).

        Parameters
        ----------
        setpoints : array_like, shape (nu,), optional
            The set points in force.
        """
        self.stats, self.bias, self._predicted = None, np.zeros(self.model.nx), None
        self.correction, self.inside_limits = 0.0, None
        if setpoints is None:
            self.mpc.reset()
            self._started = False
        else:
            self.mpc.reset(u_previous=np.where(self.running, as_array(setpoints, "setpoints", (self.nu,)), 0.0))
            self._started = True

    def measured(self, x) -> np.ndarray:
        """The model state read from ``x`` (through ``measure``, else ``x`` itself).

        Parameters
        ----------
        x : array_like
            The measurement.

        Returns
        -------
        ndarray
        """
        return np.asarray(x, dtype=float) if self.measure is None else self.measure(x)[0]

    def carry_over(self, other: "ScheduleMPC") -> None:
        """Take over from ``other``, a controller on the same model (another line-up's limits, say):
        its offset estimate, its flow correction and the set points it applied last.

        Parameters
        ----------
        other : ScheduleMPC
            The controller handing over.
        """
        if other.model is not self.model:
            raise ArgumentError(f"other: expected a controller on the same model (states {self.names}), got one on "
                                f"another model (states {list(other.model.state_names)})")
        self.reset(setpoints=other.mpc.u_previous)
        self.bias, self.correction, self._predicted = other.bias.copy(), other.correction, other._predicted

    def __call__(self, x, reference, u_reference=None) -> np.ndarray:
        """The speed set points for the next control interval.

        Parameters
        ----------
        x : array_like
            The measurement (the model state, or what ``measure`` reads it from).
        reference : array_like, shape (horizon + 1, nx)
            Reference rows r_0 .. r_N, r_0 now; the flow target is read from the flow column.
        u_reference : array_like, optional
            Not used (the protocol's argument).

        Returns
        -------
        ndarray, shape (nu,)
        """
        ref = np.asarray(reference, dtype=float)
        if self.measure is not None:
            z, setpoints = self.measure(x)
            if not self._started:
                self.mpc.reset(u_previous=np.where(self.running, setpoints, 0.0))
        else:
            z = np.asarray(x, dtype=float)
        self._started = True
        # the pressures measured now inside the MAOP and the minimum suction less the margin (to 1 kPa)
        self.inside_limits = bool(np.all(z >= self.mpc.x_min - 1.0) and np.all(z <= self.mpc.x_max + 1.0))
        if self._predicted is not None:
            self.bias += self.bias_gain * (z - self._predicted - self.bias)
        target = ref[:, self.flow_column]
        error, band = target[0] - z[self.flow], self.integral_band * target[0]
        if self.integral_time is not None and abs(error) <= band:   # anti-wind-up: the correction stays inside the band
            self.correction = float(np.clip(self.correction + error * self.dt / self.integral_time, -band, band))
        window = np.zeros((ref.shape[0], self.model.nx))
        window[:, self.flow] = target + self.correction
        u = np.where(self.running, self.mpc(z, window, offset=self.bias), 0.0)  # stopped: exactly 0, not 1e-15
        self._predicted = self.model.predict(z, u[None, :])[1]
        self.stats = self.mpc.stats
        return u

    @property
    def plan(self):
        """The set points planned at the last call, (horizon, nu)."""
        return self.mpc.plan


def running_mask_of_names(stations, running) -> np.ndarray:
    """Which of ``stations`` run: all by default, else those named in ``running`` (checked).

    For the schedule controllers, which know their stations by name (a model's set points);
    :func:`koopoc.pipeline.dispatch.running_mask` is the same for a line's stations. One name
    may be given as a str.

    Parameters
    ----------
    stations : sequence of str
        The station names, in the order of the mask.
    running : str, sequence of str or None
        Names of the running stations (one as a str); None for all.

    Returns
    -------
    ndarray of bool
    """
    running = list(stations) if running is None else [running] if isinstance(running, str) else list(running)
    unknown = [r for r in running if r not in stations]
    if unknown or not running:
        raise ArgumentError(f"running: expected station names from {list(stations)}, got {running}")
    return np.array([s in running for s in stations])


def line_options(line, state_names) -> dict:
    """What a schedule MPC takes from a simulated ``line``: its stations' speed ranges, its MAOP and
    minimum suction, its measurements (:func:`line_measurement`) and its delivery flow's column."""
    return dict(f_min=[s.f_min for s in line.stations], f_max=[s.f_max for s in line.stations], maop=line.maop,
                min_suction=line.min_suction, measure=line_measurement(line, state_names), flow_column=line.flow_index)


def line_measurement(line, state_names):
    """For :class:`ScheduleMPC` on a simulated line: x -> (the named outputs, the drive speeds)."""
    names = list(state_names)

    def measure(x):
        y = line.outputs(np.asarray(x, dtype=float))
        return np.array([y[n] for n in names]), np.asarray(x)[line.speed_slice]

    return measure
