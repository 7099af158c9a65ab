"""Figures of closed-loop runs: the x-y path against the reference, states, inputs, solve times.

Each function takes ``{label: ClosedLoopResult}`` so controllers are drawn side by side, and
returns the matplotlib Figure (Agg backend: no screen needed).
"""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .simulate import ClosedLoopResult  # noqa: E402


def _first(results: dict[str, ClosedLoopResult]) -> ClosedLoopResult:
    return next(iter(results.values()))


def plot_xy(results: dict[str, ClosedLoopResult], x_index: int = 0, y_index: int = 1):
    """Path in the plane of two states (the thesis's figs. 4.1 and 4.4), reference dashed."""
    fig, ax = plt.subplots(figsize=(5.5, 5))
    ref = _first(results).reference
    ax.plot(ref[:, x_index], ref[:, y_index], "k--", lw=2, label="reference")
    for label, res in results.items():
        ax.plot(res.x[:, x_index], res.x[:, y_index], lw=1.2, label=label)
    first = _first(results)
    ax.set_xlabel(first.state_names[x_index])
    ax.set_ylabel(first.state_names[y_index])
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=8)
    ax.set_title("path")
    fig.tight_layout()
    return fig


def plot_states(results: dict[str, ClosedLoopResult]):
    """Every state over time against its reference (thesis fig. 4.3). An angle's reference is
    drawn on the branch (multiple of 2 pi) nearest the first run's state, the one its wrapped
    error measures against."""
    first = _first(results)
    nx = first.x.shape[1]
    shown = first.x - first.error
    fig, axes = plt.subplots(nx, 1, figsize=(7, 1.8 * nx), sharex=True, squeeze=False)
    for i, ax in enumerate(axes[:, 0]):
        ax.plot(first.t, shown[:, i], "k--", lw=2, label="reference")
        for label, res in results.items():
            ax.plot(res.t, res.x[:, i], lw=1.1, label=label)
        ax.set_ylabel(first.state_names[i])
    axes[0, 0].legend(loc="best", fontsize=8)
    axes[-1, 0].set_xlabel("time [s]")
    fig.tight_layout()
    return fig


def plot_inputs(results: dict[str, ClosedLoopResult]):
    """Inputs over time (zero-order hold), with the input reference where there is one."""
    first = _first(results)
    nu = first.u.shape[1]
    fig, axes = plt.subplots(max(nu, 1), 1, figsize=(7, 1.8 * max(nu, 1)), sharex=True, squeeze=False)
    for i in range(nu):
        ax = axes[i, 0]
        if first.u_reference is not None:
            ax.step(first.t[:-1], first.u_reference[:, i], "k--", where="post", lw=2, label="input reference")
        for label, res in results.items():
            ax.step(res.t[:-1], res.u[:, i], where="post", lw=1.1, label=label)
        ax.set_ylabel(first.input_names[i])
    axes[0, 0].legend(loc="best", fontsize=8)
    axes[-1, 0].set_xlabel("time [s]")
    fig.tight_layout()
    return fig


def plot_solve_times(results: dict[str, ClosedLoopResult]):
    """Per-step solve time of each controller, in milliseconds, on a log scale."""
    fig, ax = plt.subplots(figsize=(7, 3))
    for label, res in results.items():
        times = np.array([s.time for s in res.stats]) * 1e3
        ax.semilogy(res.t[: len(times)], times, lw=1, label=label)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("solve time [ms]")
    ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    return fig


def save_figures(results: dict[str, ClosedLoopResult], folder, prefix: str = "", xy: tuple[int, int] | None = None) -> list[Path]:
    """Write the states, inputs and solve-time figures (and the path, when ``xy`` names two
    states) as PNG files under ``folder``; return their paths."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    figures = {"states": plot_states(results), "inputs": plot_inputs(results),
               "solve_times": plot_solve_times(results)}
    if xy is not None:
        figures["path"] = plot_xy(results, *xy)
    paths = []
    for name, fig in figures.items():
        path = folder / f"{prefix}{name}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def plot_schedule(runs: dict, line):
    """A pipeline against its schedule: delivery flow and target, every station's set point, the
    highest discharge pressure against the MAOP, and the power, controllers side by side."""
    fig, axes = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
    first = next(iter(runs.values()))
    hours = first.t / 3600
    axes[0].plot(hours, first.target, "k--", lw=1.5, label="schedule")
    for label, run in runs.items():
        axes[0].plot(hours, run.outputs["delivery_flow"], lw=1.2, label=label)
        steps = np.arange(run.u.shape[0]) * run.control_interval / 3600
        for j in range(run.u.shape[1]):
            axes[1].step(steps, run.u[:, j], where="post", lw=0.9, label=f"{label}: {line.input_names[j]}")
        discharge = np.max([v for k, v in run.outputs.items() if k.startswith("Pd_")], axis=0)
        axes[2].plot(hours, discharge, lw=1.0, label=label)
        axes[3].plot(hours, run.outputs["power"] / 1e3, lw=1.0, label=label)
    axes[2].axhline(line.maop, color="r", lw=1, ls=":", label="MAOP")
    for ax, name in zip(axes, ("delivery flow (m3/h)", "set points (Hz)", "highest discharge (kPa)", "power (MW)")):
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7)
    axes[1].legend(fontsize=5, ncol=2)
    axes[2].legend(fontsize=7)
    axes[-1].set_xlabel("time (h)")
    fig.tight_layout()
    return fig


def schedule_figures(folder, label: str, runs: dict, line) -> list[Path]:
    """Write :func:`plot_schedule` for one schedule into ``folder``; return the paths."""
    path = Path(folder) / f"schedule-{''.join(c if c.isalnum() else '-' for c in label)}.png"
    fig = plot_schedule(runs, line)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]


def plot_advice(advice):
    """The advisor's plan: set points per station, and the predicted flow against the targets,
    discharge pressures and power."""
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    k = np.arange(len(advice.times) + 1)
    for j, name in enumerate(advice.input_names):
        axes[0].step(k[:-1], advice.setpoints[:, j], where="post", label=name)
    axes[1].step(k[:-1], advice.targets, "k--", where="post", label="schedule")
    axes[1].plot(k, advice.predicted["delivery_flow"], label="predicted delivery flow")
    for name, values in advice.predicted.items():
        if name.startswith("Pd_"):
            axes[2].plot(k, values, lw=1, label=name)
    for ax, label in zip(axes, ("set points (Hz)", "flow (m3/h)", "discharge (kPa)")):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=3)
    axes[-1].set_xlabel(f"control intervals from {advice.times[0]}")
    fig.suptitle("advisory set points (not applied to any control system)", fontsize=9)
    fig.tight_layout()
    return fig
