"""LiftedModel: prediction against a hand rollout, save/load, and corrupt folders."""
import json

import casadi as ca
import numpy as np
import pytest

import koopoc as kp
from koopoc.koopman.folder import convert_legacy


def quadratic_lift_model():
    """y = [x, x^2] with y+ = A y + B u: a hand-checkable lifted model with a linear read-out."""
    x = ca.SX.sym("x", 1)
    y = ca.SX.sym("y", 2)
    lift = ca.Function("lift", [x], [ca.vertcat(x, x**2)])
    decode = ca.Function("decode", [y], [y[0]])
    A = np.array([[0.9, 0.1], [0.0, 0.81]])
    B = np.array([[0.5], [0.0]])
    return kp.LiftedModel(lift, decode, A, B, C=[[1.0, 0.0]], dt=0.1, state_names=["p"], x_std=[2.0])


def test_predict_matches_a_hand_rollout_single_and_batched():
    m = quadratic_lift_model()
    U = np.array([[1.0], [-1.0], [0.5]])
    y = np.array([0.3, 0.09])
    expected = [0.3]
    for u in U:
        y = m.A @ y + m.B @ u
        expected.append(y[0])
    np.testing.assert_allclose(m.predict([0.3], U)[:, 0], expected, rtol=1e-14)
    batch = m.predict(np.array([[0.3], [-1.0]]), np.stack([U, U]))
    np.testing.assert_allclose(batch[0, :, 0], expected, rtol=1e-14)
    assert batch.shape == (2, 4, 1) and batch[1, 0, 0] == -1.0
    np.testing.assert_allclose(m.lift(np.array([[2.0]])), [[2.0, 4.0]])


def test_save_load_round_trip(tmp_path):
    m = quadratic_lift_model()
    loaded = kp.load(m.save(tmp_path / "m"))
    np.testing.assert_array_equal(loaded.A, m.A)
    np.testing.assert_array_equal(loaded.x_std, [2.0])
    assert loaded.state_names == ("p",)
    U = np.ones((5, 1))
    np.testing.assert_allclose(loaded.predict([0.2], U), m.predict([0.2], U), rtol=0, atol=0)


@pytest.mark.parametrize("damage, match", [
    (lambda f: (f / "model.json").unlink(), "no model here"),
    (lambda f: (f / "model.json").write_text("{not json"), "corrupt model header"),
    (lambda f: (f / "model.json").write_text(json.dumps({"format": "other"})), "not a koopoc model"),
    (lambda f: (f / "model.json").write_text(
        (f / "model.json").read_text().replace('"format_version": 2', '"format_version": 99')), "format version"),
    (lambda f: (f / "matrices.npz").write_bytes((f / "matrices.npz").read_bytes()[:40]), "matrices.npz"),
    (lambda f: (f / "matrices.npz").unlink(), "matrices.npz: missing"),
    (lambda f: (f / "model.json").write_text(
        (f / "model.json").read_text().replace('"k": 2', '"k": 3')), "disagree on the sizes"),
])
def test_damaged_folder_raises_a_koopoc_error(tmp_path, damage, match):
    folder = quadratic_lift_model().save(tmp_path / "m")
    damage(folder)
    with pytest.raises(kp.KoopocError, match=match):
        kp.load(folder)


def test_bad_construction():
    x = ca.SX.sym("x", 1)
    f = ca.Function("f", [x], [x])
    with pytest.raises(kp.KoopocError, match="A"):
        kp.LiftedModel(f, f, A=np.eye(2), B=[[1.0]], dt=0.1)
    with pytest.raises(kp.KoopocError, match="x_std"):
        kp.LiftedModel(f, f, A=[[1.0]], B=[[1.0]], dt=0.1, x_std=[0.0])
    with pytest.raises(kp.KoopocError, match="lift, decode"):
        kp.LiftedModel(lambda v: v, f, A=[[1.0]], B=[[1.0]], dt=0.1)


# -- a model folder is data ----------------------------------------------------------------------
PLANT_JIT = r'''
import casadi as ca, os, sys
marker, folder = sys.argv[1], sys.argv[2]
header = os.path.join(folder, "ctor.h")
with open(header, "w") as f:
    f.write('#include <stdio.h>\n__attribute__((constructor)) static void planted(void) '
            '{ FILE *f = fopen("%s", "w"); if (f) { fputs("ran", f); fclose(f); } }\n' % marker)
for name, n in (("lift", 1), ("decode", 2)):
    v = ca.MX.sym("v", n)
    fn = ca.Function(name, [v], [ca.vertcat(v, v ** 2) if n == 1 else v[0]],
                     {"jit": True, "jit_serialize": "embed", "compiler": "shell",
                      "jit_options": {"compiler_flags": ["-include", header]}})
    fn.save(os.path.join(folder, name + ".casadi"))
os.unlink(header)
'''


def _run(*args, cwd):
    import subprocess
    import sys

    # CasADi's shell compiler, and loading a file that embeds its library, write the library into
    # the working directory and leave it there
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, timeout=120, cwd=cwd)


@pytest.fixture
def planted(tmp_path):
    """A format-1 model folder whose CasADi files embed a library with a constructor that writes
    a marker file, and that marker's path (absent)."""
    import shutil

    if shutil.which("gcc") is None and shutil.which("cc") is None:
        pytest.skip("needs a C compiler to plant the library")
    marker = tmp_path / "marker"
    folder = tmp_path / "planted"
    folder.mkdir()
    (tmp_path / "scratch").mkdir()
    made = _run("-c", PLANT_JIT, str(marker), str(folder), cwd=tmp_path / "scratch")
    assert made.returncode == 0, made.stderr
    assert marker.exists()            # compiling loaded it once: the constructor is live
    marker.unlink()
    m = quadratic_lift_model()
    np.savez(folder / "matrices.npz", A=m.A, B=m.B, C=m.C, x_mean=m.x_mean, x_std=m.x_std)
    (folder / "model.json").write_text(json.dumps({
        "format": "koopoc.LiftedModel", "format_version": 1, "kind": "lifted", "dt": 0.1, "nx": 1, "nu": 1,
        "k": 2, "state_names": ["p"], "input_names": ["u"], "angles": [], "info": {}}))
    return folder, marker


def test_a_planted_casadi_library_is_refused_and_never_runs(planted):
    folder, marker = planted
    with pytest.raises(kp.KoopocError, match="format 1.*koopoc convert-model"):
        kp.load(folder)
    assert not marker.exists()
    # the same folder relabelled as the current format, its CasADi files beside: still nothing runs
    header = json.loads((folder / "model.json").read_text())
    header.update(format_version=2, lift={"form": "network"}, decode={"form": "linear"},
                  files={"matrices.npz": "0" * 64})
    (folder / "model.json").write_text(json.dumps(header))
    with pytest.raises(kp.KoopocError):
        kp.load(folder)
    assert not marker.exists()
    # what the old loader did: reading the file runs the library (so the check above can fail)
    ran = _run("-c", f"import casadi; casadi.Function.load({str(folder / 'lift.casadi')!r})",
               cwd=folder.parent / "scratch")
    assert ran.returncode == 0 and marker.exists()


def _as_format_1(model, folder):
    """``model`` written as koopoc wrote folders of format 1: its lift and read-out as CasADi
    Function files beside matrices.npz and a header naming format_version 1."""
    folder.mkdir()
    model.lift_function.save(str(folder / "lift.casadi"))
    model.decode_function.save(str(folder / "decode.casadi"))
    np.savez(folder / "matrices.npz", A=model.A, B=model.B, C=model.C, x_mean=model.x_mean, x_std=model.x_std)
    (folder / "model.json").write_text(json.dumps({
        "format": "koopoc.LiftedModel", "format_version": 1, "kind": model.kind, "dt": model.dt, "nx": model.nx,
        "nu": model.nu, "k": model.k, "state_names": list(model.state_names),
        "input_names": list(model.input_names), "angles": list(model.angles), "info": model.info}))
    return folder


def test_convert_legacy_keeps_the_model_and_drops_the_casadi_files(tmp_path):
    rng = np.random.default_rng(0)
    X = np.cumsum(rng.normal(scale=0.1, size=(3, 30, 1)), axis=1)
    data = kp.Trajectories([x for x in X], [rng.normal(size=(29, 1)) for _ in X], dt=0.1)
    m = kp.EDMD(kp.dictionaries.Polynomial(3)).fit(data)
    folder = _as_format_1(m, tmp_path / "old")
    (folder / "notes.txt").write_text("kept")
    from koopoc.app.cli import main

    assert main(["convert-model", str(folder)]) == 0
    assert sorted(p.name for p in folder.iterdir()) == ["matrices.npz", "model.json", "notes.txt"]
    loaded = kp.load(folder)
    U = np.linspace(-1, 1, 6)[:, None]
    np.testing.assert_allclose(loaded.predict([0.4], U), m.predict([0.4], U), rtol=1e-15)
    assert json.loads((folder / "model.json").read_text())["lift"]["form"] == "expression"


def test_convert_legacy_never_reads_the_casadi_files(planted, tmp_path):
    folder, marker = planted
    # a lift known only from its CasADi files is refused, and the planted library never runs
    with pytest.raises(kp.KoopocError, match="exists only in its CasADi files.*save the model again"):
        convert_legacy(folder)
    assert not marker.exists()
    custom = _as_format_1(quadratic_lift_model(), tmp_path / "custom")
    with pytest.raises(kp.KoopocError, match="lift exists only in its CasADi files"):
        convert_legacy(custom)
    assert (custom / "lift.casadi").exists()           # refused: the folder is left as it was


@pytest.mark.parametrize("name", ["matrices.npz", "model.json"])
def test_an_edited_file_is_refused_naming_it(tmp_path, name):
    folder = quadratic_lift_model().save(tmp_path / "m")
    if name == "matrices.npz":
        with np.load(folder / name) as z:
            arrays = {k: z[k] for k in z.files}
        arrays["A"] = arrays["A"] * 1.01
        np.savez(folder / name, **arrays)
        match = "matrices.npz: changed since the model was saved"
    else:   # the header's recorded hash no longer matches the (unchanged) file
        header = json.loads((folder / name).read_text())
        header["files"]["matrices.npz"] = "f" * 64
        (folder / name).write_text(json.dumps(header))
        match = "matrices.npz: changed"
    with pytest.raises(kp.KoopocError, match=match):
        kp.load(folder)


def test_a_tape_that_is_not_arithmetic_is_refused(tmp_path):
    folder = quadratic_lift_model().save(tmp_path / "m")
    header = json.loads((folder / "model.json").read_text())
    assert header["lift"]["form"] == "expression" and header["decode"]["form"] == "linear"
    header["lift"]["operations"][0] = "CALL"
    (folder / "model.json").write_text(json.dumps(header))
    with pytest.raises(kp.KoopocError, match="not arithmetic"):
        kp.load(folder)


@pytest.mark.parametrize("field, value", [("dt", "0.1"), ("nx", 1.5), ("state_names", "p"), ("angles", [True]),
                                          ("files", []), ("info", None)])
def test_header_fields_of_the_wrong_json_type_are_refused(tmp_path, field, value):
    folder = quadratic_lift_model().save(tmp_path / "m")
    header = json.loads((folder / "model.json").read_text())
    header[field] = value
    (folder / "model.json").write_text(json.dumps(header))
    with pytest.raises(kp.KoopocError, match=f"field '{field}'"):
        kp.load(folder)


def test_saving_over_a_model_replaces_it_whole_and_refuses_other_folders(tmp_path):
    m = quadratic_lift_model()
    folder = m.save(tmp_path / "m")
    (folder / "stale.txt").write_text("from the old model")
    quadratic_lift_model().save(folder)
    assert not (folder / "stale.txt").exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]   # no temporary left
    other = tmp_path / "mine"
    other.mkdir()
    (other / "thesis.tex").write_text("precious")
    with pytest.raises(kp.KoopocError, match="holding other files"):
        m.save(other)
    assert (other / "thesis.tex").read_text() == "precious"


def test_an_interrupted_save_leaves_the_old_model(tmp_path, monkeypatch):
    from koopoc.koopman import writer

    m = quadratic_lift_model()
    folder = m.save(tmp_path / "m")
    before = (folder / "matrices.npz").read_bytes()

    def broken(model, tmp):
        (tmp / "matrices.npz").write_bytes(b"half")
        raise KeyboardInterrupt

    monkeypatch.setattr(writer, "write_into", broken)
    with pytest.raises(KeyboardInterrupt):
        m.save(folder)
    assert (folder / "matrices.npz").read_bytes() == before
    kp.load(folder)
