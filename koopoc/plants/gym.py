"""A gymnasium environment with a continuous (Box) action space as a black-box plant.

Needs the optional extra: ``pip install 'koopoc[gym]'``.
"""
from __future__ import annotations

import numpy as np

from ..errors import ArgumentError, MissingExtra, as_array, check_choice
from .blackbox import BlackBox

__all__ = ["Gymnasium"]

STATES = ("observation", "internal")


def _gymnasium():
    try:
        import gymnasium
    except ImportError:
        raise MissingExtra("kp.plants.Gymnasium needs gymnasium, which is not installed: "
                           "pip install 'koopoc[gym]'") from None
    return gymnasium


def _env_dt(env):
    """The environment's own step length in seconds, or None where it states none: ``dt`` of the
    unwrapped environment (MuJoCo's frame_skip times the timestep, Pendulum's 0.05, Acrobot's 0.2),
    else its ``tau`` (CartPole's 0.02)."""
    core = env.unwrapped
    for attr in ("dt", "tau"):
        value = getattr(core, attr, None)
        if isinstance(value, (int, float, np.number)) and not isinstance(value, bool) and np.isfinite(value) \
                and value > 0:
            return float(value)
    return None


def _internal_get(env):
    return np.array(env.unwrapped.state, dtype=float)


def _internal_set(env, x):
    # classic-control environments keep their whole state in ``state`` and read it back each step
    env.unwrapped.state = np.array(x, dtype=float)


class Gymnasium(BlackBox):
    """A gymnasium environment as a plant: ``step(x, u)`` puts the environment in state x, calls its
    own ``env.step(u)`` and reads the state after it.

    Parameters
    ----------
    env : str or gymnasium.Env
        An environment id (made with ``gymnasium.make(env, **make_kwargs)``) or an environment.
        Its action space must be a ``Box``; actions are passed in its shape and dtype.
    dt : float, optional
        Seconds per environment step. Found, when not given, as the unwrapped environment's ``dt``
        attribute, else its ``tau``; the ``render_fps`` of its metadata is a display rate and is
        not used (Pendulum's is 30 against its dt of 0.05 s). Required where neither exists
        (``MountainCarContinuous-v0``, whose equations are written per step: ``dt=1.0``); refused
        when it disagrees with the environment's own.
    state : {"observation", "internal"}
        What the plant's state x is, unless ``get_state``/``set_state`` say otherwise:

        * ``"observation"``: the observation, which must then be the environment's whole state
          ``env.unwrapped.state`` (checked on a reset), as in MountainCarContinuous;
        * ``"internal"``: ``env.unwrapped.state`` itself, where the observation is a function of it
          (Pendulum's [cos th, sin th, th_dot] of its state [th, th_dot]).

        Either way a step sets ``env.unwrapped.state = x`` first, the classic-control convention.
    get_state, set_state : callable, optional
        ``get_state(env) -> x`` and ``set_state(env, x)``, both or neither: the map for any other
        environment (MuJoCo's ``env.unwrapped.set_state(qpos, qvel)`` and its ``data.qpos``/``qvel``).
    seed : int
        The seed of the first reset, done here (gymnasium refuses a step before one).
    make_kwargs : dict, optional
        Keyword arguments of ``gymnasium.make`` for an id.
    state_names, input_names, state_units, input_units, angles, name
        As :class:`BlackBox`; ``name`` defaults to the environment's id.
    x_min, x_max : array_like, optional
        State bounds; default the observation space's with ``state="observation"``, else none.

    Notes
    -----
    A step from the state the environment last returned (after a reset or a step) continues from
    its internal state as it is, so a trajectory from :meth:`reset` is the environment's own to
    the last bit; any other x is set first. The input bounds are the action space's ``low`` and ``high``. Rewards, ``terminated`` and
    ``truncated`` are not part of the plant: a step after the episode ended (or past the time
    limit's steps) is still a step of the dynamics. What the environment returns is read in float64
    (MountainCarContinuous keeps its state in float32).

    Examples
    --------
    >>> import pytest; gymnasium = pytest.importorskip("gymnasium")
    >>> import koopoc as kp
    >>> car = kp.plants.Gymnasium("MountainCarContinuous-v0", dt=1.0)
    >>> car.u_min, car.u_max
    (array([-1.]), array([1.]))
    >>> x0 = car.reset(seed=0)
    >>> car.step(x0, [1.0]).shape
    (2,)
    """

    def __init__(self, env, *, dt: float | None = None, state: str = "observation", get_state=None,
                 set_state=None, seed: int = 0, make_kwargs: dict | None = None, state_names=None,
                 input_names=None, state_units=None, input_units=None, x_min=None, x_max=None, angles=(),
                 name: str | None = None):
        gym = _gymnasium()
        if make_kwargs is not None and not isinstance(make_kwargs, dict):
            raise ArgumentError(f"make_kwargs: expected a dict, got {type(make_kwargs).__name__}")
        if isinstance(env, str):
            try:
                env = gym.make(env, **(make_kwargs or {}))
            except gym.error.Error as exc:
                raise ArgumentError(f"env: gymnasium could not make {env!r} ({exc})") from None
        elif make_kwargs:
            raise ArgumentError("make_kwargs: expected none with an environment already made, got "
                                f"{sorted(make_kwargs)}")
        if not isinstance(env, gym.Env):
            raise ArgumentError(f"env: expected an environment id or a gymnasium.Env, got {type(env).__name__}")
        if not isinstance(env.action_space, gym.spaces.Box):
            raise ArgumentError(f"env: expected a continuous (Box) action space, got {env.action_space}")
        if (get_state is None) != (set_state is None):
            raise ArgumentError("get_state, set_state: expected both or neither, got "
                                f"{'get_state' if set_state is None else 'set_state'} alone")
        if get_state is None:
            check_choice(state, "state", STATES)
        elif not (callable(get_state) and callable(set_state)):
            raise ArgumentError("get_state, set_state: expected callables get_state(env) -> x and set_state(env, x)")
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ArgumentError(f"seed: expected a non-negative integer, got {seed!r}")
        self.env = env
        self.env_id = env.spec.id if env.spec is not None else type(env.unwrapped).__name__
        self.state_kind = "custom" if get_state is not None else state
        self._get, self._set = (get_state, set_state) if get_state is not None else (_internal_get, _internal_set)
        self._action_shape, self._action_dtype = env.action_space.shape, env.action_space.dtype
        obs, _ = env.reset(seed=int(seed))
        x0 = self._state_after(obs)
        self._last = x0.copy()
        if self.state_kind == "observation":
            self._check_observation_is_state(obs)

        own = _env_dt(env)
        if dt is None:
            if own is None:
                raise ArgumentError(f"dt: {self.env_id} states no step length (its unwrapped environment has "
                                    "neither dt nor tau); pass dt=... in seconds per env.step")
            dt = own
        elif own is not None and not np.isclose(float(dt), own, rtol=1e-9, atol=0.0):
            raise ArgumentError(f"dt: expected {self.env_id}'s own step length {own:g} s, got {dt!r}")

        nu = int(np.prod(self._action_shape))
        if self.state_kind == "observation" and x_min is None and x_max is None:
            x_min = np.asarray(env.observation_space.low, float).reshape(-1)
            x_max = np.asarray(env.observation_space.high, float).reshape(-1)
        super().__init__(self._env_step, nx=x0.shape[0], nu=nu, dt=dt, state_names=state_names,
                         input_names=input_names, state_units=state_units, input_units=input_units,
                         u_min=np.asarray(env.action_space.low, float).reshape(-1),
                         u_max=np.asarray(env.action_space.high, float).reshape(-1),
                         x_min=x_min, x_max=x_max, angles=angles, name=self.env_id if name is None else name)

    def _state_after(self, obs) -> np.ndarray:
        """The plant's state once the environment has stepped or reset to observation ``obs``."""
        x = obs if self.state_kind == "observation" else self._get(self.env)
        if isinstance(x, dict):
            raise ArgumentError(f"state: {self.env_id}'s observation is a dict; pass get_state/set_state")
        return as_array(np.array(x, dtype=float).reshape(-1), f"{self.env_id} state", (None,))

    def _check_observation_is_state(self, obs) -> None:
        internal = getattr(self.env.unwrapped, "state", None)
        try:
            same = internal is not None and np.allclose(np.asarray(internal, float).reshape(-1),
                                                        np.asarray(obs, float).reshape(-1), rtol=1e-6, atol=1e-7)
        except (TypeError, ValueError):
            same = False
        if not same:
            raise ArgumentError(f"state: expected {self.env_id}'s observation to be its whole state "
                                "env.unwrapped.state, got "
                                f"{'no such attribute' if internal is None else 'an observation that differs from it'}; "
                                "pass state='internal' or get_state/set_state")

    def _env_step(self, x, u) -> np.ndarray:
        # the environment already is in the state it last returned: setting it again from that
        # copy would lose what its observation rounded off (MountainCar's float32 of its reset)
        if self._last is None or not np.array_equal(x, self._last):
            self._set(self.env, x)
        action = np.asarray(u, dtype=self._action_dtype).reshape(self._action_shape)
        obs, *_ = self.env.step(action)
        self._last = self._state_after(obs).copy()
        return self._last.copy()

    def reset(self, seed: int) -> np.ndarray:
        """The environment's own initial state for ``seed`` (``env.reset(seed=seed)``), as x (nx,):
        the same seed gives the same state.

        Parameters
        ----------
        seed : int
            The environment's reset seed.
        """
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ArgumentError(f"seed: expected a non-negative integer, got {seed!r}")
        obs, _ = self.env.reset(seed=int(seed))
        self._last = self._state_after(obs).copy()
        return self._last.copy()

    def __repr__(self) -> str:
        return (f"Gymnasium({self.env_id!r}, state={self.state_kind!r}, nx={self.nx}, nu={self.nu}, dt={self.dt}, "
                f"states={self.state_names}, inputs={self.input_names})")
