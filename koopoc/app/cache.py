"""The jobs' one data cache: what a problem's data or historian takes minutes to make is made once,
kept under the data cache's folder (:func:`koopoc.resources.cache_dir`), and read from there
again, each entry named by a hash of everything that made it (a change to any of it makes a new
entry; delete the folder at any time)."""
from __future__ import annotations

import hashlib
import inspect
import json
from pathlib import Path

from .. import __version__
from ..data import Trajectories
from ..defaults import DATA_CACHE
from ..resources import cache_dir


def entry(stem: str, key, cache=None, suffix: str = "") -> Path:
    """The path of the cache entry ``<stem>-<hash of key>[suffix]`` under ``cache`` (default: the
    data cache).

    Parameters
    ----------
    stem : str
        The entry's readable part, e.g. ``dubins-x1``.
    key : list
        Everything that made the entry (JSON, with ``str`` for what JSON cannot hold).
    cache : path-like, optional
        The cache's folder (default ``cache_dir() / DATA_CACHE``).
    suffix : str, optional
        The file's suffix (``.parquet``); none for an entry of several files.

    Returns
    -------
    Path
    """
    folder = cache_dir() / DATA_CACHE if cache is None else Path(cache)
    digest = hashlib.sha1(json.dumps(key, default=str).encode()).hexdigest()[:12]
    return folder / f"{stem}-{digest}{suffix}"


def cached_data(problem, multiple: int, cache=None, progress: bool = False) -> Trajectories:
    """The problem's data at ``multiple`` times its dt, generated once and kept in ``cache``
    (default: the data cache, :func:`koopoc.resources.cache_dir`).

    Parameters
    ----------
    problem : Problem
    multiple : int
        Control interval multiple.
    cache : path-like, optional
        The cache's folder.
    progress : bool, default False
        Show the generator's progress where it has one.

    Returns
    -------
    Trajectories
    """
    params = problem.data_params(multiple)
    plant = problem.plant_at(multiple)
    key = [problem.name, problem.data.generator.__name__, problem.dt * multiple, problem.data.seed,
           sorted(params.items()), repr(plant), plant.u_min, plant.u_max, plant.x_min, plant.x_max, __version__]
    path = entry(f"{problem.name}-x{multiple}", key, cache)
    if path.with_suffix(".json").exists():
        return Trajectories.load(path)
    if "progress" in inspect.signature(problem.data.generator).parameters:
        params["progress"] = progress
    data = problem.data.generator(plant, seed=problem.data.seed, **params)
    path.parent.mkdir(parents=True, exist_ok=True)
    data.save(path)
    return data


def historian_frame(problem, cache=None):
    """A pipeline problem's historian as a frame: read from its path, or synthesized once and
    kept in ``cache`` (default: the data cache, :func:`koopoc.resources.cache_dir`).

    Parameters
    ----------
    problem : PipelineProblem
    cache : path-like, optional
        The cache's folder.

    Returns
    -------
    pandas.DataFrame
    """
    import pandas as pd

    from ..pipeline.synthesis import SYNTHESIS_VERSION, synthesize

    spec = problem.historian
    if spec.path is not None:
        path = Path(spec.path)
        return pd.read_parquet(path) if path.suffix == ".parquet" else pd.read_csv(path, dtype=str, keep_default_na=False)
    line = problem.line(1.0)
    key = [problem.name, spec.hours, spec.seed, sorted(spec.synthesize.items()), repr(line),
           [repr(s) for s in line.stations], line.params, __version__, SYNTHESIS_VERSION]
    path = entry(f"{problem.name}-historian", key, cache, ".parquet")
    if path.exists():
        return pd.read_parquet(path)
    record = synthesize(line, hours=spec.hours, seed=spec.seed, **spec.synthesize)
    record.write(path)
    return record.frame
