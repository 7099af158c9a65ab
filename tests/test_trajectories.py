"""Tests of koopoc.data.trajectories: the Trajectories container."""
import json

import casadi as ca
import numpy as np
import pytest

import koopoc as kp
from koopoc.data.trajectories import Scaling, Trajectories
from koopoc.errors import KoopocError
from koopoc.plant import Plant


def make(n=5, T=6, nx=2, nu=1, seed=0, **kw):
    rng = np.random.default_rng(seed)
    return Trajectories(rng.normal(size=(n, T + 1, nx)), rng.normal(size=(n, T, nu)), 0.1, **kw)


def ragged(lengths=(3, 5, 1), nx=2, nu=1, **kw):
    rng = np.random.default_rng(1)
    xs = [rng.normal(size=(T + 1, nx)) for T in lengths]
    us = [rng.normal(size=(T, nu)) for T in lengths]
    return Trajectories(xs, us, 0.05, **kw)


# -- construction ------------------------------------------------------------------------------
def test_from_arrays():
    x, u = np.arange(2 * 4 * 3).reshape(2, 4, 3), np.ones((2, 3, 1), dtype=int)
    data = Trajectories(x, u, 0.1, state_names=["a", "b", "c"], state_units=["m", "m/s", "rad"],
                        angles=["c"], meta={"generator": "test", "n": np.int64(3)})
    assert (data.n_traj, len(data), data.nx, data.nu, data.dt) == (2, 2, 3, 1, 0.1)
    assert data.x.dtype == np.float64 and np.array_equal(data.x, x) and np.array_equal(data.u, u)
    assert data.lengths.tolist() == [3, 3] and data.n_samples == 6
    assert data.state_names == ("a", "b", "c") and data.input_names == ("u0",)
    assert data.state_units == ("m", "m/s", "rad") and data.input_units == ("",)
    assert data.angles == (2,) and data.meta == {"generator": "test", "n": 3}
    x[0, 0, 0] = 99.0  # stored a copy
    assert data.x[0, 0, 0] == 0.0
    with pytest.raises(ValueError):
        data.x_list[0][0, 0] = 1.0  # stored arrays are read-only
    assert "n_traj=2" in repr(data) and "T=3" in repr(data)


def test_from_lists_unequal_lengths():
    data = ragged()
    assert data.lengths.tolist() == [3, 5, 1] and data.n_samples == 9
    assert [a.shape for a in data.x_list] == [(4, 2), (6, 2), (2, 2)]
    assert [a.shape for a in data.u_list] == [(3, 1), (5, 1), (1, 1)]
    with pytest.raises(KoopocError, match="x: .*unequal lengths.*x_list"):
        data.x
    with pytest.raises(KoopocError, match="u: .*unequal lengths.*u_list"):
        data.u
    assert "T=1..5" in repr(data)


def test_nu_zero():
    data = Trajectories([np.zeros((4, 2)), np.ones((3, 2))], [np.zeros((3, 0)), np.zeros((2, 0))], 0.1)
    assert data.nu == 0 and data.input_names == () and data.u_list[1].shape == (2, 0)
    assert Trajectories(np.zeros((2, 4, 2)), None, 0.1).u.shape == (2, 3, 0)
    X, U = data.windows(2)
    assert X.shape == (3, 3, 2) and U.shape == (3, 2, 0)
    sc = data.scaling()
    assert sc.u_mean.shape == (0,) and sc.u_std.shape == (0,) and sc.x_mean.shape == (2,)


def test_from_plant():
    x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    plant = Plant(ca.vertcat(x[1], -ca.sin(x[0]) + u), 0.02, x=x, u=u, state_names=["theta", "omega"],
                  input_names=["tau"], state_units=["rad", "rad/s"], input_units=["N m"], angles=["theta"],
                  name="pend")
    X = plant.simulate([[0.1, 0.0]], np.zeros((1, 2, 1)))
    data = Trajectories.from_plant(plant, X, np.zeros((1, 2, 1)), meta={"seed": 1})
    assert data.dt == 0.02 and data.state_names == ("theta", "omega") and data.input_units == ("N m",)
    assert data.angles == (0,) and data.meta == {"plant": "pend", "seed": 1}


@pytest.mark.parametrize("x, u, kw, match", [
    (np.zeros((4, 2)), np.zeros((1, 3, 1)), {}, r"x: expected an array of shape \(n_traj, T\+1, nx\).*\(4, 2\)"),
    ([np.zeros(4)], [np.zeros((3, 1))], {}, r"x\[0\]: expected a 2-D array.*\(4,\)"),
    (np.zeros((2, 4, 2)), np.zeros((3, 3, 1)), {}, "u: expected 2 trajectories.*got 3"),
    ([np.zeros((4, 2)), np.zeros((5, 2))], [np.zeros((3, 1)), np.zeros((3, 1))], {},
     r"u\[1\]: expected len\(x\[1\]\) - 1 = 4 time steps, got 3"),
    ([np.zeros((4, 2)), np.zeros((4, 3))], [np.zeros((3, 1))] * 2, {}, r"x\[1\]: expected nx=2 .*got 3"),
    ([np.zeros((4, 2))] * 2, [np.zeros((3, 1)), np.zeros((3, 2))], {}, r"u\[1\]: expected nu=1 .*got 2"),
    (np.zeros((1, 3, 2)), np.zeros((1, 2, 1)), {"dt": 0.0}, "dt: expected a positive number, got 0.0"),
    (np.zeros((1, 3, 2)), np.zeros((1, 2, 1)), {"dt": -1}, "dt: expected a positive number"),
    (np.zeros((1, 3, 2)), np.zeros((1, 2, 1)), {"state_names": ["a"]}, "state_names: expected 2 names, got 1"),
    (np.zeros((1, 3, 2)), np.zeros((1, 2, 1)), {"state_names": ["a", "a"]}, "state_names: expected distinct"),
    (np.zeros((1, 3, 2)), np.zeros((1, 2, 1)), {"input_names": ["a", "b"]}, "input_names: expected 1 names"),
    (np.zeros((1, 3, 2)), np.zeros((1, 2, 1)), {"state_units": ["m"]}, "state_units: expected 2 names"),
    (np.zeros((1, 3, 2)), np.zeros((1, 2, 1)), {"input_units": []}, "input_units: expected 1 names, got 0"),
    (np.zeros((1, 3, 2)), np.zeros((1, 2, 1)), {"angles": [2]}, r"angles: expected state indices in \[0, 2\)"),
    (np.zeros((1, 3, 2)), np.zeros((1, 2, 1)), {"angles": ["z"]}, "angles: .*got 'z'"),
    (np.zeros((1, 3, 2)), np.zeros((1, 2, 1)), {"meta": {"f": object()}}, "meta: expected a JSON-serialisable"),
    (np.zeros((1, 3, 2)), np.zeros((1, 2, 1)), {"meta": [1]}, "meta: expected a JSON-serialisable dict, got list"),
    ([], [], {}, "x: expected at least one trajectory, got none"),
    (np.zeros((0, 3, 2)), np.zeros((0, 2, 1)), {}, "x: expected at least one trajectory"),
    ([np.zeros((0, 2))], [np.zeros((0, 1))], {}, r"x\[0\]: expected at least one sample"),
    ([[["a", "b"]]], [np.zeros((0, 1))], {}, r"x\[0\]: expected numbers"),
])
def test_validation_errors(x, u, kw, match):
    kw = {"dt": 0.1, **kw}
    with pytest.raises(KoopocError, match=match):
        Trajectories(x, u, kw.pop("dt"), **kw)


@pytest.mark.parametrize("field, arrays, match", [
    ("x", lambda x, u: (x.__setitem__((1, 2, 1), np.nan), x, u),
     r"x\[1\]: expected finite values, got nan in trajectory 1 at time index 2, column 1 \('b'\)"),
    ("u", lambda x, u: (u.__setitem__((0, 1, 0), np.inf), x, u),
     r"u\[0\]: expected finite values, got inf in trajectory 0 at time index 1, column 0 \('f'\)"),
])
def test_non_finite_names_trajectory_time_and_column(field, arrays, match):
    _, x, u = arrays(np.zeros((2, 4, 2)), np.zeros((2, 3, 1)))
    with pytest.raises(KoopocError, match=match):
        Trajectories(x, u, 0.1, state_names=["a", "b"], input_names=["f"])


# -- indexing and concatenation ----------------------------------------------------------------
def test_indexing():
    data = ragged((3, 5, 1, 2))
    x1, u1 = data[1]
    assert np.array_equal(x1, data.x_list[1]) and np.array_equal(u1, data.u_list[1])
    assert np.array_equal(data[-1][0], data.x_list[3])
    sub = data[1:3]
    assert isinstance(sub, Trajectories) and sub.lengths.tolist() == [5, 1]
    assert data[np.array([3, 0])].lengths.tolist() == [2, 3]
    assert data[[True, False, False, True]].lengths.tolist() == [3, 2]
    assert sub.dt == data.dt and sub.state_names == data.state_names
    assert [len(u) for _, u in data] == [3, 5, 1, 2]
    with pytest.raises(KoopocError, match="index: expected a trajectory index in"):
        data[4]
    with pytest.raises(IndexError):
        data[-5]
    with pytest.raises(KoopocError, match="index: expected a selection of at least one"):
        data[2:2]
    with pytest.raises(KoopocError, match="index: expected a boolean mask of shape"):
        data[np.array([True, False])]


def test_concatenate():
    a, b = make(n=2, meta={"g": 1}), make(n=3, T=4, seed=1, meta={"g": 1})
    c = Trajectories.concatenate([a, b])
    assert c.lengths.tolist() == [6, 6, 4, 4, 4] and c.meta == {"g": 1}
    assert np.array_equal(c.x_list[2], b.x_list[0])
    assert Trajectories.concatenate([a, make(meta={"g": 2})]).meta == {"parts": [{"g": 1}, {"g": 2}]}
    with pytest.raises(KoopocError, match=r"parts\[1\].dt: expected 0.1"):
        Trajectories.concatenate([a, ragged()])
    with pytest.raises(KoopocError, match=r"parts\[1\].nx: expected 2"):
        Trajectories.concatenate([a, make(nx=3)])
    with pytest.raises(KoopocError, match=r"parts\[1\].state_names"):
        Trajectories.concatenate([a, make(state_names=["p", "q"])])
    with pytest.raises(KoopocError, match="parts: expected a non-empty sequence"):
        Trajectories.concatenate([])


# -- split, windows, scaling -------------------------------------------------------------------
def _ids(part):
    return [int(x[0, 0]) for x in part.x_list]


def test_split_by_trajectory():
    x = np.zeros((20, 3, 1)) + np.arange(20)[:, None, None]  # trajectory i has x = i everywhere
    data = Trajectories(x, np.zeros((20, 2, 1)), 0.1)
    parts = data.split((0.8, 0.1, 0.1), seed=3)
    assert [p.n_traj for p in parts] == [16, 2, 2]
    ids = [_ids(p) for p in parts]
    assert sorted(sum(ids, [])) == list(range(20))  # disjoint and covering
    for p in parts:  # never within a trajectory
        assert all(np.all(xi == xi[0, 0]) and len(xi) == 3 for xi in p.x_list)
    assert [_ids(p) for p in data.split((0.8, 0.1, 0.1), seed=3)] == ids
    assert [_ids(p) for p in data.split((0.8, 0.1, 0.1), seed=4)] != ids
    assert [p.n_traj for p in data.split((0.5, 0.5))] == [10, 10]
    assert [p.n_traj for p in data[:7].split((1 / 3, 1 / 3, 1 / 3))] == [3, 2, 2]


@pytest.mark.parametrize("fractions, match", [
    ((0.5, 0.4), "fractions: expected positive numbers summing to 1"),
    ((1.2, -0.2), "fractions: expected positive numbers summing to 1"),
    ((0.98, 0.01, 0.01), "fractions: .*each part needs at least one trajectory"),
])
def test_split_errors(fractions, match):
    with pytest.raises(KoopocError, match=match):
        make(n=10).split(fractions)


def test_windows_by_hand():
    x0 = np.arange(5.0)[:, None] * [1, 10]  # T = 4
    x1 = 100 + np.arange(3.0)[:, None] * [1, 10]  # T = 2
    x2 = np.array([[7.0, 7.0], [8.0, 8.0]])  # T = 1: shorter than a window of 2, skipped
    data = Trajectories([x0, x1, x2], [np.arange(4.0)[:, None], 50 + np.arange(2.0)[:, None], [[9.0]]], 0.1)
    X, U = data.windows(2)
    assert X.shape == (4, 3, 2) and U.shape == (4, 2, 1)  # 3 windows in x0, 1 in x1
    expect_X = [x0[0:3], x0[1:4], x0[2:5], x1[0:3]]
    expect_U = [[[0], [1]], [[1], [2]], [[2], [3]], [[50], [51]]]
    assert np.array_equal(X, expect_X) and np.array_equal(U, expect_U)
    X, U = data.windows(1, stride=2)
    assert np.array_equal(X, [x0[0:2], x0[2:4], x1[0:2], x2]) and np.array_equal(U[:, 0, 0], [0, 2, 50, 9])
    with pytest.raises(KoopocError, match="steps: expected at most the longest trajectory's 4 transitions"):
        data.windows(5)
    with pytest.raises(KoopocError, match="steps: expected a positive integer"):
        data.windows(0)
    with pytest.raises(KoopocError, match="stride: expected a positive integer"):
        data.windows(1, stride=1.5)


def test_scaling_against_numpy():
    data = ragged((3, 5, 1), nx=3, nu=2)
    X, U = np.concatenate(data.x_list), np.concatenate(data.u_list)
    sc = data.scaling()
    assert isinstance(sc, Scaling)
    np.testing.assert_allclose(sc.x_mean, X.mean(0))
    np.testing.assert_allclose(sc.x_std, X.std(0))
    np.testing.assert_allclose(sc.u_mean, U.mean(0))
    np.testing.assert_allclose(sc.u_std, U.std(0))
    assert np.array_equal(sc.x_min, X.min(0)) and np.array_equal(sc.x_max, X.max(0))
    assert np.array_equal(sc.u_min, U.min(0)) and np.array_equal(sc.u_max, U.max(0))
    back = Scaling.from_dict(json.loads(json.dumps(sc.to_dict())))
    assert all(np.array_equal(getattr(back, k), getattr(sc, k)) for k in sc.to_dict())
    with pytest.raises(Exception):
        sc.x_mean = np.zeros(3)  # frozen
    with pytest.raises(KoopocError, match="scaling: expected a dict with keys"):
        Scaling.from_dict({"x_mean": [0.0]})


def test_scaling_constant_channel_has_unit_std():
    x = np.zeros((2, 4, 2))
    x[..., 0] = 0.1  # constant (its float std may be ~1e-17, not exactly 0)
    x[1, :, 1] = 1.0
    sc = Trajectories(x, np.full((2, 3, 1), 3.0), 0.1).scaling()
    assert sc.x_std[0] == 1.0 and sc.u_std[0] == 1.0 and sc.x_std[1] == 0.5


# -- files -------------------------------------------------------------------------------------
@pytest.mark.parametrize("factory", [make, ragged])
@pytest.mark.parametrize("suffix", ["", ".npz", ".json"])
def test_save_load_round_trip(tmp_path, factory, suffix):
    data = factory(state_names=["p", "q"], state_units=["m", "m/s"], angles=[1],
                   meta={"generator": "random", "params": {"amp": 0.5}, "rejected": np.int64(2)})
    npz, js = data.save(tmp_path / f"d{suffix}")
    assert npz == tmp_path / "d.npz" and js == tmp_path / "d.json" and npz.exists() and js.exists()
    back = Trajectories.load(tmp_path / f"d{suffix}")
    assert back.lengths.tolist() == data.lengths.tolist() and back.dt == data.dt
    assert all(np.array_equal(a, b) for a, b in zip(back.x_list, data.x_list))
    assert all(np.array_equal(a, b) for a, b in zip(back.u_list, data.u_list))
    assert (back.state_names, back.input_names) == (data.state_names, data.input_names)
    assert (back.state_units, back.input_units, back.angles) == (data.state_units, data.input_units, (1,))
    assert back.meta == {"generator": "random", "params": {"amp": 0.5}, "rejected": 2}
    header = json.loads(js.read_text())
    assert header["format_version"] == 1 and "koopoc_version" in header


def test_save_load_nu_zero(tmp_path):
    data = Trajectories([np.ones((3, 2)), np.zeros((5, 2))], None, 0.1)
    data.save(tmp_path / "z")
    back = Trajectories.load(tmp_path / "z")
    assert back.nu == 0 and back.lengths.tolist() == [2, 4]


def test_load_errors(tmp_path):
    with pytest.raises(KoopocError, match="missing.json"):
        Trajectories.load(tmp_path / "missing")
    make().save(tmp_path / "d")
    (tmp_path / "d.npz").write_bytes(b"not a zip file")
    with pytest.raises(KoopocError, match=r"d\.npz: could not read"):
        Trajectories.load(tmp_path / "d")
    make().save(tmp_path / "e")
    (tmp_path / "e.json").write_text("{broken")
    with pytest.raises(KoopocError, match=r"e\.json: could not read"):
        Trajectories.load(tmp_path / "e")
    make().save(tmp_path / "f")
    header = json.loads((tmp_path / "f.json").read_text())
    (tmp_path / "f.json").write_text(json.dumps({**header, "format_version": 99}))
    with pytest.raises(KoopocError, match=r"f\.json: expected format .* version 1, got .*99"):
        Trajectories.load(tmp_path / "f")
    make().save(tmp_path / "g")
    (tmp_path / "g.json").write_text(json.dumps({**header, "nx": 3}))
    with pytest.raises(KoopocError, match=r"g\.npz: invalid trajectory data"):
        Trajectories.load(tmp_path / "g")
    np.savez(tmp_path / "h.npz", x=np.array([{"a": 1}], dtype=object), u=np.zeros(1), lengths=np.zeros(1))
    (tmp_path / "h.json").write_text(json.dumps(header))
    with pytest.raises(KoopocError, match=r"h\.npz: could not read"):  # would need pickle
        Trajectories.load(tmp_path / "h")


# -- CSV ---------------------------------------------------------------------------------------
@pytest.mark.parametrize("nu", [0, 2])
def test_csv_round_trip_exact(tmp_path, nu):
    data = ragged((3, 5, 1), nu=nu, state_names=["p", "q"])
    data.to_csv(tmp_path / "d.csv")
    back = Trajectories.from_csv(tmp_path / "d.csv", states=["p", "q"], inputs=data.input_names)
    assert back.dt == data.dt and back.lengths.tolist() == [3, 5, 1]
    assert all(np.array_equal(a, b) for a, b in zip(back.x_list, data.x_list))
    assert all(np.array_equal(a, b) for a, b in zip(back.u_list, data.u_list))
    assert back.input_names == data.input_names and back.meta["trajectory_ids"] == [0, 1, 2]


CSV = """run,time,pos,vel,force
a,0.0,1.0,0.0,0.5
a,0.5,1.1,0.2,0.4
a,1.0,1.3,0.1,
b,2.0,5.0,1.0,1.5
b,2.5,5.5,1.0,
"""


def test_csv_custom_columns(tmp_path):
    (tmp_path / "d.csv").write_text(CSV)
    data = Trajectories.from_csv(tmp_path / "d.csv", trajectory="run", time="time", states=["pos", "vel"],
                                 inputs=["force"])
    assert data.dt == 0.5 and data.lengths.tolist() == [2, 1] and data.meta["trajectory_ids"] == ["a", "b"]
    assert np.array_equal(data.x_list[1], [[5.0, 1.0], [5.5, 1.0]])
    assert np.array_equal(data.u_list[0], [[0.5], [0.4]])
    kw = dict(trajectory="run", time="time", states=["pos", "vel"], inputs=["force"])
    assert Trajectories.from_csv(tmp_path / "d.csv", dt=0.5, **kw).dt == 0.5
    with pytest.raises(KoopocError, match="column 'time', row 1 .*0.25 as in the given dt"):
        Trajectories.from_csv(tmp_path / "d.csv", dt=0.25, **kw)


@pytest.mark.parametrize("edit, match", [
    (lambda s: s.replace("force", "f"), r"expected column 'force', got columns"),
    (lambda s: s.replace("a,1.0,", "a,1.2,"), r"column 'time', row 2 \(trajectory 'a'\): expected uniform"),
    (lambda s: s.replace("b,2.5", "b,2.7"),
     r"column 'time', row 4 \(trajectory 'b'\): expected uniform time steps of 0.5 as in the first step of "
     r"trajectory 'a', got a step of 0.7"),
    (lambda s: s.replace("a,0.5,1.1", "a,0.5,"), r"column 'pos', row 1: expected a number, got NaN"),
    (lambda s: s.replace("a,0.5,1.1,0.2,0.4", "a,0.5,1.1,0.2,"),
     r"column 'force', row 1: expected a number \(only the last row.*got NaN"),
    (lambda s: s.replace("1.3,0.1", "1.3,oops"), r"column 'vel', row 2: expected a number, got 'oops'"),
    (lambda s: s.replace("b,2.0", ",2.0"), r"column 'run': expected at least one row, each with an id"),
    (lambda s: s.splitlines()[0], r"no rows \(empty data\)"),
])
def test_csv_errors(tmp_path, edit, match):
    (tmp_path / "d.csv").write_text(edit(CSV))
    with pytest.raises(KoopocError, match=match):
        Trajectories.from_csv(tmp_path / "d.csv", trajectory="run", time="time", states=["pos", "vel"],
                              inputs=["force"])


def test_csv_missing_file(tmp_path):
    with pytest.raises(KoopocError, match="nope.csv: could not read CSV"):
        Trajectories.from_csv(tmp_path / "nope.csv", states=["x0"], inputs=[])


def test_the_reflected_image_is_what_a_symmetric_plant_produces():
    plant = kp.plants.CartPole(dt=0.05)
    data = kp.data.random_excitation(plant, 3, 10, x0_low=[-0.5, -1, -3, -3], x0_high=[0.5, 1, 3, 3], seed=0)
    image = data.reflected([-1, -1, -1, -1], [-1])
    for x, u in zip(image.x_list, image.u_list):       # the cart-pole run from the negated start and force
        np.testing.assert_allclose(plant.simulate(x[0], u), x, rtol=0, atol=1e-12)
    assert image.state_names == data.state_names and image.angles == data.angles
    with pytest.raises(kp.KoopocError, match="state_signs"):
        data.reflected([-1, 0.5, 1, 1], [1])
    with pytest.raises(kp.KoopocError, match="input_signs"):
        data.reflected([1, 1, 1, 1], [1, 1])
