"""DeepKoopman export: CasADi lift/decode parity with torch (float64), generated C code, the model
folder (save/load, corrupt files), and serving a saved model with torch unavailable."""
import fractions
import json
import shutil
import subprocess
import sys
import textwrap

import casadi as ca
import numpy as np
import pytest
import torch

import koopoc as kp


@pytest.fixture(scope="module")
def dubins():
    data = kp.data.dubins_bezier(n_traj=4, n_points=100, seed=0)
    return data.split((0.75, 0.25), seed=0)


@pytest.fixture(scope="module")
def models(dubins):
    """Briefly trained models of both lift forms (the Dubins heading enters as sin, cos)."""
    train, val = dubins
    kw = dict(num_real=2, num_complex_pairs=2, widths=(16, 16))
    return {"state": kp.DeepKoopman(4, 2, activation="relu", **kw).fit(train, val, epochs=3),
            "thesis": kp.DeepKoopman(4, 2, activation="elu", include_state=False, **kw).fit(train, val, epochs=3),
            "tanh": kp.DeepKoopman(4, 2, activation="tanh", stable=True, **kw).fit(train, val, epochs=3)}


def random_states(n=1000, seed=0):
    rng = np.random.default_rng(seed)
    return rng.uniform([-2, -2, -2 * np.pi, 0], [2, 2, 2 * np.pi, 3], size=(n, 4))


@pytest.mark.parametrize("name", ["state", "thesis", "tanh"])
@pytest.mark.parametrize("symbolic", ["MX", "SX"])
def test_casadi_lift_and_decode_match_torch_in_float64(models, name, symbolic):
    model = models[name]
    assert model.net.angles == (2,)                      # taken from the data: theta
    lifted = model.to_lifted(symbolic=symbolic)
    net = model.torch_module(torch.float64)
    X = random_states()
    with torch.no_grad():
        Y = net.encode(torch.as_tensor(X)).numpy()
        Xd = net.decode(torch.as_tensor(Y)).numpy()
    np.testing.assert_allclose(lifted.lift(X), Y, rtol=0, atol=1e-9 * max(1, np.abs(Y).max()))
    np.testing.assert_allclose(lifted.decode(Y), Xd, rtol=0, atol=1e-9 * max(1, np.abs(Xd).max()))
    assert lifted.kind == "deep_koopman"
    np.testing.assert_allclose(lifted.A, model.A, rtol=0, atol=0)
    np.testing.assert_allclose(lifted.B, model.B, rtol=0, atol=0)


def test_lifted_prediction_equals_the_torch_prediction(models, dubins):
    _, val = dubins
    x0, U = val.x[:, 0], val.u[:, :30]
    for model in models.values():
        np.testing.assert_allclose(model.to_lifted().predict(x0, U), model.predict(x0, U), rtol=0, atol=1e-9)


def test_to_casadi_gives_the_lifted_models_dict(models):
    d = models["state"].to_casadi()
    assert isinstance(d["lift"], ca.Function) and d["lift"].size1_out(0) == models["state"].k
    np.testing.assert_allclose(np.asarray(d["C"]), models["state"].C)
    assert models["thesis"].to_casadi()["C"] is None


def test_generated_c_code_of_the_lift_compiles_and_agrees(models, tmp_path):
    lift = models["state"].to_lifted().lift_function
    cg = ca.CodeGenerator("deep_lift.c")
    cg.add(lift)
    cg.generate(str(tmp_path) + "/")
    so = tmp_path / "deep_lift.so"
    subprocess.run(["gcc", "-shared", "-fPIC", "-O1", str(tmp_path / "deep_lift.c"), "-o", str(so), "-lm"],
                   check=True, capture_output=True)
    compiled = ca.external("lift", str(so))
    for x in random_states(50, seed=1):
        np.testing.assert_allclose(np.asarray(compiled(x)), np.asarray(lift(x)), rtol=0, atol=1e-12)


def test_save_and_load_restore_the_torch_model_and_the_lifted_one(models, dubins, tmp_path):
    _, val = dubins
    x0, U = val.x[0, 0], val.u[0, :25]
    for name, model in models.items():
        folder = model.save(tmp_path / name)
        assert sorted(p.name for p in folder.iterdir()) == sorted(
            ("model.json", "matrices.npz", "config.json", "weights.pt", "scaling.json", "history.json"))
        assert sorted(json.loads((folder / "model.json").read_text())["files"]) == sorted(
            ("matrices.npz", "config.json", "weights.pt", "scaling.json", "history.json"))
        back = kp.DeepKoopman.load(folder)
        np.testing.assert_array_equal(back.predict(x0, U), model.predict(x0, U))
        assert back.history == json.loads(json.dumps(model.history)) and back.config == model.config
        np.testing.assert_array_equal(back.scaling.x_std, model.scaling.x_std)
        lifted = kp.load(folder)
        assert lifted.kind == "deep_koopman" and lifted.angles == (2,)
        np.testing.assert_allclose(lifted.predict(x0, U), model.predict(x0, U), rtol=0, atol=1e-9)


def test_refitted_models_round_trip(models, dubins, tmp_path):
    train, val = dubins
    for model, kw in ((models["state"], {"keep_eigen_form": False}), (models["thesis"], {"readout": True})):
        new = model.refit(train, **kw)
        back = kp.DeepKoopman.load(new.save(tmp_path / str(len(kw))))
        np.testing.assert_allclose(back.A, new.A, atol=0)
        assert (back.C is None) == (new.C is None)
        np.testing.assert_allclose(kp.load(tmp_path / str(len(kw))).predict(val.x[0, 0], val.u[0, :10]),
                                   new.predict(val.x[0, 0], val.u[0, :10]), atol=1e-9)


@pytest.fixture()
def saved(models, tmp_path):
    folder = models["state"].save(tmp_path / "m")
    return folder


@pytest.mark.parametrize("damage, file", [
    (lambda f: (f / "config.json").write_text("{not json"), "config.json"),
    (lambda f: (f / "config.json").unlink(), "config.json"),
    (lambda f: (f / "weights.pt").write_bytes((f / "weights.pt").read_bytes()[:200]), "weights.pt"),
    (lambda f: (f / "weights.pt").unlink(), "weights.pt"),
    (lambda f: (f / "scaling.json").write_text("[]"), "scaling.json"),
    (lambda f: (f / "history.json").write_text("{"), "history.json"),
])
def test_corrupt_folders_raise_naming_the_file(saved, damage, file):
    damage(saved)
    with pytest.raises(kp.KoopocError, match=file):
        kp.DeepKoopman.load(saved)


def test_incompatible_weights_and_settings_raise(saved, models, tmp_path):
    other = kp.DeepKoopman(4, 2, num_real=3, num_complex_pairs=0, widths=(5,))
    other.fit(kp.data.dubins_bezier(n_traj=2, n_points=30, seed=1), epochs=1)
    other_folder = other.save(tmp_path / "other")
    shutil.copy(other_folder / "weights.pt", saved / "weights.pt")
    with pytest.raises(kp.KoopocError, match="weights.pt: changed since the model was saved"):
        kp.DeepKoopman.load(saved)
    _rehash(saved)     # past the hash check (an edit made to look consistent), the contents are checked
    with pytest.raises(kp.KoopocError, match="weights.pt: incompatible"):
        kp.DeepKoopman.load(saved)
    cfg = json.loads((other_folder / "config.json").read_text())
    cfg["settings"]["activation"] = "swish"
    (other_folder / "config.json").write_text(json.dumps(cfg))
    _rehash(other_folder)
    with pytest.raises(kp.KoopocError, match="config.json"):
        kp.DeepKoopman.load(other_folder)
    other.save(other_folder)
    torch.save({"x": torch.zeros(2)}, other_folder / "weights.pt")
    _rehash(other_folder)
    with pytest.raises(kp.KoopocError, match="weights.pt: incompatible"):
        kp.DeepKoopman.load(other_folder)
    torch.save({"x": fractions.Fraction(1, 3)}, other_folder / "weights.pt")   # not plain tensors:
    _rehash(other_folder)
    with pytest.raises(kp.KoopocError, match="weights.pt: corrupt or not a weights file"):  # refused
        kp.DeepKoopman.load(other_folder)


def test_saved_model_serves_without_torch(models, dubins, tmp_path):
    _, val = dubins
    x0, U = val.x[0, 0], val.u[0, :40]
    for name in ("state", "thesis"):
        folder = models[name].save(tmp_path / name)
        np.save(tmp_path / f"{name}_expected.npy", models[name].predict(x0, U))
    np.save(tmp_path / "x0.npy", x0)
    np.save(tmp_path / "U.npy", U)
    script = textwrap.dedent(f"""
        import sys
        sys.modules["torch"] = None          # any import of torch now fails
        import numpy as np, koopoc as kp
        base = {str(tmp_path)!r}
        x0, U = np.load(base + "/x0.npy"), np.load(base + "/U.npy")
        for name in ("state", "thesis"):
            model = kp.load(base + "/" + name)
            err = np.abs(model.predict(x0, U) - np.load(base + "/" + name + "_expected.npy")).max()
            assert err < 1e-9, (name, err)
        try:
            kp.DeepKoopman
        except ImportError:
            print("torch-free ok")
    """)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "torch-free ok" in out.stdout


def test_import_koopoc_does_not_import_torch():
    out = subprocess.run([sys.executable, "-c", "import sys; sys.modules['torch'] = None; import koopoc; "
                          "import koopoc.koopman; print('ok')"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0 and "ok" in out.stdout, out.stderr


def test_numpy_evaluation_of_the_export_reproduces_the_training_loss(models, dubins):
    """koopoc.koopman.evaluate.koopman_loss (numpy, any LiftedModel) on the exported model gives the
    deep model's own unregularised eq. 3.26 figure: the two share the conventions."""
    from koopoc.koopman import evaluate

    _, val = dubins
    for model in models.values():
        mine = model.loss_terms(val, num_shifts=7, num_shifts_middle=5, a2=0.1)
        theirs = evaluate.koopman_loss(model.to_lifted(), val, num_shifts=7, num_shifts_middle=5, a2=0.1)
        for term in ("recon", "pred", "lin", "inf"):
            assert theirs[term] == pytest.approx(mine[term], rel=1e-9, abs=1e-14), term
        assert theirs["total"] == pytest.approx(mine["unregularised"], rel=1e-9)


@pytest.fixture(scope="module")
def unseen(dubins):
    """A lift blind to the Dubins car's position and periodic in its heading."""
    return kp.DeepKoopman(4, 2, num_real=2, num_complex_pairs=2, widths=(16, 16), activation="elu",
                          ignorable=("x", "y"), periodic_angles=True).fit(dubins[0], epochs=2)


@pytest.mark.parametrize("name", ["state", "thesis", "tanh", "unseen"])
def test_the_numpy_lift_and_its_jacobian_match_the_casadi_lift(models, unseen, name):
    lifted = (unseen if name == "unseen" else models[name]).to_lifted()
    network, X = lifted.lift_network, random_states(40)
    assert network is not None and (network.nx, network.k) == (lifted.nx, lifted.k)
    expected = lifted.lift(X)
    np.testing.assert_allclose(network.lift(X), expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.stack([network.lift_one(x) for x in X]), expected, rtol=0, atol=1e-12)
    x = ca.SX.sym("x", 4)
    jac = ca.Function("lift_jacobian", [x], [ca.jacobian(lifted.lift_function.expand()(x), x)])
    Y, J = network.jacobian(X)
    np.testing.assert_allclose(Y, expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(J, np.stack([np.asarray(jac(xi)) for xi in X]), rtol=0, atol=1e-10)


def test_the_numpy_lift_is_saved_with_the_model(models, tmp_path):
    lifted = models["state"].to_lifted()
    back = kp.load(lifted.save(tmp_path / "m"))
    X = random_states(5)
    np.testing.assert_array_equal(back.lift_network.lift(X), lifted.lift_network.lift(X))
    data = kp.data.dubins_bezier(n_traj=2, n_points=30, seed=0)
    edmd = kp.EDMD(kp.dictionaries.Polynomial(2)).fit(data)
    assert edmd.lift_network is None and kp.load(edmd.save(tmp_path / "e")).lift_network is None
    with pytest.raises(kp.KoopocError, match="lift_network"):
        kp.LiftedModel(edmd.lift_function, edmd.decode_function, edmd.A, edmd.B, edmd.C, dt=edmd.dt,
                       lift_network=lifted.lift_network)
    other = models["tanh"].to_lifted()          # the right sizes, another function
    with pytest.raises(kp.KoopocError, match="same function"):
        kp.LiftedModel(lifted.lift_function, lifted.decode_function, lifted.A, lifted.B, lifted.C, dt=lifted.dt,
                       lift_network=other.lift_network)


def test_a_damaged_numpy_lift_is_refused():
    from koopoc.koopman.network import DenseLift

    with pytest.raises(kp.KoopocError, match="encoder_states"):
        DenseLift([np.ones((2, 1))], [np.zeros(2)], "tanh", [0.0], [2.0], [3], [], True)
    with pytest.raises(kp.KoopocError, match="weights"):
        DenseLift([np.ones((2, 3))], [np.zeros(2)], "tanh", [0.0], [2.0], [0], [], True)


def _rehash(folder):
    """Record the folder's current files in model.json, as an attacker who edits them would."""
    from koopoc.files import sha256

    header = json.loads((folder / "model.json").read_text())
    header["files"] = {name: sha256(folder / name) for name in header["files"]}
    (folder / "model.json").write_text(json.dumps(header))


def _edit_json(folder, name, change):
    data = json.loads((folder / name).read_text())
    change(data)
    (folder / name).write_text(json.dumps(data))


@pytest.mark.parametrize("edit, words", [
    (lambda f: _edit_json(f, "config.json", lambda c: c.update(dt=-1)), "dt: expected a positive"),
    (lambda f: _edit_json(f, "config.json", lambda c: c.update(state_names=["x", "y"])), "state_names: expected 4"),
    (lambda f: _edit_json(f, "scaling.json", lambda c: c.update(x_std=[0.0] * len(c["x_std"]))), "x_std: expected positive"),
    (lambda f: _edit_json(f, "scaling.json", lambda c: c.update(u_mean=[float("nan")] * len(c["u_mean"]))), "finite"),
    (lambda f: torch.save({}, f / "weights.pt"), "state_dict of tensors.*empty"),
    (lambda f: torch.save(7, f / "weights.pt"), "state_dict of tensors"),
    (lambda f: torch.save({k: v * float("nan") if v.is_floating_point() else v for k, v in
                           torch.load(f / "weights.pt", weights_only=True).items()}, f / "weights.pt"), "finite weights"),
])
def test_a_consistently_edited_folder_with_bad_contents_is_refused(saved, edit, words):
    edit(saved)
    with pytest.raises(kp.KoopocError, match="changed since the model was saved"):
        kp.DeepKoopman.load(saved)       # the hashes catch the edit first ...
    _rehash(saved)
    with pytest.raises(kp.KoopocError, match=words):
        kp.DeepKoopman.load(saved)       # ... and a folder rehashed to match is still checked
