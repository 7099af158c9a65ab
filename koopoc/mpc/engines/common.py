"""What every Koopman MPC engine keeps between calls, and how each falls back.

An engine plans on one model with one :class:`~koopoc.mpc.options.MPCOptions`; between calls it
keeps the plan it last applied (``plan``, (N, nu)), the input in force (``u_prev``, what the rate
terms start from) and the last call's :class:`~koopoc.mpc.base.SolveStats`. A failed solve applies
the previous plan shifted by one step, else the input nearest zero within the bounds.
"""
from __future__ import annotations

import logging

import numpy as np

from ..base import SolveStats, quiet_c_stdout, shift_one_step, tracked_reference
from .opti import OptiProblem


class Engine:
    """The state and fallback every engine shares (module docstring).

    Parameters
    ----------
    model : LiftedModel
        The model planned on.
    options : MPCOptions
        The checked settings.

    Attributes
    ----------
    plan : ndarray (N, nu) or None
        The inputs planned at the last successful call (shifted by a fallback since).
    u_prev : ndarray (nu,)
        The input in force.
    stats : SolveStats or None
        The last call's.
    qp_size : dict
        ``variables`` and ``constraints`` of the QP a step solves.
    """

    #: The engine's QP form and Gauss-Newton method, as :class:`koopoc.KoopmanMPC` reports them.
    qp_form, gauss_newton = "condensed", None

    def __init__(self, model, options):
        self.model, self.options = model, options
        self.nx, self.nu, self.horizon, self.angles = model.nx, model.nu, options.horizon, model.angles
        self.hessian_condition = None
        self.plan = self.stats = None
        self.u_prev = np.zeros(self.nu)
        self._opti = None

    def reset(self, u_previous: np.ndarray) -> None:
        """Forget the plan and the last call's statistics; ``u_previous`` becomes the input in force.

        Parameters
        ----------
        u_previous : ndarray, shape (nu,)
            The input in force (checked by the caller).
        """
        self.plan, self.stats, self.u_prev = None, None, u_previous

    def step(self, x, ref, u_ref, offset) -> np.ndarray:
        """One call: the input to apply (the arguments checked by the caller).

        Parameters
        ----------
        x : ndarray, shape (nx,)
            The state.
        ref : ndarray, shape (N + 1, nx)
            The reference rows.
        u_ref : ndarray, shape (N, nu)
            The input reference.
        offset : ndarray, shape (nx,)
            The output offset (zeros where the engine takes none).

        Returns
        -------
        ndarray, shape (nu,)
        """
        raise NotImplementedError

    def applied(self, plan, elapsed: float, iterations: int, status: str, failure: str) -> np.ndarray:
        """End a call: keep ``plan`` and apply its first input, or, where ``plan`` is None, log
        ``failure`` and apply :meth:`fallback`; record the input in force and the call's statistics.

        Parameters
        ----------
        plan : ndarray (N, nu) or None
            The call's plan, None where it failed.
        elapsed : float
            The call's time [s].
        iterations : int
            The solver's iterations (-1 where it does not say).
        status : str
            The solver's status.
        failure : str
            What failed, for the log (``"QP"``, ...).

        Returns
        -------
        ndarray, shape (nu,)
        """
        if plan is not None:
            self.plan = plan
            u = plan[0]
        else:
            logging.getLogger(type(self).__module__).info(
                "Koopman MPC %s failed (%s); applying the shifted previous plan", failure, status)
            u = self.fallback()
        self.u_prev = u
        self.stats = SolveStats(elapsed, iterations, status, plan is not None)
        return u.copy()

    def fallback(self) -> np.ndarray:
        """The input of a failed call: the plan shifted by one step (kept as the plan), else the
        input nearest zero within the bounds.

        Returns
        -------
        ndarray, shape (nu,)
        """
        if self.plan is not None and self.horizon > 1:
            self.plan = shift_one_step(self.plan)
            return self.plan[0]
        return np.clip(np.zeros(self.nu), self.options.u_min, self.options.u_max)

    def tracked_reference(self, x: np.ndarray, ref: np.ndarray) -> np.ndarray:
        """``ref`` as tracked: each angle column moved to the branch nearest x's angle, then every
        bounded column projected onto the state bounds (:func:`koopoc.mpc.base.tracked_reference`).

        Parameters
        ----------
        x : ndarray, shape (nx,)
            The state.
        ref : ndarray, shape (N + 1, nx)
            The reference rows.

        Returns
        -------
        ndarray, shape (N + 1, nx)
        """
        return tracked_reference(x, ref, self.angles, self.options.x_min, self.options.x_max)

    def opti_start(self, x, ref, u_ref):
        """Where the Opti reference solve starts (None: the solver's own start, as for a QP).

        Parameters
        ----------
        x : ndarray, shape (nx,)
            The state.
        ref : ndarray, shape (N + 1, nx)
            The reference rows.
        u_ref : ndarray, shape (N, nu)
            The input reference.
        """
        return None

    def solve_with_opti(self, x, ref, u_ref, offset) -> np.ndarray:
        """The problem solved through ``casadi.Opti`` (:class:`~koopoc.mpc.engines.opti.OptiProblem`,
        built on first use) from :meth:`opti_start`: the first input of its plan.

        Parameters
        ----------
        x : ndarray, shape (nx,)
            The state.
        ref : ndarray, shape (N + 1, nx)
            The reference rows.
        u_ref : ndarray, shape (N, nu)
            The input reference.
        offset : ndarray, shape (nx,)
            The output offset.

        Returns
        -------
        ndarray, shape (nu,)
        """
        if self._opti is None:
            self._opti = OptiProblem(self.model, self.options, nonlinear=self.gauss_newton is not None)
        start = self.opti_start(x, ref, u_ref)
        with quiet_c_stdout():
            return self._opti.solve(x, self.tracked_reference(x, ref), u_ref, self.u_prev, offset, start)
