"""Property-based checks over the public entry points: whatever the input, the outcome is a valid
result or a KoopocError, never another exception."""
import json
import math

import numpy as np
import pandas as pd
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import koopoc as kp
from koopoc.app.cli import build_parser

FAST = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture,
                                                                        HealthCheck.too_slow])

numbers = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64), st.integers(-10**6, 10**6),
                    st.complex_numbers(max_magnitude=10), st.text(max_size=3), st.none(), st.booleans())
shapes = st.lists(st.integers(0, 4), min_size=0, max_size=3)


def arrays(draw_shape):
    return draw_shape.flatmap(lambda shape: st.lists(numbers, min_size=math.prod(shape), max_size=math.prod(shape))
                              .map(lambda v: np.array(v, dtype=object).reshape(shape) if shape else
                                   (v[0] if v else 0.0)))


def valid_or_koopoc_error(fn, *args, **kw):
    try:
        return fn(*args, **kw)
    except kp.KoopocError:
        return None


@FAST
@given(x=arrays(shapes), u=arrays(shapes), dt=numbers)
def test_trajectories(x, u, dt):
    data = valid_or_koopoc_error(kp.Trajectories, x, u, dt=dt)
    if data is not None:
        assert data.dt > 0 and all(np.isfinite(xi).all() for xi in data.x_list)


@FAST
@given(x=arrays(shapes), u=arrays(shapes))
def test_plant_step(x, u):
    out = valid_or_koopoc_error(kp.plants.DubinsCar().step, x, u)
    if out is not None:
        assert out.shape == (4,) and np.isfinite(out).all()


@pytest.fixture(scope="module")
def controllers():
    model = kp.load("models/dubins")
    plant = kp.plants.DubinsCar(dt=0.01)
    weights = dict(Q=[100, 100, 10, 10], R=[1e-2, 1e-2])
    return (kp.KoopmanMPC(model, horizon=5, u_min=[-2, -2], u_max=[2, 2], **weights),
            kp.NMPC(plant, horizon=5, **weights))


@FAST
@given(x=arrays(shapes), ref=arrays(st.sampled_from([[6, 4], [6, 6], [2, 4], [6], []])), which=st.integers(0, 1))
def test_controller_calls(controllers, x, ref, which):
    u = valid_or_koopoc_error(controllers[which], x, ref)
    if u is not None:
        assert np.shape(u) == (2,) and np.isfinite(u).all()


@pytest.fixture(scope="module")
def saved(tmp_path_factory):
    import casadi as ca

    x, y = ca.SX.sym("x", 1), ca.SX.sym("y", 2)
    model = kp.LiftedModel(ca.Function("lift", [x], [ca.vertcat(x, x ** 2)]), ca.Function("decode", [y], [y[0]]),
                           A=[[0.9, 0.1], [0, 0.8]], B=[[1.0], [0.0]], C=[[1.0, 0.0]], dt=0.1)
    folder = model.save(tmp_path_factory.mktemp("m") / "m")
    return folder, (folder / "model.json").read_text()


json_values = st.recursive(st.one_of(st.none(), st.booleans(), st.integers(-5, 5), st.floats(allow_nan=False),
                                     st.text(max_size=4)),
                           lambda inner: st.one_of(st.lists(inner, max_size=3),
                                                   st.dictionaries(st.text(max_size=4), inner, max_size=3)),
                           max_leaves=6)


@FAST
@given(field=st.sampled_from(["format", "format_version", "kind", "dt", "nx", "nu", "k", "state_names",
                              "input_names", "angles", "lift", "decode", "info", "files"]), value=json_values)
def test_load_with_a_mutated_header(saved, field, value):
    folder, original = saved
    header = json.loads(original)
    header[field] = value
    (folder / "model.json").write_text(json.dumps(header))
    try:
        model = valid_or_koopoc_error(kp.load, folder)
        if model is not None:
            assert model.predict([0.5], [[0.0]]).shape == (2, 1)
    finally:
        (folder / "model.json").write_text(original)


@FAST
@given(cells=st.lists(st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=5),
                                st.sampled_from(["I/O Timeout", "", "nan", " 1.5 "])), min_size=8, max_size=8),
       times=st.lists(st.one_of(st.datetimes(min_value=pd.Timestamp("2000-01-01").to_pydatetime(),
                                             max_value=pd.Timestamp("2100-01-01").to_pydatetime())
                                .map(lambda t: t.isoformat() + "Z"), st.text(max_size=6)), min_size=0, max_size=3),
       zone=st.sampled_from([None, "UTC", "Europe/Berlin"]))
def test_historian_read_on_generated_frames(cells, times, zone):
    t = pd.Timestamp("2026-01-01T00:00:00Z") + pd.to_timedelta(np.arange(40), unit="s")
    frame = pd.DataFrame({"time": t.strftime("%Y-%m-%dT%H:%M:%SZ"), "Q": np.arange(40.0), "F": np.ones(40)})
    frame = frame.astype(object)
    for i, value in enumerate(cells):
        frame.loc[3 + 4 * i, "Q" if i % 2 else "F"] = value
    for i, value in enumerate(times):
        frame.loc[7 * i + 1, "time"] = value
    data = valid_or_koopoc_error(kp.data.historian.read, frame, states=["Q"], inputs=["F"], time_zone=zone,
                                 min_steps=2, stuck_after=None)
    if data is not None:
        assert all(np.isfinite(x).all() for x in data.x_list)


@FAST
@given(argv=st.lists(st.one_of(st.sampled_from(["run", "nmpc", "dubins", "cartpole", "--horizon", "--out", "-5",
                                                "1e9", "inf", "nan", "--controllers", "0", "advise", "--now",
                                                "--model", "x", "--study", "../a", "sweep", "--workers", "data",
                                                "excitation", "--n-traj", "train", "--interval"]),
                                st.text(max_size=4)), max_size=6))
def test_the_argument_parser(argv):
    parser = build_parser()
    try:
        parser.parse_args(argv)
    except SystemExit as exc:     # argparse's way out: usage errors are code 2, --help is 0
        assert exc.code in (0, 2)
