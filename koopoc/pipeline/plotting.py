"""Figures of the pipeline: a run against its delivery schedule, and the advisor's plan. On the
Agg canvas of :func:`koopoc.plotting.new_figure` (matplotlib's backend is never switched)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..plotting import new_figure
from .names import DISCHARGE, of_kind


def plot_schedule(runs: dict, line):
    """A pipeline against its schedule: delivery flow and target, every station's set point, the
    highest discharge pressure against the MAOP, and the power, controllers side by side."""
    fig, axes = new_figure(4, 1, figsize=(8, 9), sharex=True)
    first = next(iter(runs.values()))
    hours = first.t / 3600
    axes[0].plot(hours, first.target, "k--", lw=1.5, label="schedule")
    for label, run in runs.items():
        axes[0].plot(hours, run.outputs["delivery_flow"], lw=1.2, label=label)
        steps = np.arange(run.u.shape[0]) * run.control_interval / 3600
        for j in range(run.u.shape[1]):
            axes[1].step(steps, run.u[:, j], where="post", lw=0.9, label=f"{label}: {line.input_names[j]}")
        discharge = np.max([run.outputs[k] for k in of_kind(run.outputs, DISCHARGE)], axis=0)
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
    plot_schedule(runs, line).savefig(path, dpi=110)
    return [path]


def plot_advice(advice):
    """The advisor's plan: set points per station, and the predicted flow against the targets,
    discharge pressures and power."""
    fig, axes = new_figure(3, 1, figsize=(8, 7), sharex=True)
    k = np.arange(len(advice.times) + 1)
    for j, name in enumerate(advice.input_names):
        axes[0].step(k[:-1], advice.setpoints[:, j], where="post", label=name)
    axes[1].step(k[:-1], advice.targets, "k--", where="post", label="schedule")
    axes[1].plot(k, advice.predicted["delivery_flow"], label="predicted delivery flow")
    for name in of_kind(advice.predicted, DISCHARGE):
        axes[2].plot(k, advice.predicted[name], lw=1, label=name)
    for ax, label in zip(axes, ("set points (Hz)", "flow (m3/h)", "discharge (kPa)")):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=3)
    axes[-1].set_xlabel(f"control intervals from {advice.times[0]}")
    fig.suptitle("advisory set points (not applied to any control system)", fontsize=9)
    fig.tight_layout()
    return fig
