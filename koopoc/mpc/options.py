"""The settings of a Koopman MPC, checked once and frozen: :class:`MPCOptions`.

:class:`koopoc.KoopmanMPC` takes its settings as keyword arguments; :meth:`MPCOptions.check`
turns them into one frozen object (weights as matrices, bounds as arrays with +-inf where
unbounded, the solver's options merged over koopoc's, move blocks as each step's block), refusing
bad ones with a one-line :class:`~koopoc.errors.ArgumentError` that names the field. Every engine
(``koopoc.mpc.engines``) reads the same object, so none checks anything again.
"""
from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType

import casadi as ca
import numpy as np

from ..defaults import QP_SOLVER, QP_SOLVERS
from ..errors import ArgumentError, as_bounds, check_choice, check_positive
from .base import quiet_c_stdout, weight_matrix
from .prediction import PREDICTIONS
from .structured import QP_FORMS

__all__ = ["COSTS", "GAUSS_NEWTON", "MAX_HORIZON", "MPCOptions", "SLACKS", "SLOW_BUILD_VARIABLES",
           "STATE_CONSTRAINTS", "WARM_STARTS", "block_index", "check_conic_options", "merged_solver_options"]

COSTS = ("state", "lifted")
STATE_CONSTRAINTS = ("soft", "hard")
SLACKS = ("per_step", "per_bound")
WARM_STARTS = ("tracked", "shifted")
GAUSS_NEWTON = ("auto", "qp", "riccati")
#: The longest horizon KoopmanMPC builds, and the condensed QP size past which its step is slow
#: enough to warn about (the warning's figures: ``benchmarks/mpc.py --build-times``).
MAX_HORIZON, SLOW_BUILD_VARIABLES = 1000, 200


def _frozen(a):
    """A read-only copy of an array (None stays None): the options' arrays are shared by the
    engines, and a caller's array is never frozen in place."""
    if a is None:
        return None
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def _plain(options):
    """A mapping of koopoc's defaults as plain (nested) dicts, which CasADi's plugins take."""
    return {k: _plain(v) if isinstance(v, (dict, MappingProxyType)) else v for k, v in options.items()}


def merged_solver_options(solver: str, given) -> dict:
    """``given`` (a dict, or None) over koopoc's options for ``solver`` (:data:`koopoc.defaults.QP_SOLVERS`),
    a key of ``given`` replacing koopoc's whole entry; a plain new dict.

    Parameters
    ----------
    solver : str
        One of :data:`koopoc.defaults.QP_SOLVERS`.
    given : dict or None
        The caller's options for the plugin.

    Returns
    -------
    dict
    """
    check_choice(solver, "solver", QP_SOLVERS)
    if given is not None and not isinstance(given, dict):
        raise ArgumentError(f"solver_options: expected a dict of {solver} options, got {type(given).__name__}")
    return dict(_plain(QP_SOLVERS[solver]), **(given or {}))


def check_conic_options(solver: str, options: dict) -> None:
    """Refuse options ``solver``'s CasADi conic does not know, in one line, before anything is
    built (CasADi would raise its own multi-line RuntimeError when the QP is made).

    Parameters
    ----------
    solver : str
        The conic plugin.
    options : dict
        Its options.
    """
    try:
        with quiet_c_stdout():     # qpOASES prints its banner when one is made
            ca.conic("options_check", solver, {"h": ca.Sparsity.dense(1, 1), "a": ca.Sparsity(0, 1)}, options)
    except RuntimeError as exc:
        first = next((line for line in str(exc).splitlines() if line.strip()), str(exc))
        detail = first.split(": ", 1)[-1].strip()       # CasADi's "Unknown option: NAME" names the one it refused
        unknown = detail.split("Unknown option: ", 1)[1].strip() if "Unknown option: " in detail else None
        refused = [unknown] if unknown in options else sorted(options)
        raise ArgumentError(f"solver_options: {solver} does not take {refused}: {detail}") from None


def block_index(move_blocks, horizon: int) -> np.ndarray:
    """For each predicted step, the index of the input block it uses.

    Parameters
    ----------
    move_blocks : int, sequence of int or None
        A number of equal blocks (the last takes the remainder), the block lengths (summing to
        ``horizon``), or None (one block a step).
    horizon : int
        The steps predicted.

    Returns
    -------
    ndarray of int, shape (horizon,)
    """
    if move_blocks is None:
        return np.arange(horizon)
    if isinstance(move_blocks, (int, np.integer)) and not isinstance(move_blocks, bool):
        if not 1 <= move_blocks <= horizon:
            raise ArgumentError(f"move_blocks: expected a number of blocks in [1, horizon={horizon}], got {move_blocks}")
        size = horizon // int(move_blocks)
        lengths = [size] * (int(move_blocks) - 1) + [horizon - size * (int(move_blocks) - 1)]
    else:
        lengths = list(move_blocks)
        if not lengths or any(not isinstance(n, (int, np.integer)) or n < 1 for n in lengths) or sum(lengths) != horizon:
            raise ArgumentError(f"move_blocks: expected positive block lengths summing to horizon={horizon}, got {lengths}")
    return np.repeat(np.arange(len(lengths)), lengths)


@dataclass(frozen=True, eq=False)
class MPCOptions:
    """The checked settings of a :class:`koopoc.KoopmanMPC` (see its parameters for each one's
    meaning). Made by :meth:`check`; frozen, its arrays read-only.

    Parameters
    ----------
    horizon : int
        N, the steps predicted.
    Q, R, Q_terminal, Q_lifted : ndarray
        Weight matrices (nx, nu, nx and k square); ``Q_terminal`` is ``Q`` where none was given,
        ``Q_lifted`` the identity.
    R_delta : ndarray or None
        Input rate weight (nu, nu).
    u_min, u_max, x_min, x_max : ndarray
        Bounds, +-inf where unbounded.
    du_max : ndarray or None
        Input rate bounds.
    cost : {"state", "lifted"}
    state_constraints : {"soft", "hard"}
    slack_weight : float
    slack : {"per_step", "per_bound"}
    solver : str
        The condensed QPs' solver, a key of :data:`koopoc.defaults.QP_SOLVERS`.
    solver_options : mapping
        Its options, the caller's merged over koopoc's (read-only at the top level).
    block_of : ndarray of int, shape (horizon,)
        The input block of each predicted step (``move_blocks`` resolved).
    sqp_iterations : int
    sqp_relinearise_above : float
        The drift of the plan, a fraction of the input range, above which a QP linearises anew.
    sqp_tolerance : float
        The sequence of QPs' stopping test, a fraction of each input's range.
    warm_start : {"tracked", "shifted"}
    prediction : {"lifted", "relifted"}
    qp_form : {"auto", "condensed", "structured"}
        As asked (the controller's ``qp_form`` says which form was chosen).
    gauss_newton : {"auto", "qp", "riccati"}
        As asked (the controller's ``gauss_newton`` says which was chosen).
    jit : bool
    """

    horizon: int
    Q: np.ndarray
    R: np.ndarray
    Q_terminal: np.ndarray
    R_delta: np.ndarray | None
    Q_lifted: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    du_max: np.ndarray | None
    x_min: np.ndarray
    x_max: np.ndarray
    cost: str
    state_constraints: str
    slack_weight: float
    slack: str
    solver: str
    solver_options: MappingProxyType
    block_of: np.ndarray
    sqp_iterations: int
    sqp_relinearise_above: float
    sqp_tolerance: float
    warm_start: str
    prediction: str
    qp_form: str
    gauss_newton: str
    jit: bool

    @property
    def constrained(self) -> np.ndarray:
        """The indices of the states with a finite bound."""
        return np.flatnonzero(np.isfinite(self.x_min) | np.isfinite(self.x_max))

    @property
    def soft(self) -> bool:
        """Whether the state bounds carry slacks."""
        return self.state_constraints == "soft"

    @property
    def n_blocks(self) -> int:
        """The input blocks over the horizon."""
        return int(self.block_of[-1]) + 1

    def tracking_weights(self, stage=None, terminal=None) -> np.ndarray:
        """The weights W_t on the tracked output at steps t + 1 = 1..N, stacked (N, n, n):
        ``stage`` before the last step and ``terminal`` at it (default Q and Q_terminal).

        Parameters
        ----------
        stage, terminal : ndarray, optional
            The weight before the last step and at it.

        Returns
        -------
        ndarray
        """
        stage = self.Q if stage is None else stage
        terminal = self.Q_terminal if terminal is None else terminal
        N = self.horizon
        return np.stack([terminal if t == N - 1 else stage for t in range(N)])

    @classmethod
    def check(cls, model, horizon: int, Q, R, *, u_min=None, u_max=None, du_max=None, x_min=None, x_max=None,
              cost: str = "state", Q_terminal=None, R_delta=None, Q_lifted=None, state_constraints: str = "soft",
              slack_weight: float = 1e4, solver: str = QP_SOLVER, solver_options: dict | None = None,
              sqp_iterations: int = 1, sqp_relinearise_above: float = 0.0, sqp_tolerance: float = 1e-10,
              warm_start: str = "tracked",
              prediction: str = "lifted", move_blocks=None, slack: str = "per_step", qp_form: str = "auto",
              gauss_newton: str = "auto", jit: bool = False, plant=None) -> MPCOptions:
        """The settings of :class:`koopoc.KoopmanMPC` (its parameters, the same names) checked
        against ``model``, a LiftedModel.

        Parameters
        ----------
        model : LiftedModel
            The model the controller plans on.
        horizon : int
            N.
        Q, R : array_like
            State and input weights.
        u_min, u_max, du_max, x_min, x_max : array_like, optional
            Bounds (left out: the plant's, else none).
        cost : str
            "state" or "lifted".
        Q_terminal, R_delta, Q_lifted : array_like, optional
            More weights.
        state_constraints : str
            "soft" or "hard".
        slack_weight : float
            The slack penalty's weight.
        solver : str
            The QP solver.
        solver_options : dict, optional
            Its options.
        sqp_iterations : int
            Gauss-Newton QPs a step.
        sqp_relinearise_above : float
            A QP linearises anew only where the plan drifted by more than this fraction of the input range.
        sqp_tolerance : float
            Stop once a QP moves no input by this fraction of its range.
        warm_start : str
            "tracked" or "shifted".
        prediction : str
            "lifted" or "relifted".
        move_blocks : int or sequence of int, optional
            Move blocking.
        slack : str
            "per_step" or "per_bound".
        qp_form : str
            "auto", "condensed" or "structured".
        gauss_newton : str
            "auto", "qp" or "riccati".
        jit : bool
            Compile the Riccati step.
        plant : Plant, optional
            Fills the bounds left out; its dt and names must be the model's.

        Returns
        -------
        MPCOptions
        """
        if plant is not None:     # the plant's bounds where none are given, as NMPC does
            from types import SimpleNamespace

            from ..simulate import check_consistent

            check_consistent(plant, SimpleNamespace(model=model))
            u_min, u_max, x_min, x_max = (getattr(plant, name, None) if value is None else value for name, value in
                                          (("u_min", u_min), ("u_max", u_max), ("x_min", x_min), ("x_max", x_max)))
        check_positive(horizon, "horizon", integer=True)
        if horizon > MAX_HORIZON:
            raise ArgumentError(f"horizon: expected at most {MAX_HORIZON} steps (a plan longer than that is no real-time "
                                f"controller: the condensed QP at N = 1000 on 2 inputs takes seconds a step), got {horizon}")
        check_choice(cost, "cost", COSTS)
        check_choice(state_constraints, "state_constraints", STATE_CONSTRAINTS)
        check_choice(solver, "solver", QP_SOLVERS)
        check_choice(qp_form, "qp_form", QP_FORMS)
        check_positive(slack_weight, "slack_weight")
        nx, nu, N = model.nx, model.nu, int(horizon)
        Q = weight_matrix(Q, nx, "Q")
        R = weight_matrix(R, nu, "R")
        Q_terminal = Q if Q_terminal is None else weight_matrix(Q_terminal, nx, "Q_terminal")
        R_delta = None if R_delta is None else weight_matrix(R_delta, nu, "R_delta")
        Q_lifted = np.eye(model.k) if Q_lifted is None else weight_matrix(Q_lifted, model.k, "Q_lifted")
        u_min, u_max = as_bounds(u_min, u_max, nu, "input")
        du_max = None if du_max is None else as_bounds(None, du_max, nu, "input rate")[1]
        if du_max is not None and np.any(du_max < 0):
            raise ArgumentError(f"du_max: expected values >= 0, got {du_max}")
        x_min, x_max = as_bounds(x_min, x_max, nx, "state")
        constrained = np.isfinite(x_min) | np.isfinite(x_max)
        if model.C is None and (cost == "state" or constrained.any()):
            raise ArgumentError("model: cost='state' and state constraints need a linear read-out C; "
                                "this model has none (use cost='lifted', or a state-inclusive model)")
        check_positive(sqp_iterations, "sqp_iterations", integer=True)
        relinearise = sqp_relinearise_above
        if isinstance(relinearise, (bool, np.bool_)) or not isinstance(relinearise, (int, float, np.number)) \
                or not relinearise >= 0:
            raise ArgumentError(f"sqp_relinearise_above: expected a fraction of the input range >= 0 (inf: never), "
                                f"got {relinearise!r}")
        check_positive(sqp_tolerance, "sqp_tolerance")
        check_choice(warm_start, "warm_start", WARM_STARTS)
        check_choice(slack, "slack", SLACKS)
        check_choice(prediction, "prediction", PREDICTIONS)
        if prediction == "relifted" and cost != "state":
            raise ArgumentError(f"cost: prediction='relifted' tracks the states themselves (cost='state'), got {cost!r}")
        bilinear = getattr(model, "N", None) is not None
        nonlinear = bilinear or prediction == "relifted"
        block_of = block_index(move_blocks, N)
        if (move_blocks is not None or slack != "per_step") and nonlinear:
            raise ArgumentError("move_blocks, slack: available on linear models predicted in the lifted space only; "
                                f"this one is {'bilinear' if bilinear else 're-lifted'}")
        options = merged_solver_options(solver, solver_options)
        check_conic_options(solver, options)
        if nonlinear and qp_form == "structured":
            raise ArgumentError("qp_form: 'structured' is available on linear models predicted in the lifted space only")
        check_choice(gauss_newton, "gauss_newton", GAUSS_NEWTON)
        if not isinstance(jit, (bool, np.bool_)):
            raise ArgumentError(f"jit: expected True or False, got {jit!r}")
        block_of.setflags(write=False)
        Q, R = _frozen(Q), _frozen(R)
        return cls(horizon=N, Q=Q, R=R, Q_terminal=Q if Q_terminal is Q else _frozen(Q_terminal),
                   R_delta=_frozen(R_delta), Q_lifted=_frozen(Q_lifted), u_min=_frozen(u_min), u_max=_frozen(u_max),
                   du_max=_frozen(du_max), x_min=_frozen(x_min), x_max=_frozen(x_max), cost=cost,
                   state_constraints=state_constraints, slack_weight=float(slack_weight), slack=slack, solver=solver,
                   solver_options=MappingProxyType(options), block_of=block_of, sqp_iterations=int(sqp_iterations),
                   sqp_relinearise_above=float(sqp_relinearise_above), sqp_tolerance=float(sqp_tolerance),
                   warm_start=warm_start, prediction=prediction, qp_form=qp_form, gauss_newton=gauss_newton,
                   jit=bool(jit))

