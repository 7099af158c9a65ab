"""A Problem: everything ``koopoc run`` needs, as frozen configs a problem file fills in.

A problem file (``problems/dubins.py``) is a short Python file that defines ``problem``::

    problem = kp.Problem(name="dubins", plant=kp.plants.DubinsCar, data=kp.DataSpec(...), ...)

``koopoc run dubins`` finds the shipped file by name; ``koopoc run path/to/mine.py`` runs yours.
"""
from __future__ import annotations

import importlib.util
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Mapping

from .errors import KoopocError


@dataclass(frozen=True)
class DataSpec:
    """How to make the data: ``generator(plant, seed=seed, **params)`` -> Trajectories, split by
    trajectory. ``points_param`` names the parameter holding samples per trajectory, so that a
    coarser control interval keeps the trajectories' duration."""

    generator: Callable
    params: Mapping = field(default_factory=dict)
    seed: int = 0
    split: tuple = (0.8, 0.1, 0.1)
    points_param: str | None = None


@dataclass(frozen=True)
class ModelSpec:
    """The Deep Koopman model (constructor and ``fit`` settings, whether A and B are refitted by
    least squares on the learned lift after training, the shipped folder per control interval
    multiple), whether a bilinear refit of it runs beside it (``bilinear_refit``: A, B and N_i
    fitted on its learned lift, ``DeepKoopman.refit(input_form="bilinear")``, holding the rests
    ``equilibria``, (x_e, u_e) pairs, exactly), a reflection the plant is symmetric under
    (``symmetry``: (state_signs, input_signs); the lifts train and refit on the training and
    validation data together with its image), the seeds of more lifts trained alike and shipped
    beside it (``ensemble_seeds``: folder ``<shipped>-seed<s>``) whose bilinear refits are averaged
    with its own (``koopoc.koopman.ensemble.average``), the EDMD baselines as (label,
    dictionary factory) or (label, dictionary factory, EDMD options), and the problem's Koopman
    controllers of record (``controllers``: {interval multiple: (the label of the model it plans
    on, its shipped controller folder)}), which ``koopoc ship-controller`` writes with
    :func:`koopoc.save_controller` and ``koopoc run`` loads instead of fitting that model again."""

    deep: Mapping = field(default_factory=dict)
    training: Mapping = field(default_factory=dict)
    refit: bool = False
    shipped: Mapping = field(default_factory=dict)     # {interval multiple: "models/<name>"}
    bilinear_refit: bool = False
    equilibria: tuple = ()
    ensemble_seeds: tuple = ()
    symmetry: tuple | None = None
    baselines: tuple = ()
    controllers: Mapping = field(default_factory=dict)

    def __post_init__(self):
        seeds = tuple(self.ensemble_seeds)
        if seeds and not self.bilinear_refit:
            raise KoopocError(f"ensemble_seeds: the members serve the averaged bilinear refit, expected "
                              f"bilinear_refit=True, got ensemble_seeds={seeds} without it")
        if self.symmetry is not None and len(self.symmetry) != 2:
            raise KoopocError(f"symmetry: expected (state_signs, input_signs), got {self.symmetry!r}")
        main = dict(self.deep).get("seed", 0)
        if any(not isinstance(s, int) or isinstance(s, bool) for s in seeds) or len(set(seeds) | {main}) != len(seeds) + 1:
            raise KoopocError(f"ensemble_seeds: expected distinct integer seeds other than the model's ({main}), got {seeds}")

    def augmented(self, data):
        """``data`` and, under ``symmetry``, its reflected image after it (the Deep Koopman
        lifts' training data; the EDMD baselines see ``data`` as it is)."""
        return data if self.symmetry is None else type(data).concatenate([data, data.reflected(*self.symmetry)])

    def deep_settings(self, seed: int | None = None) -> dict:
        """The DeepKoopman settings, from ``seed`` instead of the model's own (an ensemble member)."""
        return dict(self.deep) if seed is None else {**self.deep, "seed": seed}


def member_folder(folder, seed: int) -> str:
    """Where the ensemble member trained from ``seed`` beside the model in ``folder`` lives."""
    return f"{folder}-seed{seed}"


@dataclass(frozen=True)
class MPCSpec:
    """Controller settings shared by Koopman MPC and NMPC, so both are judged on one cost."""

    horizon: int
    Q: tuple
    R: tuple
    u_min: tuple | None = None
    u_max: tuple | None = None
    x_min: tuple | None = None
    x_max: tuple | None = None
    R_delta: tuple | None = None
    Q_terminal: tuple | None = None      # the weight at k = N (default Q)
    sqp_iterations: int = 1              # Koopman MPC on a bilinear model: QPs per step
    bilinear_prediction: str = "lifted"  # ... and how it predicts: "lifted" or "relifted"
    jit: bool = False                    # compile Koopman MPC's Riccati step to C (KoopmanMPC(jit=...))
    terminal_lqr_at: tuple | None = None  # re-lifted: Q_terminal = the model's LQR cost-to-go at (x_e, u_e)
    # Koopman MPC's state bounds tightened by this much per state: a learned model's prediction
    # errs, and the true plant must stay within the bounds themselves
    koopman_state_margin: tuple | None = None
    solver: str = "daqp"
    use_input_reference: bool = False
    nmpc_initial_guess: object = "rollout"

    def __post_init__(self):
        if self.bilinear_prediction not in ("lifted", "relifted"):
            raise KoopocError(f"bilinear_prediction: expected 'lifted' or 'relifted', got {self.bilinear_prediction!r}")
        if self.terminal_lqr_at is not None:
            if len(self.terminal_lqr_at) != 2:
                raise KoopocError(f"terminal_lqr_at: expected a rest (x_e, u_e), got {self.terminal_lqr_at!r}")
            if self.Q_terminal is not None:
                raise KoopocError("Q_terminal, terminal_lqr_at: expected one terminal weight, got both")


@dataclass(frozen=True)
class TrackingTask:
    """Track ``n_references`` held-out trajectories at each control interval multiple of the
    data's dt; passes when the tracking MAE is at most ``mae_max`` with no failed solve."""

    n_references: int = 5
    intervals: tuple = (1,)
    mae_max: float = 1e-3


@dataclass(frozen=True)
class SetpointTask:
    """Reach and hold set points from given starts within ``duration`` seconds; passes when every
    judged error stays below ``tolerance`` over the final ``hold_seconds`` with no failed solve
    in that time. ``cases`` are (label, x0, target state)."""

    cases: tuple
    duration: float
    tolerance: tuple
    hold_seconds: float = 1.0
    intervals: tuple = (1,)


@dataclass(frozen=True)
class GoalTask:
    """Reach a goal set from given starts within a step budget.

    Each case starts from a state, either given (``cases``: (label, x0)) or the plant's own
    seeded initial state (``seeds``: ``plant.reset(seed)``, as a gymnasium plant has). The
    controllers are asked to track ``target``, a state inside the goal set, for ``max_steps``
    steps. A case passes when the state enters the box ``goal_low <= x <= goal_high`` (per state;
    +-inf leaves a state free) within ``max_steps`` steps with no failed solve before it got
    there. The report gives the steps to the goal and the energy, the sum over those steps of
    ``u^T u`` (the input's squared magnitude; times dt it is the integral of |u|^2).

    Examples
    --------
    >>> task = GoalTask(seeds=(0, 1), target=(0.5, 0.0), goal_low=(0.45, 0.0),
    ...                 goal_high=(float("inf"),) * 2, max_steps=300)
    >>> task.reached([[0.0, 0.0], [0.46, 0.01]])
    1
    """

    target: tuple
    goal_low: tuple
    goal_high: tuple
    max_steps: int
    cases: tuple = ()
    seeds: tuple = ()
    intervals: tuple = (1,)

    def __post_init__(self):
        import numpy as np

        from .errors import as_array, as_bounds, check_positive

        check_positive(self.max_steps, "max_steps", integer=True)
        target = as_array(self.target, "target", (None,))
        low, high = as_bounds(self.goal_low, self.goal_high, target.shape[0], "goal")
        outside = np.flatnonzero((target < low) | (target > high))
        if outside.size:
            raise KoopocError(f"target: expected a state inside the goal set, got target[{outside[0]}] = "
                              f"{target[outside[0]]} outside [{low[outside[0]]}, {high[outside[0]]}]")
        cases = []
        for case in self.cases:
            if not isinstance(case, (tuple, list)) or len(case) != 2 or not isinstance(case[0], str):
                raise KoopocError(f"cases: expected (label, x0) pairs, got {case!r}")
            cases.append((case[0], tuple(as_array(case[1], f"cases {case[0]!r} x0", target.shape).tolist())))
        for seed in self.seeds:
            if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
                raise KoopocError(f"seeds: expected non-negative integers, got {seed!r}")
        if not cases and not self.seeds:
            raise KoopocError("cases, seeds: expected at least one start, got none")
        object.__setattr__(self, "cases", tuple(cases))
        object.__setattr__(self, "target", tuple(target.tolist()))
        object.__setattr__(self, "goal_low", tuple(float(v) for v in low))
        object.__setattr__(self, "goal_high", tuple(float(v) for v in high))

    def reached(self, x) -> int | None:
        """The first sample index of ``x`` (T, nx) inside the goal set, or None."""
        import numpy as np

        X = np.asarray(x, dtype=float)
        inside = np.all((X >= np.asarray(self.goal_low)) & (X <= np.asarray(self.goal_high)), axis=1)
        hits = np.flatnonzero(inside)
        return int(hits[0]) if hits.size else None


@dataclass(frozen=True)
class Problem:
    """A plant factory ``plant(dt)``, its data, model, controller settings, task, the ranges a
    sweep may search (``search_space``: {parameter: (low, high) or list of choices}; a parameter
    of ``kp.DeepKoopman`` or of its ``fit``), the training settings a sweep trial changes
    (``sweep_training``, over ``model.training``: a shorter budget per trial), and controllers
    that need no learned model, run beside the MPCs (``baseline_controllers``: (label,
    ``factory(plant)``) pairs; each controller follows the controller protocol, ``horizon`` 0 for
    a feedback rule). The plant may be a black box (``kp.plants.BlackBox``): NMPC on the true
    model then does not run, and the report says so."""

    name: str
    plant: Callable
    dt: float
    data: DataSpec
    model: ModelSpec
    mpc: MPCSpec
    task: TrackingTask | SetpointTask | GoalTask
    search_space: Mapping = field(default_factory=dict)
    sweep_training: Mapping = field(default_factory=dict)
    description: str = ""
    baseline_controllers: tuple = ()     # (label, factory(plant) -> controller): run beside the MPCs

    def plant_at(self, multiple: int):
        return self.plant(dt=self.dt * multiple)

    def training_at(self, multiple: int) -> dict:
        """The fit settings at ``multiple`` times dt: trajectories keep their duration, so there
        are ``multiple`` times fewer windows, and ``multiple`` times the epochs keep the number of
        optimiser steps."""
        training = dict(self.model.training)
        if "epochs" in training:
            training["epochs"] = int(training["epochs"]) * multiple
        return training

    def data_params(self, multiple: int) -> dict:
        params = dict(self.data.params)
        if self.data.points_param and multiple != 1:
            n = params[self.data.points_param]
            params[self.data.points_param] = (n - 1) // multiple + 1
        return params


@dataclass(frozen=True)
class HistorianSpec:
    """The historian a pipeline model learns from: synthesized over ``hours`` with ``seed`` (and
    ``synthesize`` options), or read from ``path`` (CSV or Parquet, with ``tags``); resampled to
    ``dt``; its whole days split in time order into ``days`` = (train, validation, test), so the
    judged days are held out; ``lineup`` (running stations' inputs) selects the data the model is for,
    default every input running."""

    states: tuple
    inputs: tuple
    dt: float = 60.0
    hours: float = 14 * 24.0
    seed: int = 0
    synthesize: Mapping = field(default_factory=dict)
    path: str | None = None
    tags: Mapping | None = None
    days: tuple = (10, 2, 2)
    lineup: tuple | None = None


@dataclass(frozen=True)
class ScheduleScenario:
    """A delivery schedule to run from the steady state at ``start_flow`` (the operators' common
    frequency) for ``duration`` seconds: ``flows`` (m^3/h) from ``times`` (s); with ``preview`` the
    controllers see the schedule ahead, else only the target in force; ``maop`` (kPa) a pressure
    restriction on the whole line for this schedule (default the line's own MAOP)."""

    label: str
    times: tuple
    flows: tuple
    start_flow: float
    duration: float
    preview: bool = False
    maop: float | None = None


@dataclass(frozen=True)
class PipelineProblem:
    """A pipeline: the line factory ``line(dt)``, its historian, the Deep Koopman model learned
    from it (``ModelSpec``: settings, training, refit, ``shipped`` folder under key 1), the schedule
    MPC's options (:class:`koopoc.mpc.ScheduleMPC`, with ``horizon``), the operator rule's PI
    settings, and the schedules the controllers are compared on. ``lineups``: more line-ups to
    learn a model for, each (running station names, shipped folder), trained with the same
    settings on the historian's stretches that ran it; with them Koopman MPC takes each target's
    line-up from the dispatch table (:func:`koopoc.mpc.dispatch_lineups`).
    ``lineup_historian``: fields of :class:`HistorianSpec` the line-ups' models learn from instead
    (another record, e.g. of operators who stop stations by a line-up table)."""

    name: str
    line: Callable
    historian: HistorianSpec
    model: ModelSpec
    mpc: Mapping
    scenarios: tuple
    rule: Mapping = field(default_factory=dict)
    lineups: tuple = ()
    lineup_historian: Mapping = field(default_factory=dict)
    description: str = ""

    def for_lineup(self, running) -> "PipelineProblem":
        """This problem with its historian (and so its model) for the line-up ``running``."""
        from dataclasses import replace

        inputs = tuple(f"f_{s}" for s in running)
        unknown = [i for i in inputs if i not in self.historian.inputs]
        if unknown or not inputs:
            raise KoopocError(f"running: expected station names of inputs {self.historian.inputs}, got {list(running)}")
        ordered = tuple(i for i in self.historian.inputs if i in inputs)
        historian = replace(self.historian, **self.lineup_historian) if ordered != self.historian.inputs \
            else self.historian
        return replace(self, historian=replace(historian, lineup=ordered))

    @property
    def running(self) -> tuple:
        """The station names of the line-up this problem's model is for."""
        return tuple(n[2:] for n in (self.historian.lineup or self.historian.inputs))

    def models(self) -> list:
        """(line-up problem, shipped folder) of every model: the main one, then ``lineups``."""
        main = [(self, self.model.shipped.get(1))]
        return main + [(self.for_lineup(running), folder) for running, folder in self.lineups]




def load_problem(name_or_path) -> "Problem | PipelineProblem":
    """A shipped problem by name (``dubins``) or a problem file by path; its ``problem`` variable."""
    from .resources import problems_dir

    if not isinstance(name_or_path, (str, Path)):
        raise KoopocError(f"problem: expected a shipped name or a path to a .py file, got {type(name_or_path).__name__}")
    path = Path(name_or_path)
    if path.suffix != ".py":
        path = problems_dir() / f"{name_or_path}.py"
    if not path.is_file():
        shipped = sorted(p.stem for p in problems_dir().glob("*.py"))
        raise KoopocError(f"problem: expected a shipped name {shipped} or a path to a .py file, got {str(name_or_path)!r}")
    spec = importlib.util.spec_from_file_location(f"koopoc_problem_{path.stem}", path)
    module = importlib.util.module_from_spec(spec)
    try:
        spec.loader.exec_module(module)
    except SyntaxError as exc:
        raise KoopocError(f"{path}:{exc.lineno}: syntax error: {exc.msg}") from None
    except Exception as exc:    # the problem file's own error: where in it, and what
        frames = [f for f in traceback.extract_tb(exc.__traceback__) if Path(f.filename).resolve() == path.resolve()]
        line = f":{frames[-1].lineno}" if frames else ""
        raise KoopocError(f"{path}{line}: the problem file failed ({type(exc).__name__}: {exc})") from None
    problem = getattr(module, "problem", None)
    if not isinstance(problem, (Problem, PipelineProblem)):
        raise KoopocError(f"{path}: expected a variable `problem = kp.Problem(...)`, got {type(problem).__name__}")
    return with_model_root(problem, problem_root(path))


def problem_root(path) -> Path:
    """The folder a problem file's relative model paths start from: the one holding its
    ``problems/`` folder (so ``models/dubins`` of the shipped problems is the installation's), or
    the file's own folder when it is not in a folder named ``problems``."""
    folder = Path(path).resolve().parent
    return folder.parent if folder.name == "problems" else folder


def with_model_root(problem, root: Path):
    """``problem`` with its relative shipped model folders made absolute under ``root``, so no
    command looks for them in the working directory."""
    from dataclasses import replace

    def absolute(folder):
        return None if folder is None else str(Path(root, folder))    # an absolute folder stays as it is

    model = replace(problem.model, shipped={k: absolute(v) for k, v in problem.model.shipped.items()},
                    controllers={k: (label, absolute(f)) for k, (label, f) in problem.model.controllers.items()})
    if isinstance(problem, PipelineProblem):
        return replace(problem, model=model, lineups=tuple((r, absolute(f)) for r, f in problem.lineups))
    return replace(problem, model=model)

