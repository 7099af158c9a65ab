"""Figures of closed-loop runs: the x-y path against the reference, states, inputs, solve times,
and the accuracy-against-speed trade-off of a set of controllers.

Each closed-loop function takes ``{label: ClosedLoopResult}`` so controllers are drawn side by
side, and returns a matplotlib Figure on the Agg canvas: no screen is needed and matplotlib's
backend is never switched (a program that has chosen one keeps it).

A diverged run (:attr:`ClosedLoopResult.diverged`) would otherwise set the axes to its 1e100s:
the axes are scaled to the reference and the runs that did not diverge, a diverged run is drawn
up to where it leaves them, marked there with an X, and its legend entry says when it diverged.
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D

from .files import save_figure
from .simulate import ClosedLoopResult

PAD = 0.05
"""Margin around the data that set an axis, as a fraction of their span (matplotlib's default)."""


def new_figure(nrows: int = 1, ncols: int = 1, *, figsize=(7, 3), **subplots):
    """A Figure on the Agg canvas and its axes (``Figure.subplots``), without pyplot."""
    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig, fig.subplots(nrows, ncols, **subplots)


def _first(results: dict[str, ClosedLoopResult]) -> ClosedLoopResult:
    return next(iter(results.values()))


def _base(results: dict[str, ClosedLoopResult]) -> ClosedLoopResult:
    """The run whose reference is drawn: the first that did not diverge (it covers the whole
    reference), else the longest."""
    kept = [r for r in results.values() if not r.diverged]
    return kept[0] if kept else max(results.values(), key=lambda r: r.x.shape[0])


def _label(label: str, res: ClosedLoopResult) -> str:
    if not res.diverged:
        return label
    return f"{label}: diverged at t = {res.metrics['diverged_time']:.2f} s (step {res.diverged_step})"


def data_limits(arrays) -> tuple[float, float] | None:
    """(low, high) over the finite values of ``arrays``, padded as matplotlib's autoscale pads
    them (:data:`PAD` of their span, or of their magnitude, or 0.05, where they are constant):
    the view the data that set an axis give it. None when there is no finite value."""
    values = np.concatenate([np.ravel(np.asarray(a, dtype=float)) for a in arrays]) if arrays else np.zeros(0)
    values = values[np.isfinite(values)]
    if values.size == 0:
        return None
    lo, hi = float(values.min()), float(values.max())
    span = hi - lo if hi > lo else (abs(lo) if lo != 0 else 1.0)
    return lo - PAD * span, hi + PAD * span


def _draw(ax, res: ClosedLoopResult, xs, ys, label: str, color: str, view, *, steps: bool = False, lw=1.1):
    """Draw one run's curve. A diverged run, when something else sets the axes (``view``, the
    limits those give, is not None), is added as an artist outside autoscaling, so its runaway
    values cannot set the axes; an X marks its last sample inside ``view`` (where it leaves the
    figure, or where it ended when this curve stayed inside; none when no sample is inside, and
    the legend entry still says it diverged)."""
    if not res.diverged or view is None:
        if steps:
            ax.step(xs, ys, where="post", lw=lw, color=color, label=label)
        else:
            ax.plot(xs, ys, lw=lw, color=color, label=label)
        return
    # Axes.add_artist leaves the data limits alone (Axes.plot would widen them to the runaway values)
    ax.add_artist(Line2D(xs, ys, lw=lw, color=color, label=label, drawstyle="steps-post" if steps else "default"))
    inside = np.ones(len(xs), dtype=bool)
    for v, lim in zip((xs, ys), view):
        if lim is not None:
            inside &= (np.asarray(v) >= lim[0]) & (np.asarray(v) <= lim[1])
    shown = np.flatnonzero(inside)
    if shown.size:
        j = shown[-1]
        ax.plot([xs[j]], [ys[j]], "X", color=color, mec="k", ms=9, zorder=5)


def plot_xy(results: dict[str, ClosedLoopResult], x_index: int = 0, y_index: int = 1):
    """Path in the plane of two states (the thesis's figs. 4.1 and 4.4), reference dashed."""
    fig, ax = new_figure(figsize=(5.5, 5))
    base = _base(results)
    ref = base.reference
    ax.plot(ref[:, x_index], ref[:, y_index], "k--", lw=2, label="reference")
    kept = [r for r in results.values() if not r.diverged]
    view = (data_limits([ref[:, x_index]] + [r.x[:, x_index] for r in kept]),
            data_limits([ref[:, y_index]] + [r.x[:, y_index] for r in kept]))
    for j, (label, res) in enumerate(results.items()):
        _draw(ax, res, res.x[:, x_index], res.x[:, y_index], _label(label, res), f"C{j % 10}", view, lw=1.2)
    ax.set_xlabel(base.state_names[x_index])
    ax.set_ylabel(base.state_names[y_index])
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=8)
    ax.set_title("path")
    fig.tight_layout()
    return fig


def plot_states(results: dict[str, ClosedLoopResult]):
    """Every state over time against its reference (thesis fig. 4.3). An angle's reference is
    drawn on the branch (multiple of 2 pi) nearest the state of the first run that did not
    diverge, the one its wrapped error measures against."""
    base = _base(results)
    nx = base.x.shape[1]
    shown = base.x - base.error
    fig, axes = new_figure(nx, 1, figsize=(7, 1.8 * nx), sharex=True, squeeze=False)
    kept = [r for r in results.values() if not r.diverged]
    for i, ax in enumerate(axes[:, 0]):
        ax.plot(base.t, shown[:, i], "k--", lw=2, label="reference")
        view = (None, data_limits([shown[:, i]] + [r.x[:, i] for r in kept]))
        for j, (label, res) in enumerate(results.items()):
            _draw(ax, res, res.t, res.x[:, i], _label(label, res), f"C{j % 10}", view)
        ax.set_ylabel(base.state_names[i])
    axes[0, 0].legend(loc="best", fontsize=8)
    axes[-1, 0].set_xlabel("time [s]")
    fig.tight_layout()
    return fig


def plot_inputs(results: dict[str, ClosedLoopResult]):
    """Inputs over time (zero-order hold), with the input reference where there is one. The axes
    fit the input reference and the runs that did not diverge (all runs when that leaves none)."""
    base = _base(results)
    nu = base.u.shape[1]
    fig, axes = new_figure(max(nu, 1), 1, figsize=(7, 1.8 * max(nu, 1)), sharex=True, squeeze=False)
    kept = [r for r in results.values() if not r.diverged]
    for i in range(nu):
        ax = axes[i, 0]
        scale = [r.u[:, i] for r in kept]
        if base.u_reference is not None:
            ax.step(base.t[:-1], base.u_reference[:, i], "k--", where="post", lw=2, label="input reference")
            scale.append(base.u_reference[:, i])
        view = (None, data_limits(scale) if scale else None)
        for j, (label, res) in enumerate(results.items()):
            _draw(ax, res, res.t[:-1], res.u[:, i], _label(label, res), f"C{j % 10}",
                  view if view[1] is not None else None, steps=True)
        ax.set_ylabel(base.input_names[i])
    axes[0, 0].legend(loc="best", fontsize=8)
    axes[-1, 0].set_xlabel("time [s]")
    fig.tight_layout()
    return fig


def plot_solve_times(results: dict[str, ClosedLoopResult]):
    """Per-step solve time of each controller, in milliseconds, on a log scale; a diverged run's
    last step marked."""
    fig, ax = new_figure(figsize=(7, 3))
    for j, (label, res) in enumerate(results.items()):
        times = np.array([s.time for s in res.stats]) * 1e3
        ax.semilogy(res.t[: len(times)], times, lw=1, color=f"C{j % 10}", label=_label(label, res))
        if res.diverged and times.size:
            ax.plot(res.t[len(times) - 1], times[-1], "X", color=f"C{j % 10}", mec="k", ms=9, zorder=5)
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
        save_figure(fig, path)
        paths.append(path)
    return paths


@dataclass(frozen=True)
class TradeoffPoint:
    """One controller at one control interval, over the task's cases: its mean tracking MAE, its
    median step (solve) time in ms, how many cases it ran, passed and diverged in."""

    controller: str
    interval: str
    mae: float
    step_ms: float
    cases: int
    passed: int
    diverged: int


MARKERS = "osD^vP*hX<>"


def plot_tradeoff(points, threshold: float | None = None, *, title: str = "accuracy against speed"):
    """Tracking error against median step time, log-log: one point per (controller, interval).

    The colour names the controller, the shape the control interval. A filled marker passed every
    case, an open one failed at least one; a red cross over it diverged in at least one (its MAE
    is then over the steps it ran). ``threshold`` (the task's MAE bound) is drawn as a dashed line:
    the accurate and fast controllers sit below it, to the left. A point with a value a log axis
    cannot show (zero, or no solve times) is named in a note instead of being dropped unseen.
    Each point is its own Line2D, ``gid`` ``"<controller> | <interval>"``.
    """
    points = list(points)
    fig, ax = new_figure(figsize=(7.5, 5))
    controllers = list(dict.fromkeys(p.controller for p in points))
    intervals = list(dict.fromkeys(p.interval for p in points))
    colors = {c: f"C{i % 10}" for i, c in enumerate(controllers)}
    shapes = {v: MARKERS[i % len(MARKERS)] for i, v in enumerate(intervals)}
    unshown = []
    for p in points:
        if not (np.isfinite(p.mae) and np.isfinite(p.step_ms) and p.mae > 0 and p.step_ms > 0):
            unshown.append(f"{p.controller} at {p.interval} (MAE {p.mae:.3g}, step {p.step_ms:.3g} ms)")
            continue
        color = colors[p.controller]
        ax.plot([p.step_ms], [p.mae], shapes[p.interval], ms=9, color=color, mec=color,
                mfc=color if p.passed == p.cases else "none", mew=1.6, gid=f"{p.controller} | {p.interval}")
        if p.diverged:
            ax.plot([p.step_ms], [p.mae], "x", color="red", ms=13, mew=2.2, zorder=5)
    if threshold is not None:
        ax.axhline(threshold, color="k", ls="--", lw=1.2)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("median step time [ms]")
    ax.set_ylabel("tracking error (mean MAE over the cases)")
    ax.grid(True, which="both", alpha=0.25)
    handles = [Line2D([], [], ls="", marker="o", ms=8, color=colors[c], label=c) for c in controllers]
    handles += [Line2D([], [], ls="", marker=shapes[v], ms=8, color="0.4", label=v) for v in intervals]
    handles += [Line2D([], [], ls="", marker="o", ms=8, color="0.4", label="filled: passed every case"),
                Line2D([], [], ls="", marker="o", ms=8, color="0.4", mfc="none", label="open: failed a case")]
    if any(p.diverged for p in points):
        handles.append(Line2D([], [], ls="", marker="x", ms=10, mew=2, color="red",
                              label="diverged in a case (MAE over its steps)"))
    if threshold is not None:
        handles.append(Line2D([], [], color="k", ls="--", label=f"task threshold, MAE {threshold:g}"))
    ax.legend(handles=handles, loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=7, frameon=False)
    ax.set_title(title if not unshown else f"{title}\nnot drawn on log axes: " + "; ".join(unshown), fontsize=9)
    fig.tight_layout()
    return fig
