"""A plant known only by its step function ``x_next = step(x, u)``: a simulator, a vendor model, a
Python function. It serves everything that only steps the plant (data generators that excite it,
closed-loop simulation, Koopman MPC on a model learned from it, ``koopoc run`` and sweeps); what
needs equations (NMPC on the true model, the OCP data generator, linearisation) refuses it.
"""
from __future__ import annotations

import math

import numpy as np

from ..errors import ArgumentError, as_angle_indices, as_array, as_bounds, as_names, check_positive

__all__ = ["BlackBox"]


def _no_equations(plant, what: str) -> ArgumentError:
    return ArgumentError(f"plant: {what} needs the plant's equations (a kp.Plant with CasADi dynamics), got "
                         f"{type(plant).__name__} {plant.name!r}, which has only a step function; learn a model "
                         f"from its data and control it with kp.KoopmanMPC")


class BlackBox:
    """A discrete-time plant given by its step function.

    Parameters
    ----------
    step : callable
        ``step(x, u) -> x_next`` with x (nx,) and u (nu,) float64 arrays, the state one sampling
        interval ``dt`` later (u held over it). With ``vectorized=True`` it is called instead with
        X (n, nx) and U (n, nu) and returns (n, nx).
    nx, nu : int
        State and input dimensions.
    dt : float
        The interval, in seconds, that one call of ``step`` advances.
    batch_step : callable, optional
        ``batch_step(X, U) -> X_next`` on (n, nx) and (n, nu): the data generators step all their
        trajectories in one call a step with it. Give this or ``vectorized``, not both.
    vectorized : bool
        ``step`` itself takes and returns batches (as ``batch_step`` would).
    state_names, input_names, state_units, input_units : sequence of str, optional
    u_min, u_max, x_min, x_max : array_like or float, optional
        Bounds; left out means unbounded.
    angles : sequence of int or str, optional
        States that are angles (radians).
    name : str

    Notes
    -----
    Every output is checked: a result of the wrong shape raises :class:`koopoc.KoopocError` naming
    ``step`` (or ``batch_step``), as does a non-finite state from :meth:`step`. In :meth:`simulate`
    (open loop, as the data generators use it) a trajectory whose state turns non-finite is not an
    error: it is left at NaN from there on, so that the generator counts it as diverged and drops
    it, as it does for a :class:`koopoc.Plant`.

    Examples
    --------
    >>> import numpy as np, koopoc as kp
    >>> def pendulum(x, u, dt=0.05):
    ...     return x + dt * np.array([x[1], -np.sin(x[0]) - 0.1 * x[1] + u[0]])
    >>> plant = kp.plants.BlackBox(pendulum, nx=2, nu=1, dt=0.05, u_min=-1, u_max=1)
    >>> plant.step([0.1, 0.0], [0.0]).round(5)
    array([ 0.1    , -0.00499])
    >>> plant.simulate([0.1, 0.0], np.zeros((3, 1))).shape
    (4, 2)
    """

    has_equations = False

    def __init__(self, step, *, nx: int, nu: int, dt: float, batch_step=None, vectorized: bool = False,
                 state_names=None, input_names=None, state_units=None, input_units=None, u_min=None,
                 u_max=None, x_min=None, x_max=None, angles=(), name: str = "black box"):
        if not callable(step):
            raise ArgumentError(f"step: expected a callable step(x, u) -> x_next, got {type(step).__name__}")
        if batch_step is not None and not callable(batch_step):
            raise ArgumentError(f"batch_step: expected None or a callable batch_step(X, U) -> X_next, got "
                                f"{type(batch_step).__name__}")
        if not isinstance(vectorized, (bool, np.bool_)):
            raise ArgumentError(f"vectorized: expected True or False, got {vectorized!r}")
        if vectorized and batch_step is not None:
            raise ArgumentError("vectorized, batch_step: expected one way to step batches, got both "
                                "(vectorized=True says step itself takes batches)")
        check_positive(nx, "nx", integer=True)
        if isinstance(nu, bool) or not isinstance(nu, (int, np.integer)) or nu < 0:
            raise ArgumentError(f"nu: expected an integer >= 0, got {nu!r}")
        check_positive(dt, "dt")
        if not isinstance(name, str):
            raise ArgumentError(f"name: expected a string, got {type(name).__name__}")
        self._step, self.vectorized = step, bool(vectorized)
        self._batch = step if vectorized else batch_step
        self.nx, self.nu, self.dt, self.name = int(nx), int(nu), float(dt), name
        self.state_names = as_names(state_names, self.nx, "x", "state_names")
        self.input_names = as_names(input_names, self.nu, "u", "input_names")
        self.state_units = as_names(state_units, self.nx, None, "state_units")
        self.input_units = as_names(input_units, self.nu, None, "input_units")
        self.u_min, self.u_max = as_bounds(u_min, u_max, self.nu, "input")
        self.x_min, self.x_max = as_bounds(x_min, x_max, self.nx, "state")
        self.angles = as_angle_indices(angles, self.state_names)
        self.multiple = 1      # calls of the step function per sampling interval (see with_dt)

    @property
    def batched(self) -> bool:
        """Whether batches are stepped in one call (``batch_step`` or ``vectorized``)."""
        return self._batch is not None

    # -- one step -----------------------------------------------------------------------------
    def _one(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        field = "step"
        if self.vectorized:
            out = self._step(x[None, :], u[None, :])
            return self._checked(out, field, (1, self.nx)).reshape(self.nx)
        return self._checked(self._step(x.copy(), u.copy()), field, (self.nx,))

    def _checked(self, out, field: str, shape: tuple) -> np.ndarray:
        try:
            arr = np.asarray(out, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ArgumentError(f"{field}: expected the next state as numbers of shape {shape}, got "
                                f"{type(out).__name__} ({exc})") from None
        if arr.shape != shape:
            # (nx, 1) or (1, nx) for (nx,) are the same numbers; any other shape is a wrong answer
            same = arr.size == math.prod(shape) and \
                tuple(d for d in arr.shape if d != 1) == tuple(d for d in shape if d != 1)
            if not same:
                raise ArgumentError(f"{field}: expected the next state of shape {shape} (nx={self.nx}), got shape "
                                    f"{arr.shape}")
            arr = arr.reshape(shape)
        return arr

    def step(self, x, u) -> np.ndarray:
        """One sampling interval: ``x[k+1] = step(x[k], u[k])``, checked to be finite, shape (nx,).

        Parameters
        ----------
        x : array_like, shape (nx,)
            The state.
        u : array_like, shape (nu,)
            The input.

        Returns
        -------
        ndarray, shape (nx,)
        """
        x = as_array(x, "x", (self.nx,))
        u = as_array(np.reshape(u, -1) if np.size(u) == self.nu else u, "u", (self.nu,))
        for _ in range(self.multiple):
            nxt = self._one(x, u)
            if not np.all(np.isfinite(nxt)):
                j = int(np.flatnonzero(~np.isfinite(nxt))[0])
                raise ArgumentError(f"step: expected a finite next state, got {nxt[j]} in {self.state_names[j]} "
                                    f"(index {j}) from x = {x.tolist()}, u = {u.tolist()}")
            x = nxt
        return x

    def step_batch(self, X, U) -> np.ndarray:
        """Step n states at once: X (n, nx), U (n, nu) -> (n, nx); one call of ``batch_step`` per
        interval where there is one, else ``step`` row by row. Non-finite rows are returned as
        they are (the caller decides).

        Parameters
        ----------
        X : array_like, shape (n, nx)
            States.
        U : array_like, shape (n, nu)
            Inputs.

        Returns
        -------
        ndarray, shape (n, nx)
        """
        X = as_array(X, "X", (None, self.nx), finite=False)
        U = as_array(U, "U", (X.shape[0], self.nu))
        for _ in range(self.multiple):
            if self._batch is not None:
                X = self._checked(self._batch(X.copy(), U.copy()), "batch_step", (X.shape[0], self.nx))
            else:
                X = np.stack([self._checked(self._step(x.copy(), u.copy()), "step", (self.nx,))
                              if np.all(np.isfinite(x)) else x for x, u in zip(X, U)])
        return X

    # -- open loop ------------------------------------------------------------------------------
    def simulate(self, x0, U) -> np.ndarray:
        """Open-loop simulation, as :meth:`koopoc.Plant.simulate`.

        x0 (nx,) with U (T, nu) gives X (T+1, nx); x0 (n, nx) with U (n, T, nu) gives (n, T+1, nx).
        A trajectory whose state turns non-finite stays NaN from there on (see the class notes).

        Parameters
        ----------
        x0 : array_like, shape (nx,) or (n, nx)
            The start(s).
        U : array_like, shape (T, nu) or (n, T, nu)
            The inputs.

        Returns
        -------
        ndarray, shape (T + 1, nx) or (n, T + 1, nx)
        """
        x0 = np.asarray(x0, dtype=float)
        batched = x0.ndim == 2
        x0 = as_array(x0, "x0", (None, self.nx) if batched else (self.nx,))
        U = as_array(U, "U", (x0.shape[0], None, self.nu) if batched else (None, self.nu))
        X0, Ub = (x0, U) if batched else (x0[None], U[None])
        n, steps = Ub.shape[0], Ub.shape[1]
        X = np.empty((n, steps + 1, self.nx))
        X[:, 0] = X0
        alive = np.ones(n, dtype=bool)
        for k in range(steps):
            nxt = np.full((n, self.nx), np.nan)
            if alive.any():
                nxt[alive] = self.step_batch(X[alive, k], Ub[alive, k])
            alive &= np.all(np.isfinite(nxt), axis=1)
            nxt[~alive] = np.nan
            X[:, k + 1] = nxt
        return X if batched else X[0]

    # -- what needs equations ---------------------------------------------------------------------
    @property
    def F(self):
        raise _no_equations(self, "the discrete CasADi Function F")

    @property
    def f(self):
        raise _no_equations(self, "the continuous dynamics f")

    def xdot(self, x, u):
        """Refused: a black box has no continuous dynamics (raises KoopocError).

        Parameters
        ----------
        x : array_like, shape (nx,)
            The state.
        u : array_like, shape (nu,)
            The input.
        """
        raise _no_equations(self, "xdot")

    def linearize(self, x, u):
        """Refused: a black box has no equations to differentiate (raises KoopocError).

        Parameters
        ----------
        x : array_like, shape (nx,)
            The state.
        u : array_like, shape (nu,)
            The input.
        """
        raise _no_equations(self, "linearize")

    def with_dt(self, dt: float) -> "BlackBox":
        """The same plant sampled every ``dt``, which must be a whole multiple of its interval: the
        step function is called that many times with the input held (zero-order hold, exact).

        Parameters
        ----------
        dt : float
            The new sampling interval in seconds.

        Returns
        -------
        BlackBox
        """
        check_positive(dt, "dt")
        ratio = dt / (self.dt / self.multiple)
        k = int(round(ratio))
        if k < 1 or abs(ratio - k) > 1e-9 * max(ratio, 1.0):
            raise ArgumentError(f"dt: a black-box plant steps at {self.dt / self.multiple:g} s; expected a whole "
                                f"multiple of it, got {dt:g} s")
        other = object.__new__(type(self))
        other.__dict__.update(self.__dict__)
        other.multiple, other.dt = k, float(dt)
        return other

    def __repr__(self) -> str:
        fn = getattr(self._step, "__qualname__", type(self._step).__name__)
        return (f"BlackBox({self.name!r}, step={fn}, nx={self.nx}, nu={self.nu}, dt={self.dt}, "
                f"states={self.state_names}, inputs={self.input_names})")


def require_equations(plant, what: str) -> None:
    """Raise one :class:`KoopocError` line unless ``plant`` has CasADi equations (a koopoc Plant)."""
    from ..plant import Plant

    if isinstance(plant, Plant):
        return
    if getattr(plant, "has_equations", True) is False:
        raise _no_equations(plant, what)
    raise ArgumentError(f"plant: {what} needs a kp.Plant (CasADi dynamics), got {type(plant).__name__}")
