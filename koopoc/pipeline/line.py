"""A liquid pipeline with pump stations in series, each driven by a variable-frequency drive.

The thesis's industrial case (section 3.3): a 16-inch (0.406 m outside, 0.387 m inside diameter)
crude/NGL line of about 1060 m^3/h capacity with five stations HS, WR, GL, NB and SF. The real SCADA
data is not public; this lumped model stands in for the line. Its parts and their sources:

- **Pump head** from the affinity laws (Karassik et al., *Pump Handbook*, 4th ed., ch. 2):
  ``H = H0 (n/n0)^2 - k Q^2``, with the shut-off head ``H0`` and ``k`` from the data-sheet rated
  point (rated flow and head at the rated frequency n0).
- **Pump efficiency** a parabola through the best-efficiency point, which moves with speed as the
  affinity laws say (``Q_bep(n) = Q_bep n/n0``): ``eta = eta_bep r (2 - r)``, ``r = Q/Q_bep(n)``;
  shaft power ``rho g Q H / (eta eta_drive)``, which with this curve stays finite at zero flow.
- **A stopped station** (speed below half its minimum) is bypassed through its check-valve line,
  with a small loss ``k_bypass Q^2``; it draws no power.
- **Drives**: each VFD follows its speed set point as a first-order lag (``drive_time_constant``).
- **Pipe friction** by Darcy-Weisbach with the Swamee-Jain friction factor (Swamee & Jain, J. Hydraul.
  Div. ASCE 102, 1976), ``hf = f(Re) L/D v|v|/(2g)``.
- **Line pack**: each segment's flow has inertia ``L / (g A)`` (the rigid-column momentum equation);
  each intermediate station's suction node stores ``g A L / a^2`` per metre of head for half of each
  adjacent segment (the lumped form of the water-hammer continuity equation; Wylie & Streeter, *Fluid
  Transients in Systems*, 1993, ch. 2), with ``a`` the pressure-wave speed (about 1000 m/s for
  crude in a steel line). A step of an upstream station's speed reaches the delivery flow over tens
  of minutes (the line pack between fills or drains) while each segment's own flow settles within
  seconds; a step of the last station reaches it at once.
- **Boundaries**: the origin tank holds HS's suction pressure, the delivery terminal holds its back
  pressure.

State (14): the five segment flows (m^3/h; the last one is the delivery flow), the suction pressures
of WR, GL, NB and SF (kPa gauge), and the five drive speeds (Hz). Input (5): the speed set points
(Hz), 0 for a stopped station, else within [f_min, f_max] of the station. :meth:`Pipeline.outputs`
gives what a historian records: delivery flow, every station's suction and discharge pressure, each
station's power and the total (kW).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..errors import ArgumentError, as_array, check_positive
from ..plant import Plant
from .names import DELIVERY_FLOW, LINE_POWER, StationNames, segment_flows

G = 9.81


@dataclass(frozen=True)
class Station:
    """One pump station: its pump's data-sheet curve at the rated frequency, its drive's range, and
    its elevation (m above datum).

    ``rated_flow`` (m^3/h) and ``rated_head`` (m) are the best-efficiency point at ``rated_frequency``;
    ``shutoff_head`` (m) the head at zero flow there.

    Parameters
    ----------
    name : str
        The station's name (``f_<name>``, ``Ps_<name>``, ``Pd_<name>`` in the state and outputs).
    shutoff_head : float
        Head at zero flow and the rated frequency, m.
    rated_flow, rated_head : float
        The best-efficiency point at the rated frequency, m^3/h and m.
    best_efficiency : float
        The pump's efficiency there (0..1).
    elevation : float
        m above datum.
    f_min, f_max : float, default 36.0 and 60.0
        The drive's speed range, Hz.
    rated_frequency : float, default 60.0
        Hz of the data-sheet curve.
    """

    name: str
    shutoff_head: float
    rated_flow: float
    rated_head: float
    best_efficiency: float
    elevation: float
    f_min: float = 36.0
    f_max: float = 60.0
    rated_frequency: float = 60.0

    def __post_init__(self):
        for field in ("shutoff_head", "rated_flow", "rated_head", "best_efficiency", "f_min", "f_max",
                      "rated_frequency"):
            check_positive(getattr(self, field), f"Station {self.name}: {field}")
        if not self.rated_head < self.shutoff_head:
            raise ArgumentError(f"Station {self.name}: rated_head must be below shutoff_head "
                                f"({self.shutoff_head} m), got {self.rated_head} m")
        if not self.best_efficiency <= 1:
            raise ArgumentError(f"Station {self.name}: best_efficiency must be <= 1, got {self.best_efficiency}")
        if not self.f_min < self.f_max:
            raise ArgumentError(f"Station {self.name}: f_min must be below f_max ({self.f_max} Hz), got {self.f_min}")

    @property
    def names(self) -> StationNames:
        """The names of this station's set point, speed, pressures and power."""
        return StationNames(self.name)

    @property
    def k(self) -> float:
        """The curve's flow coefficient in m / (m^3/s)^2."""
        return (self.shutoff_head - self.rated_head) / (self.rated_flow / 3600.0) ** 2


@dataclass(frozen=True)
class Segment:
    """A pipe segment downstream of a station: its length (m) and the elevation (m) of its end.

    Parameters
    ----------
    length : float
        m.
    end_elevation : float
        m above datum at the segment's end.
    """

    length: float
    end_elevation: float

    def __post_init__(self):
        check_positive(self.length, "Segment: length")


# A plausible line for the thesis's description: stations sized for the segment each one drives.
STATIONS = (
    Station("HS", shutoff_head=1270.0, rated_flow=1000.0, rated_head=970.0, best_efficiency=0.84, elevation=650.0),
    Station("WR", shutoff_head=1040.0, rated_flow=950.0, rated_head=810.0, best_efficiency=0.82, elevation=672.0),
    Station("GL", shutoff_head=1360.0, rated_flow=1050.0, rated_head=1010.0, best_efficiency=0.86, elevation=655.0),
    Station("NB", shutoff_head=960.0, rated_flow=900.0, rated_head=750.0, best_efficiency=0.80, elevation=690.0),
    Station("SF", shutoff_head=1070.0, rated_flow=1000.0, rated_head=820.0, best_efficiency=0.83, elevation=668.0),
)
SEGMENTS = (Segment(62e3, 672.0), Segment(55e3, 655.0), Segment(68e3, 690.0), Segment(50e3, 668.0),
            Segment(60e3, 660.0))


class Pipeline(Plant):
    """Pump stations in series on one line (see the module docstring for the model).

    Parameters
    ----------
    dt : float
        Sampling time in seconds (the historian's 1 s by default).
    stations, segments : sequences of Station and Segment, same length
        Segment i runs from station i's discharge to station i+1's suction (the last one to the
        delivery terminal).
    diameter, roughness : float
        Inside diameter and absolute roughness, m.
    density, viscosity : float
        kg/m^3 and kinematic m^2/s.
    wave_speed : float
        Pressure-wave speed, m/s (line pack).
    origin_pressure, delivery_pressure : float
        The origin tank's pressure at the first suction and the terminal's back pressure, kPa.
    drive_time_constant : float
        Seconds for a drive to cover 63 % of a speed set-point step.
    bypass_loss : float
        Head lost through a stopped station's bypass at 1000 m^3/h, m.
    maop, min_suction : float
        Maximum allowable operating pressure at every discharge and the lowest allowed suction, kPa.
    integrator : {"rk4", "cvodes"}, default "rk4"
        As for :class:`koopoc.Plant`.
    substeps : int, default 2
        RK4 steps per sampling interval.
    name : str, default "pipeline"
        The plant's name.

    Examples
    --------
    >>> import koopoc as kp
    >>> line = kp.pipeline.Pipeline()
    >>> x = line.steady_state([55.0] * 5)
    >>> round(float(line.outputs(x)["delivery_flow"]))
    967
    """

    def __init__(self, dt: float = 1.0, *, stations=STATIONS, segments=SEGMENTS, diameter: float = 0.387,
                 roughness: float = 4.5e-5, density: float = 850.0, viscosity: float = 6e-6,
                 wave_speed: float = 1000.0, origin_pressure: float = 500.0, delivery_pressure: float = 300.0,
                 drive_time_constant: float = 4.0, bypass_loss: float = 4.0, maop: float = 9930.0,
                 min_suction: float = 300.0, integrator: str = "rk4", substeps: int = 2, name: str = "pipeline"):
        stations, segments = tuple(stations), tuple(segments)
        if not stations or len(stations) != len(segments):
            raise ArgumentError(f"segments: expected one segment downstream of each of the {len(stations)} "
                                f"stations, got {len(segments)}")
        for value, field in ((diameter, "diameter"), (roughness, "roughness"), (density, "density"),
                             (viscosity, "viscosity"), (wave_speed, "wave_speed"),
                             (drive_time_constant, "drive_time_constant"), (bypass_loss, "bypass_loss"),
                             (maop, "maop")):
            check_positive(value, field)
        self.stations, self.segments = stations, segments
        self.params = dict(diameter=diameter, roughness=roughness, density=density, viscosity=viscosity,
                           wave_speed=wave_speed, origin_pressure=origin_pressure,
                           delivery_pressure=delivery_pressure, drive_time_constant=drive_time_constant,
                           bypass_loss=bypass_loss, maop=maop, min_suction=min_suction)
        self.maop, self.min_suction = float(maop), float(min_suction)
        self.area = math.pi * diameter**2 / 4
        self._kpa_per_m = density * G / 1e3
        n = len(stations)
        self.n_stations = n
        x, u = ca.SX.sym("x", 3 * n - 1), ca.SX.sym("u", n)
        flows = x[:n] / 3600.0
        speeds = x[2 * n - 1:]
        heads = self._node_heads(x)
        area = self.area
        qdot, hdot = [], []
        for i, (seg, st) in enumerate(zip(segments, stations)):
            gain = self.pump_head(st, speeds[i], flows[i])
            drop = heads[i] + gain - heads[i + 1] - self.friction_head(seg.length, flows[i])
            qdot.append(G * area / seg.length * drop * 3600.0)
        self.capacitance = np.array([G * area * (segments[j - 1].length + segments[j].length) / 2 / wave_speed**2
                                     for j in range(1, n)])     # m^3 stored per metre of head at each suction node
        for j in range(1, n):
            hdot.append((flows[j - 1] - flows[j]) / self.capacitance[j - 1] * self._kpa_per_m)
        sdot = [(u[i] - speeds[i]) / drive_time_constant for i in range(n)]
        xdot = ca.vertcat(*qdot, *hdot, *sdot)
        named = [st.names for st in stations]
        state_names = (list(segment_flows(named)) + [s.suction for s in named[1:]]
                       + [s.speed for s in named])
        inf = [math.inf] * (2 * n - 1)
        super().__init__(xdot, dt, x=x, u=u, state_names=state_names, input_names=[s.setpoint for s in named],
                         state_units=["m3/h"] * n + ["kPa"] * (n - 1) + ["Hz"] * n,
                         input_units=["Hz"] * n, u_min=[0.0] * n, u_max=[s.f_max for s in stations],
                         x_min=[-m for m in inf] + [0.0] * n, x_max=inf + [s.f_max for s in stations],
                         integrator=integrator, substeps=substeps, name=name)
        self.output_names = ((DELIVERY_FLOW,) + tuple(s.suction for s in named)
                             + tuple(s.discharge for s in named) + tuple(s.power for s in named)
                             + (LINE_POWER,))
        self.output_units = ("m3/h",) + ("kPa",) * (2 * n) + ("kW",) * (n + 1)
        self.h = ca.Function("h", [x], [self._outputs(x)], ["x"], ["y"])
        self._imbalance = None  # head_imbalance on numbers, built on first use
        self.flow_index = n - 1  # the delivery flow in the state
        self.speed_slice = slice(2 * n - 1, 3 * n - 1)  # the drive speeds in the state

    # -- the hydraulics, usable on numbers and CasADi expressions alike ----------------------------
    def friction_head(self, length, flow):
        """Darcy-Weisbach head loss (m) over ``length`` at ``flow`` (m^3/s), signed with the flow.

        Parameters
        ----------
        length : float
            m.
        flow : float or casadi expression
            m^3/s.
        """
        p = self.params
        speed = flow / self.area
        magnitude = ca.sqrt(speed**2 + 1e-8)  # |v| kept smooth at zero flow
        reynolds = magnitude * p["diameter"] / p["viscosity"]
        factor = 0.25 / ca.log10(p["roughness"] / (3.7 * p["diameter"]) + 5.74 / reynolds**0.9) ** 2
        return factor * length / p["diameter"] * speed * magnitude / (2 * G)

    def pump_head(self, station: Station, speed, flow):
        """Head (m) across a station at drive ``speed`` (Hz) and ``flow`` (m^3/s): the pump's
        affinity-law curve while it runs, the bypass loss once stopped.

        Parameters
        ----------
        station : Station
            The station.
        speed : float or casadi expression
            Hz.
        flow : float or casadi expression
            m^3/s.
        """
        ratio = speed / station.rated_frequency
        running = station.shutoff_head * ratio**2 - station.k * flow**2
        bypass = -self.params["bypass_loss"] * flow * ca.fabs(flow) / (1000 / 3600) ** 2
        return ca.if_else(speed >= station.f_min / 2, running, bypass)

    def pump_power(self, station: Station, speed, flow):
        """Shaft power (kW) drawn at drive ``speed`` and ``flow`` (m^3/s); 0 for a stopped station.
        ``rho g Q H / eta`` with ``eta = eta_bep r (2 - r)`` simplifies to the expression below, finite
        at zero flow; a 0.95 drive-and-motor efficiency on top.

        Parameters
        ----------
        station : Station
            The station.
        speed : float or casadi expression
            Hz.
        flow : float or casadi expression
            m^3/s.
        """
        running = speed >= station.f_min / 2
        ratio = ca.fmax(speed, station.f_min / 2) / station.rated_frequency  # the stopped branch stays finite
        bep_flow = station.rated_flow / 3600.0 * ratio
        head = station.shutoff_head * ratio**2 - station.k * flow**2
        power = self.params["density"] * G * head * bep_flow**2 / (station.best_efficiency * (2 * bep_flow - flow))
        power = power / 0.95 / 1e3
        return ca.if_else(running, power, 0.0)

    def _node_heads(self, x):
        """Piezometric heads (m) at every suction node and at the delivery terminal."""
        n, st, seg = self.n_stations, self.stations, self.segments
        origin = st[0].elevation + self.params["origin_pressure"] / self._kpa_per_m
        inner = [st[j].elevation + x[n + j - 1] / self._kpa_per_m for j in range(1, n)]
        delivery = seg[-1].end_elevation + self.params["delivery_pressure"] / self._kpa_per_m
        return [origin, *inner, delivery]

    def _outputs(self, x):
        n = self.n_stations
        flows, speeds = x[:n] / 3600.0, x[2 * n - 1:]
        suction = ca.vertcat(self.params["origin_pressure"], x[n:2 * n - 1])
        gains = ca.vertcat(*[self.pump_head(st, speeds[i], flows[i]) for i, st in enumerate(self.stations)])
        power = ca.vertcat(*[self.pump_power(st, speeds[i], flows[i]) for i, st in enumerate(self.stations)])
        return ca.vertcat(x[n - 1], suction, suction + gains * self._kpa_per_m, power, ca.sum1(power))

    # -- numeric interface ---------------------------------------------------------------------
    def outputs(self, x) -> dict:
        """What the historian records at state ``x`` (nx,) or states (T, nx): a dict of the
        :attr:`output_names` to floats or (T,) arrays.

        Parameters
        ----------
        x : array_like, shape (nx,) or (T, nx)
            State(s).

        Returns
        -------
        dict
        """
        X = self._state_rows(x)
        Y = np.asarray(self.h.map(X.shape[0])(X.T)).T
        single = np.ndim(x) == 1
        return {name: float(Y[0, i]) if single else Y[:, i] for i, name in enumerate(self.output_names)}

    def line_pack(self, x):
        """The volume (m^3) the line holds by its pressure at state ``x`` (nx,) or states (T, nx):
        each suction node's capacitance times its pressure head above gauge zero. Its rate of change
        is the first segment's flow less the delivery flow (continuity), so a change of line-up that
        raises the pressures along the line stores oil that the delivery has not yet seen.

        Parameters
        ----------
        x : array_like, shape (nx,) or (T, nx)
            State(s).
        """
        n = self.n_stations
        pack = self._state_rows(x)[:, n:2 * n - 1] / self._kpa_per_m @ self.capacitance
        return float(pack[0]) if np.ndim(x) == 1 else pack

    def _state_rows(self, x) -> np.ndarray:
        """``x`` (nx,) or (T, nx) as checked rows (T, nx)."""
        X = np.atleast_2d(as_array(x, "x"))
        if X.shape[1] != self.nx:
            raise ArgumentError(f"x: expected {self.nx} states per row, got shape {X.shape}")
        return X

    def check_speeds(self, f, field: str = "f") -> np.ndarray:
        """``f`` (n_stations,) checked: each 0 (stopped) or within its station's [f_min, f_max].

        Parameters
        ----------
        f : array_like, shape (n_stations,)
            Speed set points, Hz.
        field : str, default "f"
            The name error messages give.

        Returns
        -------
        ndarray
        """
        f = as_array(f, field, (self.n_stations,))
        for st, value in zip(self.stations, f):
            if value != 0 and not st.f_min <= value <= st.f_max:
                raise ArgumentError(f"{field}: station {st.name} must run within [{st.f_min}, {st.f_max}] Hz "
                                    f"or be stopped (0), got {value} Hz")
        return f

    def steady_heads(self, f, flow):
        """Piezometric heads (m) at every suction node and the terminal, and every station's head
        gain, when each segment carries ``flow`` (m^3/h) at speeds ``f``: numbers or CasADi
        expressions. The terminal's head from this recursion equals its held head only at the
        equilibrium flow (see :meth:`steady_state`).

        Parameters
        ----------
        f : array_like, shape (n_stations,)
            Speed set points, Hz (0 = stopped).
        flow : float
            m^3/s.
        """
        q = flow / 3600.0
        heads, gains = [self._node_heads(ca.DM.zeros(self.nx))[0]], []
        for st, seg, speed in zip(self.stations, self.segments, [f[i] for i in range(self.n_stations)]):
            gains.append(self.pump_head(st, speed, q))
            heads.append(heads[-1] + gains[-1] - self.friction_head(seg.length, q))
        return heads, gains

    def head_imbalance(self, f, flow):
        """The terminal's head from :meth:`steady_heads` minus its held head (m); zero at equilibrium,
        decreasing in ``flow``. A CasADi expression for symbolic ``f`` or ``flow``; for numbers, a
        float from one call of the same expression built once as a Function (the root searches of
        :meth:`steady_state` and the dispatch call it thousands of times).

        Parameters
        ----------
        f : array_like, shape (n_stations,)
            Speed set points, Hz (0 = stopped).
        flow : float
            m^3/h, as :meth:`steady_heads` takes it.
        """
        if isinstance(f, (ca.SX, ca.MX)) or isinstance(flow, (ca.SX, ca.MX)):
            heads, _ = self.steady_heads(f, flow)
            return heads[-1] - self._node_heads(ca.DM.zeros(self.nx))[-1]
        if self._imbalance is None:
            fs, qs = ca.SX.sym("f", self.n_stations), ca.SX.sym("flow")
            self._imbalance = ca.Function("head_imbalance", [fs, qs], [self.head_imbalance(fs, qs)])
        return float(self._imbalance(np.reshape(np.asarray(f, dtype=float), -1), float(flow)))

    def steady_state(self, f) -> np.ndarray:
        """The equilibrium state at speed set points ``f`` (Hz; 0 = stopped): every segment carries
        the same flow, the one at which the stations' heads balance friction and elevation.

        Parameters
        ----------
        f : array_like, shape (n_stations,)
            Speed set points, Hz (0 = stopped).

        Returns
        -------
        ndarray, shape (nx,)
        """
        from scipy.optimize import brentq

        f = self.check_speeds(f)
        imbalance = lambda q: float(self.head_imbalance(f, q))
        if imbalance(0.0) <= 0:
            raise ArgumentError(f"f: at speeds {f.tolist()} Hz the stations cannot lift the line against its "
                                "elevation and terminal pressure: no forward flow")
        upper = 1000.0
        while imbalance(upper) > 0:
            upper *= 2
        flow = brentq(imbalance, 0.0, upper, xtol=1e-10)
        heads, _ = self.steady_heads(f, flow)
        n = self.n_stations
        suction = [(float(heads[j]) - self.stations[j].elevation) * self._kpa_per_m for j in range(1, n)]
        return np.concatenate([np.full(n, flow), suction, f])

    def with_dt(self, dt: float) -> "Pipeline":
        """The same line sampled at another interval.

        Parameters
        ----------
        dt : float
            Seconds.

        Returns
        -------
        Pipeline
        """
        return self.replaced(dt=dt)

    def replaced(self, *, dt: float | None = None, substeps: int | None = None, **params) -> "Pipeline":
        """The same line with another sampling time, RK4 substeps, or parameters (``maop=...``).

        Parameters
        ----------
        dt : float, optional
            Seconds.
        substeps : int, optional
            RK4 steps per sampling interval.
        **params
            Constructor parameters to change (``maop=...``).

        Returns
        -------
        Pipeline
        """
        return Pipeline(self.dt if dt is None else dt, stations=self.stations, segments=self.segments,
                        integrator=self.integrator, substeps=self.substeps if substeps is None else substeps,
                        name=self.name, **dict(self.params, **params))
