"""``koopoc sweep``: a hyperparameter search judged by closed-loop control (thesis sections 4.1.4
and 4.2.1: a low training error does not predict good control), on an Optuna study.

Each trial draws network and training settings from the problem's ``search_space``, trains the
Deep Koopman model with them as ``koopoc run`` trains it (one training path,
:mod:`koopoc.app.training`; the problem's ``sweep_training`` budget), runs the problem's
closed-loop task on the *validation* references and records both errors. The study lives in a storage that many
processes can share: SQLite in the sweep folder by default, or any database URL Optuna takes
(PostgreSQL, MySQL), so workers on many machines join one study by giving the same URL and study
name. Workers keep a heartbeat: a trial whose worker died is marked failed by the next worker (or
run) that opens the study, and running the same command again resumes the study until the
requested number of trials has finished. The results (tables, Pareto set, rank correlation,
figures, the best model exported with its card) are in :mod:`koopoc.app.sweep_results`.
"""
from __future__ import annotations

import contextlib
import logging
import math
import multiprocessing
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import (
    ArgumentError,
    FileError,
    KoopocError,
    TrainingError,
    check_positive,
)
from ..problem import Problem
from . import sweep_results
from .cache import cached_data
from .cards import shifts
from .problems import load_problem
from .run import closed_loop_error
from .training import DEEP, judged_label, lift_settings, lifted_models, train_lifts

log = logging.getLogger(__name__)
OBJECTIVES = ("control", "training")
FINISHED = ("COMPLETE", "PRUNED")


@dataclass(frozen=True)
class SweepConfig:
    """What ``koopoc sweep`` was asked for. ``problem`` is a shipped name or a path (workers load
    it again in their own process); ``trials`` counts finished (complete or pruned) trials of
    the whole study, across runs and machines."""

    problem: str
    trials: int
    storage: str | None = None
    study: str | None = None
    workers: int = 1
    objectives: tuple = ("control",)
    seed: int = 0
    out: str = "runs"
    export: str | None = None
    heartbeat: int = 10
    progress: bool = True

    def __post_init__(self):
        check_positive(self.trials, "trials", integer=True)
        check_positive(self.workers, "workers", integer=True)
        check_positive(self.heartbeat, "heartbeat", integer=True)
        objectives = tuple(self.objectives)
        if not objectives or objectives[0] != "control" or len(set(objectives)) != len(objectives) \
                or not set(objectives) <= set(OBJECTIVES):
            raise ArgumentError(f"objectives: expected ('control',) or ('control', 'training'), got {objectives}")
        object.__setattr__(self, "objectives", objectives)


def study_name(config: SweepConfig, problem: Problem) -> str:
    return config.study or f"{problem.name}-sweep"


def sweep_folder(config: SweepConfig, problem: Problem) -> Path:
    """runs/sweep-<study>: a fixed folder, so that the same command finds its study again."""
    return Path(config.out) / f"sweep-{study_name(config, problem)}"


def open_study(config: SweepConfig, problem: Problem):
    """Create or load the study (same name, same storage: same study)."""
    import warnings

    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    # heartbeats are "experimental" in Optuna; they are what makes a killed worker's trial fail cleanly
    warnings.filterwarnings("ignore", category=optuna.exceptions.ExperimentalWarning)
    url = config.storage or f"sqlite:///{sweep_folder(config, problem).resolve() / 'study.db'}"
    engine = {"connect_args": {"timeout": 60}} if url.startswith("sqlite") else None
    try:
        storage = _rdb_storage(url, config.heartbeat, engine)
    except ImportError as exc:
        raise KoopocError(f"--storage: {url!r} needs a database driver that is not installed ({exc}); "
                          "for PostgreSQL: pip install 'psycopg[binary]'") from None
    except Exception as exc:    # SQLAlchemy's errors for bad URLs, refused connections, ...
        raise KoopocError(f"--storage: cannot open {url!r} ({type(exc).__name__}: {str(exc).splitlines()[0]})") from None
    single = len(config.objectives) == 1
    sampler = optuna.samplers.TPESampler(seed=config.seed)
    pruner = optuna.pruners.MedianPruner(n_startup_trials=4, n_warmup_steps=3) if single else None
    study = optuna.create_study(storage=storage, study_name=study_name(config, problem), load_if_exists=True,
                                directions=["minimize"] * len(config.objectives), sampler=sampler, pruner=pruner)
    stored = study.user_attrs.get("objectives")
    if stored is None:
        study.set_user_attr("objectives", list(config.objectives))
        study.set_user_attr("problem", problem.name)
    elif tuple(stored) != config.objectives:
        raise ArgumentError(f"--objectives: study {study.study_name!r} optimises {tuple(stored)}, asked for {config.objectives}")
    return study


def _rdb_storage(url: str, heartbeat: int, engine, attempts: int = 5):
    """Optuna's RDBStorage; a few tries, since processes that open a new database at the same
    moment race to create its tables (one gets an IntegrityError and finds them made on retry)."""
    import time

    import optuna
    import sqlalchemy.exc

    for attempt in range(attempts):
        try:
            return optuna.storages.RDBStorage(url, heartbeat_interval=heartbeat, engine_kwargs=engine)
        except (sqlalchemy.exc.IntegrityError, sqlalchemy.exc.OperationalError):
            if attempt == attempts - 1:
                raise
            time.sleep(0.2 * (attempt + 1))


def finished_states() -> tuple:
    """The trial states that count toward ``--trials``: complete and pruned."""
    import optuna

    return tuple(getattr(optuna.trial.TrialState, s) for s in FINISHED)


def n_finished(study) -> int:
    return len(study.get_trials(deepcopy=False, states=finished_states()))


def fail_stale_trials(study) -> list[int]:
    """Mark failed the running trials whose worker is dead; return their numbers.

    Optuna's :func:`optuna.storages.fail_stale_trials` fails a running trial whose last heartbeat
    is older than the storage's grace period (``grace_period``, by default twice the heartbeat
    interval), but passes over a running trial with no heartbeat at all: a worker killed between
    ``study.ask()`` and its heartbeat thread's first record leaves such a trial, which nothing
    would ever fail. This fails those too once their ``datetime_start`` is older than the same
    grace period (a live worker records its first heartbeat as the trial starts). A trial with a
    recent heartbeat, or one started within the grace period, is left alone, so live workers on
    other machines sharing the storage keep theirs (``datetime_start`` is read on the clock of
    the machine that started the trial, so the clocks of machines sharing a study must agree to
    well within the grace period). Without heartbeats (or where Optuna's internals differ from
    those checked, see :func:`_numbers_with_heartbeat`) only Optuna's own rule applies.

    Parameters
    ----------
    study : optuna.study.Study
        An open study on an RDB storage (SQLite file or database URL) with heartbeats.

    Returns
    -------
    list of int
        The numbers of the trials failed for lack of any heartbeat (those Optuna's rule failed
        are not listed).
    """
    import datetime
    import warnings

    import optuna

    with warnings.catch_warnings():    # "experimental", as Optuna's own optimize loop says when it calls it
        warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
        optuna.storages.fail_stale_trials(study)       # RUNNING trials whose heartbeat stopped
    running = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,))
    if not running:
        return []
    # read the trials before their heartbeats: a heartbeat recorded in between spares its trial
    found = _numbers_with_heartbeat(study, [t.number for t in running])
    if found is None:
        return []
    grace_s, beating = found
    now = datetime.datetime.now(datetime.timezone.utc)
    failed = []
    for trial in running:
        if trial.number in beating or trial.datetime_start is None:
            continue
        # Optuna stores datetime_start in UTC and hands it back as naive local time: compare aware
        age_s = (now - trial.datetime_start.astimezone(datetime.timezone.utc)).total_seconds()
        if age_s <= grace_s:
            continue
        try:
            study.tell(trial.number, state=optuna.trial.TrialState.FAIL, skip_if_finished=False)
        except optuna.exceptions.UpdateFinishedTrialError:
            continue        # another process finished or failed it in the meantime
        log.warning("trial %d: running for %.0f s without a single heartbeat (its worker died as it started); "
                    "marked failed", trial.number, age_s)
        failed.append(trial.number)
    return failed


def _numbers_with_heartbeat(study, numbers: list[int]) -> tuple[float, set[int]] | None:
    """(grace period in s, those of ``numbers`` that have a heartbeat record) for the study; None
    where heartbeats are off, and None with a warning logged where Optuna's internals are not
    those this was checked against or the database cannot be read.

    Private Optuna API, kept to this one function: Optuna has no public way to ask whether a
    trial has a heartbeat record (:class:`~optuna.trial.FrozenTrial` does not carry it), so this
    reads the ``trial_heartbeats`` table through Optuna's SQLAlchemy model
    (``optuna.storages._rdb.models``) and the RDBStorage behind ``study._storage`` (wrapped in
    ``_CachedStorage``); the grace period is computed as ``RDBStorage._get_stale_trial_ids``
    does (``grace_period``, else twice ``heartbeat_interval``). Checked against Optuna 5.1.0
    with SQLAlchemy 2.1 only; another version whose internals differ gets the warning, not a
    wrong answer, unless it keeps these names with another meaning.
    """
    try:
        import sqlalchemy
        import sqlalchemy.exc
    except ImportError:        # no SQLAlchemy: no RDB storage either
        return None
    try:
        from optuna.storages._rdb import models

        storage = study._storage
        storage = getattr(storage, "_backend", storage)       # _CachedStorage -> RDBStorage
        interval = storage.get_heartbeat_interval()
        if interval is None:
            return None         # heartbeats off: a trial's age says nothing about its worker
        grace_s = float(2 * interval if storage.grace_period is None else storage.grace_period)
        trial, beat = models.TrialModel, models.TrialHeartbeatModel
        query = (sqlalchemy.select(trial.number).join(beat, beat.trial_id == trial.trial_id)
                 .where(trial.study_id == study._study_id, trial.number.in_(numbers)))
        with storage.engine.connect() as connection:
            return grace_s, {int(n) for n in connection.execute(query).scalars()}
    except (ImportError, AttributeError, TypeError, sqlalchemy.exc.SQLAlchemyError) as exc:
        log.warning("cannot read the trials' heartbeats (%s: %s); running trials that never sent one are "
                    "left as they are", type(exc).__name__, exc)
        return None


# -- one trial -----------------------------------------------------------------------------
def suggest(trial, space) -> dict:
    """Draw one setting per ``space`` entry: (low, high) of ints -> an int, of floats -> a float
    (log-uniform when 0 < low and high / low >= 10), a list -> one of its items."""
    params = {}
    for name, spec in space.items():
        if isinstance(spec, list):
            labels = [str(c) for c in spec]
            if len(set(labels)) != len(labels):
                raise ArgumentError(f"search_space[{name!r}]: choices must differ, got {spec}")
            params[name] = spec[labels.index(trial.suggest_categorical(name, labels))]
            continue
        if not (isinstance(spec, tuple) and len(spec) == 2) or not spec[0] < spec[1]:
            raise ArgumentError(f"search_space[{name!r}]: expected (low, high) with low < high or a list of "
                                f"choices, got {spec!r}")
        low, high = spec
        if all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in spec):
            params[name] = trial.suggest_int(name, int(low), int(high))
        else:
            params[name] = trial.suggest_float(name, float(low), float(high), log=0 < low and high / low >= 10)
    return params


def trial_settings(problem: Problem, params: dict) -> tuple[dict, dict]:
    """(DeepKoopman settings, fit settings) of a trial: the problem's, then the sweep's training
    budget, then the drawn parameters, each sent where its name belongs
    (:func:`koopoc.app.training.lift_settings`)."""
    return lift_settings(problem, 1, params, training=problem.sweep_training)


class TrialObjective:
    """Train the problem's model as ``koopoc run`` does (:mod:`koopoc.app.training`: the lift and
    its ensemble members, on the data and its mirror image, refitted, saved under
    ``folder/trials/<n>``), with the trial's settings; run the task on the validation references
    with Koopman MPC on the model the problem's controller of record plans on
    (:func:`koopoc.app.training.judged_label`: its bilinear refit where that is the controller of
    record, else the lift); record both errors, pass/fail and timings as trial attributes.

    The training error (reported to the pruner each epoch of the lift's training, and the second
    objective) is the eq. 3.26 loss without the weight penalty on the validation split at the
    problem's own num_shifts and num_shifts_middle, so that trials drawing other values stay
    comparable."""

    def __init__(self, problem: Problem, folder: Path, objectives: tuple):
        self.problem, self.folder, self.objectives = problem, Path(folder), objectives
        self.plant = problem.plant_at(1)
        data = cached_data(problem, 1)
        self.train, self.val, _ = data.split(problem.data.split, seed=problem.data.seed)
        self.reference_shifts = shifts(problem.model.training)

    def __call__(self, trial):
        import time

        import optuna
        import torch

        from ..koopman.evaluate import koopman_loss
        from ..koopman.losses import evaluate_losses

        start = time.perf_counter()
        deep, training = trial_settings(self.problem, suggest(trial, self.problem.search_space))
        trial.set_user_attr("settings", {"model": _jsonable(deep), "training": _jsonable(training)})
        prune = len(self.objectives) == 1
        # one yardstick for every trial: the loss at the problem's own Sp and T, whatever this
        # trial trains with (a longer Sp or T alone makes a trial's own loss larger)
        Sp, T = self.reference_shifts
        Xv, Uv = (torch.tensor(a, dtype=torch.float32) for a in self.val.windows(max(Sp, T)))

        def report(model, record):
            if prune and record["phase"] == "total":
                device = next(model.net.parameters()).device
                with torch.no_grad():
                    value = evaluate_losses(model.net, Xv.to(device), Uv.to(device), num_shifts=Sp,
                                            num_shifts_middle=T).as_floats()["unregularised"]
                trial.report(value, record["epoch"])
                if trial.should_prune():
                    raise optuna.TrialPruned(f"pruned at epoch {record['epoch']}")

        lifts = train_lifts(self.problem.model, self.train, self.val, self.folder / "trials" / f"{trial.number:04d}",
                            deep=deep, training=training, callback=report)
        judged = judged_label(self.problem)
        models = lifted_models(self.problem, [lift.folder for lift in lifts], self.train, self.val,
                               bilinear=judged != DEEP)
        trial.set_user_attr("training_time_s", time.perf_counter() - start)
        lifted = models[DEEP]
        training_error = koopman_loss(lifted, self.val, Sp, T)["total"]
        control_error, n_passed, n_cases = closed_loop_error(self.problem, models[judged], self.val)
        trial.set_user_attr("judged_model", judged)
        trial.set_user_attr("training_error", training_error)
        trial.set_user_attr("control_error", control_error)
        trial.set_user_attr("passed", n_passed == n_cases)
        trial.set_user_attr("cases_passed", f"{n_passed} of {n_cases}")
        trial.set_user_attr("latent_size", lifted.k - (self.plant.nx if deep.get("include_state", True) else 0))
        trial.set_user_attr("wall_time_s", time.perf_counter() - start)
        if not (math.isfinite(control_error) and math.isfinite(training_error)):
            raise TrainingError(f"trial {trial.number}: non-finite error (control {control_error}, training {training_error})")
        return control_error if prune else (control_error, training_error)


def _jsonable(settings: dict) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in settings.items()}


def check_study_file(folder: Path) -> None:
    """Refuse a sweep folder whose trials/ has models but whose SQLite study is missing, empty or
    not a database: starting a new study there would mix new trials with the old ones' models."""
    db, trials = folder / "study.db", folder / "trials"
    if not trials.is_dir() or not any(trials.iterdir()):
        return
    try:
        with open(db, "rb") as f:
            head = f.read(16)
    except FileNotFoundError:
        head = b""
    if head != b"SQLite format 3\x00":
        raise FileError(f"{db}: damaged or missing (expected the SQLite study of the {trials} beside it); "
                        f"restore it, or move {folder} aside to start a new sweep")


# -- workers -----------------------------------------------------------------------------------
def _exit_with_parent(parent: int) -> None:
    """End this worker process when the sweep that started it dies, even by kill -9: on Linux
    the kernel sends SIGTERM (PR_SET_PDEATHSIG); everywhere a watchdog thread also checks once a
    second that the parent is still ours, so no worker trains on as an orphan."""
    import signal
    import sys
    import threading
    import time

    if sys.platform.startswith("linux"):
        import ctypes

        with contextlib.suppress(OSError, AttributeError):
            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)     # 1 = PR_SET_PDEATHSIG

    def watch():
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    if os.getppid() != parent:      # died before we asked
        os._exit(1)
    threading.Thread(target=watch, name="koopoc-parent-watchdog", daemon=True).start()


def _work(config: SweepConfig, index: int, n_trials: int, parent: int | None = None) -> None:
    """One worker: ``n_trials`` trials on the shared study, stopping early once the study has
    ``config.trials`` finished ones (other workers or machines count too). ``parent``: the pid of
    the sweep that spawned this worker process, which must not outlive it."""
    import optuna

    if parent is not None:
        _exit_with_parent(parent)
        import torch

        torch.set_num_threads(1)     # one core a worker process
    problem = load_problem(config.problem)
    study = open_study(config, problem)
    # a seed of its own per worker and per resumption, so that no two draw the same sequence
    seed = config.seed + 1000 * index + len(study.get_trials(deepcopy=False))
    study.sampler = optuna.samplers.TPESampler(seed=seed)
    objective = TrialObjective(problem, sweep_folder(config, problem), config.objectives)
    stop = optuna.study.MaxTrialsCallback(config.trials, states=finished_states())
    study.optimize(objective, n_trials=n_trials, callbacks=[stop], catch=(KoopocError, RuntimeError, ValueError),
                   show_progress_bar=config.progress and config.workers == 1)


def sweep(config: SweepConfig):
    """Run (or resume) the sweep; return (report path, results) from :mod:`koopoc.app.sweep_results`."""
    problem = load_problem(config.problem)
    if not problem.search_space:
        raise ArgumentError(f"{problem.name}: the problem has no search_space to sweep")
    trial_settings(problem, {name: None for name in problem.search_space})   # names checked before any work
    folder = sweep_folder(config, problem)
    folder.mkdir(parents=True, exist_ok=True)
    if config.storage is None:
        check_study_file(folder)
    study = open_study(config, problem)
    fail_stale_trials(study)     # trials of dead workers (heartbeat lost, or never sent) -> failed
    cached_data(problem, 1, progress=config.progress)     # once, before workers race for the cache
    remaining = max(config.trials - n_finished(study), 0)
    quotas = [remaining // config.workers + (i < remaining % config.workers) for i in range(config.workers)]
    quotas = [q for q in quotas if q]
    log.info("study %s: %d finished, %d to run on %d workers", study.study_name, n_finished(study), remaining, len(quotas))
    if len(quotas) == 1:
        _work(config, 0, quotas[0])
    elif quotas:
        context = multiprocessing.get_context("spawn")
        processes = [context.Process(target=_work, args=(config, i, q, os.getpid()), name=f"koopoc-sweep-{i}")
                     for i, q in enumerate(quotas)]
        for p in processes:
            p.start()
        for p in processes:
            p.join()
        bad = [p.exitcode for p in processes if p.exitcode != 0]
        if bad:
            log.warning("%d sweep workers exited with codes %s", len(bad), bad)
    study = open_study(config, problem)
    fail_stale_trials(study)     # none of a dead worker's trials reaches the report as RUNNING
    return sweep_results.write(config, problem, study, folder)
