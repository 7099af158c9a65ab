"""koopoc installs without torch and serves saved models without it; what it ships is installed."""
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent

BLOCK_TORCH = r'''
import importlib.abc, sys
class NoTorch(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch."):
            raise ModuleNotFoundError(f"No module named {name!r} (blocked by the test)")
sys.meta_path.insert(0, NoTorch())
'''

SERVE = BLOCK_TORCH + r'''
import numpy as np, koopoc as kp
model = kp.load(ROOT + "/models/dubins")
mpc = kp.KoopmanMPC(model, horizon=10, Q=[100, 100, 10, 10], R=[1e-2, 1e-2], u_min=[-3, -3], u_max=[3, 3])
plant = kp.plants.DubinsCar(dt=0.01)
t = np.arange(40) * 0.01
ref = np.column_stack([t, 0 * t, 0 * t, np.ones_like(t)])
result = kp.simulate(plant, mpc, ref[0], ref, steps=20)
assert result.metrics["failed_solves"] == 0
kp.analysis.to_statespace(model)
edmd = kp.EDMD(kp.dictionaries.Polynomial(2)).fit(kp.data.dubins_bezier(n_traj=2, n_points=40, seed=0))
try:
    kp.DeepKoopman
except kp.KoopocError as exc:
    print("REFUSED:", exc)
assert "torch" not in sys.modules
'''


def test_saved_models_serve_without_torch_and_learning_says_what_to_install():
    out = subprocess.run([sys.executable, "-c", SERVE.replace("ROOT", repr(str(ROOT)))], capture_output=True,
                         text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    line = out.stdout.strip().splitlines()[-1]
    assert line.startswith("REFUSED: DeepKoopman needs torch") and "pip install 'koopoc[learn]'" in line


def test_the_cli_names_the_extra_in_one_line(tmp_path):
    code = BLOCK_TORCH + "import sys\nfrom koopoc.app.cli import main\nsys.exit(main(sys.argv[1:]))\n"
    out = subprocess.run([sys.executable, "-c", code, "train", "dubins", "--out", str(tmp_path / "m"), "--quiet"],
                         capture_output=True, text=True, timeout=300)
    assert out.returncode == 2 and out.stderr.strip().count("\n") == 0
    assert "koopoc[learn]" in out.stderr


def test_torch_is_an_extra_and_everything_shipped_is_installed():
    tomllib = pytest.importorskip("tomllib")       # Python 3.11+
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    assert not any(re.match(r"torch\b", d) for d in project["project"]["dependencies"])
    assert any(re.match(r"torch\b", d) for d in project["project"]["optional-dependencies"]["learn"])
    data_files = project["tool"]["setuptools"]["data-files"]
    assert data_files["share/koopoc/problems"] == ["problems/*.py"]
    shipped = sorted(str(p.relative_to(ROOT)) for p in (ROOT / "models").rglob("*")
                     if p.is_dir() and any(f.is_file() for f in p.iterdir()))     # controller folders nest a model
    assert sorted(k[len("share/koopoc/"):] for k in data_files if k.startswith("share/koopoc/models/")) == shipped
    assert all(data_files[f"share/koopoc/{m}"] == [f"{m}/*.*"] for m in shipped)     # files only, not the nested folder
    undotted = [str(f) for f in (ROOT / "models").rglob("*") if f.is_file() and "." not in f.name]
    assert not undotted, f"*.* would not install {undotted}"
