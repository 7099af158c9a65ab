"""Time-delay coordinates: the last few observations and inputs as one vector.

When the measured outputs do not determine the state (an angle without its rate), a short
history of them does, for an observable plant: the delay vector

    z_k = [o_k, o_{k-1}, ..., o_{k-d+1}, u_{k-1}, ..., u_{k-d+1}]      (d p + (d - 1) nu entries)

of the ``d`` latest observations o (p each) and the ``d - 1`` inputs between them follows
z_{k+1} = G(z_k, u_k), a state-space model of its own, which a Koopman learner lifts like any
state. :func:`delay_embed` turns Trajectories of observations into Trajectories of delay vectors
(each trajectory loses its first d - 1 samples, which have no full history), and
:func:`delay_vector` builds z_k online from the history a controller has seen, in the same layout.
With d = 1, z_k = o_k.

Examples
--------
>>> import numpy as np, koopoc as kp
>>> data = kp.Trajectories(np.arange(12.0).reshape(1, 6, 2), np.ones((1, 5, 1)), dt=0.1,
...                        state_names=("p", "v"))
>>> z = kp.data.delay_embed(data, 2, observed=["p"])
>>> z.state_names, z.x_list[0][0].tolist(), z.nu
(('p', 'p[k-1]', 'u0[k-1]'), [2.0, 0.0, 1.0], 1)
"""
from __future__ import annotations

import numpy as np

from ..errors import ArgumentError, as_array, check_positive
from .trajectories import Trajectories

__all__ = ["delay_embed", "delay_names", "delay_size", "delay_vector", "observed_indices"]


def _check_delays(delays) -> int:
    check_positive(delays, "delays", integer=True)
    return int(delays)


def delay_size(n_observed: int, nu: int, delays: int) -> int:
    """The length d p + (d - 1) nu of the delay vector of ``delays`` = d observations of p =
    ``n_observed`` values and the nu-input history between them.

    Parameters
    ----------
    n_observed : int
        p >= 1, the values in one observation o_k.
    nu : int
        The plant's input dimension, >= 0 (0: no input history).
    delays : int
        d >= 1, the observations in the delay vector.

    Returns
    -------
    int
        d p + (d - 1) nu; p when d = 1.

    Raises
    ------
    KoopocError
        When ``n_observed`` or ``delays`` is not a positive integer, or ``nu`` not an integer >= 0.

    Examples
    --------
    >>> delay_size(2, 1, 3)
    8
    """
    check_positive(n_observed, "n_observed", integer=True)
    if isinstance(nu, bool) or not isinstance(nu, (int, np.integer)) or nu < 0:
        raise ArgumentError(f"nu: expected an integer >= 0, got {nu!r}")
    d = _check_delays(delays)
    return d * int(n_observed) + (d - 1) * int(nu)


def observed_indices(observed, state_names) -> tuple[int, ...]:
    """The state indices ``observed`` names (indices or names, in the given order), or all
    states when ``observed`` is None.

    Parameters
    ----------
    observed : None, int, str, or sequence of int or str
        The measured states, by index or by name, each at most once; None: every state.
    state_names : sequence of str
        The names of the states, which also fix their number.

    Returns
    -------
    tuple of int
        The indices, in the order of ``observed``.

    Raises
    ------
    KoopocError
        For an unknown name, an index out of range, a repeated state or an empty ``observed``.

    Examples
    --------
    >>> observed_indices(["theta", 0], ("x", "xdot", "theta", "thetadot"))
    (2, 0)
    """
    names = tuple(state_names)
    if observed is None:
        return tuple(range(len(names)))
    if isinstance(observed, (str, int, np.integer)):
        observed = [observed]
    out = []
    for o in observed:
        i = names.index(o) if isinstance(o, str) and o in names else o
        if isinstance(i, (bool, np.bool_)) or not isinstance(i, (int, np.integer)) or not 0 <= i < len(names):
            raise ArgumentError(f"observed: expected state indices in [0, {len(names)}) or names in {names}, got {o!r}")
        if int(i) in out:
            raise ArgumentError(f"observed: expected each state at most once, got {names[int(i)]!r} twice")
        out.append(int(i))
    if not out:
        raise ArgumentError("observed: expected at least one observed state, got none")
    return tuple(out)


def delay_names(observation_names, input_names, delays: int) -> tuple[str, ...]:
    """The names of the delay vector's entries: ``theta``, ``theta[k-1]``, ..., ``F[k-1]``, ...

    Parameters
    ----------
    observation_names : sequence of str
        The names of the p observed values, in the order of o_k.
    input_names : sequence of str
        The names of the nu inputs.
    delays : int
        d >= 1, the observations in the delay vector.

    Returns
    -------
    tuple of str
        d p + (d - 1) nu names in :func:`delay_embed`'s layout: the observations o_k (their own
        names), then o_{k-1} ... o_{k-d+1} (``name[k-j]``), then the inputs u_{k-1} ... u_{k-d+1}
        (``name[k-j]``).

    Examples
    --------
    >>> delay_names(("theta",), ("F",), 3)
    ('theta', 'theta[k-1]', 'theta[k-2]', 'F[k-1]', 'F[k-2]')
    """
    d = _check_delays(delays)
    obs = [n if j == 0 else f"{n}[k-{j}]" for j in range(d) for n in observation_names]
    return tuple(obs + [f"{n}[k-{j}]" for j in range(1, d) for n in input_names])


def delay_vector(observations, inputs) -> np.ndarray:
    """z_k from the latest observations (d, p), oldest first (o_{k-d+1} ... o_k), and the inputs
    between them (d - 1, nu), oldest first (u_{k-d+1} ... u_{k-1}), in :func:`delay_embed`'s layout.

    Parameters
    ----------
    observations : array_like (d, p)
        The d latest observations, oldest first, the last row o_k; d >= 1, p >= 1.
    inputs : array_like (d - 1, nu)
        The inputs applied between them, oldest first (u_{k-d+1} ... u_{k-1}).

    Returns
    -------
    ndarray (d p + (d - 1) nu,)
        [o_k, ..., o_{k-d+1}, u_{k-1}, ..., u_{k-d+1}], the layout of :func:`delay_embed` and
        :func:`delay_names`.

    Raises
    ------
    KoopocError
        When ``observations`` is empty or ``inputs`` does not have d - 1 rows.

    Examples
    --------
    >>> delay_vector([[1.0], [2.0], [3.0]], [[10.0], [20.0]]).tolist()
    [3.0, 2.0, 1.0, 20.0, 10.0]
    >>> delay_vector([[1.0, 2.0]], []).tolist()       # d = 1: the latest observation alone
    [1.0, 2.0]
    """
    O = as_array(observations, "observations", (None, None))
    if O.shape[0] == 0 or O.shape[1] == 0:
        raise ArgumentError(f"observations: expected (d, p) with d >= 1 and p >= 1, got shape {O.shape}")
    U = np.asarray(inputs, dtype=float)
    # no past inputs (d = 1, or an autonomous plant): any empty array stands for the (d - 1, 0) block
    U = as_array(np.zeros((O.shape[0] - 1, 0)) if U.size == 0 else U, "inputs", (O.shape[0] - 1, None))
    return np.concatenate([O[::-1].ravel(), U[::-1].ravel()])


def delay_embed(data: Trajectories, delays: int, observed=None) -> Trajectories:
    """The delay-vector Trajectories of ``data``'s observed states (see the module docstring).

    Parameters
    ----------
    data : Trajectories
        Observations (or full states, of which ``observed`` picks the measured ones) and inputs.
    delays : int, >= 1
        d: how many observations the delay vector holds (d - 1 past ones beside the latest).
    observed : sequence of int or str, optional
        The states that are measured, by index or name, in the order they enter z; default all.

    Returns
    -------
    Trajectories
        Trajectory i of T_i + 1 samples gives T_i - d + 2 delay vectors z_{d-1} ... z_{T_i} with
        the inputs u_{d-1} ... u_{T_i - 1}; names from :func:`delay_names`, each delayed copy
        of an angle an angle, units repeated, and ``meta["delay"]`` recording d, the observed
        and the source states.

    Raises
    ------
    KoopocError
        When a trajectory has fewer than d samples (it has no full history; none is dropped).

    Examples
    --------
    >>> import numpy as np, koopoc as kp
    >>> X = np.arange(8.0).reshape(1, 4, 2); U = 10 * np.arange(1.0, 4.0).reshape(1, 3, 1)
    >>> z = kp.data.delay_embed(kp.Trajectories(X, U, dt=1.0), 2, observed=[0])
    >>> z.x_list[0].tolist(), z.u_list[0].ravel().tolist()
    ([[2.0, 0.0, 10.0], [4.0, 2.0, 20.0], [6.0, 4.0, 30.0]], [20.0, 30.0])
    """
    if not isinstance(data, Trajectories):
        raise ArgumentError(f"data: expected koopoc Trajectories, got {type(data).__name__}")
    d = _check_delays(delays)
    obs = observed_indices(observed, data.state_names)
    xs, us = [], []
    for i, (x, u) in enumerate(data):
        if len(x) < d:
            raise ArgumentError(f"data: expected every trajectory to have at least delays={d} samples (a full "
                                f"history), got {len(x)} in trajectory {i}")
        O = x[:, obs]
        n = len(x) - d + 1
        # column block j holds o_{k-j} (and u_{k-j}) for the rows k = d-1 ... T_i
        parts = [O[d - 1 - j: d - 1 - j + n] for j in range(d)]
        parts += [u[d - 1 - j: d - 1 - j + n] for j in range(1, d)]
        xs.append(np.hstack(parts))
        us.append(u[d - 1:])
    names = [data.state_names[i] for i in obs]
    units = [data.state_units[i] for i in obs]
    angles = [j * len(obs) + m for j in range(d) for m, i in enumerate(obs) if i in data.angles]
    meta = {**data.meta, "delay": {"delays": d, "observed": names, "source_states": list(data.state_names)}}
    return Trajectories(xs, us, data.dt, state_names=delay_names(names, data.input_names, d),
                        input_names=data.input_names, input_units=data.input_units,
                        state_units=[*(units * d), *(list(data.input_units) * (d - 1))], angles=angles, meta=meta)
