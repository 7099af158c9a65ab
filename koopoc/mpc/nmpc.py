"""Nonlinear MPC on the true plant model (thesis algorithm 5): multiple shooting, IPOPT with MUMPS."""
from __future__ import annotations

import logging
import time

import casadi as ca
import numpy as np

from ..defaults import IPOPT_QUIET
from ..errors import ArgumentError, as_array, as_bounds, check_choice, check_positive
from ..plant import Plant
from ..plants.blackbox import require_equations
from .base import SolveStats, check_call, shift_one_step, tracked_reference, tracking_error, weight_matrix

log = logging.getLogger(__name__)

_ACCEPTED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
_GUESSES = ("rollout", "reference", "zeros")


class NMPC:
    """Tracking NMPC with the plant's own dynamics, compiled once and warm started every step.

    Solves, at each call, ::

        min  sum_{k=1..N} ||x_k - r_k||^2_Q  (Q_terminal at k = N)
           + sum_{k=0..N-1} ||u_k - u_ref,k||^2_R + ||u_k - u_{k-1}||^2_R_delta
        s.t. x_0 = x,  x_{k+1} = F(x_k, u_k),  u_min <= u_k <= u_max,  x_min <= x_k <= x_max (k >= 1)

    where F is the plant's discretisation at its dt, angle errors are wrapped into (-pi, pi], r_k
    is the reference row with every bounded state projected onto [x_min, x_max] (a reference
    outside the bounds is tracked at them, as by :class:`koopoc.KoopmanMPC`), and u_{-1} is the
    input applied at the previous call. The problem is written with ``casadi.Opti``
    and compiled with ``expand=True`` into one Function (``to_function``).

    Parameters
    ----------
    plant : Plant
    horizon : int
        N, the number of steps predicted.
    Q, R : array_like
        State and input weights: a scalar, a diagonal or a matrix.
    Q_terminal, R_delta : array_like, optional
        Terminal state weight (default Q) and input-rate weight (default none).
    u_min, u_max, x_min, x_max : array_like, optional
        Bounds; left out, the plant's own bounds apply. State bounds are hard constraints.
    output_bounds : (casadi.Function, array_like, array_like), optional
        ``(h, y_min, y_max)``: hard bounds on outputs y = h(x) at every predicted state (k >= 1),
        e.g. pressures that are functions of the state; infinite entries are left free.
    initial_guess : {"rollout", "reference", "zeros"} or array_like (N, nu)
        The guess for the first solve after ``reset``. "rollout" (default) simulates the plant from
        x under the input reference (zeros when none is given), so the guess satisfies the
        dynamics; an array is an input sequence rolled out the same way, the way to break the
        symmetry of a swing-up from rest, where F = 0 is a stationary point of the NLP.
        "reference" takes the reference window as the state guess, "zeros" the state held.
        Later solves start from the shifted previous solution.
    max_iter : int
        IPOPT iteration limit; a solve that reaches it counts as failed.
    ipopt_options : dict, optional
        Extra IPOPT options (without the ``ipopt.`` prefix). An unknown name raises KoopocError.
    verbose : bool
        Let IPOPT print.

    Examples
    --------
    >>> import numpy as np, koopoc as kp
    >>> car = kp.plants.DubinsCar(dt=0.05)
    >>> nmpc = kp.NMPC(car, horizon=10, Q=[10, 10, 1, 1], R=0.01)
    >>> u = nmpc(np.zeros(4), np.tile([1.0, 0, 0, 0], (11, 1)))
    >>> nmpc.stats.success
    True
    """

    def __init__(self, plant: Plant, horizon: int, Q, R, *, Q_terminal=None, R_delta=None, u_min=None,
                 u_max=None, x_min=None, x_max=None, output_bounds=None, initial_guess="rollout",
                 max_iter: int = 200, ipopt_options: dict | None = None, verbose: bool = False):
        require_equations(plant, "NMPC")
        check_positive(horizon, "horizon", integer=True)
        check_positive(max_iter, "max_iter", integer=True)
        nx, nu, N = plant.nx, plant.nu, int(horizon)
        if isinstance(initial_guess, str):
            check_choice(initial_guess, "initial_guess", _GUESSES)
        else:
            initial_guess = as_array(initial_guess, "initial_guess", (N, nu))
        self.plant, self.horizon, self.initial_guess = plant, N, initial_guess
        self.nx, self.nu, self.angles = nx, nu, plant.angles
        self.Q = weight_matrix(Q, nx, "Q")
        self.R = weight_matrix(R, nu, "R")
        self.Q_terminal = self.Q if Q_terminal is None else weight_matrix(Q_terminal, nx, "Q_terminal")
        self.R_delta = None if R_delta is None else weight_matrix(R_delta, nu, "R_delta")
        self.u_min, self.u_max = as_bounds(plant.u_min if u_min is None else u_min,
                                           plant.u_max if u_max is None else u_max, nu, "input")
        self.x_min, self.x_max = as_bounds(plant.x_min if x_min is None else x_min,
                                           plant.x_max if x_max is None else x_max, nx, "state")
        self.output_bounds = None
        if output_bounds is not None:
            h, y_min, y_max = output_bounds
            if not isinstance(h, ca.Function) or h.n_in() != 1 or h.size1_in(0) != nx:
                raise ArgumentError(f"output_bounds: expected (Function h(x) of the {nx} states, y_min, y_max), got {h!r}")
            self.output_bounds = (h, *as_bounds(y_min, y_max, h.size1_out(0), "output"))
        self._solve = self._build(max_iter, dict(ipopt_options or {}), verbose)
        self.reset()

    def _build(self, max_iter: int, ipopt_options: dict, verbose: bool) -> ca.Function:
        nx, nu, N, F = self.nx, self.nu, self.horizon, self.plant.F
        opti = ca.Opti()
        X, U = opti.variable(nx, N + 1), opti.variable(nu, N)
        x0, ref = opti.parameter(nx), opti.parameter(nx, N + 1)
        u_ref, u_prev = opti.parameter(nu, N), opti.parameter(nu)
        cost = 0
        for k in range(N):
            opti.subject_to(X[:, k + 1] == F(X[:, k], U[:, k]))
            e = tracking_error(X[:, k + 1], ref[:, k + 1], self.angles)
            cost += ca.bilin(self.Q_terminal if k == N - 1 else self.Q, e, e)
            du = U[:, k] - u_ref[:, k]
            cost += ca.bilin(self.R, du, du)
            if self.R_delta is not None:
                step = U[:, k] - (u_prev if k == 0 else U[:, k - 1])
                cost += ca.bilin(self.R_delta, step, step)
        opti.subject_to(X[:, 0] == x0)
        for i in range(nu):
            if np.isfinite(self.u_min[i]):
                opti.subject_to(U[i, :] >= self.u_min[i])
            if np.isfinite(self.u_max[i]):
                opti.subject_to(U[i, :] <= self.u_max[i])
        for i in range(nx):
            if np.isfinite(self.x_min[i]):
                opti.subject_to(X[i, 1:] >= self.x_min[i])
            if np.isfinite(self.x_max[i]):
                opti.subject_to(X[i, 1:] <= self.x_max[i])
        if self.output_bounds is not None:
            h, y_min, y_max = self.output_bounds
            Y = h.map(N)(X[:, 1:])
            for i in range(Y.shape[0]):
                if np.isfinite(y_min[i]):
                    opti.subject_to(Y[i, :] >= y_min[i])
                if np.isfinite(y_max[i]):
                    opti.subject_to(Y[i, :] <= y_max[i])
        opti.minimize(cost)
        ipopt = {"max_iter": max_iter, **IPOPT_QUIET, "linear_solver": "mumps"}
        if verbose:
            ipopt["print_level"] = 5
        ipopt.update(ipopt_options)
        opts = {"expand": True, "print_time": verbose, "error_on_fail": False,
                "ipopt": ipopt}
        try:
            opti.solver("ipopt", opts)
            fn = opti.to_function("nmpc", [x0, ref, u_ref, u_prev, X, U], [X, U],
                                  ["x0", "ref", "u_ref", "u_prev", "X_guess", "U_guess"], ["X", "U"])
        except RuntimeError as exc:
            raise ArgumentError(f"ipopt_options: CasADi refused the solver options: {str(exc).splitlines()[-1]}") from None
        self._check_options(fn, ipopt_options)
        return fn

    def _check_options(self, fn: ca.Function, ipopt_options: dict) -> None:
        """IPOPT reports an unknown option only when it runs, so run it once on a trivial point."""
        if not ipopt_options:
            return
        z = np.zeros
        fn(z(self.nx), z((self.nx, self.horizon + 1)), z((self.nu, self.horizon)), z(self.nu),
           z((self.nx, self.horizon + 1)), z((self.nu, self.horizon)))
        if fn.stats().get("return_status") == "Invalid_Option":
            raise ArgumentError(f"ipopt_options: IPOPT rejected one of {sorted(ipopt_options)} "
                                "(unknown name or invalid value)")

    def reset(self, u_previous=None) -> None:
        """Forget the warm start; the previous input (what ``R_delta`` starts from) becomes
        ``u_previous``, default zeros.

        Parameters
        ----------
        u_previous : array_like, shape (nu,), optional
            The input in force (default zeros).
        """
        self._X = None
        self._U = None
        self._u_prev = np.zeros(self.nu) if u_previous is None else as_array(u_previous, "u_previous", (self.nu,)).copy()
        self.stats = None

    @property
    def plan(self):
        """The plan the next call starts from, as (X (N+1, nx), U (N, nu)); None before a solve
        succeeds. After a failed solve it is the previous plan shifted by one step."""
        return None if self._U is None else (self._X.T.copy(), self._U.T.copy())

    def _guess(self, x, ref, u_ref):
        if self._X is not None:
            X, U = shift_one_step(self._X, axis=1), shift_one_step(self._U, axis=1)
            X[:, 0] = x
            return X, U
        U = np.clip(u_ref.T, self.u_min[:, None], self.u_max[:, None])
        if isinstance(self.initial_guess, np.ndarray):
            U = np.clip(self.initial_guess.T, self.u_min[:, None], self.u_max[:, None])
        elif self.initial_guess == "zeros":
            return np.tile(x[:, None], (1, self.horizon + 1)), np.zeros((self.nu, self.horizon))
        elif self.initial_guess == "reference":      # the window as tracked: angles near x already
            X = ref.T.copy()
            X[:, 0] = x
            return X, U
        return self.plant.simulate(x, U.T).T, U

    def __call__(self, x, reference, u_reference=None) -> np.ndarray:
        """The input to apply at state ``x``: the first of the plan IPOPT finds, warm started from the
        previous plan; after a failed solve, the previous plan shifted by one step.

        Parameters
        ----------
        x : array_like, shape (nx,)
            The plant's state now.
        reference : array_like, shape (horizon + 1, nx)
            Reference rows r_0 .. r_N, r_0 now.
        u_reference : array_like, shape (horizon, nu), optional
            Input reference (R then weighs u - u_ref).

        Returns
        -------
        ndarray, shape (nu,)
        """
        x, ref, u_ref = check_call(x, reference, u_reference, self.nx, self.nu, self.horizon)
        ref = tracked_reference(x, ref, self.angles, self.x_min, self.x_max)
        X0, U0 = self._guess(x, ref, u_ref)
        start = time.perf_counter()
        X, U = self._solve(x, ref.T, u_ref.T, self._u_prev, X0, U0)
        elapsed = time.perf_counter() - start
        st = self._solve.stats()
        status = st.get("return_status", "unknown")
        X, U = np.asarray(X), np.asarray(U).reshape(self.nu, self.horizon)
        ok = status in _ACCEPTED and np.all(np.isfinite(U))
        if ok:
            self._X, self._U = X, U
            u = U[:, 0]
        else:
            log.info("NMPC solve failed (%s); applying the shifted previous plan", status)
            u = self._fallback()
        self._u_prev = u
        self.stats = SolveStats(elapsed, int(st.get("iter_count", -1)), status, bool(ok))
        return u.copy()

    def _fallback(self) -> np.ndarray:
        """The previous plan shifted by one step, or the input nearest zero within bounds."""
        if self._U is not None and self._U.shape[1] > 1:
            self._U, self._X = shift_one_step(self._U, axis=1), shift_one_step(self._X, axis=1)
            return self._U[:, 0]
        return np.clip(np.zeros(self.nu), self.u_min, self.u_max)
