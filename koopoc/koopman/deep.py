"""Deep Koopman autoencoder with control inputs (thesis eqs. 3.21-3.25), in torch.

The network lifts x to y, advances y+ = A y + B u with constant matrices (or, in the bilinear
input form, y+ = A y + B u + sum_i u_i N_i y), and reads x back out.
The model owns its settings, the data's scaling and names, and its network (``deepnet.py``);
training is the trainer's (``train.py``: :class:`~koopoc.koopman.train.Trainer`), the
least-squares refit ``refit.py``'s, the losses ``losses.py``'s, the torch -> CasADi export and
the model folder ``export.py``'s. They use the model through its public methods only, and this
module is the only one that imports them all. Importing it imports torch; ``import koopoc`` does
not (``kp.DeepKoopman`` is resolved lazily), so saved models serve MPC without torch.
"""
from __future__ import annotations

import copy
import logging

import numpy as np
import torch

from ..data.delay import delay_embed, delay_size
from ..defaults import NUM_SHIFTS, NUM_SHIFTS_MIDDLE
from ..errors import ArgumentError, as_angle_indices, as_array, check_choice, check_positive
from . import export as _export, losses as _losses, refit as _refit
from .deepnet import ACTIVATIONS, KoopmanNet
from .train import Trainer, TrainOptions

logger = logging.getLogger(__name__)

#: The most weights an encoder may have: beyond it one epoch on a CPU takes hours and the
#: network's memory grows past a workstation's.
MAX_WEIGHTS = 20_000_000


class DeepKoopman:
    """Deep Koopman model with inputs: y = lift(x), y+ = A y + B u, x = C y or decode(y).

    Parameters
    ----------
    nx, nu : int
        State and input dimensions (nu = 0 is allowed: an autonomous system).
    num_real, num_complex_pairs : int
        Real eigenvalues and complex-conjugate pairs of K(lambda); the learned lift has
        m = num_real + 2 * num_complex_pairs features. Default 4 and 4 (12 learned features beside
        the state): the size the learning benchmark runs at on seven data sets of five plants of
        2-4 states (:doc:`/learning`; sizes were not compared there, beyond 8 and 8 on one) and
        ``benchmarks/new_plants.py`` on two plants koopoc does not ship.
    widths : sequence of int
        Hidden widths of the encoder (the decoder uses them reversed).
    activation : {"relu", "elu", "tanh"}
    include_state : bool
        True (default; koopoc goes past the thesis here): y = [x / x_std; phi(x)], so the
        constant C = [diag(x_std) 0] reads x out exactly, state costs and constraints stay
        linear in y, and no decoder network is used (it would only let the model's prediction
        drift from what the MPC's linear read-out sees). A is then block upper-triangular
        [[A_xx, A_xz], [0, K(lambda)]]: the state rows are predicted from the state and the
        features, and the eigenvalues are eig(A_xx) and those of K. False: the thesis form,
        y = phi(x), A = K(lambda), a decoder network, and C only on request (``refit``).
    angles : sequence of int or str, optional
        States given to the encoder as (sin, cos) beside the angle itself; None takes the
        training data's angles at fit time.
    periodic_angles : bool
        Give the encoder the angles only as (sin, cos), not the angle itself, so the lift is
        2 pi-periodic in them: a pole that has turned over once is lifted like one that has not
        (the state rows still hold the angle). Default False (the angle and its sin, cos).
    ignorable : sequence of int or str
        Ignorable (cyclic) coordinates: states the dynamics do not depend on, such as the
        cart's position on a level track. The encoder does not see them, so the learned lift
        and dynamics are the same wherever they stand; with ``include_state`` they stay in the
        lift's state rows, so they are still predicted and read out.
    stable : {"auto", True, False}
        Bound the learned eigenvalues so that a long open-loop prediction stays bounded.
        "auto" (default): every learned eigenvalue at most ``rho_max`` in modulus by
        construction: K's real eigenvalues and complex radii clipped to [-rho_max, rho_max], and
        A_xx a full matrix whose free block is scaled in the forward pass to spectral radius at
        most rho_max (the states still couple directly); after each optimiser step the
        parameters are projected into those bounds, so that a mode can reach modulus 1 exactly
        (a limit cycle's do) with its gradient intact. The integrators, the ``ignorable``
        states and ``periodic_angles`` (eigenvalue exactly 1, their columns of A fixed identity
        columns), are left as they are, so "auto" works with them. An explicit least-squares
        ``refit`` is plain least squares and returns a ``stable=False`` model; the dense refit
        ``fit`` makes by default is kept only within the bound (see ``fit(refit=...)``), and then
        stays bounded alike if trained further. Why a default: a model trained without the
        bound on a forced Van der Pol oscillator (1,000 runs of 200 steps) fitted its 7 training
        shifts well and diverged over 300 steps (relative error 2.7e7 %); trajectories that stay
        in a bounded region give no reason for a mode that grows.
        False: the eigenvalues are free (A_xx a free matrix starting at I): for plants that are
        truly unstable where the model must predict, such as the cart-pole held upright, whose
        falling pole is a growing mode. True: the older stable form, every eigenvalue bounded
        with A_xx = diag(rho_max tanh(p)) (diagonal, so its eigenvalues are its entries; the
        coupling between states goes through A_xz and the features); refused with ignorable
        states or periodic angles, which are integrators.
    rho_max : float
        Spectral-radius bound in (0, 1] under ``stable`` (default 1: no mode grows; a mode at 1
        stays, as a position that is the integral of a speed needs).
    input_form : {"linear", "bilinear"}
        "linear" (default, the thesis): y+ = A y + B u. "bilinear": y+ = A y + B u + sum_i u_i
        N_i y with full matrices N_i (k x k each, starting at zero), the form a control-affine
        plant's Koopman lift takes in general: the input's effect may change with the state (the
        cart-pole's force tips the pole one way hanging, the other way upright). Full rather than
        low-rank N_i: k is a few tens here, so nu k^2 parameters are cheap, and a low rank would
        be one more setting to tune. Koopman MPC solves a short sequence of QPs on this form.
    seed : int
        Seeds the weight initialisation (and is the default training seed).
    delays : int
        d >= 1. With d > 1 the encoder's input is the time-delay vector of the last d
        observations and the d - 1 inputs between them (:mod:`koopoc.data.delay`), for plants
        whose measured outputs do not determine the state: ``nx`` is then the number of
        observed values p, and the model's ``nx`` (its lift's input, what ``lift``, ``predict``
        and MPC take) is d p + (d - 1) nu. ``fit``, ``refit`` and ``loss_terms`` take the
        observations' Trajectories and embed them; their state names become the delay
        vector's (``theta``, ``theta[k-1]``, ``F[k-1]``, ...), every delayed copy of an angle an
        angle. Default 1: the state itself.
    observed : sequence of int or str, optional
        With ``delays``: the measured states of the data, by index or name (nx of them), when
        the data hold more than the observations (default: all of them).

    Attributes
    ----------
    config : dict
        The settings above, as JSON values (what :meth:`save` writes and ``load`` rebuilds from).
    net : KoopmanNet or None
        The torch network itself (not a copy): built at construction when the angles are given
        as indices, otherwise by the first fit; the trainer trains it in place.
    dt, scaling, state_names, input_names, data_angles
        Taken from the training data by the first fit (:meth:`prepare`); None (``()`` for
        ``data_angles``) before.
    history : list of dict
        One record per training epoch, written by the trainer.
    fit_info : dict
        What the last fit or refit did (see :class:`koopoc.koopman.train.TrainOptions`).

    Notes
    -----
    Users pass physical units: the training data's scaling (``Trajectories.scaling()``) lives in
    the network and its export. States enter the encoder as (x - x_mean) / x_std; inputs are
    divided by u_std but not centred, and the state rows of y are x / x_std, not centred, since
    an offset would need a constant term in y+ = A y + B u or x = C y, which have none.
    The eigenvalues are learned constants (parameters), not outputs of Lusch et al.'s auxiliary
    network: a state-dependent K(lambda(y)) makes the prediction nonlinear in y, so the MPC
    would no longer be a QP. Learned values start at 0.8-0.99 (real) and radius 0.9-0.99 with
    angles 0.05-0.5 rad (complex), suited to sampling times that are short for the dynamics.

    Examples
    --------
    >>> import koopoc as kp
    >>> data = kp.data.dubins_bezier(n_traj=4, n_points=60, seed=0)
    >>> train, val = data.split((0.75, 0.25))
    >>> model = kp.DeepKoopman(4, 2, num_real=2, num_complex_pairs=1, widths=(16,))
    >>> model = model.fit(train, val, epochs=3, batch_size=64)
    >>> model.predict(data.x[0, 0], data.u[0, :5]).shape
    (6, 4)
    """

    def __init__(self, nx: int, nu: int, *, num_real: int = 4, num_complex_pairs: int = 4, widths=(80, 80),
                 activation: str = "relu", include_state: bool = True, angles=None, periodic_angles: bool = False,
                 ignorable=(), stable="auto", rho_max: float = 1.0, input_form: str = "linear",
                 seed: int = 0, delays: int = 1, observed=None):
        check_positive(nx, "nx", integer=True)
        check_positive(delays, "delays", integer=True)
        if isinstance(observed, (str, int, np.integer)):
            observed = [observed]
        if observed is not None and len(observed) != nx:
            raise ArgumentError(f"observed: expected nx={nx} measured states, got {len(observed)}: {list(observed)}")
        for field, v in (("nu", nu), ("num_real", num_real), ("num_complex_pairs", num_complex_pairs)):
            if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < 0:
                raise ArgumentError(f"{field}: expected an integer >= 0, got {v!r}")
        if num_real + num_complex_pairs == 0:
            raise ArgumentError("num_real, num_complex_pairs: expected at least one eigenvalue, got 0 and 0")
        if isinstance(widths, (str, bytes)) or not hasattr(widths, "__iter__"):
            raise ArgumentError(f"widths: expected a sequence of positive integers, got {widths!r}")
        widths = tuple(widths)
        for w in widths:
            check_positive(w, "widths", integer=True)
        n_in = delay_size(nx, nu, delays) if isinstance(nu, (int, np.integer)) and nu >= 0 else nx
        sizes = [3 * n_in, *widths, 2 * (num_real + 2 * num_complex_pairs)]   # at most: every state an angle
        weights = sum(a * b for a, b in zip(sizes[:-1], sizes[1:]))
        if weights > MAX_WEIGHTS or nx > MAX_WEIGHTS:
            raise ArgumentError(f"widths, nx, num_real, num_complex_pairs: about {weights:,} weights a network, more than "
                                f"koopoc trains ({MAX_WEIGHTS:,}: hours an epoch on a CPU); got widths {widths}")
        check_choice(activation, "activation", ACTIVATIONS)
        check_choice(input_form, "input_form", ("linear", "bilinear"))
        check_positive(rho_max, "rho_max")
        if rho_max > 1 or isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
            raise ArgumentError(f"rho_max, seed: expected rho_max in (0, 1] and an integer seed, got {rho_max}, {seed!r}")
        if isinstance(ignorable, str):
            raise ArgumentError(f"ignorable: expected a sequence of state names or indices, got the string {ignorable!r}")
        ignorable = [int(i) if isinstance(i, (int, np.integer)) else i for i in ignorable]
        if not isinstance(periodic_angles, (bool, np.bool_)):
            raise ArgumentError(f"periodic_angles: expected True or False, got {periodic_angles!r}")
        if periodic_angles and not include_state:
            raise ArgumentError("periodic_angles: expected include_state=True (the state rows keep the angle itself; "
                                "a periodic lift alone cannot tell one turn from the next), got include_state=False")
        if not (isinstance(stable, (bool, np.bool_)) or (isinstance(stable, str) and stable == "auto")):
            raise ArgumentError(f"stable: expected 'auto', True or False, got {stable!r}")
        stable = stable if isinstance(stable, str) else bool(stable)
        if stable is True and (ignorable or periodic_angles):
            raise ArgumentError("stable: an ignorable state or a periodic angle is an integrator (x+ = x + ..., an "
                                "eigenvalue at 1), got stable=True with ignorable or periodic_angles; "
                                "stable='auto' bounds the other eigenvalues and keeps the integrators")
        if ignorable and not include_state:
            raise ArgumentError("ignorable: expected include_state=True (the state rows keep the ignorable states), "
                                f"got ignorable={ignorable} with include_state=False")
        self.config = {"nx": int(nx), "nu": int(nu), "num_real": int(num_real),
                       "num_complex_pairs": int(num_complex_pairs), "widths": [int(w) for w in widths],
                       "activation": activation, "include_state": bool(include_state),
                       "angles": None if angles is None else list(angles), "periodic_angles": bool(periodic_angles),
                       "ignorable": ignorable, "stable": stable,
                       "rho_max": float(rho_max), "input_form": input_form, "seed": int(seed),
                       "delays": int(delays),
                       "observed": None if observed is None else [o if isinstance(o, str) else int(o) for o in observed]}
        self.net: KoopmanNet | None = None
        self.dt = None
        self.state_names = self.input_names = None
        self.data_angles: tuple[int, ...] = ()
        self.scaling = None
        self.history: list[dict] = []
        self.fit_info: dict = {}
        if angles is not None and all(isinstance(a, (int, np.integer)) for a in [*angles, *ignorable]):
            self.build_network(*self._encoder_inputs(self._angle_indices(angles, None), None))  # names wait for the data's

    nx = property(lambda self: delay_size(self.config["nx"], self.config["nu"], self.config.get("delays", 1)),
                  doc="The lift's input dimension: the state's, or with delays the delay vector's.")
    nu = property(lambda self: self.config["nu"])
    include_state = property(lambda self: self.config["include_state"])

    def _angle_indices(self, angles, names) -> tuple[int, ...]:
        return as_angle_indices(angles, tuple(names or (f"x{i}" for i in range(self.nx))))

    def _encoder_inputs(self, angles, names) -> tuple[tuple[int, ...], tuple[int, ...]]:
        """(the angles the encoder sees as sin, cos; the states it sees standardised) from the
        settings, for the states named ``names`` whose angles are ``angles`` (indices)."""
        c = self.config
        names = tuple(names or (f"x{i}" for i in range(self.nx)))
        ignorable = as_angle_indices(c.get("ignorable", ()), names, field="ignorable")
        trig = tuple(a for a in angles if a not in ignorable)
        states = tuple(i for i in range(self.nx)
                       if i not in ignorable and not (c.get("periodic_angles", False) and i in angles))
        if not trig and not states:
            raise ArgumentError(f"ignorable: expected the encoder to see at least one state, got every state of "
                                f"{names} ignorable or a periodic angle")
        return trig, states

    # -- the surface the trainer, the refit and the export use -----------------------------------
    def build_network(self, angles, encoder_states) -> KoopmanNet:
        """Replace ``net`` with a fresh network from the settings, initialised from the model's
        seed (the caller's torch RNG is left as it was).

        Parameters
        ----------
        angles : sequence of int
            The states the encoder sees as (sin, cos).
        encoder_states : sequence of int
            The states the encoder sees standardised.

        Returns
        -------
        KoopmanNet
            The new ``net``.
        """
        c = self.config
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(c["seed"])
            self.net = KoopmanNet(self.nx, c["nu"], angles, c["num_real"], c["num_complex_pairs"],
                                  c["widths"], c["activation"], c["include_state"], c["stable"], c["rho_max"],
                                  c.get("input_form", "linear"), encoder_states)
        return self.net

    def prepare(self, train) -> KoopmanNet:
        """Make the model ready to train on ``train``: on the first fit, build the network for the
        data's angles and names (unless the one built at construction already fits them) and
        take the data's scaling, dt, names and angles; a fitted model keeps its own and
        continues from its weights.

        Parameters
        ----------
        train : Trajectories
            The training data (checked by :meth:`check_data`).

        Returns
        -------
        KoopmanNet
            ``net``, the network to train in place.
        """
        if self.dt is not None:
            return self.net
        wanted = self.config["angles"]
        angles = self._angle_indices(train.angles if wanted is None else wanted, train.state_names)
        inputs = self._encoder_inputs(angles, train.state_names)
        if self.net is None or (self.net.angles, self.net.encoder_states) != inputs:
            self.build_network(*inputs)
        s = train.scaling()
        self.net.set_scaling(s.x_mean, s.x_std, s.u_std)
        self.scaling, self.dt = s, train.dt
        self.state_names, self.input_names = train.state_names, train.input_names
        self.data_angles = train.angles
        return self.net

    def check_data(self, data, field: str) -> None:
        """Raise a koopoc error naming ``field`` unless ``data`` are Trajectories of the model's
        sizes (and, once fitted, its dt).

        Parameters
        ----------
        data : Trajectories
            The data to check (already embedded, for a model with ``delays``).
        field : str
            The argument's name in the message.
        """
        from ..data import Trajectories

        if not isinstance(data, Trajectories):
            raise ArgumentError(f"{field}: expected koopoc Trajectories, got {type(data).__name__}")
        if (data.nx, data.nu) != (self.nx, self.nu):
            raise ArgumentError(f"{field}: expected data with nx={self.nx}, nu={self.nu} (the model's), "
                                f"got nx={data.nx}, nu={data.nu}")
        if self.dt is not None and abs(data.dt - self.dt) > 1e-12 * self.dt:
            raise ArgumentError(f"{field}: expected dt={self.dt} (the model's), got {data.dt}")

    def require_fitted(self) -> KoopmanNet:
        """``net`` itself (not a copy), after checking that the model is fitted or loaded.

        Returns
        -------
        KoopmanNet
        """
        return self._require_net(fitted=True)

    def with_network(self, net: KoopmanNet, *, config: dict | None = None,
                     fit_info: dict | None = None) -> "DeepKoopman":
        """A new model that shares this one's data record (dt, scaling, names) and copies its
        history, with the network ``net`` (and ``config``, ``fit_info`` where given); this
        model is not changed. The refits build their results this way.

        Parameters
        ----------
        net : KoopmanNet
            The new model's network.
        config : dict, optional
            Its settings (default: this model's).
        fit_info : dict, optional
            Its fit record (default: this model's).

        Returns
        -------
        DeepKoopman
        """
        new = copy.copy(self)
        new.net, new.history = net, list(self.history)
        if config is not None:
            new.config = config
        if fit_info is not None:
            new.fit_info = fit_info
        return new

    def _require_net(self, fitted: bool = False) -> KoopmanNet:
        if self.net is None or (fitted and self.dt is None):
            raise ArgumentError("model: expected a fitted DeepKoopman (call fit(train, val) first), got an unfitted one")
        return self.net

    @property
    def k(self) -> int:
        """Lifted dimension."""
        return self.config["num_real"] + 2 * self.config["num_complex_pairs"] + (self.nx if self.include_state else 0)

    # -- learning (the trainer in train.py, the refit in refit.py) -----------------------------
    def embedded(self, data):
        """``data`` as the network sees it: the delay-vector Trajectories of its observations when
        ``delays`` > 1 (data already of the delay vector's size pass unchanged), else ``data``.

        Parameters
        ----------
        data : Trajectories or None
            Observations (or full states, of which ``observed`` are measured) and inputs, or
            delay vectors already (``nx`` the model's); None passes through.

        Returns
        -------
        Trajectories or None
            :func:`koopoc.data.delay_embed` of ``data`` with the model's ``delays`` and
            ``observed`` when ``delays`` > 1 and ``data`` is not already embedded; otherwise
            ``data`` itself.
        """
        c = self.config
        if c.get("delays", 1) == 1 or data is None or getattr(data, "nx", None) == self.nx:
            return data
        return delay_embed(data, c["delays"], c.get("observed"))

    def fit(self, train, val=None, **options) -> "DeepKoopman":
        """Train in place on ``train`` (validated on ``val``) and return this model:
        ``Trainer(TrainOptions(**options)).fit(self, train, val)`` on the embedded data.

        Parameters
        ----------
        train : Trajectories
            Training data.
        val : Trajectories, optional
            Validation data (best epoch, early stopping, the kept refit).
        **options
            Training settings (``epochs``, ``lr``, ``num_shifts``, ``time_limit``, ...): the
            fields of :class:`koopoc.koopman.train.TrainOptions`, where each is documented.

        Returns
        -------
        DeepKoopman
            This model, trained.
        """
        return Trainer(TrainOptions(**options)).fit(self, self.embedded(train), self.embedded(val))

    def refit(self, data, *, keep_eigen_form: bool = True, readout: bool = False, ridge: float = 1e-8,
              input_form: str | None = None, equilibria=None, val=None, rollout_horizon=None) -> "DeepKoopman":
        """A new model with A and B (and N) refitted by least squares on the learned lift (this one
        unchanged); ``input_form="bilinear"`` turns a linear model bilinear; with ``val`` the refit
        is kept only if its rollout error on ``val`` is not worse. See
        :func:`koopoc.koopman.refit.refit`.

        Parameters
        ----------
        data : Trajectories
            The transitions to fit on.
        keep_eigen_form : bool, default True
            Keep the block (eigenvalue) form, so the model can be trained further; False fits a dense A.
        readout : bool, default False
            Also fit a linear read-out x = C y for a phi-only model.
        ridge : float, default 1e-8
            Ridge weight, relative to the mean squared regressor.
        input_form : {None, "linear", "bilinear"}
            None keeps the model's form; "bilinear" adds full N_i; "linear" drops them.
        equilibria : sequence of (x_e, u_e), optional
            Rests the refit holds exactly (needs ``keep_eigen_form=False``).
        val : Trajectories, optional
            Keep the refit only if its rollout error on ``val`` is not worse.
        rollout_horizon : int, optional
            Steps of that rollout (default: the validation runs' length, at most 1000).

        Returns
        -------
        DeepKoopman
        """
        return _refit.refit(self, self.embedded(data), keep_eigen_form=keep_eigen_form, readout=readout, ridge=ridge,
                            input_form=input_form, equilibria=equilibria, val=self.embedded(val),
                            rollout_horizon=rollout_horizon)

    def loss_terms(self, data, *, num_shifts: int = NUM_SHIFTS, num_shifts_middle: int = NUM_SHIFTS_MIDDLE, a1=1.0, a2=0.0,
                   a3=1e-5) -> dict:
        """The eq. 3.26 loss terms on all windows of ``data``, in float64, as floats.

        Parameters
        ----------
        data : Trajectories
            The data whose windows are scored.
        num_shifts, num_shifts_middle : int, default 7
            Sp and T of eq. 3.26: prediction and linearity shifts.
        a1, a2, a3 : float
            Weights of the prediction and linearity terms, the infinity-norm term, and the weight penalty.

        Returns
        -------
        dict
            Each loss term as a float.
        """
        net = self.torch_module()
        X, U = self.embedded(data).windows(max(num_shifts, num_shifts_middle))
        terms = _losses.evaluate_losses(net, torch.tensor(X), torch.tensor(U), num_shifts=num_shifts,
                                num_shifts_middle=num_shifts_middle, a1=a1, a2=a2, a3=a3)
        return terms.as_floats()

    # -- numeric use ---------------------------------------------------------------------------
    def torch_module(self, dtype=torch.float64) -> KoopmanNet:
        """A copy of the network in ``dtype`` on the CPU, in eval mode (float64 for exact comparisons).

        Parameters
        ----------
        dtype : torch.dtype, default torch.float64
            The copy's floating-point type.

        Returns
        -------
        KoopmanNet
        """
        return copy.deepcopy(self._require_net()).to("cpu", dtype).eval()

    def lift(self, x) -> np.ndarray:
        """y = lift(x) for x (nx,) or (n, nx), in float64.

        Parameters
        ----------
        x : array_like, shape (nx,) or (n, nx)
            State(s) in physical units.

        Returns
        -------
        ndarray, shape (k,) or (n, k)
        """
        x = np.asarray(x, dtype=float)
        X = as_array(x.reshape(-1, self.nx), "x", (None, self.nx))
        with torch.no_grad():
            Y = self.torch_module().encode(torch.tensor(X)).numpy()
        return Y[0] if x.ndim == 1 else Y

    def predict(self, x0, U) -> np.ndarray:
        """Open-loop prediction as :meth:`LiftedModel.predict`: (len(U) + 1, nx), row 0 is x0;
        x0 (n, nx) with U (n, T, nu) gives (n, T + 1, nx). Float64.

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
        net = self.torch_module()
        x0 = np.asarray(x0, dtype=float)
        batched = x0.ndim == 2
        x0 = as_array(x0, "x0", (None, self.nx) if batched else (self.nx,))
        U = as_array(U, "U", (x0.shape[0], None, self.nu) if batched else (None, self.nu))
        X0, UU = (x0, U) if batched else (x0[None], U[None])
        with torch.no_grad():
            A, UU, out = net.A(), torch.tensor(UU), [torch.tensor(X0)]
            y = net.encode(out[0])
            for t in range(UU.shape[1]):
                y = net.step(y, UU[:, t], A)
                out.append(net.decode(y))
        X = torch.stack(out, 1).numpy()
        return X if batched else X[0]

    # The matrices are read from the network's parameters cast to float64, not from a copy of
    # the network: the same values as torch_module()'s, without copying the encoder.
    @property
    def A(self) -> np.ndarray:
        """Lifted dynamics (k, k), float64."""
        with torch.no_grad():
            return self._require_net().A(torch.float64).numpy()

    @property
    def B(self) -> np.ndarray:
        """Input matrix (k, nu) for physical inputs (B / u_std), float64."""
        net = self._require_net()
        with torch.no_grad():
            return (net.read("B", torch.float64) / net.read("u_std", torch.float64)).numpy()

    @property
    def N(self) -> np.ndarray | None:
        """Bilinear input matrices (nu, k, k) for physical inputs (N_i / u_std_i), float64; None
        for the linear form."""
        net = self._require_net()
        if net.N is None:
            return None
        with torch.no_grad():
            return (net.N_masked(torch.float64) / net.read("u_std", torch.float64)[:, None, None]).numpy()

    @property
    def C(self) -> np.ndarray | None:
        """Linear read-out x = C y: [diag(x_std) 0] when state-inclusive, else the least-squares C
        of ``refit(..., readout=True)`` or None."""
        net = self._require_net()
        if self.include_state:
            return np.hstack([np.diag(net.read("x_std", torch.float64).numpy()), np.zeros((self.nx, net.m))])
        return None if net.C_readout is None else net.read("C_readout", torch.float64).numpy().copy()

    def eigenvalues(self) -> np.ndarray:
        """Discrete-time eigenvalues of A (complex); log(eig) / dt gives continuous-time ones."""
        return np.linalg.eigvals(self.A)

    # -- export and files (implementations in export.py) -------------------------------------------
    def to_lifted(self, symbolic: str = "MX"):
        """The torch-free :class:`~koopoc.LiftedModel` (kind "deep_koopman"); see export.to_lifted.

        Parameters
        ----------
        symbolic : {"MX", "SX"}, default "MX"
            The CasADi graph type of the exported lift and decode Functions.

        Returns
        -------
        LiftedModel
        """
        return _export.to_lifted(self, symbolic=symbolic)

    def to_casadi(self, symbolic: str = "MX") -> dict:
        """``to_lifted().to_casadi()``: lift and decode Functions, A, B, C as DM.

        Parameters
        ----------
        symbolic : {"MX", "SX"}, default "MX"
            The CasADi graph type of the exported Functions.

        Returns
        -------
        dict
        """
        return self.to_lifted(symbolic=symbolic).to_casadi()

    def save(self, folder):
        """Write the LiftedModel folder plus config.json, weights.pt, scaling.json, history.json.

        Parameters
        ----------
        folder : str or Path
            The model folder: new, empty, or holding a koopoc model.
        """
        return _export.save(self, folder)

    @classmethod
    def load(cls, folder) -> "DeepKoopman":
        """Restore a saved model with its torch network; errors name the offending file.

        Parameters
        ----------
        folder : str or Path
            A folder written by :meth:`save`.

        Returns
        -------
        DeepKoopman
        """
        return _export.load(cls, folder)

    def __repr__(self) -> str:
        c = self.config
        state = "unfitted" if self.dt is None else f"dt={self.dt}, epochs={len(self.history)}"
        return (f"DeepKoopman(nx={c['nx']}, nu={c['nu']}, num_real={c['num_real']}, "
                f"num_complex_pairs={c['num_complex_pairs']}, include_state={c['include_state']}, {state})")
