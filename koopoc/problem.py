"""A Problem: everything ``koopoc run`` needs, as frozen configs a problem file fills in.

A problem file (``problems/dubins.py``) is a short Python file that defines ``problem``::

    problem = kp.Problem(name="dubins", plant=kp.plants.DubinsCar, data=kp.DataSpec(...), ...)

``koopoc run dubins`` finds the shipped file by name; ``koopoc run path/to/mine.py`` runs yours
(the loading is the application's, :func:`koopoc.app.problems.load_problem`).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Mapping

from .defaults import QP_SOLVER
from .errors import ArgumentError


@dataclass(frozen=True)
class DataSpec:
    """How to make the data: ``generator(plant, seed=seed, **params)`` -> Trajectories, split by
    trajectory. ``points_param`` names the parameter holding samples per trajectory, so that a
    coarser control interval keeps the trajectories' duration.

    Parameters
    ----------
    generator : callable
        ``generator(plant, seed=seed, **params)`` returning :class:`koopoc.Trajectories`, e.g.
        :func:`koopoc.data.dubins_bezier`.
    params : mapping, optional
        Keyword arguments of ``generator`` besides the plant and the seed.
    seed : int, default 0
        The generator's seed; the split uses it too.
    split : tuple of float, default (0.8, 0.1, 0.1)
        Fractions of trajectories for training, validation and test.
    points_param : str, optional
        The name of the parameter in ``params`` that holds samples per trajectory.

    Examples
    --------
    >>> import koopoc as kp
    >>> spec = kp.DataSpec(kp.data.dubins_bezier, params={"n_traj": 70, "n_points": 1000},
    ...                    points_param="n_points")
    >>> spec.split
    (0.8, 0.1, 0.1)
    """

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
    :func:`koopoc.save_controller` and ``koopoc run`` loads instead of fitting that model again.

    Parameters
    ----------
    deep : mapping, optional
        Keyword arguments of :class:`koopoc.DeepKoopman` (``num_real``, ``widths``, ``seed``, ...).
    training : mapping, optional
        Keyword arguments of ``DeepKoopman.fit`` (``epochs``, ``num_shifts``, ...).
    refit : bool, default False
        Refit A and B by least squares on the learned lift after training.
    shipped : mapping, optional
        {control interval multiple: model folder}, e.g. ``{1: "models/dubins"}``.
    bilinear_refit : bool, default False
        Run a bilinear refit of the learned lift (A, B and N_i) beside the linear model.
    equilibria : tuple, optional
        Rests (x_e, u_e) the bilinear refit holds exactly.
    ensemble_seeds : tuple of int, optional
        Seeds of more lifts trained alike, shipped as ``<shipped>-seed<s>``, whose bilinear refits
        are averaged with the model's own; needs ``bilinear_refit``.
    symmetry : tuple, optional
        (state_signs, input_signs) of a reflection the plant is symmetric under.
    baselines : tuple, optional
        The EDMD baselines: (label, dictionary factory) or (label, dictionary factory, EDMD
        options).
    controllers : mapping, optional
        {control interval multiple: (model label, shipped controller folder)}.
    rollout_refit : mapping, optional
        Keyword arguments of :func:`koopoc.koopman.rollout_refit.rollout_refit` (``horizon``,
        ``stride``, ``max_iter``): after the least-squares bilinear refits, their state rows are
        refitted on the average's multi-step re-lifted error (validated on the validation split,
        holding ``equilibria``); needs ``bilinear_refit``.

    Examples
    --------
    >>> import koopoc as kp
    >>> spec = kp.ModelSpec(deep={"num_real": 4}, shipped={1: "models/vdp"})
    >>> spec.deep_settings(seed=3)
    {'num_real': 4, 'seed': 3}
    """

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
    rollout_refit: Mapping | None = None

    def __post_init__(self):
        seeds = tuple(self.ensemble_seeds)
        if self.rollout_refit is not None and not self.bilinear_refit:
            raise ArgumentError("rollout_refit: it refits the bilinear refits' state rows, expected bilinear_refit=True, "
                                f"got rollout_refit={dict(self.rollout_refit)} without it")
        if seeds and not self.bilinear_refit:
            raise ArgumentError(f"ensemble_seeds: the members serve the averaged bilinear refit, expected "
                                f"bilinear_refit=True, got ensemble_seeds={seeds} without it")
        if self.symmetry is not None and len(self.symmetry) != 2:
            raise ArgumentError(f"symmetry: expected (state_signs, input_signs), got {self.symmetry!r}")
        main = dict(self.deep).get("seed", 0)
        if any(not isinstance(s, int) or isinstance(s, bool) for s in seeds) or len(set(seeds) | {main}) != len(seeds) + 1:
            raise ArgumentError(f"ensemble_seeds: expected distinct integer seeds other than the model's ({main}), got {seeds}")

    def augmented(self, data):
        """``data`` and, under ``symmetry``, its reflected image after it (the Deep Koopman
        lifts' training data; the EDMD baselines see ``data`` as it is).

        Parameters
        ----------
        data : Trajectories
            Training or validation data.

        Returns
        -------
        Trajectories
        """
        return data if self.symmetry is None else type(data).concatenate([data, data.reflected(*self.symmetry)])

    def deep_settings(self, seed: int | None = None) -> dict:
        """The DeepKoopman settings, from ``seed`` instead of the model's own (an ensemble member).

        Parameters
        ----------
        seed : int, optional
            The member's seed; None keeps the model's own settings.

        Returns
        -------
        dict
        """
        return dict(self.deep) if seed is None else {**self.deep, "seed": seed}


def member_folder(folder, seed: int) -> str:
    """Where the ensemble member trained from ``seed`` beside the model in ``folder`` lives."""
    return f"{folder}-seed{seed}"


@dataclass(frozen=True)
class MPCSpec:
    """Controller settings shared by Koopman MPC and NMPC, so both are judged on one cost.

    Parameters
    ----------
    horizon : int
        Prediction horizon N in control steps.
    Q, R : tuple of float
        Diagonal state and input weights.
    u_min, u_max : tuple of float, optional
        Input bounds (default: the plant's).
    x_min, x_max : tuple of float, optional
        State bounds.
    R_delta : tuple of float, optional
        Weight on the input's change from one step to the next.
    Q_terminal : tuple of float, optional
        The state weight at k = N (default Q).
    sqp_iterations : int, default 1
        Koopman MPC on a bilinear model: QPs per control step.
    sqp_relinearise_above : float, optional
        A QP keeps the last sensitivities where the plan drifted less than this fraction of the
        input range since they were taken (``KoopmanMPC(sqp_relinearise_above=...)``; None:
        KoopmanMPC's default, every QP linearises).
    sqp_tolerance : float, optional
        Their stopping test, a fraction of each input's range (``KoopmanMPC(sqp_tolerance=...)``;
        None: KoopmanMPC's default).
    bilinear_prediction : {"lifted", "relifted"}, default "lifted"
        How Koopman MPC predicts on a bilinear model (``KoopmanMPC(prediction=...)``).
    jit : bool, default False
        Compile Koopman MPC's Riccati step to C (``KoopmanMPC(jit=...)``).
    terminal_lqr_at : tuple, optional
        A rest (x_e, u_e): the re-lifted Koopman MPC's terminal weight is the model's LQR
        cost-to-go there; excludes ``Q_terminal``.
    koopman_state_margin : tuple of float, optional
        How much Koopman MPC's state bounds are tightened per state (not NMPC's): a learned
        model's prediction errs, and the true plant must stay within the bounds themselves.
    solver : str, default "daqp"
        Koopman MPC's QP solver.
    use_input_reference : bool, default False
        Weigh u - u_ref instead of u (the data's inputs as the reference).
    nmpc_initial_guess : str or array_like, default "rollout"
        NMPC's first initial guess (``NMPC(initial_guess=...)``).

    Examples
    --------
    >>> import koopoc as kp
    >>> kp.MPCSpec(horizon=25, Q=(10.0, 1.0), R=(0.1,)).solver
    'daqp'
    """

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
    sqp_relinearise_above: float | None = None  # ... a QP linearises anew once the plan drifted more
    sqp_tolerance: float | None = None   # ... and stop once a step moves no input by this part of its range
    bilinear_prediction: str = "lifted"  # ... and how it predicts: "lifted" or "relifted"
    jit: bool = False                    # compile Koopman MPC's Riccati step to C (KoopmanMPC(jit=...))
    terminal_lqr_at: tuple | None = None  # re-lifted: Q_terminal = the model's LQR cost-to-go at (x_e, u_e)
    # Koopman MPC's state bounds tightened by this much per state: a learned model's prediction
    # errs, and the true plant must stay within the bounds themselves
    koopman_state_margin: tuple | None = None
    solver: str = QP_SOLVER
    use_input_reference: bool = False
    nmpc_initial_guess: object = "rollout"

    def __post_init__(self):
        if self.bilinear_prediction not in ("lifted", "relifted"):
            raise ArgumentError(f"bilinear_prediction: expected 'lifted' or 'relifted', got {self.bilinear_prediction!r}")
        if self.terminal_lqr_at is not None:
            if len(self.terminal_lqr_at) != 2:
                raise ArgumentError(f"terminal_lqr_at: expected a rest (x_e, u_e), got {self.terminal_lqr_at!r}")
            if self.Q_terminal is not None:
                raise ArgumentError("Q_terminal, terminal_lqr_at: expected one terminal weight, got both")


@dataclass(frozen=True)
class TrackingTask:
    """Track ``n_references`` held-out trajectories at each control interval multiple of the
    data's dt; passes when the tracking MAE is at most ``mae_max`` with no failed solve.

    Parameters
    ----------
    n_references : int, default 5
        Held-out test trajectories to track.
    intervals : tuple of int, default (1,)
        Control intervals, as multiples of the data's dt.
    mae_max : float, default 1e-3
        The largest tracking MAE that passes.

    Examples
    --------
    >>> import koopoc as kp
    >>> kp.TrackingTask(n_references=5, intervals=(1, 5), mae_max=1.32e-3).intervals
    (1, 5)
    """

    n_references: int = 5
    intervals: tuple = (1,)
    mae_max: float = 1e-3


@dataclass(frozen=True)
class SetpointTask:
    """Reach and hold set points from given starts within ``duration`` seconds; passes when every
    judged error stays below ``tolerance`` over the final ``hold_seconds`` with no failed solve
    in that time. ``cases`` are (label, x0, target state).

    Parameters
    ----------
    cases : tuple
        (label, x0, target state) triples.
    duration : float
        Seconds each case runs.
    tolerance : tuple of float
        The largest error per state that passes over the final ``hold_seconds``.
    hold_seconds : float, default 1.0
        How long the errors must stay within ``tolerance`` at the end.
    intervals : tuple of int, default (1,)
        Control intervals, as multiples of the data's dt.

    Examples
    --------
    >>> import koopoc as kp
    >>> task = kp.SetpointTask(cases=(("to the origin", [1.0, 0.0], [0.0, 0.0]),), duration=5.0,
    ...                        tolerance=(0.05, 0.05))
    >>> task.hold_seconds
    1.0
    """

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
    ``u^T u`` (the input's squared magnitude; times dt it is the integral of ``|u|^2``).

    Parameters
    ----------
    target : tuple of float
        The state the controllers track, inside the goal set.
    goal_low, goal_high : tuple of float
        The goal box per state; +-inf leaves a state free.
    max_steps : int
        The step budget of each case.
    cases : tuple, optional
        (label, x0) starts.
    seeds : tuple of int, optional
        Seeds of the plant's own initial states (``plant.reset(seed)``).
    intervals : tuple of int, default (1,)
        Control intervals, as multiples of the data's dt.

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
            raise ArgumentError(f"target: expected a state inside the goal set, got target[{outside[0]}] = "
                                f"{target[outside[0]]} outside [{low[outside[0]]}, {high[outside[0]]}]")
        cases = []
        for case in self.cases:
            if not isinstance(case, (tuple, list)) or len(case) != 2 or not isinstance(case[0], str):
                raise ArgumentError(f"cases: expected (label, x0) pairs, got {case!r}")
            cases.append((case[0], tuple(as_array(case[1], f"cases {case[0]!r} x0", target.shape).tolist())))
        for seed in self.seeds:
            if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
                raise ArgumentError(f"seeds: expected non-negative integers, got {seed!r}")
        if not cases and not self.seeds:
            raise ArgumentError("cases, seeds: expected at least one start, got none")
        object.__setattr__(self, "cases", tuple(cases))
        object.__setattr__(self, "target", tuple(target.tolist()))
        object.__setattr__(self, "goal_low", tuple(float(v) for v in low))
        object.__setattr__(self, "goal_high", tuple(float(v) for v in high))

    def reached(self, x) -> int | None:
        """The first sample index of ``x`` (T, nx) inside the goal set, or None.

        Parameters
        ----------
        x : array_like, shape (T, nx)
            A state trajectory.

        Returns
        -------
        int or None
        """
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
    model then does not run, and the report says so.

    Parameters
    ----------
    name : str
        The problem's name (run folders, reports).
    plant : callable
        ``plant(dt=...)`` returning the plant, e.g. ``kp.plants.DubinsCar``.
    dt : float
        The data's sampling interval in seconds.
    data : DataSpec
        How to make the data.
    model : ModelSpec
        The learned model and the EDMD baselines.
    mpc : MPCSpec
        The controllers' settings.
    task : TrackingTask, SetpointTask or GoalTask
        What the controllers are judged on.
    search_space : mapping, optional
        {parameter: (low, high) or list of choices} for ``koopoc sweep``.
    sweep_training : mapping, optional
        Training settings a sweep trial changes over ``model.training``.
    description : str, optional
        Text for the report (a problem file passes its docstring).
    baseline_controllers : tuple, optional
        (label, ``factory(plant)``) pairs of controllers that need no learned model.

    Examples
    --------
    >>> import koopoc as kp
    >>> problem = kp.Problem(name="car", plant=kp.plants.DubinsCar, dt=0.01,
    ...                      data=kp.DataSpec(kp.data.dubins_bezier, params={"n_traj": 10, "n_points": 100}),
    ...                      model=kp.ModelSpec(baselines=(("DMDc", kp.dictionaries.Identity),)),
    ...                      mpc=kp.MPCSpec(horizon=20, Q=(100.0, 100.0, 10.0, 10.0), R=(1e-2, 1e-2)),
    ...                      task=kp.TrackingTask(n_references=2))
    >>> problem.plant_at(5).dt
    0.05
    """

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
        """The plant at ``multiple`` times the data's dt.

        Parameters
        ----------
        multiple : int
            Control interval multiple.
        """
        return self.plant(dt=self.dt * multiple)

    def training_at(self, multiple: int) -> dict:
        """The fit settings at ``multiple`` times dt: trajectories keep their duration, so there
        are ``multiple`` times fewer windows, and ``multiple`` times the epochs keep the number of
        optimiser steps.

        Parameters
        ----------
        multiple : int
            Control interval multiple.

        Returns
        -------
        dict
        """
        training = dict(self.model.training)
        if "epochs" in training:
            training["epochs"] = int(training["epochs"]) * multiple
        return training

    def data_params(self, multiple: int) -> dict:
        """The generator's parameters at ``multiple`` times dt: fewer samples per trajectory
        (``data.points_param``), the same duration.

        Parameters
        ----------
        multiple : int
            Control interval multiple.

        Returns
        -------
        dict
        """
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
    default every input running.

    Parameters
    ----------
    states, inputs : tuple of str
        The model's state and input names.
    dt : float, default 60.0
        Resampling interval in seconds.
    hours : float, default 336.0
        Hours to synthesize.
    seed : int, default 0
        The synthesizer's seed.
    synthesize : mapping, optional
        More options of :func:`koopoc.pipeline.synthesize`.
    path : str, optional
        A historian file (CSV or Parquet) to read instead of synthesizing one.
    tags : mapping, optional
        {model name: column} for a file read from ``path``.
    days : tuple of int, default (10, 2, 2)
        Whole days for training, validation and test, in time order.
    lineup : tuple of str, optional
        The running stations' inputs the model is for (default every input).
    """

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
    restriction on the whole line for this schedule (default the line's own MAOP).

    Parameters
    ----------
    label : str
        The schedule's name (``koopoc run pipeline --schedule LABEL``).
    times : tuple of float
        Seconds from the start at which each flow target begins.
    flows : tuple of float
        Delivery flow targets in m^3/h.
    start_flow : float
        The steady flow the run starts from, in m^3/h.
    duration : float
        Seconds to run.
    preview : bool, default False
        Whether the controllers see the schedule ahead.
    maop : float, optional
        A pressure restriction in kPa on the whole line for this schedule.
    """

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
    MPC's options (:class:`koopoc.pipeline.ScheduleMPC`, with ``horizon``), the operator rule's PI
    settings, and the schedules the controllers are compared on. ``lineups``: more line-ups to
    learn a model for, each (running station names, shipped folder), trained with the same
    settings on the historian's stretches that ran it; with them Koopman MPC takes each target's
    line-up from the dispatch table (:func:`koopoc.pipeline.dispatch_lineups`).
    ``lineup_historian``: fields of :class:`HistorianSpec` the line-ups' models learn from instead
    (another record, e.g. of operators who stop stations by a line-up table).

    Parameters
    ----------
    name : str
        The problem's name.
    line : callable
        ``line(dt=...)`` returning a :class:`koopoc.pipeline.Pipeline`.
    historian : HistorianSpec
        The historian the model learns from.
    model : ModelSpec
        The Deep Koopman model's settings, training, refit and ``shipped`` folder (key 1).
    mpc : mapping
        Options of :class:`koopoc.pipeline.ScheduleMPC`, with ``horizon``.
    scenarios : tuple of ScheduleScenario
        The schedules the controllers are compared on.
    rule : mapping, optional
        Options of the operators' rule, :class:`koopoc.pipeline.CommonFrequencyPI`.
    lineups : tuple, optional
        (running station names, shipped folder) of more line-ups to learn a model for.
    lineup_historian : mapping, optional
        Fields of :class:`HistorianSpec` the line-ups' models learn from instead.
    description : str, optional
        Text for the report.
    """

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
        """This problem with its historian (and so its model) for the line-up ``running``.

        Parameters
        ----------
        running : sequence of str
            Names of the running stations.

        Returns
        -------
        PipelineProblem
        """
        from dataclasses import replace

        from .pipeline.names import setpoints

        inputs = setpoints(running)
        unknown = [i for i in inputs if i not in self.historian.inputs]
        if unknown or not inputs:
            raise ArgumentError(f"running: expected station names of inputs {self.historian.inputs}, got {list(running)}")
        ordered = tuple(i for i in self.historian.inputs if i in inputs)
        historian = replace(self.historian, **self.lineup_historian) if ordered != self.historian.inputs \
            else self.historian
        return replace(self, historian=replace(historian, lineup=ordered))

    @property
    def running(self) -> tuple:
        """The station names of the line-up this problem's model is for."""
        from .pipeline.names import stations_of

        return tuple(s.station for s in stations_of(self.historian.lineup or self.historian.inputs, "historian.inputs"))

    def models(self) -> list:
        """(line-up problem, shipped folder) of every model: the main one, then ``lineups``."""
        main = [(self, self.model.shipped.get(1))]
        return main + [(self.for_lineup(running), folder) for running, folder in self.lineups]
