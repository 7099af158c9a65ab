"""The NMPC baseline runs behind ``koopoc nmpc``: Dubins tracking of held-out Bezier trajectories
and the cart-pole swing-up, each writing a report folder under ``runs/``."""
from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from . import plants
from .data import dubins_bezier
from .files import new_run_folder
from .mpc import NMPC
from .plotting import save_figures
from .report import Row, write_report
from .simulate import simulate


@dataclass(frozen=True)
class DubinsDemo:
    """NMPC on the true Dubins model tracking ``n_references`` trajectories from the held-out
    (test) part of the default Bezier data set (70 trajectories of 1000 points, split 0.8/0.1/0.1
    by trajectory with ``seed``). The input reference is the flat inputs. Each run stops N steps
    before the trajectory's end so that every prediction window is real data. Passes when the
    tracking MAE (mean over states and time) is at most ``mae_target``."""

    n_references: int = 5
    horizon: int = 20
    dt: float = 0.01
    n_traj: int = 70
    n_points: int = 1000
    seed: int = 0
    Q: tuple = (100.0, 100.0, 10.0, 10.0)
    R: tuple = (1e-2, 1e-2)
    mae_target: float = 1e-3


@dataclass(frozen=True)
class SwingUpDemo:
    """NMPC on the true cart-pole model swinging up from rest to upright at each target cart
    position, with the plant's bounds |F| <= 2, |x| <= 1. Passes when |theta - pi| (wrapped) and
    |x - x*| stay below ``tolerance`` over the final ``hold_seconds`` of ``duration`` seconds."""

    targets: tuple = (0.0, 1.0)
    horizon: int = 60
    dt: float = 0.05
    duration: float = 8.0
    Q: tuple = (10.0, 1.0, 10.0, 1.0)
    R: tuple = (1e-2,)
    tolerance: float = 0.05
    hold_seconds: float = 1.0
    x_index_hold: tuple = field(default=(0, 2))


def _run_folder(root, name: str) -> Path:
    folder = new_run_folder(root, name)
    return folder


def run_dubins(config: DubinsDemo = DubinsDemo(), out="runs", progress: bool = False):
    """Run the Dubins NMPC demo; return (report path, rows)."""
    plant = plants.DubinsCar(dt=config.dt)
    data = dubins_bezier(plant, n_traj=config.n_traj, n_points=config.n_points, seed=config.seed)
    test = data.split((0.8, 0.1, 0.1), seed=config.seed)[2]
    n = min(config.n_references, len(test))
    nmpc = NMPC(plant, config.horizon, Q=np.diag(config.Q), R=np.diag(config.R))
    folder = _run_folder(out, "dubins-nmpc")
    rows, figures = [], []
    for i in tqdm(range(n), disable=not progress, desc="Dubins NMPC"):
        x_ref, u_ref = test[i]
        # the last N samples serve as the final window's preview, not as a padded still pose
        res = simulate(plant, nmpc, x_ref[0], x_ref, steps=len(u_ref) - config.horizon,
                       u_reference=u_ref, progress=progress)
        rows.append(Row(f"bezier {i}", "NMPC (true model)", res, res.metrics["mae"] <= config.mae_target))
        if i < 2:
            figures += save_figures({"NMPC": res}, folder / "figures", prefix=f"bezier{i}_", xy=(0, 1))
    summary = (f"NMPC with the true Dubins model, N = {config.horizon}, dt = {config.dt} s, on {n} "
               f"held-out Bezier trajectories. Pass: tracking MAE <= {config.mae_target:g}.")
    path = write_report(folder, "Dubins car: NMPC tracking", rows, settings=asdict(config),
                        figures=figures, summary=summary)
    return path, rows


def run_swingup(config: SwingUpDemo = SwingUpDemo(), out="runs", progress: bool = False):
    """Run the cart-pole swing-up demo; return (report path, rows)."""
    plant = plants.CartPole(dt=config.dt)
    nmpc = NMPC(plant, config.horizon, Q=np.diag(config.Q), R=np.diag(config.R))
    steps = int(round(config.duration / config.dt))
    tol = np.full(plant.nx, np.inf)
    tol[list(config.x_index_hold)] = config.tolerance
    folder = _run_folder(out, "cartpole-nmpc")
    rows, figures = [], []
    for target in tqdm(config.targets, disable=not progress, desc="swing-up NMPC"):
        ref = np.tile([target, 0.0, np.pi, 0.0], (steps + 1, 1))
        res = simulate(plant, nmpc, np.zeros(plant.nx), ref, progress=progress)
        passed = res.holds_over_last(tol, config.hold_seconds) and res.metrics["failed_solves"] == 0
        rows.append(Row(f"x* = {target:g} (settled {res.settling_time(tol):.2f} s)", "NMPC (true model)", res, passed))
        figures += save_figures({"NMPC": res}, folder / "figures", prefix=f"target{target:g}_")
    summary = (f"NMPC with the true cart-pole model, N = {config.horizon}, dt = {config.dt} s, from rest "
               f"(theta = 0, hanging) to upright (theta = pi). Pass: |theta - pi| and |x - x*| below "
               f"{config.tolerance} over the final {config.hold_seconds} s of {config.duration} s, no failed solve.")
    path = write_report(folder, "Cart-pole: NMPC swing-up", rows, settings=asdict(config),
                        figures=figures, summary=summary)
    return path, rows


DEMOS = {"dubins": (DubinsDemo, run_dubins), "cartpole": (SwingUpDemo, run_swingup)}
