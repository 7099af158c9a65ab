"""The numerically condensed QP of KoopmanMPC against the symbolic build it replaced: the same
Hessian, constraint matrix, gradient and bounds, and the same closed loop."""
import casadi as ca
import numpy as np
import pytest

import koopoc as kp
from koopoc.mpc.engines import CondensedMPC, OptiProblem


def symbolic_matrices(mpc):
    """The QP matrices as the symbolic build made them (the reference): CasADi differentiates the
    ``Opti`` problem of ``OptiProblem`` (H, G constant; gradient and constraint offset affine
    in the parameters, J p + c)."""
    problem = OptiProblem(mpc.model, mpc.options)
    opti, z, params = problem.opti, problem.opti.x, problem.params
    zeros = [0] * len(params)
    H, G = (ca.sparsify(M) for M in ca.Function("m", list(params), [ca.hessian(opti.f, z)[0],
                                                                    ca.jacobian(opti.g, z)])(*zeros))
    P = ca.vertcat(*[ca.vec(v) for v in params])
    affine = ca.vertcat(ca.substitute(ca.gradient(opti.f, z), z, ca.DM.zeros(z.numel())),
                        ca.substitute(opti.g, z, ca.DM.zeros(z.numel())))
    J, c = (ca.sparsify(M) for M in ca.Function("a", list(params), [ca.jacobian(affine, P), affine])(*zeros))
    return H, G, J, c, ca.evalf(opti.lbg), ca.evalf(opti.ubg)


def random_model(k=6, nx=3, nu=2, seed=0, angles=()):
    """A stable random lifted model whose first nx lifted states are the state (y = [x; x^2])."""
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(k, k))
    A *= 0.97 / max(abs(np.linalg.eigvals(A)))
    B = rng.normal(size=(k, nu))
    x = ca.SX.sym("x", nx)
    y = ca.SX.sym("y", k)
    lift = ca.Function("lift", [x], [ca.vertcat(x, x[: k - nx] ** 2)])
    decode = ca.Function("decode", [y], [y[:nx]])
    return kp.LiftedModel(lift, decode, A, B, C=np.hstack([np.eye(nx), np.zeros((nx, k - nx))]), dt=0.1,
                          angles=list(angles))


BOUNDS = {"u_min": [-1.0, -0.5], "u_max": [1.0, 0.8], "x_min": [-0.4, -np.inf, -0.3], "x_max": [0.4, 0.5, np.inf]}
CONFIGS = {
    "plain": {},
    "input bounds, rate weight and bounds": {"u_min": [-1.0, -0.5], "u_max": [1.0, 0.8], "R_delta": [0.1, 0.2],
                                                  "du_max": [0.3, np.inf]},
    "soft states per step, terminal weight": dict(BOUNDS, Q_terminal=[50.0, 5.0, 1.0], slack_weight=3.0),
    "hard states": dict(BOUNDS, state_constraints="hard"),
    "soft per bound, blocks, rates": dict(BOUNDS, slack="per_bound", slack_weight=2.0, move_blocks=[2, 3, 4, 6], R_delta=0.1,
                                          du_max=0.4),
    "blocks, rate bounds, soft states": dict(BOUNDS, move_blocks=4, du_max=[0.2, 0.3], R_delta=[[0.2, 0.05],
                                                                                                  [0.05, 0.1]]),
    "lifted cost, soft states": dict(BOUNDS, cost="lifted", slack_weight=0.5, Q_lifted=np.diag([1.0, 2.0, 1.0, 0.1, 0.1, 0.1]),
                                     R_delta=0.05),
    "full weights, angle": dict(BOUNDS, angles=(2,), Q=[[10.0, 1.0, 0.0], [1.0, 5.0, 0.0], [0.0, 0.0, 1.0]],
                                R=[[0.1, 0.02], [0.02, 0.2]], Q_terminal=[[20.0, 0.0, 1.0], [0.0, 5.0, 0.0],
                                                                          [1.0, 0.0, 3.0]], du_max=0.5),
}


def controller(options, N=15, matrices=None):
    """KoopmanMPC on the random model; compiled on ``matrices`` (the symbolic build's) if given."""
    kw = {"Q": [10.0, 1.0, 2.0], "R": [0.1, 0.05]}
    kw.update(options)
    angles = kw.pop("angles", ())
    mpc = kp.KoopmanMPC(random_model(angles=angles), N, qp_form="condensed", **kw)
    if matrices is not None:
        mpc.engine = CondensedMPC(mpc.model, mpc.options, matrices=matrices(mpc))
        mpc.reset()
    return mpc


def assert_close(new, old, field):
    new, old = np.asarray(ca.DM(new).full()), np.asarray(ca.DM(old).full())
    assert new.shape == old.shape, field
    scale = max(np.max(np.abs(old[np.isfinite(old)]), initial=0.0), 1e-300)
    finite = np.isfinite(old)
    assert np.array_equal(finite, np.isfinite(new)) and np.array_equal(old[~finite], new[~finite]), field
    np.testing.assert_allclose(new[finite], old[finite], rtol=1e-9, atol=1e-9 * scale, err_msg=field)


@pytest.mark.parametrize("name", CONFIGS)
def test_the_numeric_qp_is_the_symbolic_one(name):
    mpc = controller(CONFIGS[name])
    new = mpc.engine.qp_matrices()
    old = symbolic_matrices(mpc)
    for field, a, b in zip(("H", "G", "J", "c", "lbg", "ubg"), new, old):
        assert_close(a, b, field)
    # and the step's gradient and bounds, at a random state, reference and previous input
    rng = np.random.default_rng(1)
    x, ref = rng.normal(size=3) * 0.3, rng.normal(size=(3, mpc.horizon + 1)) * 0.3
    u_ref, u_prev, offset = rng.normal(size=(2, mpc.horizon)) * 0.1, rng.normal(size=2) * 0.1, rng.normal(size=3) * 0.01
    reference = controller(CONFIGS[name], matrices=lambda _: old)
    qp_data = (c.condensed_step()["qp_data"] for c in (mpc, reference))
    for field, a, b in zip(("g", "lba", "uba"), next(qp_data)(x, ref, u_ref, u_prev, offset),
                           next(qp_data)(x, ref, u_ref, u_prev, offset)):
        assert_close(a, b, field)


@pytest.mark.parametrize("name", CONFIGS)
def test_the_closed_loop_is_the_symbolic_builds(name):
    mpc = controller(CONFIGS[name])
    reference = controller(CONFIGS[name], matrices=symbolic_matrices)
    model = mpc.model
    x, t = np.array([0.3, -0.2, 0.1]), np.arange(50 + mpc.horizon + 1)
    ref = 0.8 * np.column_stack([np.sin(0.2 * t), np.cos(0.15 * t), np.sin(0.1 * t + 1.0)])
    for step in range(50):
        window = ref[step: step + mpc.horizon + 1]
        u, u_old = mpc(x, window), reference(x, window)
        assert mpc.stats.success and reference.stats.success
        np.testing.assert_allclose(u, u_old, rtol=0, atol=1e-8)
        x = 0.8 * x + 0.1 * model.B[:3] @ u + 0.01 * np.sin(step)     # a plant the model misses


def test_the_dubins_model_and_its_heading():
    """The shipped Dubins model (34 lifted states, a heading) with bounds on every term."""
    model = kp.load("models/dubins")
    options = {"u_min": [-2.0, -1.0], "u_max": [2.0, 1.0], "du_max": [0.5, 0.5], "R_delta": 1e-3,
                   "x_min": [-np.inf, -np.inf, -np.inf, -0.5], "x_max": [np.inf, np.inf, np.inf, 2.0], "move_blocks": 8}
    mpc = kp.KoopmanMPC(model, 16, [100.0, 100.0, 10.0, 10.0], [1e-2, 1e-2], qp_form="condensed", **options)
    for field, a, b in zip(("H", "G", "J", "c", "lbg", "ubg"), mpc.engine.qp_matrices(), symbolic_matrices(mpc)):
        assert_close(a, b, field)


@pytest.mark.parametrize("N", [1, 2])
def test_one_and_two_steps_and_an_unstable_model(N):
    for name in ("soft per bound, blocks, rates", "full weights, angle"):
        options = dict(CONFIGS[name], **({"move_blocks": N} if "move_blocks" in CONFIGS[name] else {}))
        mpc = controller(options, N=N)
        for field, a, b in zip(("H", "G", "J", "c", "lbg", "ubg"), mpc.engine.qp_matrices(), symbolic_matrices(mpc)):
            assert_close(a, b, field)
    x = ca.SX.sym("x", 2)
    f = ca.Function("f", [x], [x])
    unstable = kp.LiftedModel(f, f, A=[[1.1, 0.2], [0.0, 1.05]], B=[[0.0], [0.1]], C=np.eye(2), dt=0.1)
    mpc = kp.KoopmanMPC(unstable, 12 * N, Q=1.0, R=0.1, u_min=-1, u_max=1, x_min=[-1, -1], x_max=[1, 1], R_delta=0.1,
                        du_max=0.1, move_blocks=3, qp_form="condensed")
    for field, a, b in zip(("H", "G", "J", "c", "lbg", "ubg"), mpc.engine.qp_matrices(), symbolic_matrices(mpc)):
        assert_close(a, b, field)
