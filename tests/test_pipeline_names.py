"""koopoc.pipeline.names: the station and tag naming every part of the pipeline reads."""
import pytest

import koopoc as kp
from koopoc.pipeline import names
from koopoc.pipeline.names import StationNames, Signal


@pytest.fixture(scope="module")
def line():
    return kp.pipeline.Pipeline()


def test_a_station_knows_its_names():
    gl = StationNames("GL")
    assert (gl.setpoint, gl.speed, gl.suction, gl.discharge, gl.power) == ("f_GL", "n_GL", "Ps_GL", "Pd_GL", "power_GL")
    # the historian's columns come in this order: the synthesizer's frames and the cache keys depend on it
    assert list(gl.tags.items()) == [("GL_FREQ_SP", "f_GL"), ("GL_PSUC", "Ps_GL"), ("GL_PDIS", "Pd_GL"),
                                     ("GL_KW", "power_GL")]


@pytest.mark.parametrize("bad", ["", " HS", "HS ", None, 3])
def test_a_station_needs_a_plain_name(bad):
    with pytest.raises(kp.KoopocError, match=r"station: expected a non-empty name without surrounding spaces, got"):
        StationNames(bad)


def test_the_line_is_named_by_the_contract(line):
    named = [st.names for st in line.stations]
    assert line.input_names == tuple(names.setpoints(line.stations)) == tuple(s.setpoint for s in named)
    assert line.state_names == (("Q_HS_WR", "Q_WR_GL", "Q_GL_NB", "Q_NB_SF", "Q_delivery")
                                + tuple(s.suction for s in named[1:]) + tuple(s.speed for s in named))
    assert line.output_names[0] == names.DELIVERY_FLOW and line.output_names[-1] == names.LINE_POWER
    assert names.of_kind(line.output_names, names.DISCHARGE) == [s.discharge for s in named]
    assert names.of_kind(line.output_names, names.SUCTION) == [s.suction for s in named]
    assert names.of_kind(line.output_names, names.POWER) == [s.power for s in named] + ["power"]


def test_every_name_says_what_it_measures(line):
    for st in line.stations:
        n = st.names
        assert names.signal(n.setpoint) == Signal(names.SETPOINT, st.name)
        assert names.signal(n.speed) == Signal(names.SPEED, st.name)
        assert names.signal(n.suction) == Signal(names.SUCTION, st.name)
        assert names.signal(n.discharge) == Signal(names.DISCHARGE, st.name)
        assert names.signal(n.power) == Signal(names.POWER, st.name)
    assert names.signal("delivery_flow") == Signal(names.FLOW, None)
    assert names.signal("power") == Signal(names.POWER, None)
    assert [names.signal(n) for n in ("Q_HS_WR", "Q_delivery", "Pd_", "x", "")] == [None] * 5
    with pytest.raises(kp.KoopocError, match=r"kind: expected one of \['delivery_flow', 'setpoint'"):
        names.of_kind(line.output_names, "pressure")


def test_stations_come_back_from_set_points():
    assert names.stations_of(("f_HS", "f_WR_2")) == (StationNames("HS"), StationNames("WR_2"))
    with pytest.raises(kp.KoopocError, match=r"^models: expected inputs named f_<station>, got \['f_A', 'u'\]$"):
        names.stations_of(["f_A", "u"], "models")


def test_the_bounded_pressures_leave_the_origin_out(line):
    discharge, suction = names.pressure_rows(line.output_names, origin=line.stations[0])
    assert [line.output_names[i] for i in discharge] == ["Pd_HS", "Pd_WR", "Pd_GL", "Pd_NB", "Pd_SF"]
    assert [line.output_names[i] for i in suction] == ["Ps_WR", "Ps_GL", "Ps_NB", "Ps_SF"]
    # a model's states: the origin is whichever station is named, not the first suction listed
    assert names.pressure_rows(["delivery_flow", "Ps_NB", "Pd_GL"], origin="HS") == ([2], [1])
    assert names.pressure_rows(["Ps_HS", "Pd_HS"], origin=StationNames("HS")) == ([1], [])


def test_the_historian_tags_cover_every_output_and_set_point(line):
    tags = names.pipeline_tags(line)
    assert list(tags)[:2] == ["DLV_FLOW", "LINE_KW"]
    assert sorted(tags.values()) == sorted(set(line.output_names) | set(line.input_names))
    assert kp.pipeline.pipeline_tags is names.pipeline_tags
