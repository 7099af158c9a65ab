"""What a pipeline's signals are called: the one contract between the line, its historian, the
models learned from it and the controllers that run it.

A station called ``GL`` has the speed set point ``f_GL`` (an input, Hz), the drive speed ``n_GL``
(a state of the line, Hz), the suction and discharge pressures ``Ps_GL`` and ``Pd_GL`` (kPa gauge)
and the shaft power ``power_GL`` (kW). The line has the delivery flow ``delivery_flow`` (m^3/h),
the total power ``power`` (kW), and in its state the segment flows ``Q_HS_WR``, ..., ``Q_delivery``.
The synthesized historian writes them under the tags ``GL_FREQ_SP``, ``GL_PSUC``, ``GL_PDIS`` and
``GL_KW``, ``DLV_FLOW`` and ``LINE_KW``.

Only this module builds such a name or takes one apart: a station knows its names
(:class:`StationNames`, also ``Station.names``), a set-point name gives back its station
(:func:`stations_of`), and :func:`signal` says what any name measures.

Examples
--------
>>> from koopoc.pipeline.names import StationNames, signal, stations_of
>>> gl = StationNames("GL")
>>> gl.setpoint, gl.suction, gl.discharge, gl.power
('f_GL', 'Ps_GL', 'Pd_GL', 'power_GL')
>>> signal("Pd_GL")
Signal(kind='discharge', station='GL')
>>> [s.station for s in stations_of(["f_HS", "f_GL"])]
['HS', 'GL']
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

from ..errors import ArgumentError

#: The line's delivery flow (m^3/h) and total shaft power (kW), and their historian tags.
DELIVERY_FLOW, LINE_POWER = "delivery_flow", "power"
DELIVERY_FLOW_TAG, LINE_POWER_TAG = "DLV_FLOW", "LINE_KW"

#: The kinds of signal a name can be (:func:`signal`).
SETPOINT, SPEED, SUCTION, DISCHARGE, POWER = "setpoint", "speed", "suction", "discharge", "power"
FLOW = "delivery_flow"
KINDS = (FLOW, SETPOINT, SPEED, SUCTION, DISCHARGE, POWER)

_PREFIX = {SETPOINT: "f_", SPEED: "n_", SUCTION: "Ps_", DISCHARGE: "Pd_", POWER: "power_"}
# the historian's tags, in the order the synthesizer writes a station's columns
_TAG_SUFFIX = {SETPOINT: "_FREQ_SP", SUCTION: "_PSUC", DISCHARGE: "_PDIS", POWER: "_KW"}


class Signal(NamedTuple):
    """What a name measures (:func:`signal`).

    Parameters
    ----------
    kind : str
        One of :data:`KINDS`.
    station : str or None
        The station it belongs to; None for the line's delivery flow and total power.
    """

    kind: str
    station: str | None


@dataclass(frozen=True)
class StationNames:
    """The names of one station's signals.

    Parameters
    ----------
    station : str
        The station's name, as in :class:`koopoc.pipeline.Station` (``"HS"``).

    Examples
    --------
    >>> StationNames("NB").tags
    {'NB_FREQ_SP': 'f_NB', 'NB_PSUC': 'Ps_NB', 'NB_PDIS': 'Pd_NB', 'NB_KW': 'power_NB'}
    """

    station: str

    def __post_init__(self):
        if not isinstance(self.station, str) or not self.station.strip() or self.station != self.station.strip():
            raise ArgumentError(f"station: expected a non-empty name without surrounding spaces, got {self.station!r}")

    def _name(self, kind: str) -> str:
        return _PREFIX[kind] + self.station

    @property
    def setpoint(self) -> str:
        """The speed set point, an input (Hz; 0 for a stopped station)."""
        return self._name(SETPOINT)

    @property
    def speed(self) -> str:
        """The drive speed, a state of the line (Hz)."""
        return self._name(SPEED)

    @property
    def suction(self) -> str:
        """The suction pressure (kPa gauge)."""
        return self._name(SUCTION)

    @property
    def discharge(self) -> str:
        """The discharge pressure (kPa gauge)."""
        return self._name(DISCHARGE)

    @property
    def power(self) -> str:
        """The shaft power (kW)."""
        return self._name(POWER)

    @property
    def tags(self) -> dict:
        """The historian tags the synthesizer writes for this station -> the names they carry:
        set point, suction, discharge and power, in that order."""
        return {self.station + suffix: self._name(kind) for kind, suffix in _TAG_SUFFIX.items()}


def signal(name: str) -> Signal | None:
    """What ``name`` measures (:class:`Signal`), or None when it is no name of this contract (a
    segment flow ``Q_...`` of the line's state, or a name of another model). Read by its prefix
    alone: apply it to a pipeline's names only.

    Parameters
    ----------
    name : str
        A state, input or output name.

    Returns
    -------
    Signal or None

    Examples
    --------
    >>> signal("power"), signal("power_SF")
    (Signal(kind='power', station=None), Signal(kind='power', station='SF'))
    >>> signal("Q_delivery") is None
    True
    """
    if name == DELIVERY_FLOW:
        return Signal(FLOW, None)
    if name == LINE_POWER:
        return Signal(POWER, None)
    for kind, prefix in _PREFIX.items():
        if isinstance(name, str) and name.startswith(prefix) and len(name) > len(prefix):
            return Signal(kind, name[len(prefix):])
    return None


def of_kind(names, kind: str) -> list[str]:
    """The names in ``names`` of signals of ``kind``, in their order.

    Parameters
    ----------
    names : iterable of str
        State, input or output names (the keys of a dict of them will do).
    kind : str
        One of :data:`KINDS`.

    Returns
    -------
    list of str

    Examples
    --------
    >>> of_kind(["delivery_flow", "Ps_WR", "Pd_HS", "Pd_WR"], DISCHARGE)
    ['Pd_HS', 'Pd_WR']
    """
    if kind not in KINDS:
        raise ArgumentError(f"kind: expected one of {list(KINDS)}, got {kind!r}")
    return [n for n in names if (s := signal(n)) is not None and s.kind == kind]


def stations_of(input_names, field: str = "model") -> tuple[StationNames, ...]:
    """The stations whose speed set points ``input_names`` are, in their order; a KoopocError
    naming ``field`` when one of them is not a set point.

    Parameters
    ----------
    input_names : sequence of str
        A model's or a line's inputs, ``f_<station>`` each.
    field : str
        What the names are, for the error message.

    Returns
    -------
    tuple of StationNames

    Examples
    --------
    >>> stations_of(["f_HS", "Pd_GL"])
    Traceback (most recent call last):
    ...
    koopoc.errors.ArgumentError: model: expected inputs named f_<station>, got ['f_HS', 'Pd_GL']
    """
    names = list(input_names)
    parsed = [signal(n) for n in names]
    if not all(s is not None and s.kind == SETPOINT for s in parsed):
        raise ArgumentError(f"{field}: expected inputs named f_<station>, got {names}")
    return tuple(StationNames(s.station) for s in parsed)


def setpoints(stations) -> tuple[str, ...]:
    """The set-point names of ``stations``.

    Parameters
    ----------
    stations : iterable
        Station names, :class:`StationNames`, or stations (objects with a ``name``).

    Returns
    -------
    tuple of str

    Examples
    --------
    >>> setpoints(["HS", "WR"])
    ('f_HS', 'f_WR')
    """
    return tuple(_station(s).setpoint for s in stations)


def segment_flows(stations) -> tuple[str, ...]:
    """The line's segment flows downstream of each of ``stations``: ``Q_<station>_<next>``, the last
    one ``Q_delivery`` (the delivery flow as a state).

    Parameters
    ----------
    stations : sequence
        The line's stations in order: names, :class:`StationNames` or stations.

    Returns
    -------
    tuple of str

    Examples
    --------
    >>> segment_flows(["HS", "WR", "GL"])
    ('Q_HS_WR', 'Q_WR_GL', 'Q_delivery')
    """
    ids = [_station(s).station for s in stations]
    return tuple(f"Q_{a}_{b}" for a, b in zip(ids, ids[1:])) + ("Q_delivery",)


def pressure_rows(names, origin) -> tuple[list[int], list[int]]:
    """Where in ``names`` the pressures bounded by the line's limits are: the indices of the
    discharge pressures (at most the MAOP) and of the suction pressures but the ``origin``
    station's (at least the minimum suction; the origin's is its tank's, held).

    Parameters
    ----------
    names : sequence of str
        A model's states or the line's outputs.
    origin : str, StationNames or Station
        The line's first station.

    Returns
    -------
    (list of int, list of int)
        The discharge rows and the bounded suction rows.

    Examples
    --------
    >>> pressure_rows(["delivery_flow", "Ps_HS", "Ps_WR", "Pd_HS", "Pd_WR"], origin="HS")
    ([3, 4], [2])
    """
    origin = _station(origin).station
    discharge, suction = [], []
    for i, n in enumerate(names):
        s = signal(n)
        if s is not None and s.kind == DISCHARGE:
            discharge.append(i)
        elif s is not None and s.kind == SUCTION and s.station != origin:
            suction.append(i)
    return discharge, suction


def pipeline_tags(line) -> dict:
    """The historian tags the synthesizer writes for ``line`` -> the names they carry: the delivery
    flow and total power, then each station's (:attr:`StationNames.tags`), in the order of the
    historian's columns.

    Parameters
    ----------
    line : koopoc.pipeline.Pipeline
        The line, or anything with ``stations`` that have a ``name``.

    Returns
    -------
    dict
        Tag -> model name.

    Examples
    --------
    >>> import koopoc as kp
    >>> list(pipeline_tags(kp.pipeline.Pipeline()))[:4]
    ['DLV_FLOW', 'LINE_KW', 'HS_FREQ_SP', 'HS_PSUC']
    """
    tags = {DELIVERY_FLOW_TAG: DELIVERY_FLOW, LINE_POWER_TAG: LINE_POWER}
    for st in line.stations:
        tags.update(_station(st).tags)
    return tags


def _station(station) -> StationNames:
    """``station`` as StationNames: given as such, as its name, or as a Station (its ``name``)."""
    if isinstance(station, StationNames):
        return station
    return StationNames(station if isinstance(station, str) else getattr(station, "name", station))
