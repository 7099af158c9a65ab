"""Koopman MPC: tracking MPC on a lifted model (thesis algorithm 4), behind one front.

:class:`KoopmanMPC` checks its settings once into a frozen :class:`~koopoc.mpc.options.MPCOptions`
and hands the planning to one engine (``koopoc.mpc.engines``), chosen by the model and the
options (:func:`choose_engine`): on a linear model predicted in the lifted space the condensed QP
compiled into one CasADi call (``engines/condensed_step.py``, the matrices from ``condensed.py``),
or the structured QP solved by HPIPM where the condensed Hessian is ill-conditioned
(``engines/multistage.py``, ``structured.py``); on a bilinear or re-lifted model a short sequence
of Gauss-Newton QPs (``engines/sequential.py``, ``sqp.py``), or, without bounds, one compiled
Riccati step (``engines/riccati.py``, ``rti.py``). The front checks each call's arguments and
keeps nothing but the engine; the problem as it reads in the thesis (eq. 2.7) is
``engines/opti.py``, what :meth:`KoopmanMPC.solve_with_opti` solves.
"""
from __future__ import annotations

import numpy as np

from ..defaults import QP_SOLVER
from ..errors import ArgumentError, as_array
from .base import as_lifted, check_call
from .engines import CondensedMPC, RiccatiMPC, SequentialMPC, StructuredMPC, condensed_qp, why_not_riccati
from .options import MPCOptions
from .structured import choose_qp_form

__all__ = ["KoopmanMPC", "choose_engine"]


def choose_engine(model, options: MPCOptions):
    """The engine that plans on ``model`` with ``options`` (the module's docstring), built.

    Parameters
    ----------
    model : LiftedModel
        The model planned on.
    options : MPCOptions
        The checked settings.

    Returns
    -------
    Engine

    Examples
    --------
    >>> import casadi as ca, koopoc as kp
    >>> x = ca.SX.sym("x", 1)
    >>> f = ca.Function("lift", [x], [x])
    >>> linear = kp.LiftedModel(f, f, A=[[1.0]], B=[[0.1]], C=[[1.0]], dt=0.1)
    >>> bilinear = kp.LiftedModel(f, f, A=[[1.0]], B=[[0.1]], C=[[1.0]], dt=0.1, N=[[[0.1]]])
    >>> [type(kp.KoopmanMPC(m, horizon=5, Q=1.0, R=1e-3, **kw).engine).__name__ for m, kw in
    ...  [(linear, {}), (linear, {"qp_form": "structured"}), (bilinear, {"u_max": 1.0}),
    ...   (bilinear, {"prediction": "relifted"})]]
    ['CondensedMPC', 'StructuredMPC', 'SequentialMPC', 'RiccatiMPC']
    """
    if getattr(model, "N", None) is not None or options.prediction == "relifted":
        why_not = why_not_riccati(options)
        if options.gauss_newton == "riccati" and why_not:
            raise ArgumentError(f"gauss_newton: 'riccati' solves the unconstrained re-lifted problem with one step a "
                                f"call; this one has {why_not}")
        if options.gauss_newton == "riccati" or (options.gauss_newton == "auto" and not why_not):
            return RiccatiMPC(model, options)
        return SequentialMPC(model, options)
    if options.qp_form == "structured":
        return StructuredMPC(model, options)
    matrices, condition = condensed_qp(model, options)      # compiled only where chosen
    if choose_qp_form(options.qp_form, condition) == "condensed":
        return CondensedMPC(model, options, matrices, condition)
    return StructuredMPC(model, options, hessian_condition=condition)


class _Setting:
    """A read-only attribute of the controller: the field of its options of the same name."""

    def __set_name__(self, owner, name):
        self.name = name

    def __get__(self, controller, owner=None):
        return self if controller is None else getattr(controller.options, self.name)

    def __set__(self, controller, value):
        raise AttributeError(f"{self.name}: the settings of a KoopmanMPC are fixed when it is built")


class KoopmanMPC:
    """Tracking MPC on a lifted linear model: one convex QP per step.

    Solves, at each call, with y_0 = lift(x) and y_{k+1} = A y_k + B u_k, ::

        min  sum_{k=1..N} ||C y_k - r_k||^2_Q  (Q_terminal at k = N)            cost="state"
             or ||y_k - lift(r_k)||^2_Q_lifted                                  cost="lifted"
           + sum_{k=0..N-1} ||u_k - u_ref,k||^2_R + ||u_k - u_{k-1}||^2_R_delta + slack penalty
        s.t. u_min <= u_k <= u_max,  |u_k - u_{k-1}| <= du_max,
             x_min <= C y_k <= x_max  (soft by default: violations cost slack_weight (s^2 + s))

    Q and R weigh physical states and inputs, as in :class:`koopoc.NMPC`, so both are compared on
    one cost. Angle references are moved to the branch (multiple of 2 pi) nearest the current
    state, so angle errors are wrapped. A reference outside the state bounds is tracked at them:
    each bounded state's reference is projected onto [x_min, x_max], entry by entry (the target
    nearest it that the controller may hold; a plan pulled against a bound for good, on a model
    that predicts the bounded state imprecisely, hunts along it;
    :func:`koopoc.mpc.base.tracked_reference`). Bounds left out mean unbounded.

    Parameters
    ----------
    model : LiftedModel or a learner with ``to_lifted()``
    horizon : int
    Q, R : array_like
        Scalar, diagonal or matrix weights on states (nx) and inputs (nu).
    u_min, u_max, du_max, x_min, x_max : array_like, optional
        Left out: the ``plant``'s where one is given (as :class:`koopoc.NMPC` takes its plant's),
        else unbounded.
    plant : Plant, optional
        The plant this controller will drive: its input and state bounds fill those left out, and
        its dt, state and input names must be the model's.
    cost : {"state", "lifted"}
        "state" (default) tracks r_k through x = C y (exact for state-inclusive lifts; needs C);
        "lifted" is the thesis's form, tracking lift(r_k) with ``Q_lifted`` (default identity).
    Q_terminal, R_delta, Q_lifted : array_like, optional
    state_constraints : {"soft", "hard"}
    slack_weight : float
        Weight of the quadratic and linear slack penalties of soft state constraints.
    solver : {"daqp", "qpoases", "osqp"}
        The QP solver behind ``casadi.conic``.
    solver_options : dict, optional
        Options passed to the solver plugin (merged over koopoc's defaults).
    move_blocks : int or sequence of int, optional
        Move blocking: the horizon's inputs in blocks held constant, as a number of equal blocks
        (the last takes the remainder) or the block lengths (summing to ``horizon``). Fewer
        decisions for a long horizon; linear models only.
    slack : {"per_step", "per_bound"}
        Soft state constraints with one slack per bound and predicted step (default), or one per
        bound over the whole horizon (its largest violation): far fewer QP variables.
    sqp_iterations : int
        On a bilinear model (y+ = A y + B u + sum_i u_i N_i y): Gauss-Newton QPs per step, each
        condensed about the current plan, the first about the previous step's plan shifted by one
        step (default 1: the real-time iteration). ``stats.iterations`` counts the QPs solved.
        Ignored for a linear model, whose one QP is exact.
    sqp_relinearise_above : float
        A QP after a step's first linearises the prediction anew (its Jacobians along the plan, the
        largest part of a re-lifted QP's time) only where the plan has moved some input by more
        than this fraction of its range (the input's own units where it is unbounded) since the
        last linearisation; otherwise it keeps that linearisation's sensitivities, with the
        residuals, state rows and nonlinear cost of the current plan (an inexact Newton step whose
        sensitivities err in proportion to the drift). Default 0: every QP linearises; inf: only
        a step's first. See ``koopoc.mpc.sqp``.
    sqp_tolerance : float
        The sequence of QPs stops once a QP's step (before the line search shortens it) moves no
        planned input by this fraction of its range (u_max - u_min; the input's own units where it
        is unbounded) or more (default 1e-10: to rounding). A few parts in 10,000 of the range skip
        the QPs that would refine an already converged plan below any actuator's resolution.
    warm_start : {"tracked", "shifted"}
        For the sequence of QPs (a bilinear model, or ``prediction="relifted"``), where the first QP
        of a step starts: the previous plan shifted by one
        step and tracked from the new state by the time-varying LQR of its linearisation, or that
        plan replayed as it is, whichever has the lower cost ("tracked", default); or always the
        plan replayed ("shifted"). See ``koopoc.mpc.sqp``.
    prediction : {"lifted", "relifted"}
        How the model predicts over the horizon: in the lifted space ("lifted", default: the
        Koopman predictor, y_0 = lift(x)), or read out and lifted again at every step
        ("relifted": x+ = decode(A lift(x) + B u + sum_i u_i N_i lift(x)), a nonlinear model on x,
        solved by the sequence of QPs on linear models too; ``cost="state"`` only). See
        ``koopoc.mpc.prediction``.
    gauss_newton : {"auto", "qp", "riccati"}
        Bilinear and re-lifted models: how each Gauss-Newton step is solved. "qp": the condensed QP
        of the sequence of QPs (``sqp.py``), which takes bounds, rate weights and a line search.
        "riccati": the unconstrained step by a Riccati recursion, rollout and Jacobians included,
        in one compiled CasADi call (``rti.py``), starting from the shifted previous plan and taking
        the full step; for ``prediction="relifted"`` with no input, rate or state bounds, no
        ``R_delta`` and ``sqp_iterations=1``. "auto" (default): "riccati" where it applies.
        ``gauss_newton`` then holds the choice.
    jit : bool
        With the Riccati step: compile it to C with the system's compiler (about 10 s at build,
        6-9x faster a step), built in a temporary folder removed with the controller (never the
        working directory); without a compiler it runs uncompiled, logged. See ``rti.py``.
    qp_form : {"auto", "condensed", "structured"}
        Linear models: the QP with the lifted states eliminated ("condensed", solved by ``solver``)
        or kept as variables, the dynamics as constraints ("structured", HPIPM; see
        ``koopoc.mpc.structured``), or structured where the condensed Hessian's condition number
        (``hessian_condition``, computed once, unless "structured" is asked for) exceeds
        ``koopoc.mpc.structured.CONDITION_LIMIT`` (1e10), as on an unstable model over a long
        horizon ("auto", default). ``qp_form`` then holds the form chosen. Bilinear and re-lifted
        models solve condensed QPs.

    Attributes
    ----------
    options : MPCOptions
        The checked settings, frozen; each of its fields also reads as an attribute of the
        controller (``mpc.horizon``, ``mpc.Q``, ``mpc.u_min``, ``mpc.block_of``, ...), except
        ``qp_form`` and ``gauss_newton``, which the controller reports as chosen.
    engine : Engine
        The engine that plans (``koopoc.mpc.engines``): :class:`~koopoc.mpc.engines.CondensedMPC`,
        :class:`~koopoc.mpc.engines.StructuredMPC`, :class:`~koopoc.mpc.engines.SequentialMPC` or
        :class:`~koopoc.mpc.engines.RiccatiMPC`, chosen by :func:`choose_engine`.
    model : LiftedModel
        The model planned on; ``nx``, ``nu`` and ``angles`` are its.

    Examples
    --------
    >>> import casadi as ca, numpy as np, koopoc as kp
    >>> x = ca.SX.sym("x", 1)
    >>> identity = ca.Function("lift", [x], [x])
    >>> model = kp.LiftedModel(identity, identity, A=[[1.0]], B=[[0.1]], C=[[1.0]], dt=0.1)
    >>> mpc = kp.KoopmanMPC(model, horizon=10, Q=1.0, R=1e-3, u_min=-1, u_max=1)
    >>> round(float(mpc([0.0], np.ones((11, 1)))[0]), 6)
    1.0
    """

    def __init__(self, model, horizon: int, Q, R, *, u_min=None, u_max=None, du_max=None, x_min=None,
                 x_max=None, cost: str = "state", Q_terminal=None, R_delta=None, Q_lifted=None,
                 state_constraints: str = "soft", slack_weight: float = 1e4, solver: str = QP_SOLVER,
                 solver_options: dict | None = None, sqp_iterations: int = 1,
                 sqp_relinearise_above: float = 0.0, sqp_tolerance: float = 1e-10, warm_start: str = "tracked",
                 prediction: str = "lifted", move_blocks=None, slack: str = "per_step", qp_form: str = "auto",
                 gauss_newton: str = "auto", jit: bool = False, plant=None):
        model = as_lifted(model)
        self.options = MPCOptions.check(
            model, horizon, Q, R, u_min=u_min, u_max=u_max, du_max=du_max, x_min=x_min, x_max=x_max, cost=cost,
            Q_terminal=Q_terminal, R_delta=R_delta, Q_lifted=Q_lifted, state_constraints=state_constraints,
            slack_weight=slack_weight, solver=solver, solver_options=solver_options, sqp_iterations=sqp_iterations,
            sqp_relinearise_above=sqp_relinearise_above, sqp_tolerance=sqp_tolerance, warm_start=warm_start,
            prediction=prediction, move_blocks=move_blocks, slack=slack, qp_form=qp_form, gauss_newton=gauss_newton,
            jit=jit, plant=plant)
        self.model, self.nx, self.nu, self.angles = model, model.nx, model.nu, model.angles
        self.engine = choose_engine(model, self.options)
        self.reset()

    # the options' fields, read through (qp_form and gauss_newton: the engine's choice, below)
    (horizon, Q, R, Q_terminal, R_delta, Q_lifted, u_min, u_max, du_max, x_min, x_max, cost, state_constraints,
     slack_weight, slack, solver, solver_options, block_of, sqp_iterations, sqp_relinearise_above, sqp_tolerance,
     warm_start, prediction, jit) = (_Setting() for _ in range(24))

    @property
    def qp_form(self) -> str:
        """The QP form solved: "condensed" or "structured" (bilinear and re-lifted models solve
        condensed QPs)."""
        return self.engine.qp_form

    @property
    def gauss_newton(self):
        """Bilinear and re-lifted models: "qp" or "riccati", how each Gauss-Newton step is
        solved; None on a linear model."""
        return self.engine.gauss_newton

    @property
    def hessian_condition(self):
        """The condensed Hessian's condition number where it was computed (None: not computed)."""
        return self.engine.hessian_condition

    @property
    def qp_size(self) -> dict:
        """``variables`` and ``constraints`` of the QP a step solves."""
        return self.engine.qp_size

    @property
    def stats(self):
        """The :class:`~koopoc.mpc.base.SolveStats` of the last call (None before the first)."""
        return self.engine.stats

    @property
    def plan(self):
        """The inputs (horizon, nu) planned at the last successful call, shifted by one step for
        each failed call since (None before the first)."""
        return self.engine.plan

    @property
    def u_previous(self) -> np.ndarray:
        """The input in force: the one applied last, or the one :meth:`reset` was given."""
        return self.engine.u_prev

    # -- the controller protocol ---------------------------------------------------------------
    def reset(self, u_previous=None) -> None:
        """Forget the warm start; the previous input (what the rate terms start from) becomes
        ``u_previous``, default zeros: pass the set points in force when taking over a running plant.

        Parameters
        ----------
        u_previous : array_like, shape (nu,), optional
            The input in force (default zeros).
        """
        self.engine.reset(np.zeros(self.nu) if u_previous is None
                          else as_array(u_previous, "u_previous", (self.nu,)).copy())

    def _checked(self, x, reference, u_reference, offset):
        x, ref, u_ref = check_call(x, reference, u_reference, self.nx, self.nu, self.horizon)
        offset = np.zeros(self.nx) if offset is None else as_array(offset, "offset", (self.nx,))
        return x, ref, u_ref, offset

    def __call__(self, x, reference, u_reference=None, *, offset=None) -> np.ndarray:
        """The input to apply at state ``x``. ``offset`` (nx,), optional: a constant output
        disturbance added to every predicted state (C y_k + offset), in cost and constraints alike:
        the estimate an offset-free controller keeps of what the model mispredicts (linear models).

        Parameters
        ----------
        x : array_like, shape (nx,)
            The plant's state now.
        reference : array_like, shape (horizon + 1, nx)
            Reference rows r_0 .. r_N, r_0 now.
        u_reference : array_like, shape (horizon, nu), optional
            Input reference (R then weighs u - u_ref).
        offset : array_like, shape (nx,), optional
            A constant output disturbance added to every predicted state.

        Returns
        -------
        ndarray, shape (nu,)
        """
        x, ref, u_ref, offset = self._checked(x, reference, u_reference, offset)
        if np.any(offset != 0) and (self.gauss_newton is not None or self.cost != "state"):
            raise ArgumentError("offset: available with cost='state' on linear models predicted in the lifted space "
                                f"only; this controller has cost={self.cost!r}, prediction={self.prediction!r} on a "
                                f"{'bilinear' if getattr(self.model, 'N', None) is not None else 'linear'} model")
        return self.engine.step(x, ref, u_ref, offset)

    def condensed_step(self) -> dict:
        """The compiled step of a linear controller with a condensed QP, as ``__call__`` uses it
        (what :func:`koopoc.mpc.export_c.export_c` generates C from).

        Returns
        -------
        dict
            ``function``: the CasADi Function (x, ref (nx, N+1), u_ref (nu, N), u_prev, z_guess,
            offset) -> (z, cost), lift, gradient and bound maps and QP solve in one graph;
            ``warm_start_shift``: indices, the next call's z_guess is ``z[warm_start_shift]``;
            ``block_of``: the input block of each predicted step (z starts with the blocks' inputs);
            ``qp_data``: the Function (x, ref, u_ref, u_prev, offset) -> (g, lba, uba) of the QP
            min 1/2 z'H z + g'z s.t. lba <= G z <= uba that ``function`` solves, with ``H`` and
            ``G`` (sparse DM, constant).

        Examples
        --------
        >>> import casadi as ca, koopoc as kp
        >>> x = ca.SX.sym("x", 1)
        >>> f = ca.Function("lift", [x], [x])
        >>> model = kp.LiftedModel(f, f, A=[[1.0]], B=[[0.1]], C=[[1.0]], dt=0.1)
        >>> step = kp.KoopmanMPC(model, horizon=3, Q=1.0, R=1e-3).condensed_step()
        >>> step["function"].name(), step["warm_start_shift"].tolist()
        ('koopman_mpc_step', [1, 2, 2])
        """
        if not isinstance(self.engine, CondensedMPC):
            raise ArgumentError(f"controller: a condensed QP step exists for linear models predicted in the lifted "
                                f"space with qp_form='condensed'; this one has qp_form={self.qp_form!r}, prediction="
                                f"{self.prediction!r} on a {'bilinear' if self.model.bilinear else 'linear'} model")
        return self.engine.condensed_step()

    def solve_with_opti(self, x, reference, u_reference=None, *, offset=None) -> np.ndarray:
        """The same problem solved through the plain ``Opti`` path (no compilation): the reference
        the compiled step is tested against, and the baseline its speed is measured against. On a
        bilinear model it is the nonlinear problem solved by IPOPT from the plan the SQP would
        start from, the local solution that ``sqp_iterations`` Gauss-Newton QPs converge to.

        Parameters
        ----------
        x : array_like, shape (nx,)
            The plant's state now.
        reference : array_like, shape (horizon + 1, nx)
            Reference rows r_0 .. r_N, r_0 now.
        u_reference : array_like, shape (horizon, nu), optional
            Input reference (R then weighs u - u_ref).
        offset : array_like, shape (nx,), optional
            A constant output disturbance added to every predicted state.

        Returns
        -------
        ndarray, shape (nu,)
            The first input of the plan.
        """
        return self.engine.solve_with_opti(*self._checked(x, reference, u_reference, offset))
