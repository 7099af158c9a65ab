"""The Trajectories container: sampled state/input trajectories of a plant, with splitting,
multi-step windows, scaling statistics, lossless save/load (npz + json, never pickle) and CSV.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from ..errors import ArgumentError, FileError, KoopocError, as_angle_indices, as_array, as_names, check_positive

FORMAT, FORMAT_VERSION = "koopoc.Trajectories", 1


class _IndexError(ArgumentError, IndexError):  # also an IndexError, so that iteration protocols work
    pass


def _frozen(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def _as_meta(meta) -> dict:
    """A normalised copy of ``meta``: numpy scalars/arrays become numbers/lists, tuples lists."""
    if meta is None:
        return {}
    if not isinstance(meta, dict):
        raise ArgumentError(f"meta: expected a JSON-serialisable dict, got {type(meta).__name__}")
    try:
        return json.loads(json.dumps(meta, default=lambda obj: obj.tolist()))  # numpy -> lists/numbers
    except (TypeError, ValueError, AttributeError) as exc:
        raise ArgumentError(f"meta: expected a JSON-serialisable dict, got one that is not ({exc})") from None


def _trajectory_list(value, field: str, hint3: str, hint2: str) -> list[np.ndarray]:
    """``value`` (a 3-D array or a list of 2-D arrays) as a list of float64 2-D copies."""
    if not isinstance(value, (list, tuple)):
        value = as_array(value, field, finite=False)
        if value.ndim != 3:
            raise ArgumentError(f"{field}: expected an array of shape {hint3} or a list of {hint2} arrays, "
                                f"got shape {value.shape}")
    out = [np.array(as_array(v, f"{field}[{i}]", finite=False)) for i, v in enumerate(value)]
    for i, a in enumerate(out):
        if a.ndim != 2:
            raise ArgumentError(f"{field}[{i}]: expected a 2-D array of shape {hint2}, got shape {a.shape}")
    return out


@dataclass(frozen=True, eq=False)
class Scaling:
    """Per-channel statistics over all samples of all trajectories (read-only float arrays).

    ``x_std`` and ``u_std`` are population standard deviations, except that a std of 0 (up to
    rounding: ``std <= 1e-12 * max|value|`` of the channel) is replaced by 1, so that constant
    channels stay unscaled rather than dividing by zero.
    """

    x_mean: np.ndarray
    x_std: np.ndarray
    u_mean: np.ndarray
    u_std: np.ndarray
    x_min: np.ndarray
    x_max: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray

    def __post_init__(self):
        for f in fields(self):
            object.__setattr__(self, f.name, _frozen(np.array(getattr(self, f.name), dtype=float).reshape(-1)))

    def to_dict(self) -> dict:
        """The statistics as a JSON-serialisable dict of lists."""
        return {f.name: getattr(self, f.name).tolist() for f in fields(self)}

    @classmethod
    def from_dict(cls, d: dict) -> "Scaling":
        """Inverse of ``to_dict``."""
        names = [f.name for f in fields(cls)]
        if not isinstance(d, dict) or any(n not in d for n in names):
            raise ArgumentError(f"scaling: expected a dict with keys {names}, got {d!r}")
        values = {n: as_array(d[n], f"scaling {n}", (None,)) for n in names}
        for n in ("x_std", "u_std"):
            if np.any(values[n] <= 0):
                raise ArgumentError(f"scaling {n}: expected positive values, got {values[n].tolist()}")
        sizes = {n: values[n].size for n in names}
        if len({sizes[n] for n in names if n.startswith("x")}) != 1 or len({sizes[n] for n in names if n.startswith("u")}) != 1:
            raise ArgumentError(f"scaling: expected the x_ and the u_ statistics of one length each, got {sizes}")
        return cls(**values)

    @classmethod
    def of_samples(cls, X, U) -> "Scaling":
        """The statistics of the state samples X (n, nx) and input samples U (m, nu).

        Read channel by channel along memory: arrays stored channel-major (Fortran order, as
        ``EDMD.fit`` keeps its tall arrays) are read in place, others copied once.

        Parameters
        ----------
        X : ndarray (n, nx)
            State samples.
        U : ndarray (m, nu)
            Input samples.

        Returns
        -------
        Scaling
        """
        def stats(A):
            A = np.ascontiguousarray(A.T)    # one channel a row: the reductions run along memory (10-30x faster)
            mean, std = A.mean(axis=1), A.std(axis=1)
            std = np.where(std <= 1e-12 * np.abs(A).max(axis=1, initial=0.0), 1.0, std)
            return mean, std, A.min(axis=1, initial=np.inf), A.max(axis=1, initial=-np.inf)

        (xm, xs, xlo, xhi), (um, us, ulo, uhi) = stats(np.asarray(X, dtype=float)), stats(np.asarray(U, dtype=float))
        return cls(xm, xs, um, us, xlo, xhi, ulo, uhi)


class Trajectories:
    """Sampled trajectories x[0..T_i], u[0..T_i-1] of one plant at a fixed sampling time.

    Parameters
    ----------
    x : array_like (n_traj, T+1, nx) or list of array_like (T_i+1, nx)
        States; as a list, trajectories may have unequal lengths.
    u : array_like (n_traj, T, nu) or list of array_like (T_i, nu), or None (meaning nu = 0)
        Inputs, u[k] held from x[k] to x[k+1].
    dt : float
        Sampling time in seconds.
    state_names, input_names, state_units, input_units : sequence of str, optional
        Defaults ``x0, x1, ...``, ``u0, ...`` and empty units.
    angles : sequence of int or str
        States that are angles, by index or by name.
    meta : dict, optional
        JSON-serialisable information (generator, parameters, rejected counts...) kept through
        save/load; stored normalised (tuples become lists, numpy scalars numbers).

    Trajectories are split, windowed and scaled for learning; their arrays are read-only.

    Examples
    --------
    >>> import numpy as np, koopoc as kp
    >>> data = kp.Trajectories(np.zeros((4, 11, 2)), np.zeros((4, 10, 1)), dt=0.1)
    >>> data
    Trajectories(n_traj=4, T=10, nx=2, nu=1, dt=0.1, states=('x0', 'x1'), inputs=('u0',))
    >>> train, val, test = data.split((0.5, 0.25, 0.25), seed=1)
    >>> X, U = data.windows(3)
    >>> X.shape, U.shape
    ((32, 4, 2), (32, 3, 1))
    """

    def __init__(self, x, u, dt, *, state_names=None, input_names=None, state_units=None,
                 input_units=None, angles=(), meta=None):
        check_positive(dt, "dt")
        xs = _trajectory_list(x, "x", "(n_traj, T+1, nx)", "(T_i+1, nx)")
        if not xs:
            raise ArgumentError("x: expected at least one trajectory, got none (empty data)")
        if u is None:
            u = [np.zeros((max(len(xi) - 1, 0), 0)) for xi in xs]
        us = _trajectory_list(u, "u", "(n_traj, T, nu)", "(T_i, nu)")
        if len(us) != len(xs):
            raise ArgumentError(f"u: expected {len(xs)} trajectories (as in x), got {len(us)}")
        nx, nu = xs[0].shape[1], us[0].shape[1]
        if nx == 0:
            raise ArgumentError("x: expected at least one state column (nx >= 1), got nx=0")
        self._state_names = as_names(state_names, nx, "x", "state_names")
        self._input_names = as_names(input_names, nu, "u", "input_names")
        self._state_units = as_names(state_units, nx, None, "state_units")
        self._input_units = as_names(input_units, nu, None, "input_units")
        for i, (xi, ui) in enumerate(zip(xs, us)):
            if len(xi) == 0:
                raise ArgumentError(f"x[{i}]: expected at least one sample (the initial state), got 0 (empty data)")
            if len(ui) != len(xi) - 1:
                raise ArgumentError(f"u[{i}]: expected len(x[{i}]) - 1 = {len(xi) - 1} time steps, got {len(ui)}")
        for field, arrays, n, names in (("x", xs, nx, self._state_names), ("u", us, nu, self._input_names)):
            for i, a in enumerate(arrays):
                if a.shape[1] != n:
                    raise ArgumentError(f"{field}[{i}]: expected n{field}={n} columns (as in {field}[0]), "
                                        f"got {a.shape[1]}")
                bad = np.argwhere(~np.isfinite(a))
                if bad.size:
                    k, c = (int(j) for j in bad[0])
                    raise ArgumentError(f"{field}[{i}]: expected finite values, got {a[k, c]} in trajectory {i} "
                                        f"at time index {k}, column {c} ({names[c]!r})")
        self._x, self._u = [_frozen(xi) for xi in xs], [_frozen(ui) for ui in us]
        self._dt, self._meta = float(dt), _as_meta(meta)
        self._angles = as_angle_indices(angles, self._state_names)

    def _like(self, xs, us, meta=None) -> "Trajectories":
        """New data with this one's dt, names, units, angles (and meta unless given)."""
        return Trajectories(xs, us, self._dt, state_names=self._state_names, input_names=self._input_names,
                            state_units=self._state_units, input_units=self._input_units,
                            angles=self._angles, meta=self._meta if meta is None else meta)

    @classmethod
    def from_plant(cls, plant, x, u, meta=None) -> "Trajectories":
        """Data of ``plant``, whose dt, names, units and angles it takes.

        ``meta`` gets ``"plant": plant.name`` unless it has a ``"plant"`` key already.

        Parameters
        ----------
        plant : Plant
            The plant the data come from.
        x : array_like or list of array_like
            States, as for :class:`Trajectories`.
        u : array_like or list of array_like
            Inputs, as for :class:`Trajectories`.
        meta : dict, optional
            Metadata to keep.

        Returns
        -------
        Trajectories
        """
        return cls(x, u, plant.dt, state_names=plant.state_names, input_names=plant.input_names,
                   state_units=plant.state_units, input_units=plant.input_units, angles=plant.angles,
                   meta={"plant": getattr(plant, "name", "plant"), **_as_meta(meta)})

    # -- properties ---------------------------------------------------------------------------
    n_traj = property(lambda self: len(self._x), doc="Number of trajectories.")
    nx = property(lambda self: self._x[0].shape[1], doc="State dimension.")
    nu = property(lambda self: self._u[0].shape[1], doc="Input dimension (may be 0).")
    dt = property(lambda self: self._dt, doc="Sampling time in seconds.")
    angles = property(lambda self: self._angles, doc="Indices of the states that are angles.")
    state_names = property(lambda self: self._state_names)
    input_names = property(lambda self: self._input_names)
    state_units = property(lambda self: self._state_units)
    input_units = property(lambda self: self._input_units)
    x_list = property(lambda self: list(self._x), doc="States: a list of read-only (T_i+1, nx) arrays.")
    u_list = property(lambda self: list(self._u), doc="Inputs: a list of read-only (T_i, nu) arrays.")
    meta = property(lambda self: json.loads(json.dumps(self._meta)), doc="A copy of the metadata.")
    lengths = property(lambda self: np.array([len(ui) for ui in self._u], dtype=int),
                       doc="Number of transitions T_i of each trajectory.")
    n_samples = property(lambda self: int(self.lengths.sum()), doc="Total number of transitions.")

    def _stacked(self, field: str, arrays) -> np.ndarray:
        if np.ptp(self.lengths):
            raise KoopocError(f"{field}: trajectories have unequal lengths (T from {self.lengths.min()} to "
                              f"{self.lengths.max()}) and do not stack; use {field}_list instead")
        return np.stack(arrays)

    x = property(lambda self: self._stacked("x", self._x),
                 doc="States stacked (n_traj, T+1, nx); only when all lengths are equal.")
    u = property(lambda self: self._stacked("u", self._u),
                 doc="Inputs stacked (n_traj, T, nu); only when all lengths are equal.")

    def __len__(self) -> int:
        return len(self._x)

    def __iter__(self):
        return iter(zip(self._x, self._u))

    def __getitem__(self, index):
        """``data[i]`` is ``(x_i, u_i)``; a slice, an index array or a boolean mask gives a subset."""
        n = self.n_traj
        if isinstance(index, (int, np.integer)):
            if not -n <= index < n:
                raise _IndexError(f"index: expected a trajectory index in [{-n}, {n}), got {index}")
            return self._x[index], self._u[index]
        idx = np.arange(n)[index] if isinstance(index, slice) else np.asarray(index)
        if idx.dtype == bool:
            if idx.shape != (n,):
                raise ArgumentError(f"index: expected a boolean mask of shape ({n},), got {idx.shape}")
            idx = np.flatnonzero(idx)
        if idx.ndim != 1 or (idx.size and not np.issubdtype(idx.dtype, np.integer)):
            raise ArgumentError(f"index: expected an int, a slice, or a 1-D array of ints or bools, got {index!r}")
        if np.any((idx < -n) | (idx >= n)):
            bad = idx[(idx < -n) | (idx >= n)][0]
            raise _IndexError(f"index: expected trajectory indices in [{-n}, {n}), got {bad}")
        if idx.size == 0:
            raise ArgumentError(f"index: expected a selection of at least one trajectory, got none from {index!r}")
        return self._like([self._x[i] for i in idx], [self._u[i] for i in idx])

    @staticmethod
    def concatenate(parts) -> "Trajectories":
        """Join data sets that agree on dt, nx, nu, names, units and angles.

        The metadata is kept when all parts have the same, else it becomes ``{"parts": [...]}``.

        Parameters
        ----------
        parts : sequence of Trajectories
            The data sets, joined in order.

        Returns
        -------
        Trajectories
        """
        parts = list(parts)
        if not parts or not all(isinstance(p, Trajectories) for p in parts):
            raise ArgumentError(f"parts: expected a non-empty sequence of Trajectories, got {parts!r}")
        first = parts[0]
        for j, p in enumerate(parts[1:], 1):
            for attr in ("dt", "nx", "nu", "state_names", "input_names", "state_units", "input_units", "angles"):
                if getattr(p, attr) != getattr(first, attr):
                    raise ArgumentError(f"parts[{j}].{attr}: expected {getattr(first, attr)!r} (as in parts[0]), "
                                        f"got {getattr(p, attr)!r}")
        metas = [p._meta for p in parts]
        meta = metas[0] if all(m == metas[0] for m in metas) else {"parts": metas}
        return first._like([xi for p in parts for xi in p._x], [ui for p in parts for ui in p._u], meta)

    def reflected(self, state_signs, input_signs) -> "Trajectories":
        """Every trajectory's image under the reflection x -> diag(state_signs) x,
        u -> diag(input_signs) u (signs +1 or -1): what a plant symmetric under it produces from
        the reflected start and inputs (the cart-pole: all states and the force negated).

        Parameters
        ----------
        state_signs : array_like of {+1, -1}, shape (nx,)
            The reflection's sign per state.
        input_signs : array_like of {+1, -1}, shape (nu,)
            The reflection's sign per input.

        Returns
        -------
        Trajectories

        Examples
        --------
        >>> import numpy as np, koopoc as kp
        >>> d = kp.Trajectories(np.ones((1, 2, 2)), np.ones((1, 1, 1)), dt=0.1)
        >>> d.reflected([-1, 1], [-1]).x[0, 0], d.reflected([-1, 1], [-1]).u[0, 0]
        (array([-1.,  1.]), array([-1.]))
        """
        s = as_array(state_signs, "state_signs", (self.nx,))
        t = as_array(input_signs, "input_signs", (self.nu,))
        if not (np.all(np.abs(s) == 1) and np.all(np.abs(t) == 1)):
            raise ArgumentError(f"state_signs, input_signs: expected +1 or -1 each, got {s.tolist()}, {t.tolist()}")
        return self._like([xi * s for xi in self._x], [ui * t for ui in self._u])

    # -- learning helpers ---------------------------------------------------------------------
    def split(self, fractions=(0.8, 0.1, 0.1), seed=0) -> tuple["Trajectories", ...]:
        """Split by trajectory (never within one) with a permutation from ``default_rng(seed)``.

        Part sizes are ``fractions * n_traj`` rounded by largest remainder; each part keeps the
        original order of its trajectories and must get at least one.

        Parameters
        ----------
        fractions : sequence of float, default (0.8, 0.1, 0.1)
            The parts' shares of the trajectories.
        seed : int, default 0
            Seed of the permutation.

        Returns
        -------
        tuple of Trajectories
            One part per fraction.
        """
        fr = np.asarray(fractions, dtype=float).reshape(-1)
        if fr.size == 0 or not np.all(np.isfinite(fr)) or np.any(fr <= 0) or abs(fr.sum() - 1) > 1e-9:
            raise ArgumentError(f"fractions: expected positive numbers summing to 1, got {tuple(fractions)}")
        n = self.n_traj
        counts = np.floor(fr * n).astype(int)
        counts[np.argsort(-(fr * n - counts), kind="stable")[: n - counts.sum()]] += 1
        if np.any(counts == 0):
            raise ArgumentError(f"fractions: {n} trajectories split as {tuple(fractions)} give counts "
                                f"{tuple(int(c) for c in counts)}; each part needs at least one trajectory")
        perm = np.random.default_rng(seed).permutation(n)
        return tuple(self[np.sort(perm[e - c:e])] for c, e in zip(counts, np.cumsum(counts)))

    def windows(self, steps: int, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """All windows (x_k..x_{k+steps}, u_k..u_{k+steps-1}), k = 0, stride, ... of each trajectory.

        Returns X (m, steps+1, nx) and U (m, steps, nu); shorter trajectories are skipped.

        Parameters
        ----------
        steps : int
            Steps per window.
        stride : int, default 1
            Steps between the starts of consecutive windows.

        Returns
        -------
        X : ndarray, shape (m, steps + 1, nx)
        U : ndarray, shape (m, steps, nu)
        """
        check_positive(steps, "steps", integer=True)
        check_positive(stride, "stride", integer=True)
        swv = np.lib.stride_tricks.sliding_window_view
        Xs, Us = [], []
        for xi, ui in zip(self._x, self._u):
            if len(ui) >= steps:
                Xs.append(swv(xi, steps + 1, axis=0)[::stride].transpose(0, 2, 1))
                Us.append(swv(ui, steps, axis=0)[::stride].transpose(0, 2, 1))
        if not Xs:
            raise ArgumentError(f"steps: expected at most the longest trajectory's {self.lengths.max()} "
                                f"transitions, got steps={steps}; no window fits")
        return np.concatenate(Xs), np.concatenate(Us)

    def scaling(self) -> Scaling:
        """Mean, std, min, max per channel over all samples; a std of 0 becomes 1 (see `Scaling`)."""
        if self.nu and self.n_samples == 0:
            raise ArgumentError("u: expected at least one input sample for scaling, got none (all T_i = 0)")
        return Scaling.of_samples(np.concatenate(self._x), np.concatenate(self._u))

    # -- files --------------------------------------------------------------------------------
    @staticmethod
    def _paths(path) -> tuple[Path, Path]:
        p = str(path)
        p = p[:-4] if p.endswith(".npz") else p[:-5] if p.endswith(".json") else p
        return Path(p + ".npz"), Path(p + ".json")

    def save(self, path) -> tuple[Path, Path]:
        """Write ``<path>.npz`` (concatenated x, u; lengths) and ``<path>.json``; return both paths.

        ``path`` may carry either suffix or none.

        Parameters
        ----------
        path : str or Path
            Where to write, with ``.npz``, ``.json`` or no suffix.

        Returns
        -------
        tuple of Path
            The ``.npz`` and ``.json`` files.
        """
        from .. import __version__

        npz, js = self._paths(path)
        header = {"format": FORMAT, "format_version": FORMAT_VERSION, "koopoc_version": __version__,
                  "dt": self._dt, "nx": self.nx, "nu": self.nu, "n_traj": self.n_traj,
                  "state_names": self._state_names, "input_names": self._input_names,
                  "state_units": self._state_units, "input_units": self._input_units,
                  "angles": self._angles, "meta": self._meta}
        try:
            with open(npz, "wb") as fh:
                np.savez_compressed(fh, x=np.concatenate(self._x), u=np.concatenate(self._u),
                                    lengths=self.lengths.astype(np.int64))
            js.write_text(json.dumps(header, indent=1))
        except OSError as exc:
            raise FileError(f"path: could not write {npz} and {js} ({exc})") from None
        return npz, js

    @classmethod
    def load(cls, path) -> "Trajectories":
        """Read what `save` wrote (never unpickling); errors name the offending file.

        Parameters
        ----------
        path : str or Path
            The path given to :meth:`save`, with either suffix or none.

        Returns
        -------
        Trajectories
        """
        npz, js = cls._paths(path)
        try:
            h = json.loads(js.read_text())
        except (OSError, ValueError) as exc:
            raise FileError(f"{js}: could not read the trajectory header ({exc})") from None
        if not isinstance(h, dict) or h.get("format") != FORMAT or h.get("format_version") != FORMAT_VERSION:
            got = (h.get("format"), h.get("format_version")) if isinstance(h, dict) else type(h).__name__
            raise FileError(f"{js}: expected format {FORMAT!r} version {FORMAT_VERSION}, got {got}")
        try:
            with np.load(npz, allow_pickle=False) as z:
                x, u, lengths = z["x"], z["u"], z["lengths"]
        except Exception as exc:  # missing file, bad zip, missing key, object arrays (pickle)...
            raise FileError(f"{npz}: could not read the trajectory arrays ({type(exc).__name__}: {exc})") \
                from None
        try:
            nx, nu = int(h["nx"]), int(h["nu"])
            if (lengths.ndim != 1 or not np.issubdtype(lengths.dtype, np.integer) or np.any(lengths < 0)
                    or x.shape != (int(np.sum(lengths + 1)), nx) or u.shape != (int(np.sum(lengths)), nu)):
                raise FileError(f"expected lengths (n_traj,) >= 0, x (sum(T_i+1), {nx}), u (sum(T_i), {nu}); "
                                f"got lengths {lengths.shape}, x {x.shape}, u {u.shape}")
            return cls(np.split(x, np.cumsum(lengths + 1)[:-1]), np.split(u, np.cumsum(lengths)[:-1]), h["dt"],
                       state_names=h["state_names"], input_names=h["input_names"], state_units=h["state_units"],
                       input_units=h["input_units"], angles=h["angles"], meta=h["meta"])
        except (KoopocError, KeyError, TypeError, ValueError) as exc:
            raise FileError(f"{npz}: invalid trajectory data ({type(exc).__name__}: {exc})") from None

    @classmethod
    def from_csv(cls, path, *, trajectory="trajectory", time="t", states, inputs, dt=None,
                 angles=(), meta=None) -> "Trajectories":
        """Read long-format CSV: one row per sample with a trajectory id, a time, states, inputs.

        Rows are in time order within each trajectory; each trajectory's last row has no input
        (empty; ignored if present). dt is inferred from the time column and must be uniform
        (within 1e-9 relative) across all trajectories; the inferred value is rounded to 12
        significant digits. A given ``dt`` is checked instead. Rows in messages count data rows
        from 0 (the header not counted). ``meta`` defaults to the file name and trajectory ids.

        Parameters
        ----------
        path : str or Path
            The CSV file.
        trajectory, time : str
            Names of the trajectory-id and time columns.
        states, inputs : sequence of str
            Names of the state and input columns, in order.
        dt : float, optional
            The sampling time; inferred from the time column when left out, checked when given.
        angles : sequence of int or str, optional
            States that are angles.
        meta : dict, optional
            Metadata to keep (default: the file name and trajectory ids).

        Returns
        -------
        Trajectories
        """
        import pandas as pd

        states, inputs = ([c] if isinstance(c, str) else list(c) for c in (states, inputs))
        try:
            exact = {"float_precision": "round_trip"} if int(pd.__version__.split(".")[0]) < 3 else {}
            df = pd.read_csv(path, **exact)  # pandas >= 3 reads floats exactly by default
        except Exception as exc:
            raise FileError(f"{path}: could not read CSV ({type(exc).__name__}: {exc})") from None
        for col in [trajectory, time, *states, *inputs]:
            if col not in df.columns:
                raise FileError(f"{path}: expected column {col!r}, got columns {list(df.columns)}")
        ids = df[trajectory].isna().to_numpy()
        if len(df) == 0 or ids.any():
            raise FileError(f"{path}: column {trajectory!r}: expected at least one row, each with an id, got "
                            + (f"no id on row {np.argmax(ids)}" if len(df) else "no rows (empty data)"))
        num = {c: pd.to_numeric(df[c], errors="coerce").to_numpy(dtype=float) for c in [time, *states, *inputs]}
        groups = df.groupby(trajectory, sort=False).indices
        if dt is not None:
            check_positive(dt, "dt")
        xs, us, ref = [], [], (None if dt is None else (float(dt), "the given dt"))
        for key, rows in groups.items():
            for col, r in [(c, rows) for c in (time, *states)] + [(c, rows[:-1]) for c in inputs]:
                nan = r[np.isnan(num[col][r])]
                if nan.size:
                    why = " (only the last row of a trajectory may have no input)" if col in inputs else ""
                    raw = df[col].iloc[nan[0]]
                    raise FileError(f"{path}: column {col!r}, row {nan[0]}: expected a number{why}, "
                                    f"got {'NaN (empty)' if pd.isna(raw) else repr(raw)}")
            d = np.diff(num[time][rows])
            if d.size and ref is None:
                ref = (d[0], f"the first step of trajectory {key!r}")
            bad = np.flatnonzero(~(np.abs(d - ref[0]) <= 1e-9 * abs(ref[0])) | (d <= 0)) if d.size else []
            if len(bad):
                raise FileError(f"{path}: column {time!r}, row {rows[bad[0] + 1]} (trajectory {key!r}): "
                                f"expected uniform time steps of {ref[0]} as in {ref[1]}, "
                                f"got a step of {d[bad[0]]}")
            xs.append(np.column_stack([num[c][rows] for c in states]))
            us.append(np.column_stack([num[c][rows[:-1]] for c in inputs] or [np.zeros((len(rows) - 1, 0))]))
        if ref is None:
            raise FileError(f"{path}: column {time!r}: cannot infer dt, every trajectory has one row; pass dt")
        if dt is None:
            dt = float(f"{ref[0]:.12g}")
        if meta is None:
            meta = {"source": str(path), "trajectory_ids": [getattr(k, "item", lambda: k)() for k in groups]}
        return cls(xs, us, dt, state_names=states, input_names=inputs, angles=angles, meta=meta)

    def to_csv(self, path, trajectory="trajectory", time="t") -> None:
        """Write the long format `from_csv` reads: ids 0..n_traj-1, times k*dt, empty last inputs.

        Parameters
        ----------
        path : str or Path
            The CSV file to write.
        trajectory, time : str
            Names of the trajectory-id and time columns.
        """
        import pandas as pd

        cols = [trajectory, time, *self._state_names, *self._input_names]
        if len(set(cols)) != len(cols):
            raise ArgumentError(f"trajectory, time: expected names distinct from the channel names, got {cols}")
        X = np.concatenate(self._x)
        U = np.concatenate([np.vstack([ui, np.full((1, self.nu), np.nan)]) for ui in self._u])
        data = {trajectory: np.repeat(np.arange(self.n_traj), self.lengths + 1),
                time: np.concatenate([np.arange(T + 1) * self._dt for T in self.lengths]),
                **{n: X[:, j] for j, n in enumerate(self._state_names)},
                **{n: U[:, j] for j, n in enumerate(self._input_names)}}
        try:
            pd.DataFrame(data, columns=cols).to_csv(path, index=False)
        except OSError as exc:
            raise FileError(f"path: could not write {path} ({exc})") from None

    def __repr__(self) -> str:
        lo, hi = self.lengths.min(), self.lengths.max()
        return (f"Trajectories(n_traj={self.n_traj}, T={lo if lo == hi else f'{lo}..{hi}'}, nx={self.nx}, "
                f"nu={self.nu}, dt={self._dt}, states={self._state_names}, inputs={self._input_names})")
