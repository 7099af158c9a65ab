"""The pipeline's schedule MPC across station line-ups: one learned model per line-up, the line-up
from the dispatch table, and stops planned so that the suction downstream holds.
"""
from __future__ import annotations

import logging

import numpy as np

from ...errors import ArgumentError, KoopocError, as_array, check_positive
from ..names import stations_of
from .schedule_mpc import ScheduleMPC, line_options

log = logging.getLogger(__name__)


class LineupScheduleMPC:
    """The schedule MPC across line-ups: for each flow target the line-up ``lineup_for(flow)``
    gives runs, on the model learned for that line-up (:class:`ScheduleMPC` each).

    ``models`` maps line-ups (running station names) to learned models; a target whose line-up has
    no model keeps the line-up in force. Starting a station switches at once. Stopping one is
    planned, because a stop takes the station's boost off the line at once and the suction
    downstream falls until the line pack refills:

    1. Shedding: the line-up in force, on its own model and offset estimate, holds the stations to
       stop at their minimum speed while the others take over their share. Where a station runs
       downstream of them, it holds the higher of the new target and the flow when the change
       came, so that the stations downstream still run fast enough to slow down and keep their
       suction when the stop comes.
    2. After ``shed_hold`` control intervals with those stations at their minimum speed and the
       pressures inside the limits less the margin, the new line-up's model takes over and they
       stop: a stop never starts from a suction already at its bound.
    3. A shed that has not got there after ``shed_limit`` intervals is given up: the line-up in
       force stays (uncapped) until the target changes, and the give-up is logged and counted
       (``shed_given_up``).

    The line-up at the first call is the one running then (drive speeds of at least half the
    minimum, where the line's bypass takes over). ``lineups`` records the line-up of every call,
    ``shedding`` whether it was shedding. Seen ahead (``preview``), the changes within the line-up
    are started early; from the first row that needs another line-up on, the rows hold the last
    target of this one. ``du_max`` is refused: the shed caps a station at its minimum at once.

    Parameters
    ----------
    models : dict
        {running station names (tuple): learned model}.
    lineup_for : callable
        flow (m^3/h) -> running station names, e.g. :func:`dispatch_lineups`.
    horizon : int
        Control intervals ahead.
    f_min, f_max : array_like (nu,)
        Speed ranges of the stations.
    shed_hold : int, default 5
        Control intervals at minimum speed, within the limits, before a stop.
    shed_limit : int, default 60
        Control intervals after which a shed that has not got there is given up.
    **options
        Options of each line-up's :class:`ScheduleMPC` (``maop``, ``min_suction``, weights, ...).
    """

    def __init__(self, models: dict, lineup_for, horizon: int, *, f_min, f_max, shed_hold: int = 5,
                 shed_limit: int = 60, **options):
        if not models:
            raise ArgumentError("models: expected at least one line-up with its model, got none")
        if options.get("du_max") is not None:
            raise ArgumentError(f"du_max: a line-up switch caps a station at its minimum speed at once, which a rate "
                                f"limit forbids; expected None, got {options['du_max']}")
        check_positive(shed_hold, "shed_hold", integer=True)
        check_positive(shed_limit, "shed_limit", integer=True)
        inputs = {tuple(m.input_names) for m in models.values()}
        if len(inputs) != 1:
            raise ArgumentError(f"models: expected the same inputs for every line-up's model, got {sorted(inputs)}")
        self.stations = tuple(s.station for s in stations_of(inputs.pop(), "models"))
        self.controllers = {}
        for lineup, model in models.items():
            key = self._ordered(lineup, "models")
            self.controllers[key] = ScheduleMPC(model, horizon, running=list(key), f_min=f_min, f_max=f_max, **options)
        dts = {c.dt for c in self.controllers.values()}
        if len(dts) != 1:
            raise ArgumentError(f"models: expected one sampling time for every line-up's model, got {sorted(dts)}")
        first = next(iter(self.controllers.values()))
        self.f_min, self.f_max = as_array(f_min, "f_min", (first.nu,)), as_array(f_max, "f_max", (first.nu,))
        self.dt, self.horizon, self.lineup_for = dts.pop(), int(horizon), lineup_for
        self.shed_hold, self.shed_limit = int(shed_hold), int(shed_limit)
        self.flow_column, self.measure = first.flow_column, options.get("measure")
        self._options, self._shedders = options, {}
        self.reset()

    @classmethod
    def for_line(cls, models: dict, line, horizon: int, lineup_for, **options) -> "LineupScheduleMPC":
        """On a simulated ``line``: its limits and measurements, as :meth:`ScheduleMPC.for_line`.

        Parameters
        ----------
        models : dict
            {running station names (tuple): learned model}.
        line : Pipeline
            The simulated line.
        horizon : int
            Control intervals ahead.
        lineup_for : callable
            flow (m^3/h) -> running station names.
        **options
            Options of each line-up's :class:`ScheduleMPC`.

        Returns
        -------
        LineupScheduleMPC
        """
        return cls(models, lineup_for, horizon, **line_options(line, next(iter(models.values())).state_names), **options)

    def _ordered(self, lineup, field: str) -> tuple:
        unknown = [s for s in lineup if s not in self.stations]
        if unknown or not lineup:
            raise ArgumentError(f"{field}: expected line-ups of stations {list(self.stations)}, got {list(lineup)}")
        return tuple(s for s in self.stations if s in lineup)

    def reset(self) -> None:
        """Reset every line-up's controller; the next call takes over from the line-up running then."""
        for c in list(self.controllers.values()) + list(self._shedders.values()):
            c.reset()
        self.active, self.stats, self.lineups, self.shedding = None, None, [], []
        self.shed_given_up = 0
        self._current, self._stopping, self._shed_calls, self._at_minimum = None, (), 0, 0
        self._shed_flow, self._given_up_at = None, None

    def _capped(self, stopping) -> np.ndarray:
        return np.array([s in stopping for s in self.stations])

    def _shedder(self, lineup: tuple, stopping: tuple) -> ScheduleMPC:
        """The line-up in force with the stations to stop capped at their minimum speed (made once)."""
        if (lineup, stopping) not in self._shedders:
            self._shedders[lineup, stopping] = ScheduleMPC(
                self.controllers[lineup].model, self.horizon, running=list(lineup), f_min=self.f_min,
                f_max=np.where(self._capped(stopping), self.f_min, self.f_max), **self._options)
        return self._shedders[lineup, stopping]

    def _use(self, controller: ScheduleMPC, x) -> None:
        """Make ``controller`` the one in force: on the same model it carries the offset estimate
        over; on another it starts afresh from the set points in force."""
        if controller is self._current:
            return
        if self._current is None:
            controller.reset()
        elif controller.model is self._current.model:
            controller.carry_over(self._current)
        else:
            controller.reset(setpoints=self._setpoints(x))
        self._current = controller

    def _setpoints(self, x) -> np.ndarray:
        """The set points in force: the drive speeds measured, else those applied last."""
        return self.measure(x)[1] if self.measure is not None else self._current.mpc.u_previous

    def _wanted(self, flow: float) -> tuple:
        """The table's line-up for ``flow``; the one in force where the table's has no model."""
        wanted = self._ordered(self.lineup_for(flow), "lineup_for")
        return wanted if wanted in self.controllers else self.active

    def _within_lineup(self, reference) -> np.ndarray:
        """The reference rows, each from the first that needs another line-up on holding the last
        target of this one (see the class docstring)."""
        reference = np.array(reference, dtype=float)
        flows = reference[:, self.flow_column]
        for k in range(1, len(flows)):
            if flows[k] != flows[k - 1] and self._wanted(float(flows[k])) != self.active:
                reference[k:, self.flow_column] = flows[k - 1]
                break
        return reference

    def __call__(self, x, reference, u_reference=None) -> np.ndarray:
        """The speed set points on the model of the target's line-up (or the one shedding towards it).

        Parameters
        ----------
        x : array_like
            The line's state.
        reference : array_like, shape (horizon + 1, nx)
            Reference rows r_0 .. r_N, r_0 now; the flow target is read from row 0's flow column.
        u_reference : array_like, optional
            Not used (the protocol's argument).

        Returns
        -------
        ndarray, shape (nu,)
        """
        target = float(np.asarray(reference, dtype=float)[0, self.flow_column])
        if self.active is None:     # taking over: the line-up in force is the one running now
            table = self._ordered(self.lineup_for(target), "lineup_for")
            now = table if self.measure is None else tuple(
                s for s, f, lo in zip(self.stations, self.measure(x)[1], self.f_min) if f >= lo / 2)
            self.active = now if now in self.controllers else table if table in self.controllers \
                else next(iter(self.controllers))
        if self._given_up_at is not None and target != self._given_up_at:
            self._given_up_at = None
        wanted = self.active if self._given_up_at is not None else self._wanted(target)
        stopping = tuple(s for s in self.active if s not in wanted)
        if stopping != self._stopping:      # a new shed (or none): its counters start again
            self._stopping, self._shed_calls, self._at_minimum, self._shed_flow = stopping, 0, 0, None
        shedding = bool(stopping) and self._at_minimum < self.shed_hold
        if shedding and self._shed_calls >= self.shed_limit:
            log.info("line-up %s: gave up stopping %s after %d intervals", self.active, stopping, self._shed_calls)
            self.shed_given_up += 1
            self._given_up_at, wanted, shedding = target, self.active, False
            self._stopping, self._shed_calls, self._at_minimum = (), 0, 0
        if shedding:
            controller = self._shedder(self.active, stopping)
            if self._shed_flow is None:     # a stop with a station downstream waits at the higher flow
                last = max(self.stations.index(s) for s in stopping)
                downstream = any(s in wanted for s in self.stations[last + 1:])
                self._shed_flow = max(target, float(controller.measured(x)[controller.flow])) if downstream else target
            reference = np.array(reference, dtype=float)
            reference[:, self.flow_column] = max(self._shed_flow, target)
        else:
            self.active = wanted
            controller = self.controllers[wanted]
            reference = self._within_lineup(reference)
        self._use(controller, x)
        if shedding:
            capped = self._capped(stopping)
            at_minimum = np.all(self._setpoints(x)[capped] <= self.f_min[capped] + 1e-3)
            self._shed_calls += 1
        u = controller(x, reference)
        if shedding:
            ok = at_minimum and controller.stats.success and controller.inside_limits
            self._at_minimum = self._at_minimum + 1 if ok else 0
        self.stats = controller.stats
        self.lineups.append(self.active)
        self.shedding.append(shedding)
        return u


def dispatch_lineups(line, resolution: float = 5.0, margin: float = 0.0):
    """``flow -> running station names`` of the dispatch optimum on ``line``'s own model (the line-up
    table a pipeline's hydraulic study gives), looked up on a grid of ``resolution`` m^3/h, with the
    MAOP and minimum suction tightened by ``margin`` kPa (the MPC's own pressure margin: a line-up
    that meets the limits only without it is one the MPC cannot run at that flow).

    Parameters
    ----------
    line : Pipeline
        The line whose own model is optimised.
    resolution : float, default 5.0
        Grid spacing in m^3/h.
    margin : float, default 0.0
        kPa the MAOP and minimum suction are tightened by.

    Returns
    -------
    callable
        flow -> tuple of running station names.
    """
    from ..dispatch import optimal

    check_positive(resolution, "resolution")
    if margin < 0:
        raise ArgumentError(f"margin: expected kPa >= 0, got {margin}")
    if margin:
        line = line.replaced(maop=line.maop - margin, min_suction=line.min_suction + margin)
    table: dict = {}

    def lineup_for(flow: float) -> tuple:
        key = round(flow / resolution) * resolution
        if key not in table:
            try:
                best = optimal(line, key).f
            except KoopocError:   # beyond what any line-up carries within the limits: run them all
                best = np.ones(line.n_stations)
            table[key] = tuple(s.name for s, f in zip(line.stations, best) if f > 0)
        return table[key]

    return lineup_for
