"""State estimation on a lifted model: Kalman filters whose state is the lifted y.

The model is read as a stochastic linear (or input-bilinear) system in its lifted coordinates,

    y+ = A y + B u [+ sum_i u_i N_i y] + w,      o = H x + v = H C y + v,

where o are the p measured values, H (p, nx) picks or combines the model's states (the angle
without its rate, say), w is the model's one-step error and v the sensors' noise.

Covariances. The process covariance W is the second moment of the model's one-step residuals
on data, r_t = lift(x_{t+1}) - A lift(x_t) - B u_t [- sum_i u_t,i N_i lift(x_t)], over every
transition: W = (1/n) sum_t r_t r_t^T (:func:`residual_covariance`; not mean-removed, since a
bias of the model is error the filter must allow for too). On the training data this is the
error the fit left; on held-out data it is larger and more honest. A feature the model predicts
exactly (a constant feature, a delay vector's shifted entries) gets zero variance there, and the
filter then trusts the model in that direction, as it should. The measurement covariance V is
diag(noise_std^2), the sensors' specification: the residuals of noise-free training data say
nothing about the sensors, and residuals of noisy training data mix the two.

Filters. :class:`KalmanFilter` with ``steady_state=True`` (the default for a linear model) uses
the constant gain L = P H_y^T (H_y P H_y^T + V)^-1 with P the stabilising solution of the filter's
discrete algebraic Riccati equation P = A P A^T - A P H_y^T (H_y P H_y^T + V)^-1 H_y P A^T + W
(``scipy.linalg.solve_discrete_are``), H_y = H C. With ``steady_state=False``, and always for a
bilinear model, the covariance is propagated step by step: for a bilinear model y+ is linear in
y once u is known, with the transition matrix A + sum_i u_i N_i, so the time-varying filter is the
exact Kalman filter of the lifted model, not an approximation. A model without a linear read-out
(a decoder network) is measured through H decode(y), linearised at each prediction: an extended
Kalman filter.

In closed loop (``koopoc.simulate(..., measurement=..., estimator=...)``) each step is
``x_hat = filter.update(o_k)``, then the controller acts on x_hat, then ``filter.predict(u_k)``.

A time-delay model (:class:`koopoc.koopman.dictionaries.Delay`, ``DeepKoopman(delays=...)``)
needs no filter: its state is the delay vector z_k of the last measurements and inputs, which
:class:`DelayObserver` assembles in the same loop. Its state is not the plant's, so it also maps
the reference, given in the plant's states, to delay coordinates (:meth:`DelayObserver.reference`).

Examples
--------
>>> import numpy as np, koopoc as kp
>>> rng = np.random.default_rng(0)
>>> U = rng.normal(size=(20, 30, 1)); X = np.zeros((20, 31, 2))
>>> for t in range(30):     # a damped oscillator; only its position is measured
...     X[:, t + 1] = X[:, t] @ np.array([[0.99, -0.1], [0.1, 0.99]]).T + U[:, t] * [0.0, 0.1]
>>> data = kp.Trajectories(X + 1e-3 * rng.normal(size=X.shape), U, dt=0.1)
>>> model = kp.EDMD(kp.dictionaries.Identity()).fit(data)
>>> kf = kp.KalmanFilter(model, measurement=[0], noise_std=0.01, data=data)
>>> kf.gain.shape
(2, 1)
"""
from __future__ import annotations

import casadi as ca
import numpy as np
from scipy.linalg import solve_discrete_are

from ..data.delay import delay_names, delay_vector, observed_indices
from ..data.trajectories import Trajectories
from ..errors import ArgumentError, KoopocError, as_array, check_positive
from .base import LiftedModel
from .residual import check_transitions, one_step_residuals

__all__ = ["DelayObserver", "KalmanFilter", "measurement_matrix", "one_step_residuals", "residual_covariance"]


def measurement_matrix(measurement, nx: int, state_names=None) -> np.ndarray:
    """The measurement matrix H (p, nx) of o = H x.

    Parameters
    ----------
    measurement : None, sequence of int or str, or array_like (p, nx)
        None: every state (H = I); a sequence: the measured states by index or name, in the
        order of o; a matrix: H itself (finite, no zero row).
    nx : int
    state_names : sequence of str, optional
        For measurements given by name.

    Examples
    --------
    >>> measurement_matrix(["theta"], 4, ("x", "xdot", "theta", "thetadot")).tolist()
    [[0.0, 0.0, 1.0, 0.0]]
    """
    names = tuple(state_names) if state_names is not None else tuple(f"x{i}" for i in range(nx))
    if len(names) != nx:
        raise ArgumentError(f"state_names: expected {nx} names, got {len(names)}")
    if measurement is None:
        return np.eye(nx)
    arr = np.asarray(measurement, dtype=object)
    if arr.ndim == 2:
        H = as_array(measurement, "measurement", (None, nx))
        if H.shape[0] == 0 or np.any(np.all(H == 0, axis=1)):
            raise ArgumentError(f"measurement: expected a matrix (p, {nx}) with p >= 1 and no zero row, got {H.tolist()}")
        return H
    try:
        rows = observed_indices(measurement, names)
    except KoopocError as exc:
        raise ArgumentError(str(exc).replace("observed:", "measurement:", 1)) from None
    return np.eye(nx)[list(rows)]


def residual_covariance(model: LiftedModel, data: Trajectories) -> np.ndarray:
    """The process covariance W = (1/n) sum_t r_t r_t^T of the one-step residuals (k, k); see the
    module docstring for why it is not mean-removed.

    Parameters
    ----------
    model : LiftedModel
        The lifted model (a DeepKoopman's ``to_lifted()``); its ``advance`` gives the
        prediction, with the bilinear terms when it has them.
    data : Trajectories
        Transitions in the model's own states and inputs (``nx`` and ``nu`` the model's; for a
        time-delay model, its dictionary's ``embed(data)``), with at least one transition.

    Returns
    -------
    ndarray (k, k)
        W, symmetric positive semidefinite; zero in the directions the model predicts exactly.

    Raises
    ------
    KoopocError
        As :func:`one_step_residuals`.

    Examples
    --------
    >>> residual_covariance(model, data).shape                             # doctest: +SKIP
    (2, 2)
    """
    R = one_step_residuals(model, data)
    return R.T @ R / len(R)


def _noise_covariance(noise_std, p: int) -> np.ndarray:
    std = np.asarray(noise_std, dtype=float) if noise_std is not None else None
    if std is None or std.ndim > 1 or (std.ndim == 1 and std.shape != (p,)):
        raise ArgumentError(f"noise_std: expected a positive number or {p} positive numbers (one per measured "
                            f"value), got {noise_std!r}")
    std = np.broadcast_to(std, (p,))
    if not np.all(np.isfinite(std)) or np.any(std <= 0):
        raise ArgumentError(f"noise_std: expected positive finite standard deviations (a Kalman filter with exact "
                            f"measurements divides by zero), got {std.tolist()}")
    return np.diag(std**2)


class KalmanFilter:
    """A Kalman filter on a lifted model's y, fed measurements o = H x + v (see the module docstring).

    Parameters
    ----------
    model : LiftedModel
        Its ``nx`` states are what H measures and what :meth:`update` estimates (for a time-delay
        model, the delay vector).
    measurement : None, sequence of int or str, or array_like (p, nx)
        What is measured (:func:`measurement_matrix`); None: every state.
    noise_std : float or array_like (p,)
        The sensors' noise standard deviations, positive, in the states' units.
    data : Trajectories, optional
        Transitions of the model's states whose one-step residuals give the process
        covariance W (:func:`residual_covariance`), and whose lifted states' covariance is the
        default initial covariance of the time-varying filter.
    process_cov : array_like (k, k), optional
        W itself, symmetric positive semidefinite; exactly one of ``data`` and ``process_cov``.
    x0 : array_like (nx,), optional
        The estimate before any measurement (default the model's training mean ``x_mean``).
    P0 : array_like (k, k), optional
        Its covariance, for the time-varying filter (default: the lifted ``data``'s covariance).
    steady_state : bool, optional
        Constant gain (default for a linear model with a linear read-out) or the covariance
        propagated step by step (a bilinear model, or a decoder read-out, needs it).

    Attributes
    ----------
    H : ndarray (p, nx)
    W, V : ndarray (k, k), (p, p)
        Process and measurement covariances.
    gain : ndarray (k, p) or None
        The steady-state gain L (a posteriori form: y <- y + L (o - H C y)); None when time-varying.
    P : ndarray (k, k)
        The covariance of the current estimate y: the steady-state a priori one, or the
        time-varying filter's after its last step.
    y : ndarray (k,)
        The current lifted estimate.

    Examples
    --------
    >>> import numpy as np, koopoc as kp
    >>> model = kp.EDMD(kp.dictionaries.Identity()).fit(kp.Trajectories(
    ...     np.cumsum(np.ones((2, 6, 1)), axis=1), np.ones((2, 5, 1)), dt=1.0))
    >>> kf = kp.KalmanFilter(model, measurement=[0], noise_std=0.1, process_cov=[[0.01]])
    >>> float(kf.update([1.0])[0]) > 0
    True
    """

    def __init__(self, model: LiftedModel, measurement=None, noise_std=None, data: Trajectories | None = None, *,
                 process_cov=None, x0=None, P0=None, steady_state: bool | None = None):
        if not isinstance(model, LiftedModel):
            raise ArgumentError(f"model: expected a koopoc LiftedModel (a DeepKoopman's to_lifted()), got "
                                f"{type(model).__name__}")
        self.model, k = model, model.k
        self.H = measurement_matrix(measurement, model.nx, model.state_names)
        p = self.H.shape[0]
        self.V = _noise_covariance(noise_std, p)
        if (data is None) == (process_cov is None):
            raise ArgumentError("data, process_cov: expected exactly one (the residuals' data or the covariance W), "
                                f"got {'both' if data is not None else 'neither'}")
        if data is not None:
            self.W = residual_covariance(model, check_transitions(model, data))
        else:
            W = as_array(process_cov, "process_cov", (k, k))
            if not np.allclose(W, W.T, rtol=1e-10, atol=1e-14 * max(1.0, np.abs(W).max())) \
                    or np.linalg.eigvalsh(0.5 * (W + W.T))[0] < -1e-10 * max(1.0, np.abs(W).max()):
                raise ArgumentError(f"process_cov: expected a symmetric positive semidefinite ({k}, {k}) matrix, got "
                                    f"eigenvalues {np.linalg.eigvalsh(0.5 * (W + W.T)).round(12).tolist()[:4]}...")
            self.W = 0.5 * (W + W.T)
        if steady_state is None:
            steady_state = not model.bilinear and model.C is not None
        if not isinstance(steady_state, (bool, np.bool_)):
            raise ArgumentError(f"steady_state: expected True, False or None, got {steady_state!r}")
        if steady_state and model.bilinear:
            raise ArgumentError("steady_state: a bilinear model's transition A + sum u_i N_i changes with the input, so "
                                "no constant gain fits it; use steady_state=False (the time-varying filter)")
        if steady_state and model.C is None:
            raise ArgumentError("steady_state: a constant gain needs a linear read-out x = C y, and this model reads x out "
                                "through a decoder only; use steady_state=False (an extended Kalman filter)")
        self.steady_state = bool(steady_state)
        self.x0 = model.x_mean.copy() if x0 is None else as_array(x0, "x0", (model.nx,))
        # innovations of a measured angle are wrapped, so that a reading across +-pi is a small error
        angle_rows = [i for i, row in enumerate(self.H) if np.count_nonzero(row) == 1
                      and int(np.flatnonzero(row)[0]) in model.angles and row[np.flatnonzero(row)[0]] == 1.0]
        self._wrap = np.zeros(p, dtype=bool)
        self._wrap[angle_rows] = True
        if model.C is not None:
            self._Hy = self.H @ model.C
        else:
            y = ca.MX.sym("y", k)
            x = model.decode_function(y)
            self._decode_jac = ca.Function("decode_jacobian", [y], [x, ca.jacobian(x, y)])
        if self.steady_state:
            self.gain, self._P_prior = self._steady_gain()
            self.P0 = self._P_prior
        else:
            self.gain = None
            if P0 is not None:
                self.P0 = as_array(P0, "P0", (k, k))
            elif data is not None:
                Y = model.lift(np.concatenate(data.x_list))
                self.P0 = np.atleast_2d(np.cov(Y, rowvar=False)) if len(Y) > 1 else self.W.copy()
            else:
                raise ArgumentError("P0: the time-varying filter needs the initial covariance (or data, whose lifted "
                                    "states' covariance is the default), got neither")
        self.reset()

    @property
    def n_measurements(self) -> int:
        return self.H.shape[0]

    def _steady_gain(self) -> tuple[np.ndarray, np.ndarray]:
        A, Hy = self.model.A, self._Hy
        try:
            P = solve_discrete_are(A.T, Hy.T, self.W, self.V)
        except (np.linalg.LinAlgError, ValueError) as exc:
            raise ArgumentError(f"measurement: no steady-state Kalman filter exists for this model and measurement "
                                f"(the Riccati equation has no stabilising solution: {exc}); the measured values may "
                                f"not observe every unstable lifted mode: measure more, or use steady_state=False") \
                from None
        P = 0.5 * (P + P.T)
        return P @ Hy.T @ np.linalg.inv(Hy @ P @ Hy.T + self.V), P

    def reset(self, x0=None) -> None:
        """Start again from ``x0`` (default the constructor's) with the initial covariance.

        Parameters
        ----------
        x0 : array_like (nx,), optional
            The state estimate to start from, lifted to y; default the constructor's ``x0``.
            ``P`` goes back to the initial covariance (the steady-state a priori one for a
            constant gain).
        """
        x0 = self.x0 if x0 is None else as_array(x0, "x0", (self.model.nx,))
        self.y = self.model.lift(x0)
        self.P = self.P0.copy()

    def _readout(self, y) -> tuple[np.ndarray, np.ndarray]:
        """(x = C y or decode(y), d x / d y)."""
        if self.model.C is not None:
            return self.model.C @ y, self.model.C
        x, J = self._decode_jac(y)
        return np.asarray(x).ravel(), np.asarray(J)

    @property
    def x(self) -> np.ndarray:
        """The current state estimate (nx,): C y, or decode(y)."""
        return self._readout(self.y)[0]

    def update(self, measurement) -> np.ndarray:
        """The measurement update with o (p,); returns the state estimate (nx,).

        Parameters
        ----------
        measurement : array_like (p,)
            The measured values o = H x + v, in the order of ``H``'s rows. The innovation of a
            measured angle (a row of H that picks one of the model's ``angles``) is wrapped to
            [-pi, pi).

        Returns
        -------
        ndarray (nx,)
            The a posteriori state estimate, C y or decode(y) (also :attr:`x`).
        """
        o = as_array(measurement, "measurement", (self.n_measurements,))
        x, J = self._readout(self.y)
        e = o - self.H @ x
        e[self._wrap] = (e[self._wrap] + np.pi) % (2 * np.pi) - np.pi
        if self.steady_state:
            self.y = self.y + self.gain @ e
        else:
            Hy = self.H @ J
            S = Hy @ self.P @ Hy.T + self.V
            L = np.linalg.solve(S, Hy @ self.P).T        # P Hy^T S^-1, S and P symmetric
            self.y = self.y + L @ e
            I_LH = np.eye(self.model.k) - L @ Hy
            self.P = I_LH @ self.P @ I_LH.T + L @ self.V @ L.T   # Joseph form: stays symmetric and PSD
        return self.x

    def predict(self, u) -> None:
        """The time update with the applied input u (nu,).

        Parameters
        ----------
        u : array_like (nu,)
            The input applied since the last :meth:`update`. The time-varying filter also
            propagates ``P`` with the model's Jacobian at (y, u) plus ``W``.
        """
        u = as_array(np.reshape(u, -1), "u", (self.model.nu,))
        if not self.steady_state:
            F = self.model.jacobians(self.y, u)[0]
            self.P = F @ self.P @ F.T + self.W
        self.y = self.model.advance(self.y[None], u[None])[0]

    def filter(self, measurements, inputs) -> np.ndarray:
        """Estimates (T + 1, nx) of a recorded run: measurements (T + 1, p) and the inputs applied
        between them (T, nu), from the current state of the filter (``reset`` first to start over).

        Parameters
        ----------
        measurements : array_like (T + 1, p)
            The measurements o_0 ... o_T, one row per sample.
        inputs : array_like (T, nu)
            The inputs u_0 ... u_{T-1} applied between them.

        Returns
        -------
        ndarray (T + 1, nx)
            The a posteriori estimates: row t after :meth:`update` with o_t, which is followed by
            :meth:`predict` with u_t. The filter is left after the last update (no prediction
            past o_T).
        """
        O = as_array(measurements, "measurements", (None, self.n_measurements))
        U = as_array(np.reshape(inputs, (len(O) - 1, -1)) if np.size(inputs) == 0 else inputs, "inputs",
                     (len(O) - 1, self.model.nu))
        out = []
        for k, o in enumerate(O):
            out.append(self.update(o))
            if k < len(U):
                self.predict(U[k])
        return np.array(out)

    def __repr__(self) -> str:
        kind = "steady-state" if self.steady_state else ("extended" if self.model.C is None else "time-varying")
        return f"KalmanFilter({kind}, k={self.model.k}, measured={self.n_measurements} of {self.model.nx} states)"


class DelayObserver:
    """The state of a time-delay model, z_k = [o_k, ..., o_{k-d+1}, u_{k-1}, ..., u_{k-d+1}]
    (:mod:`koopoc.data.delay`), assembled in closed loop from the measurements and the inputs
    applied: the estimator of ``koopoc.simulate`` for a controller on a delay model.

    Nothing is estimated: z_k is the recorded history itself, noise included, as the delay model
    saw it in training. Before ``delays`` measurements have arrived, the history is filled with
    the first measurement and the input ``u0``, the history of a plant at rest there (exact for a
    start at rest under u0, an error of the missing motion otherwise).

    Its state is in coordinates of its own, so it also maps the reference: ``simulate`` gives the
    controller :meth:`reference` of each window of the plant's reference, and checks the
    controller's model against :attr:`state_names` (not the plant's names).

    Parameters
    ----------
    plant : Plant or object with ``nx``, ``nu`` and optionally ``state_names``, ``input_names``
        The plant whose states are measured: its state names resolve ``measurement`` and name the
        delay vector's entries (:func:`koopoc.data.delay_names`).
    measurement : sequence of int or str, or array_like (p, nx)
        What is measured, as ``simulate``'s ``measurement`` (:func:`measurement_matrix`): the
        same states, in the order the delay model's ``observed`` put them.
    delays : int
        d >= 1, the measurements in the delay vector (the ``delays`` of the model's lift).
    u0 : array_like (nu,), optional
        The input taken as applied before the first step (default zeros), for the history's
        fill and for the past inputs of :meth:`reference`.

    Attributes
    ----------
    H : ndarray (p, nx)
    delays : int
    state_names : tuple of str
        The delay vector's entries, the names a delay model fitted on ``kp.data.delay_embed``
        of the plant's Trajectories has (a measurement given as a matrix names its rows
        ``o0``, ``o1``, ...).
    z : ndarray (d p + (d - 1) nu,) or None
        The latest delay vector; None before the first :meth:`update`.

    Examples
    --------
    >>> import numpy as np, koopoc as kp
    >>> plant = kp.plants.BlackBox(lambda x, u: x + 0.1 * np.array([x[1], u[0]]), nx=2, nu=1, dt=0.1,
    ...                            state_names=("p", "v"), input_names=("F",))
    >>> obs = kp.DelayObserver(plant, ["p"], delays=2)
    >>> obs.state_names
    ('p', 'p[k-1]', 'F[k-1]')
    >>> obs.reset(); obs.update([1.0]).tolist()
    [1.0, 1.0, 0.0]
    >>> obs.predict([0.5]); obs.update([1.2]).tolist()
    [1.2, 1.0, 0.5]
    """

    def __init__(self, plant, measurement, delays: int, *, u0=None):
        nx, nu = getattr(plant, "nx", None), getattr(plant, "nu", None)
        for field, value, least in (("nx", nx, 1), ("nu", nu, 0)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < least:
                raise ArgumentError(f"plant: expected a plant with integer {field} (a kp.Plant or BlackBox), got "
                                    f"{type(plant).__name__} with {field}={value!r}")
        names = getattr(plant, "state_names", None)
        self.H = measurement_matrix(measurement, int(nx), names)
        check_positive(delays, "delays", integer=True)
        self.delays, self.nu = int(delays), int(nu)
        self.u0 = np.zeros(self.nu) if u0 is None else as_array(np.reshape(u0, -1), "u0", (self.nu,))
        picked = [np.flatnonzero(row) for row in self.H]
        if names is not None and all(len(i) == 1 and row[i[0]] == 1.0 for i, row in zip(picked, self.H)):
            observed = [str(names[int(i[0])]) for i in picked]
        else:
            observed = [f"o{j}" for j in range(len(self.H))]
        inputs = getattr(plant, "input_names", None) or [f"u{j}" for j in range(self.nu)]
        self.state_names = delay_names(observed, [str(n) for n in inputs], self.delays)
        self.reset()

    @property
    def n_measurements(self) -> int:
        return self.H.shape[0]

    def reset(self) -> None:
        """Forget the history: the next :meth:`update` starts it again."""
        self._observations, self._inputs, self.z = [], [], None

    def update(self, measurement) -> np.ndarray:
        """Add the measurement o_k (p,) and return the delay vector z_k.

        Parameters
        ----------
        measurement : array_like (p,)
            The measured values, in the order of ``H``'s rows.

        Returns
        -------
        ndarray (d p + (d - 1) nu,)
            z_k in :func:`koopoc.data.delay_vector`'s layout (also :attr:`z`).
        """
        o = as_array(np.reshape(measurement, -1), "measurement", (self.n_measurements,))
        d = self.delays
        if not self._observations:      # no history yet: that of a plant at rest at o_0 under u0
            self._observations = [o] * d
            self._inputs = [self.u0] * (d - 1)
        else:
            self._observations = (self._observations + [o])[-d:]
        self.z = delay_vector(np.array(self._observations), np.array(self._inputs).reshape(d - 1, self.nu))
        return self.z

    def predict(self, u) -> None:
        """Record the input u_k applied after the latest :meth:`update`.

        Parameters
        ----------
        u : array_like (nu,)
            The input applied; it enters the next delay vector as u_{k-1}.
        """
        u = as_array(np.reshape(u, -1), "u", (self.nu,))
        if self.delays > 1:
            self._inputs = (self._inputs + [u])[-(self.delays - 1):]

    def reference(self, window, u_reference=None) -> np.ndarray:
        """A reference window in the plant's states (rows r_k ... r_{k+N}) in delay coordinates.

        Row j is the delay vector of the measured references H r_{k+j}, H r_{k+j-1}, ...,
        H r_{k+j-d+1} and the reference inputs between them. Rows before the window's first
        repeat it, and the past inputs are ``u_reference``'s rows (before its first, its first)
        or, without it, ``u0``. A constant reference gives the delay vector of a plant resting
        there; weights of zero on the delayed entries make the controller track o_k alone.

        Parameters
        ----------
        window : array_like (N + 1, nx)
            Reference rows in the plant's states.
        u_reference : array_like (M, nu), optional
            The inputs known to produce the reference, row j from the window's first row on.

        Returns
        -------
        ndarray (N + 1, d p + (d - 1) nu)
        """
        R = as_array(window, "window", (None, self.H.shape[1]))
        O = R @ self.H.T
        n, d = len(O), self.delays
        if u_reference is None:
            Ur = np.tile(self.u0, (n, 1))
        else:
            Ur = as_array(np.reshape(u_reference, (-1, self.nu)), "u_reference", (None, self.nu))
            if len(Ur) == 0:
                raise ArgumentError(f"u_reference: expected at least one row of {self.nu} inputs, got none")
        rows = []
        for j in range(n):
            past = [O[max(j - i, 0)] for i in range(d - 1, -1, -1)]
            inputs = [Ur[min(max(j - i, 0), len(Ur) - 1)] for i in range(d - 1, 0, -1)]
            rows.append(delay_vector(np.array(past), np.array(inputs).reshape(d - 1, self.nu)))
        return np.array(rows)

    def __repr__(self) -> str:
        return f"DelayObserver(delays={self.delays}, measured={self.n_measurements}, states={self.state_names})"
