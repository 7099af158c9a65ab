"""The Koopman MPC exported as C: compiled with the system compiler, run in a closed loop on the
Dubins car beside the Python controller, the same input to 1e-8, with input bounds active in some
steps; what cannot be exported is refused; the command line."""
import json
import shutil

import numpy as np
import pytest

import koopoc as kp
from koopoc.app.cli import main
from koopoc.mpc.export_c import CController, build

needs_cc = pytest.mark.skipif(shutil.which("cc") is None or shutil.which("make") is None,
                              reason="no C compiler (cc) or make on PATH: the exported folder cannot be built here")
STEPS, N, DT = 200, 20, 0.01
Q, R = np.diag([100.0, 100.0, 10.0, 10.0]), np.diag([1e-2, 1e-2])


@pytest.fixture(scope="module")
def car_edmd():
    """Polynomial(2) EDMD of the Dubins car from random excitation: 14 lifted states."""
    plant = kp.plants.DubinsCar(dt=DT)
    data = kp.data.random_excitation(plant, 20, 100, x0_low=[-1, -1, -np.pi, 0.0], x0_high=[1, 1, np.pi, 1.0],
                                     u_low=[-1, -1], u_high=[1, 1], seed=0)
    return kp.EDMD(kp.dictionaries.Polynomial(2)).fit(data)


def circle(steps, radius=2.0, speed=1.0):
    """A circle at 1 m/s turning at 0.5 rad/s, heading along it from (0, 0): the car, starting
    there at rest, must speed up at the bound first, then tracks inside the bounds."""
    t = np.arange(steps + N + 1) * DT
    turn = speed / radius * t
    return np.column_stack([radius * (np.cos(turn) - 1.0), radius * np.sin(turn), turn + np.pi / 2,
                            np.full_like(t, speed)])


X0 = [0.0, 0.0, np.pi / 2, 0.0]


def closed_loop(mpc, folder, x0, ref, u_ref=None, glitch=None):
    """The C controller drives the car; the Python one is asked at the same states (as measured:
    ``glitch(k, x)``, when given). Returns both inputs and both controllers' successes."""
    plant = kp.plants.DubinsCar(dt=DT)
    u_ref = np.zeros((len(ref), 2)) if u_ref is None else u_ref
    mpc.reset()
    x, U_c, U_py, ok_c, ok_py = np.asarray(x0, float), [], [], [], []
    with CController(folder) as c:
        for k in range(STEPS):
            measured = x if glitch is None else glitch(k, x)
            window, u_window = ref[k: k + N + 1], u_ref[k: k + N]
            U_c.append(c(measured, window, u_window))
            ok_c.append(c.stats.success)
            U_py.append(mpc(measured, window, u_window))
            ok_py.append(mpc.stats.success)
            x = plant.step(x, U_c[-1])
    return np.array(U_c), np.array(U_py), np.array(ok_c), np.array(ok_py)


@needs_cc
@pytest.mark.parametrize("daqp_setup", ["once", "every_step"])
def test_the_c_controller_gives_the_python_inputs_with_bounds_active(car_edmd, tmp_path, daqp_setup):
    mpc = kp.KoopmanMPC(car_edmd, N, Q=Q, R=R, u_min=[-1.0, -1.0], u_max=[1.0, 1.0])
    folder = build(kp.export_c(mpc, tmp_path / "c", daqp_setup=daqp_setup))
    assert (folder / "libkoopman_mpc.a").is_file()
    U_c, U_py, ok_c, ok_py = closed_loop(mpc, folder, X0, circle(STEPS))
    assert ok_c.all() and ok_py.all()
    np.testing.assert_allclose(U_c, U_py, rtol=0, atol=1e-8)
    at_bound = np.isclose(np.abs(U_py), 1.0, rtol=0, atol=1e-9).any(axis=1)
    assert 0 < at_bound.sum() < STEPS        # the bounds bind in some steps, not in all


@needs_cc
def test_the_warm_start_gives_the_cold_starts_inputs_in_fewer_iterations(car_edmd, tmp_path):
    """daqp's warm start (the last solved step's working set) against the cold start: the same
    inputs, to rounding, and fewer active-set iterations over a closed loop whose speed bound binds
    for many steps on end."""
    mpc = kp.KoopmanMPC(car_edmd, N, Q=Q, R=R, u_min=[-1.0, -1.0], u_max=[1.0, 1.0])
    runs = {}
    for warm in (True, False):
        folder = build(kp.export_c(mpc, tmp_path / f"warm-{warm}", name=f"warm_{int(warm)}", warm_start=warm))
        assert json.loads((folder / "export.json").read_text())["warm_start"] is warm
        plant, x, U, iterations = kp.plants.DubinsCar(dt=DT), np.asarray(X0, float), [], []
        ref = circle(STEPS)
        with CController(folder) as c:
            for k in range(STEPS):
                U.append(c(x, ref[k: k + N + 1]))
                assert c.stats.success
                iterations.append(c.stats.iterations)
                x = plant.step(x, U[-1])
        runs[warm] = np.array(U), np.array(iterations)
    np.testing.assert_allclose(runs[True][0], runs[False][0], rtol=0, atol=1e-9)
    assert (runs[False][1] >= 1).all()
    assert runs[True][1].sum() < runs[False][1].sum()


@needs_cc
def test_rate_bounds_soft_state_bounds_move_blocks_and_fallbacks_match(car_edmd, tmp_path):
    """Input rate bounds and weight, soft state bounds with one slack per bound, blocked inputs,
    the shifted warm start and the blocks' plan in C as in Python. A speed measured far past hard
    bounds for three steps makes those QPs infeasible: both controllers apply their plans
    shifted, and take up again after."""
    common = {"u_min": [-1.0, -1.0], "u_max": [1.0, 1.0], "du_max": [0.05, 0.05], "R_delta": np.diag([0.1, 0.1]),
              "move_blocks": [2, 3, 5, 10]}
    soft = kp.KoopmanMPC(car_edmd, N, Q=Q, R=R, x_min=[-3, -3, -np.inf, -0.2], x_max=[3, 3, np.inf, 0.8],
                         slack="per_bound", **common)
    folder = build(kp.export_c(soft, tmp_path / "soft", name="soft_mpc"))
    U_c, U_py, ok_c, ok_py = closed_loop(soft, folder, X0, circle(STEPS))
    assert ok_c.all() and ok_py.all()
    np.testing.assert_allclose(U_c, U_py, rtol=0, atol=1e-8)
    rates = np.abs(np.diff(U_py, axis=0))
    assert np.isclose(rates, 0.05, rtol=0, atol=1e-9).any()       # the rate bound binds

    hard = kp.KoopmanMPC(car_edmd, N, Q=Q, R=R, x_min=[-3, -3, -np.inf, -0.5], x_max=[3, 3, np.inf, 1.5],
                         state_constraints="hard", **common)
    folder = build(kp.export_c(hard, tmp_path / "hard", name="hard_mpc"))
    too_fast = lambda k, x: np.array([x[0], x[1], x[2], 3.0]) if 100 <= k < 103 else x
    U_c, U_py, ok_c, ok_py = closed_loop(hard, folder, X0, circle(STEPS), glitch=too_fast)
    np.testing.assert_array_equal(ok_c, ok_py)
    assert not ok_py[100:103].any() and ok_py[:100].all() and ok_py[103:].all()
    np.testing.assert_allclose(U_c, U_py, rtol=0, atol=1e-8)


@needs_cc
@pytest.mark.slow
def test_the_shipped_deep_koopman_model_as_c(tmp_path):
    """The shipped linear Deep Koopman model (34 lifted states, an 80-80 network lift) under the
    dubins problem's weights, with input bounds: the same inputs over 200 closed-loop steps."""
    model = kp.load("models/dubins")
    mpc = kp.KoopmanMPC(model, N, Q=Q, R=R, u_min=[-2.0, -2.0], u_max=[2.0, 2.0])
    folder = build(kp.export_c(mpc, tmp_path / "deep"))
    U_c, U_py, ok_c, ok_py = closed_loop(mpc, folder, [0.2, -0.1, 1.0, 0.0], circle(STEPS))
    assert ok_c.all() and ok_py.all()
    np.testing.assert_allclose(U_c, U_py, rtol=0, atol=1e-8)
    at_bound = np.isclose(np.abs(U_py), 2.0, rtol=0, atol=1e-9).any(axis=1)
    assert 0 < at_bound.sum() < STEPS


def test_what_cannot_be_exported_is_refused_with_the_reason(car_edmd, tmp_path):
    data = kp.data.random_excitation(kp.plants.DubinsCar(dt=DT), 5, 50, x0_low=-1, x0_high=1, u_low=[-1, -1],
                                     u_high=[1, 1], seed=1)
    bilinear = kp.EDMD(kp.dictionaries.Polynomial(1), input_form="bilinear").fit(data)
    cases = [
        (kp.KoopmanMPC(bilinear, 5, Q=Q, R=R), "its model is bilinear"),
        (kp.KoopmanMPC(car_edmd, 5, Q=Q, R=R, qp_form="structured"), "qp_form='structured'"),
        (kp.KoopmanMPC(car_edmd, 5, Q=Q, R=R, solver="qpoases"), "solver='qpoases'"),
        (kp.KoopmanMPC(car_edmd, 5, Q=Q, R=R, prediction="relifted"), "prediction='relifted'"),
        ("not a controller", "expected a koopoc KoopmanMPC, got str"),
    ]
    for mpc, why in cases:
        with pytest.raises(kp.KoopocError, match=f"controller: cannot export as C: .*{why}"):
            kp.export_c(mpc, tmp_path / "refused")
    assert not (tmp_path / "refused").exists()
    mpc = kp.KoopmanMPC(car_edmd, 5, Q=Q, R=R)
    with pytest.raises(kp.KoopocError, match="name: expected a C prefix .* got 'Koopman-MPC'"):
        kp.export_c(mpc, tmp_path / "c", name="Koopman-MPC")
    with pytest.raises(kp.KoopocError, match="daqp_setup: expected one of"):
        kp.export_c(mpc, tmp_path / "c", daqp_setup="sometimes")
    with pytest.raises(kp.KoopocError, match="warm_start: daqp_setup='every_step' runs CasADi's daqp interface"):
        kp.export_c(mpc, tmp_path / "c", daqp_setup="every_step", warm_start=True)
    with pytest.raises(kp.KoopocError, match="warm_start: expected True, False or None, got 1"):
        kp.export_c(mpc, tmp_path / "c", warm_start=1)
    tuned = kp.KoopmanMPC(car_edmd, 5, Q=Q, R=R, solver_options={"daqp": {}})
    with pytest.raises(kp.KoopocError, match="daqp_setup: 'once' runs daqp with its default settings"):
        kp.export_c(tuned, tmp_path / "c")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("mine")
    with pytest.raises(kp.KoopocError, match="other files"):
        kp.export_c(mpc, tmp_path / "other")
    assert (tmp_path / "other" / "notes.txt").read_text() == "mine"


def test_the_folder_and_its_manifest(car_edmd, tmp_path):
    mpc = kp.KoopmanMPC(car_edmd, N, Q=Q, R=R, u_min=[-1.0, -1.0], u_max=[1.0, 1.0])
    folder = kp.export_c(mpc, tmp_path / "c", name="car")
    names = {p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file()}
    assert {"car.h", "car.c", "car_casadi.c", "car_casadi.h", "example.c", "Makefile", "README.md", "export.json",
            "daqp/lib/libdaqpstat.a", "daqp/include/daqp/api.h", "daqp/LICENSE"} <= names
    manifest = json.loads((folder / "export.json").read_text())
    # 14 = the monomials of degree 1 and 2 in 4 states; 40 = 20 steps of 2 inputs, each bounded
    assert manifest["sizes"] == {"nx": 4, "nu": 2, "k": 14, "horizon": N, "n_z": 40, "n_blocks": N,
                                 "qp_constraints": 40}
    assert set(manifest["sha256"]) == names - {"export.json"}
    header = (folder / "car.h").read_text()
    for symbol in ("car_t *car_init(const double *u_previous)", "int car_step(car_t *mpc", "void car_free(car_t *mpc)",
                   "#define CAR_HORIZON 20", "#define CAR_NU 2"):
        assert symbol in header
    (folder / "stale.o").write_text("from an earlier build")
    kp.export_c(mpc, folder, name="car")      # an earlier export is replaced whole
    assert not (folder / "stale.o").exists() and (folder / "car.h").is_file()


def test_command_line(tmp_path, capsys):
    out = tmp_path / "dubins-c"
    assert main(["export-c", "models/dubins", "--problem", "dubins", "--out", str(out)]) == 0
    assert "exported:" in capsys.readouterr().out
    manifest = json.loads((out / "export.json").read_text())
    assert manifest["controller"]["model_kind"] == "deep_koopman" and manifest["sizes"]["k"] == 34
    assert manifest["warm_start"] is True
    cold = tmp_path / "dubins-c-cold"
    assert main(["export-c", "models/dubins", "--problem", "dubins", "--cold-start", "--out", str(cold)]) == 0
    assert json.loads((cold / "export.json").read_text())["warm_start"] is False
    capsys.readouterr()
    for argv, message in [
        (["export-c", "models/dubins", "--out", str(tmp_path / "a")], "--problem: models/dubins is a model folder"),
        (["export-c", "models/dubins-controller", "--out", str(tmp_path / "b")], "its model is bilinear"),
        (["export-c", "models/dubins-controller", "--problem", "dubins", "--out", str(tmp_path / "b")],
         "is a controller folder"),
        (["export-c", "models/dubins", "--problem", "dubins", "--name", "9lives", "--out", str(tmp_path / "c")],
         "name: expected a C prefix"),
        (["export-c", "models/dubins", "--problem", "dubins", "--daqp-setup", "every_step", "--cold-start", "--out",
          str(tmp_path / "d")], None),
    ]:
        if message is None:     # --cold-start beside every_step asks for what that setup does anyway
            assert main(argv) == 0
            capsys.readouterr()
            continue
        assert main(argv) == 2
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and message in err, err
