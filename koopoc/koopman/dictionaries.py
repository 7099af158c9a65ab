"""Lifting dictionaries for EDMD, written as CasADi expressions.

A dictionary maps the state x (nx) to features y (k). Because ``expression`` builds a CasADi
expression, the fitted lift is a CasADi Function: MPC and a loaded model need neither torch nor
any regression library. Every dictionary has

- ``fit(X) -> self``: choose whatever depends on the training states X (n, nx) (RBF centres);
- ``n_features(nx)``: k;
- ``expression(x)``: the features of a CasADi column symbol x, as a CasADi column;
- ``evaluate(X)``: the features of many states X (n, nx) as an (n, k) numpy array, the values
  ``expression`` gives (Identity, Polynomial and ThinPlateRBF compute them in numpy, which is
  what :class:`~koopoc.koopman.edmd.EDMD` fits on; other dictionaries map the CasADi Function);
- ``includes_state``: True when the first nx features are exactly x, so C = [I 0] reads the
  state out exactly;
- ``config()``: a JSON-serialisable description (with fitted values), which
  :func:`from_config` turns back into the dictionary (all but `Custom`).

Examples
--------
>>> import casadi as ca, koopoc as kp
>>> poly = kp.dictionaries.Polynomial(degree=3)
>>> poly.n_features(4)
34
>>> x = ca.SX.sym("x", 2)
>>> kp.dictionaries.Polynomial(degree=2).expression(x).T
SX([[x_0, x_1, sq(x_0), (x_0*x_1), sq(x_1)]])
"""
from __future__ import annotations

from itertools import combinations_with_replacement
from math import comb

import casadi as ca
import numpy as np

from ..data.delay import delay_embed
from ..errors import ArgumentError, KoopocError, as_array, check_choice, check_positive

__all__ = ["Custom", "Delay", "Dictionary", "Identity", "Polynomial", "ThinPlateRBF", "from_config"]

_TINY = np.finfo(float).tiny  # log(max(r^2, tiny)) keeps r^2 log r finite (= 0) at a centre


def _check_symbol(x, field: str = "x") -> int:
    """The length of the CasADi column symbol ``x``, or a KoopocError."""
    if not isinstance(x, (ca.SX, ca.MX)) or x.size2() != 1 or x.size1() < 1:
        got = f"{type(x).__name__} of shape {getattr(x, 'shape', None)}"
        raise ArgumentError(f"{field}: expected a CasADi SX or MX column (nx, 1) with nx >= 1, got {got}")
    return x.size1()


def _states(X, nx: int | None = None) -> np.ndarray:
    """X (n, nx) as a float array for ``evaluate``; non-finite values pass through, as they do
    through the CasADi Function."""
    X = as_array(X, "X", (None, nx), finite=False)
    if X.shape[1] == 0:
        raise ArgumentError(f"X: expected states (n, nx) with nx >= 1, got shape {X.shape}")
    return X


def _training_states(X) -> np.ndarray:
    X = as_array(X, "X", (None, None))
    if X.shape[0] == 0 or X.shape[1] == 0:
        raise ArgumentError(f"X: expected training states (n, nx) with n >= 1 and nx >= 1, got shape {X.shape}")
    return X


class Dictionary:
    """The interface every lifting dictionary follows (see the module docstring)."""

    includes_state: bool = False

    def fit(self, X) -> "Dictionary":
        """Nothing to choose from the data: check X (n, nx) and return self.

        Parameters
        ----------
        X : array_like, shape (n, nx)
            Training states.

        Returns
        -------
        Dictionary
            This dictionary, fitted.
        """
        _training_states(X)
        return self

    def n_features(self, nx: int) -> int:  # pragma: no cover - abstract
        """The number of features k for ``nx`` states.

        Parameters
        ----------
        nx : int
            Number of states.

        Returns
        -------
        int
        """
        raise NotImplementedError

    def expression(self, x):  # pragma: no cover - abstract
        """The features of the CasADi symbol ``x`` as a (k, 1) expression: the lift.

        Parameters
        ----------
        x : casadi.SX or casadi.MX, shape (nx, 1)
            A plain state symbol.

        Returns
        -------
        casadi.SX or casadi.MX
        """
        raise NotImplementedError

    def config(self) -> dict:  # pragma: no cover - abstract
        """The dictionary as JSON-serialisable settings (with anything fitted), which :func:`from_config`
        rebuilds it from.

        Returns
        -------
        dict
        """
        raise NotImplementedError

    def function(self, nx: int, name: str = "lift") -> ca.Function:
        """The lift as a CasADi Function x (nx) -> y (k) on an SX symbol.

        Parameters
        ----------
        nx : int
            Number of states.
        name : str, default "lift"
            The Function's name.

        Returns
        -------
        casadi.Function
        """
        check_positive(nx, "nx", integer=True)
        x = ca.SX.sym("x", nx)
        return ca.Function(name, [x], [self.expression(x)], ["x"], ["y"])

    def evaluate(self, X) -> np.ndarray:
        """The features of the states X (n, nx), as an (n, k) array: ``function`` mapped over the rows.

        Subclasses whose features are plain array arithmetic override this with numpy, which for
        tens of thousands of states is several times faster than a CasADi ``map`` and the
        conversion of its result; the values agree with ``expression`` to rounding.

        Parameters
        ----------
        X : array_like, shape (n, nx)
            States.

        Returns
        -------
        ndarray, shape (n, k)
        """
        X = _states(X)
        if X.shape[0] == 0:
            return np.zeros((0, self.n_features(X.shape[1])))
        return np.asarray(self.function(X.shape[1]).map(X.shape[0])(X.T)).T.reshape(X.shape[0], -1)

    def __repr__(self) -> str:
        cfg = {k: v for k, v in self.config().items() if k not in ("type", "centers", "scale")}
        return f"{type(self).__name__}({', '.join(f'{k}={v!r}' for k, v in cfg.items())})"


class Identity(Dictionary):
    """y = x: EDMD with this dictionary is DMD with control (DMDc).

    Examples
    --------
    >>> import koopoc as kp
    >>> kp.dictionaries.Identity().n_features(4)
    4
    """

    includes_state = True

    def n_features(self, nx: int) -> int:
        check_positive(nx, "nx", integer=True)
        return int(nx)

    def expression(self, x):
        _check_symbol(x)
        return x

    def evaluate(self, X) -> np.ndarray:
        # the features are the states: a read-only view, not a copy of a tall array
        Y = _states(X).view()
        Y.flags.writeable = False
        return Y

    def config(self) -> dict:
        return {"type": "identity"}


class Polynomial(Dictionary):
    """All monomials of the state up to ``degree`` (thesis section 4.1.3).

    Features, in order: the state x (degree 1), then the constant 1 if ``include_constant``,
    then the monomials of degree 2, 3, ... in lexicographic order of their variable indices
    (x0^2, x0 x1, ..., x1^2, ...). There are C(nx + degree, degree) - 1 of them without the
    constant: 34 for nx = 4, degree = 3. The state comes first, so ``includes_state`` is True.

    Parameters
    ----------
    degree : int, >= 1
    include_constant : bool
        Add the feature 1 (an intercept in the lifted dynamics). The thesis fits without one, so
        that the zero state with zero input stays at zero.

    Examples
    --------
    >>> import koopoc as kp
    >>> kp.dictionaries.Polynomial(degree=2, include_constant=True).n_features(3)
    10
    """

    includes_state = True

    def __init__(self, degree: int = 3, include_constant: bool = False):
        check_positive(degree, "degree", integer=True)
        if not isinstance(include_constant, (bool, np.bool_)):
            raise ArgumentError(f"include_constant: expected True or False, got {include_constant!r}")
        self.degree, self.include_constant = int(degree), bool(include_constant)

    def exponent_tuples(self, nx: int) -> list[tuple[int, ...]]:
        """The variable indices of each non-constant monomial, in feature order.

        Parameters
        ----------
        nx : int
            Number of states.

        Returns
        -------
        list of tuple of int
        """
        check_positive(nx, "nx", integer=True)
        return [c for d in range(1, self.degree + 1) for c in combinations_with_replacement(range(nx), d)]

    def n_features(self, nx: int) -> int:
        check_positive(nx, "nx", integer=True)
        return comb(int(nx) + self.degree, self.degree) - 1 + int(self.include_constant)

    def expression(self, x):
        nx = _check_symbol(x)
        monomial = {(): 1}
        for c in self.exponent_tuples(nx):  # each product reuses the one of lower degree
            monomial[c] = monomial[c[:-1]] * x[c[-1]]
        terms = [monomial[c] for c in self.exponent_tuples(nx)]
        if self.include_constant:
            terms.insert(nx, ca.DM(1.0) if isinstance(x, ca.MX) else ca.SX(1.0))
        return ca.vertcat(*terms)

    def evaluate(self, X) -> np.ndarray:
        # The products of ``expression`` in its order, so the values match it bit for bit. Each
        # feature is one contiguous row of Yt, written in place: fresh arrays per monomial cost
        # more in page faults than the products themselves. Returned as the (n, k) view Yt.T.
        X = _states(X)
        nx = X.shape[1]
        tuples = self.exponent_tuples(nx)
        row = {c: j + (1 if self.include_constant and j >= nx else 0) for j, c in enumerate(tuples)}
        Yt = np.empty((self.n_features(nx), X.shape[0]))
        Yt[:nx] = X.T
        if self.include_constant:
            Yt[nx] = 1.0
        for c in tuples[nx:]:
            np.multiply(Yt[row[c[:-1]]], Yt[row[c[-1:]]], out=Yt[row[c]])
        return Yt.T

    def config(self) -> dict:
        return {"type": "polynomial", "degree": self.degree, "include_constant": self.include_constant}


class ThinPlateRBF(Dictionary):
    """Thin-plate spline radial basis functions phi_j(x) = r_j^2 log r_j (Korda & Mezic 2018).

    r_j = ||(x - c_j) / scale|| is the distance to centre c_j, in the states' own units by
    default (scale = 1), or in units of each state's standard deviation over the training
    states with ``standardize=True``. phi_j is 0 at the centre. Features: x first when
    ``include_state`` (then ``includes_state`` is True), then the ``n_centers`` RBFs.

    Parameters
    ----------
    n_centers : int, >= 1
    seed : int
        Seeds ``numpy.random.default_rng`` for the centres.
    include_state : bool
    centers : {"box", "data"}
        "box": drawn uniformly in the bounding box of the training states (Korda & Mezic);
        "data": drawn without replacement from the training states.
    standardize : bool, default False
        Divide each state by its training standard deviation before measuring distances, so
        that every state spreads the basis alike. The default was chosen by measurement
        (``benchmarks/edmd_fit.py --rbf-study``: 25, 50 and 100 centres, three centre seeds
        each, open-loop errors on held-out trajectories): in the states' own units the 10-step
        MAE was 1.7-4.7 times lower on the Dubins data, 1.0-1.5 times on a forced Van der Pol
        oscillator and 1.3 times on the cart-pole, and the 1-step error lower in all nine
        cases. At 50 steps raw units were better on Dubins, equal within 2 % on Van der Pol
        and worse on the cart-pole, where neither setting predicts usefully that far (MAE
        above 1) and two of three 100-centre fits diverged. In closed loop, Koopman MPC
        (N = 20) on ThinPlateRBF(50) tracked five held-out Dubins trajectories with a median
        MAE of 3.6e-3 in raw units against 1.4e-2 standardised. Raw units let the states with
        the widest spread shape the basis, and on these plants those carry the nonlinearity
        (the Dubins heading, the pole's angle and rate), while standardising spends as much
        resolution on states that enter linearly (the Dubins position). Set True when a state
        with a small numeric range carries the nonlinearity. Saved models record the setting
        they were fitted with.

    Examples
    --------
    >>> import numpy as np, koopoc as kp
    >>> rbf = kp.dictionaries.ThinPlateRBF(5, seed=1).fit(np.random.default_rng(0).normal(size=(50, 2)))
    >>> rbf.n_features(2), rbf.centers.shape
    (7, (5, 2))
    """

    def __init__(self, n_centers: int, seed: int = 0, include_state: bool = True, *, centers: str = "box",
                 standardize: bool = False):
        check_positive(n_centers, "n_centers", integer=True)
        check_choice(centers, "centers", {"box", "data"})
        if not isinstance(seed, (int, np.integer)) or isinstance(seed, bool) or seed < 0:
            raise ArgumentError(f"seed: expected a non-negative integer, got {seed!r}")
        self.n_centers, self.seed, self.center_sampling = int(n_centers), int(seed), centers
        self.include_state, self.standardize = bool(include_state), bool(standardize)
        self.centers: np.ndarray | None = None
        self.scale: np.ndarray | None = None

    @property
    def includes_state(self) -> bool:
        return self.include_state

    def fit(self, X) -> "ThinPlateRBF":
        """Draw the centres from X (n, nx) with the seed, and the distance scale.

        Parameters
        ----------
        X : array_like, shape (n, nx)
            Training states.

        Returns
        -------
        ThinPlateRBF
            This dictionary, fitted.
        """
        X = _training_states(X)
        rng = np.random.default_rng(self.seed)
        if self.center_sampling == "box":
            self.centers = rng.uniform(X.min(axis=0), X.max(axis=0), size=(self.n_centers, X.shape[1]))
        else:
            if X.shape[0] < self.n_centers:
                raise ArgumentError(f"X: centers='data' needs at least n_centers={self.n_centers} training "
                                    f"states, got {X.shape[0]}")
            self.centers = X[np.sort(rng.choice(X.shape[0], self.n_centers, replace=False))].copy()
        std = X.std(axis=0)
        self.scale = np.where(std > 1e-12 * np.abs(X).max(axis=0, initial=0.0), std, 1.0) \
            if self.standardize else np.ones(X.shape[1])
        return self

    def n_features(self, nx: int) -> int:
        check_positive(nx, "nx", integer=True)
        return self.n_centers + (int(nx) if self.include_state else 0)

    def expression(self, x):
        nx = _check_symbol(x)
        if self.centers is None:
            raise KoopocError("ThinPlateRBF: expected fit(X) before expression (the centres come from the data)")
        if nx != self.centers.shape[1]:
            raise ArgumentError(f"x: expected {self.centers.shape[1]} states (as in the fitted data), got {nx}")
        xs = x / ca.DM(self.scale)
        terms = [x] if self.include_state else []
        for c in self.centers / self.scale:
            r2 = ca.sumsqr(xs - ca.DM(c))
            terms.append(0.5 * r2 * ca.log(ca.fmax(r2, _TINY)))  # r^2 log r = r^2 log(r^2) / 2
        return ca.vertcat(*terms)

    def evaluate(self, X) -> np.ndarray:
        if self.centers is None:
            raise KoopocError("ThinPlateRBF: expected fit(X) before evaluate (the centres come from the data)")
        X = _states(X, self.centers.shape[1])
        n, nx = X.shape
        # The arithmetic of ``expression`` (the squared distance summed state by state, in order),
        # feature-major into Yt (k, n), in blocks of samples whose temporaries stay in cache.
        Xs = np.ascontiguousarray((X / self.scale).T)
        Cs = (self.centers / self.scale).T[:, :, None]     # (nx, n_centers, 1)
        off = nx if self.include_state else 0
        Yt = np.empty((self.n_features(nx), n))
        if off:
            Yt[:off] = X.T
        block = max(256, 2**16 // self.n_centers)
        r2, d = np.empty((self.n_centers, block)), np.empty((self.n_centers, block))
        for lo in range(0, n, block):
            m = min(block, n - lo)
            acc, tmp = r2[:, :m], d[:, :m]
            for i in range(nx):
                np.subtract(Xs[i, lo:lo + m], Cs[i], out=tmp if i else acc)
                if i:
                    np.multiply(tmp, tmp, out=tmp)
                    np.add(acc, tmp, out=acc)
                else:
                    np.multiply(acc, acc, out=acc)
            np.log(np.maximum(acc, _TINY, out=tmp), out=tmp)
            np.multiply(np.multiply(0.5, acc, out=acc), tmp, out=Yt[off:, lo:lo + m])
        return Yt.T

    def config(self) -> dict:
        cfg = {"type": "thin_plate_rbf", "n_centers": self.n_centers, "seed": self.seed,
               "include_state": self.include_state, "centers_from": self.center_sampling,
               "standardize": self.standardize}
        if self.centers is not None:
            cfg.update(centers=self.centers.tolist(), scale=self.scale.tolist())
        return cfg


class Custom(Dictionary):
    """A user's features: ``fn`` maps a CasADi column symbol x to a CasADi expression (or a list
    of scalar expressions) of ``n_features`` entries.

    Set ``includes_state=True`` only when the first nx features are exactly x. A Custom
    dictionary cannot be rebuilt from its config (that would mean storing code); a saved model
    keeps its lift all the same, as an expression tape (its arithmetic as data, rebuilt without
    running code from the folder: :doc:`/model-folders`).

    Parameters
    ----------
    fn : callable
        ``fn(x)`` of a CasADi column symbol, returning an expression or a list of scalar expressions.
    n_features : int
        The number of features ``fn`` returns.
    includes_state : bool, default False
        Whether the first nx features are exactly x (then C reads the state out exactly).
    name : str, default "custom"
        A name for messages and the model's record.

    Examples
    --------
    >>> import casadi as ca, koopoc as kp
    >>> trig = kp.dictionaries.Custom(lambda x: ca.vertcat(x, ca.sin(x), ca.cos(x)), n_features=3,
    ...                               includes_state=True, name="trig")
    >>> trig.expression(ca.SX.sym("x")).shape
    (3, 1)
    """

    def __init__(self, fn, n_features: int, includes_state: bool = False, name: str = "custom"):
        if not callable(fn):
            raise ArgumentError(f"fn: expected a callable x -> CasADi expression, got {type(fn).__name__}")
        check_positive(n_features, "n_features", integer=True)
        self.fn, self._n_features, self.name = fn, int(n_features), str(name)
        self._includes_state = bool(includes_state)

    @property
    def includes_state(self) -> bool:
        return self._includes_state

    def n_features(self, nx: int) -> int:
        check_positive(nx, "nx", integer=True)
        if self._includes_state and self._n_features < nx:
            raise ArgumentError(f"n_features: includes_state needs at least nx={nx} features, got {self._n_features}")
        return self._n_features

    def expression(self, x):
        _check_symbol(x)
        try:
            out = self.fn(x)
            out = ca.vertcat(*out) if isinstance(out, (list, tuple)) else out
            out = ca.vec(out)
        except Exception as exc:
            raise ArgumentError(f"fn ({self.name}): failed on a CasADi symbol ({type(exc).__name__}: {exc})") from None
        if out.numel() != self._n_features:
            raise ArgumentError(f"fn ({self.name}): expected {self._n_features} features (n_features), "
                                f"got {out.numel()}")
        return out

    def config(self) -> dict:
        return {"type": "custom", "name": self.name, "n_features": self._n_features,
                "includes_state": self._includes_state}


class Delay(Dictionary):
    """A time-delay lift: ``base``'s features of the delay vector of the last ``delays``
    observations and the inputs between them (:mod:`koopoc.data.delay`), for plants whose
    measured outputs do not determine the state.

    :class:`~koopoc.koopman.edmd.EDMD` turns the training Trajectories into delay vectors with
    :meth:`embed` before it fits, so the model's lift input, its ``nx`` and ``state_names`` are
    those of the delay vector z_k = [o_k, ..., o_{k-d+1}, u_{k-1}, ..., u_{k-d+1}]; online, build
    z_k with :func:`koopoc.data.delay_vector` from the same history. With ``base`` Identity (the
    default) EDMD is DMD with control on delay coordinates (Hankel DMDc).

    Parameters
    ----------
    delays : int, >= 1
        d, the observations in the delay vector.
    base : Dictionary, optional
        The features of z (default Identity); ``includes_state`` is base's.
    observed : sequence of int or str, optional
        The states of the training data that are measured, by index or name (default all: the
        data holds observations only).

    Examples
    --------
    >>> import koopoc as kp
    >>> lift = kp.dictionaries.Delay(3, kp.dictionaries.Polynomial(2), observed=["theta"])
    >>> lift.n_features(kp.data.delay_size(1, 1, 3))     # z has 3 angles and 2 forces
    20
    """

    def __init__(self, delays: int, base: Dictionary | None = None, observed=None):
        check_positive(delays, "delays", integer=True)
        base = Identity() if base is None else base
        if not isinstance(base, Dictionary) or isinstance(base, Delay):
            raise ArgumentError(f"base: expected a koopoc dictionary other than Delay (Identity, Polynomial, "
                                f"ThinPlateRBF, Custom), got {type(base).__name__}")
        if isinstance(observed, (str, int, np.integer)):
            observed = [observed]
        self.delays, self.base = int(delays), base
        self.observed = None if observed is None else [o if isinstance(o, str) else int(o) for o in observed]

    @property
    def includes_state(self) -> bool:
        return self.base.includes_state

    def embed(self, data):
        """The delay-vector Trajectories of ``data`` (:func:`koopoc.data.delay_embed`).

        Parameters
        ----------
        data : Trajectories
            Observations, or full states of which the dictionary's ``observed`` are measured,
            with their inputs; every trajectory at least ``delays`` samples long.

        Returns
        -------
        Trajectories
            The delay vectors z_k and the inputs u_k, each trajectory ``delays`` - 1 samples
            shorter: what :meth:`fit` and the model's lift take.
        """
        return delay_embed(data, self.delays, self.observed)

    def fit(self, X) -> "Delay":
        """Fit ``base`` on the delay vectors Z (n, nz) (what :meth:`embed` made of the data).

        Parameters
        ----------
        X : array_like, shape (n, nz)
            Training delay vectors, nz = :func:`koopoc.data.delay_size` of the observations,
            inputs and ``delays``.

        Returns
        -------
        Delay
            This dictionary, its ``base`` fitted.
        """
        self.base.fit(X)
        return self

    def n_features(self, nx: int) -> int:
        return self.base.n_features(nx)

    def expression(self, x):
        return self.base.expression(x)

    def evaluate(self, X) -> np.ndarray:
        return self.base.evaluate(X)

    def config(self) -> dict:
        return {"type": "delay", "delays": self.delays, "observed": self.observed, "base": self.base.config()}

    def __repr__(self) -> str:
        return f"Delay({self.delays}, {self.base!r}, observed={self.observed!r})"


def from_config(config: dict) -> Dictionary:
    """The dictionary ``config()`` describes (fitted values included); `Custom` cannot be rebuilt.

    Parameters
    ----------
    config : dict
        What a dictionary's ``config()`` returned.

    Returns
    -------
    Dictionary

    Examples
    --------
    >>> import koopoc as kp
    >>> kp.dictionaries.from_config({"type": "polynomial", "degree": 2, "include_constant": False})
    Polynomial(degree=2, include_constant=False)
    """
    kind = config.get("type") if isinstance(config, dict) else None
    check_choice(kind, "config['type']", {"identity", "polynomial", "thin_plate_rbf", "custom", "delay"})
    try:
        if kind == "delay":
            return Delay(config["delays"], from_config(config["base"]), config["observed"])
        if kind == "identity":
            return Identity()
        if kind == "polynomial":
            return Polynomial(config["degree"], config["include_constant"])
        if kind == "custom":
            raise ArgumentError(f"config: a Custom dictionary ({config.get('name')!r}) cannot be rebuilt from JSON; "
                                "pass the callable again, or load the saved model, whose lift is kept as an expression tape")
        rbf = ThinPlateRBF(config["n_centers"], config["seed"], config["include_state"],
                           centers=config["centers_from"], standardize=config["standardize"])
    except KeyError as exc:
        raise ArgumentError(f"config: missing key {exc} for a {kind!r} dictionary") from None
    if "centers" in config:
        rbf.centers = as_array(config["centers"], "config['centers']", (rbf.n_centers, None))
        rbf.scale = as_array(config["scale"], "config['scale']", (rbf.centers.shape[1],))
    return rbf
