"""Runs extended past their recorded end by joining them where their states meet.

A plant's state is Markov: from wherever a recorded run passes close to a state of another run,
that run's recorded continuation, with its own inputs, is what the plant does next (up to the
distance between the two states, carried along by the dynamics). Joining runs there gives runs
longer than any one recorded, so that a learner can be trained and validated on predictions past
the recorded length; the join distance is what it costs, and a join is made only within a
tolerance.
"""
from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

from ..errors import ArgumentError, check_optional_number, check_positive
from .trajectories import Trajectories

__all__ = ["Joined", "extend_runs", "median_step", "MAX_JOINS"]

#: The most joins one extended run is made of (each adds at least half a run; the bound keeps the
#: cost of data of many very short runs in hand).
MAX_JOINS = 16


@dataclasses.dataclass(frozen=True)
class Joined:
    """What :func:`extend_runs` made (read-only).

    Parameters
    ----------
    data : Trajectories
        Every run, in the data's order, extended as far as joins within the tolerance allowed,
        at most to ``steps`` (a run already that long is kept as recorded).
    steps : int
        The length asked for.
    tolerance : float
        The largest join distance allowed (standardised states, see :func:`extend_runs`).
    joins : int
        The joins made.
    largest_join : float
        Their largest distance (0 when there were none).
    """

    data: Trajectories
    steps: int
    tolerance: float
    joins: int
    largest_join: float

    @property
    def reached(self) -> int:
        """How many runs reached ``steps``."""
        return int(np.sum(self.data.lengths >= self.steps))

    @property
    def runs(self) -> int:
        """How many runs there are."""
        return self.data.n_traj

    def full(self) -> Trajectories | None:
        """The runs that reached ``steps`` (None when none did)."""
        full = np.flatnonzero(self.data.lengths >= self.steps)
        return self.data[full] if full.size else None

    def summary(self) -> dict:
        """The figures as a JSON-serialisable dict (no data)."""
        return {"steps": self.steps, "tolerance": self.tolerance, "reached": self.reached, "runs": self.runs,
                "joins": self.joins, "largest_join": self.largest_join}


def _standardised(data: Trajectories, scale) -> list[np.ndarray]:
    if scale is None:
        scale = data.scaling().x_std
    else:
        scale = np.asarray(scale, dtype=float).reshape(-1)
        if scale.shape != (data.nx,) or not np.all(np.isfinite(scale)) or np.any(scale <= 0):
            raise ArgumentError(f"scale: expected {data.nx} finite positive numbers (one per state), got {scale}")
    return [np.asarray(x) / scale for x in data.x_list]


def median_step(data: Trajectories, scale=None) -> float:
    """The median distance between consecutive states, each state divided by the data's std.

    Parameters
    ----------
    data : Trajectories
        Runs with at least one transition.
    scale : array_like (nx,), optional
        The divisor of each state instead of the data's std.

    Returns
    -------
    float
        The median of ``||(x[k+1] - x[k]) / std||`` over every transition: :func:`extend_runs`'s
        default tolerance.
    """
    steps = [np.linalg.norm(np.diff(x, axis=0), axis=1) for x in _standardised(data, scale) if len(x) > 1]
    if not steps:
        raise ArgumentError("data: expected a trajectory with at least one step, got none")
    return float(np.median(np.concatenate(steps)))


def extend_runs(data: Trajectories, steps: int, *, tolerance: float | None = None, scale=None) -> Joined:
    """Each run extended to ``steps`` steps by joining it to the recorded continuations of others.

    From a run's last state the nearest state of another run is found among the states that
    have at least half of their run still ahead (each join adds at least half a run); if it is
    within ``tolerance``, the other run's inputs from that state on and its states after it are
    appended, and so on until the run is ``steps`` long. A run already in the chain is not joined
    again, so nothing is replayed, and a run is made of at most :data:`MAX_JOINS` joins.
    Distances are Euclidean in states divided by the data's standard deviation per channel
    (:meth:`Trajectories.scaling`, or ``scale``), angles as recorded (a joined run is continuous
    in the recorded coordinates). A run that meets no state within ``tolerance`` before it is
    ``steps`` long ends there; a run longer than ``steps`` is kept as recorded. Of equally near
    states, the one with the most steps ahead is taken. Deterministic (the same data give the
    same runs).

    Parameters
    ----------
    data : Trajectories
        The recorded runs.
    steps : int
        The length of the extended runs (transitions).
    tolerance : float, optional
        The largest join distance (inclusive); default :func:`median_step` of ``data`` (in the
        same units), so that a join moves the state by no more than the median sampling step does.
    scale : array_like (nx,), optional
        The divisor of each state in the distances instead of the data's std (a validation set
        joined in the training data's units).

    Returns
    -------
    Joined
        The extended runs and what the joins cost.

    Examples
    --------
    One run of 300 steps (a decaying spiral) cut into runs of 100 that overlap by half: joined,
    the three runs that have 200 steps ahead of their start are the long run again.

    >>> import numpy as np, koopoc as kp
    >>> t = np.arange(301) * 0.05
    >>> x = np.exp(-0.2 * t)[:, None] * np.stack([np.sin(t), np.cos(t)], axis=1)
    >>> parts = kp.Trajectories([x[k:k + 101] for k in range(0, 201, 50)],
    ...                         [np.zeros((100, 0)) for _ in range(0, 201, 50)], dt=0.05)
    >>> joined = kp.data.extend_runs(parts, 200)
    >>> joined.reached, joined.largest_join, joined.data.lengths.tolist()
    (3, 0.0, [200, 200, 200, 150, 100])
    >>> bool(np.array_equal(joined.full().x_list[0], x[:201]))
    True
    """
    if not isinstance(data, Trajectories):
        raise ArgumentError(f"data: expected koopoc Trajectories, got {type(data).__name__}")
    check_positive(steps, "steps", integer=True)
    check_optional_number(tolerance, "tolerance", 0, "distance")
    if tolerance is None:
        tolerance = median_step(data, scale)
    xs, us = data.x_list, data.u_list
    scaled = _standardised(data, scale)
    # the states with at least half of their run ahead: (run, step) of each
    lengths = np.asarray(data.lengths, dtype=int)
    run_of = np.repeat(np.arange(len(us)), np.where(lengths > 0, lengths // 2 + 1, 0))
    step_of = np.concatenate([np.arange(n // 2 + 1) for n in lengths if n > 0] or [np.zeros(0, dtype=int)])
    ahead = lengths[run_of] - step_of
    tree = cKDTree(np.stack([scaled[j][m] for j, m in zip(run_of, step_of)])) if len(run_of) else None
    out_x, out_u, joins, largest = [], [], 0, 0.0
    for i in range(len(xs)):
        parts_x, parts_u, used, length, distances = [xs[i]], [us[i]], {i}, len(us[i]), []
        last = scaled[i][-1]
        while length < steps and tree is not None and len(distances) < MAX_JOINS:
            near = _nearest_unused(tree, last, float(tolerance), run_of, ahead, used)
            if near is None:
                break
            distance, k = near
            j, m = int(run_of[k]), int(step_of[k])
            parts_x.append(xs[j][m + 1:])
            parts_u.append(us[j][m:])
            used.add(j)
            distances.append(distance)
            length += len(us[j]) - m
            last = scaled[j][-1]
        keep = max(steps, len(us[i]))
        out_x.append(np.concatenate(parts_x)[:keep + 1])
        out_u.append(np.concatenate(parts_u)[:keep])
        joins += len(distances)
        largest = max([largest, *distances])
    return Joined(data._like(out_x, out_u), int(steps), float(tolerance), joins, largest)


def _nearest_unused(tree, point, tolerance, run_of, ahead, used):
    """(distance, index) of the pool's nearest state within ``tolerance`` whose run is not in
    ``used`` (of equally near ones, the one with the most steps ahead); None if there is none."""
    # the tree's bound is strict (and compares squares): query a little past the tolerance, then keep
    # the distances within it
    bound = tolerance * (1 + 1e-9) + 1e-150
    k = 16
    while True:
        k = min(k, tree.n)
        distance, index = tree.query(point, k=k, distance_upper_bound=bound)
        distance, index = np.atleast_1d(distance), np.atleast_1d(index)
        found = np.isfinite(distance)
        free = [(float(d), int(n)) for d, n in zip(distance[found], index[found])
                if d <= tolerance and int(run_of[n]) not in used]
        nearest = [(d, n) for d, n in free if d == free[0][0]] if free else []
        if nearest and (len(nearest) < len(free) or not found.all() or k == tree.n):
            return max(nearest, key=lambda dn: (ahead[dn[1]], -dn[1]))
        if not found.all() or k == tree.n:   # every state within tolerance was looked at
            return None
        k *= 4
