"""A nonlinear plant: continuous CasADi dynamics xdot = f(x, u), discretised at a sampling time.

Every other part of koopoc sees a plant through ``step``, ``simulate`` and the discrete CasADi
Function ``F`` (x[k], u[k]) -> x[k+1]; models never see ``f``.
"""
from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from .errors import ArgumentError, as_angle_indices, as_array, as_bounds, as_names, check_choice, check_positive

INTEGRATORS = ("rk4", "cvodes")


def _symbols_like(f: ca.Function):
    """Symbols of the type ``f`` can be called with symbolically (SX when it expands, else MX)."""
    nx, nu = f.size1_in(0), f.size1_in(1)
    try:
        x, u = ca.SX.sym("x", nx), ca.SX.sym("u", nu)
        return x, u, f(x, u)
    except RuntimeError:
        x, u = ca.MX.sym("x", nx), ca.MX.sym("u", nu)
        return x, u, f(x, u)


def _check_symbols(x, u, xdot) -> None:
    """Raise a KoopocError (not CasADi's RuntimeError) unless x and u are plain symbols of one type
    and xdot depends on nothing but them."""
    for sym, field in ((x, "x"), (u, "u")):
        if not isinstance(sym, (ca.SX, ca.MX)) or not sym.is_valid_input():
            raise ArgumentError(f"dynamics: {field} must be a purely symbolic CasADi SX or MX "
                                f"(e.g. casadi.SX.sym({field!r}, n)), got {type(sym).__name__} {sym}")
    if type(x) is not type(u) or not isinstance(xdot, (type(x), ca.DM)):
        raise ArgumentError(f"dynamics: x, u and xdot must be of one CasADi type (SX or MX), got "
                            f"x {type(x).__name__}, u {type(u).__name__}, xdot {type(xdot).__name__}")
    if isinstance(xdot, ca.DM):
        return
    inputs = ca.symvar(ca.vertcat(x, u))
    free = [s.name() for s in ca.symvar(xdot) if not any(ca.is_equal(s, i) for i in inputs)]
    if free:
        raise ArgumentError(f"dynamics: xdot depends on symbols that are neither x nor u: {free}")


@dataclass(frozen=True)
class Linearization:
    """Jacobians of the dynamics at (x, u): continuous (A, B) of f, discrete (Ad, Bd) of F."""

    A: np.ndarray
    B: np.ndarray
    Ad: np.ndarray
    Bd: np.ndarray


class Plant:
    """Continuous-time controlled dynamics, discretised with sampling time ``dt``.

    Parameters
    ----------
    dynamics : casadi.Function or casadi expression
        Either a Function ``f(x, u) -> xdot`` or the expression ``xdot`` built from the symbols
        passed as ``x`` and ``u``.
    dt : float
        Sampling time in seconds: ``step`` holds u constant over one dt (zero-order hold).
    x, u : casadi.SX or casadi.MX, optional
        The state and input symbols; required when ``dynamics`` is an expression.
    state_names, input_names, state_units, input_units : sequence of str, optional
        Names and units of the states and inputs (default ``x0, x1, ...`` and ``u0, ...``).
    u_min, u_max, x_min, x_max : array_like or float, optional
        Bounds; left out means unbounded.
    angles : sequence of int or str, optional
        States that are angles (radians): controllers wrap their errors, models may encode them.
    integrator : {"rk4", "cvodes"}
        Fixed-step RK4 with ``substeps`` per dt (default), or CasADi's adaptive CVODES.
    substeps : int
        RK4 steps per sampling interval.
    name : str
        The plant's name (reports, error messages).

    Examples
    --------
    >>> import casadi as ca, koopoc as kp
    >>> x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
    >>> plant = kp.Plant(ca.vertcat(x[1], -x[0] + u), x=x, u=u, dt=0.1)
    >>> plant.step([1.0, 0.0], [0.0]).round(4)
    array([ 0.995 , -0.0998])
    """

    def __init__(self, dynamics, dt: float, *, x=None, u=None, state_names=None, input_names=None,
                 state_units=None, input_units=None, u_min=None, u_max=None, x_min=None, x_max=None,
                 angles=(), integrator: str = "rk4", substeps: int = 4, name: str = "plant"):
        check_positive(dt, "dt")
        check_positive(substeps, "substeps", integer=True)
        check_choice(integrator, "integrator", INTEGRATORS)
        if isinstance(dynamics, ca.Function):
            if dynamics.n_in() != 2 or dynamics.n_out() != 1:
                raise ArgumentError(f"dynamics: expected a Function f(x, u) -> xdot, got {dynamics.n_in()} "
                                    f"inputs and {dynamics.n_out()} outputs")
            x, u, xdot = _symbols_like(dynamics)
        else:
            if x is None or u is None:
                raise ArgumentError("dynamics: an expression needs its symbols, pass x=... and u=...")
            xdot = dynamics
        if not isinstance(xdot, (ca.SX, ca.MX, ca.DM)) or xdot.size2() != 1 and xdot.numel() != 0:
            raise ArgumentError(f"dynamics: expected a column expression xdot, got {type(xdot).__name__} "
                                f"of shape {getattr(xdot, 'shape', None)}")
        _check_symbols(x, u, xdot)
        nx, nu = x.numel(), u.numel()
        if xdot.numel() != nx:
            raise ArgumentError(f"dynamics: expected xdot of dimension nx={nx} (the state's), got {xdot.numel()}")
        self.nx, self.nu, self.dt = nx, nu, float(dt)
        self.name = name
        self.integrator, self.substeps = integrator, int(substeps)
        self.state_names = as_names(state_names, nx, "x", "state_names")
        self.input_names = as_names(input_names, nu, "u", "input_names")
        self.state_units = as_names(state_units, nx, None, "state_units")
        self.input_units = as_names(input_units, nu, None, "input_units")
        self.u_min, self.u_max = as_bounds(u_min, u_max, nu, "input")
        self.x_min, self.x_max = as_bounds(x_min, x_max, nx, "state")
        self.angles = as_angle_indices(angles, self.state_names)
        self.f = ca.Function("f", [x, u], [xdot], ["x", "u"], ["xdot"])
        self.F = self._discretise(x, u, xdot)
        self._jac = ca.Function("jacobian_f", [x, u], [ca.jacobian(xdot, x), ca.jacobian(xdot, u)])
        xn = self.F(x, u)
        self._jac_d = ca.Function("jacobian_F", [x, u], [ca.jacobian(xn, x), ca.jacobian(xn, u)])
        self._rollouts: dict[tuple[int, int], ca.Function] = {}

    def _discretise(self, x, u, xdot) -> ca.Function:
        if self.integrator == "cvodes":
            xm, um = ca.MX.sym("x", self.nx), ca.MX.sym("u", self.nu)
            ode = self.f(xm, um)
            integ = ca.integrator("cvodes", "cvodes", {"x": xm, "p": um, "ode": ode}, 0.0, self.dt,
                                  {"abstol": 1e-10, "reltol": 1e-10})
            return ca.Function("F", [xm, um], [integ(x0=xm, p=um)["xf"]], ["x", "u"], ["x_next"])
        h = self.dt / self.substeps
        xk = x
        for _ in range(self.substeps):
            k1 = self.f(xk, u)
            k2 = self.f(xk + h / 2 * k1, u)
            k3 = self.f(xk + h / 2 * k2, u)
            k4 = self.f(xk + h * k3, u)
            xk = xk + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return ca.Function("F", [x, u], [xk], ["x", "u"], ["x_next"])

    # -- numeric interface -------------------------------------------------------------------
    def _check_x(self, x, field="x") -> np.ndarray:
        return as_array(x, field, (self.nx,))

    def _check_u(self, u, field="u") -> np.ndarray:
        return as_array(np.reshape(u, -1) if np.size(u) == self.nu else u, field, (self.nu,))

    def step(self, x, u) -> np.ndarray:
        """One sampling interval: x[k+1] = F(x[k], u[k]) with u held constant.

        Parameters
        ----------
        x : array_like, shape (nx,)
            The state x[k].
        u : array_like, shape (nu,)
            The input u[k].

        Returns
        -------
        ndarray, shape (nx,)
            x[k+1].
        """
        return np.asarray(self.F(self._check_x(x), self._check_u(u))).reshape(self.nx)

    def xdot(self, x, u) -> np.ndarray:
        """The continuous dynamics f(x, u).

        Parameters
        ----------
        x : array_like, shape (nx,)
            The state.
        u : array_like, shape (nu,)
            The input.

        Returns
        -------
        ndarray, shape (nx,)
            The state's time derivative.
        """
        return np.asarray(self.f(self._check_x(x), self._check_u(u))).reshape(self.nx)

    def rollout_function(self, steps: int, batch: int = 1) -> ca.Function:
        """The compiled Function (x0 (nx, batch), U (nu, steps*batch)) -> X (nx, steps*batch).

        Parameters
        ----------
        steps : int
            Sampling intervals per trajectory.
        batch : int, default 1
            Trajectories simulated in one call.

        Returns
        -------
        casadi.Function
        """
        key = (steps, batch)
        if key not in self._rollouts:
            acc = self.F.mapaccum("rollout", steps)
            self._rollouts[key] = acc if batch == 1 else acc.map(batch, "thread", 2)
        return self._rollouts[key]

    def simulate(self, x0, U) -> np.ndarray:
        """Open-loop simulation from x0 under inputs U.

        x0 (nx,) with U (T, nu) gives X (T+1, nx); x0 (n, nx) with U (n, T, nu) gives (n, T+1, nx).

        Parameters
        ----------
        x0 : array_like, shape (nx,) or (n, nx)
            The start, or one start per trajectory.
        U : array_like, shape (T, nu) or (n, T, nu)
            The inputs, each held over one sampling interval.

        Returns
        -------
        ndarray, shape (T + 1, nx) or (n, T + 1, nx)
        """
        x0 = np.asarray(x0, dtype=float)
        batched = x0.ndim == 2
        x0 = as_array(x0, "x0", (None, self.nx) if batched else (self.nx,))
        U = as_array(U, "U", (x0.shape[0], None, self.nu) if batched else (None, self.nu))
        steps = U.shape[-2]
        if steps == 0:
            return x0[..., None, :].copy()
        if not batched:
            X = np.asarray(self.rollout_function(steps)(x0, U.T)).T
            return np.vstack([x0, X])
        n = x0.shape[0]
        Uc = np.concatenate([U[i].T for i in range(n)], axis=1)
        X = np.asarray(self.rollout_function(steps, n)(x0.T, Uc))
        X = X.T.reshape(n, steps, self.nx)
        return np.concatenate([x0[:, None, :], X], axis=1)

    def linearize(self, x, u) -> Linearization:
        """Jacobians of f (continuous) and of F (discrete, one dt) at the point (x, u).

        Parameters
        ----------
        x : array_like, shape (nx,)
            The state.
        u : array_like, shape (nu,)
            The input.

        Returns
        -------
        Linearization
            ``A``, ``B`` (continuous) and ``Ad``, ``Bd`` (discrete) at the point.
        """
        x, u = self._check_x(x), self._check_u(u)
        A, B = (np.asarray(m) for m in self._jac(x, u))
        Ad, Bd = (np.asarray(m) for m in self._jac_d(x, u))
        return Linearization(A, B.reshape(self.nx, self.nu), Ad, Bd.reshape(self.nx, self.nu))

    def with_dt(self, dt: float) -> "Plant":
        """The same plant sampled at another interval.

        Parameters
        ----------
        dt : float
            The new sampling interval in seconds.

        Returns
        -------
        Plant
        """
        return Plant(self.f, dt, state_names=self.state_names, input_names=self.input_names,
                     state_units=self.state_units, input_units=self.input_units, u_min=self.u_min,
                     u_max=self.u_max, x_min=self.x_min, x_max=self.x_max, angles=self.angles,
                     integrator=self.integrator, substeps=self.substeps, name=self.name)

    def __repr__(self) -> str:
        return (f"Plant({self.name!r}, nx={self.nx}, nu={self.nu}, dt={self.dt}, "
                f"states={self.state_names}, inputs={self.input_names})")
