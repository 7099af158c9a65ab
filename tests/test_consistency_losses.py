"""The optional consistency terms of the Deep Koopman loss (issue 21's routes, off by default):
``lin_scale`` (L_lin weighted between absolute and variance-divided units) and ``a5`` L_relift
(the rollout continued past the window, its features against the encoder's of its read-out)."""
import numpy as np
import pytest
import torch

import koopoc as kp
from koopoc.koopman.losses import evaluate_losses, koopman_losses
from koopoc.koopman.train import TrainOptions


@pytest.fixture()
def case():
    model = kp.DeepKoopman(2, 1, num_real=1, num_complex_pairs=1, widths=(3,), activation="tanh", angles=())
    rng = np.random.default_rng(0)
    net = model.net.double()
    with torch.no_grad():
        for name, t in net.state_dict().items():
            t.copy_(torch.as_tensor(rng.uniform(0.5, 1.5, t.shape) if name.endswith("std")
                                    else rng.normal(0, 0.6, t.shape)))
    net.requires_grad_(False)
    X, U = torch.as_tensor(rng.normal(size=(6, 5, 2))), torch.as_tensor(rng.normal(size=(6, 4, 1)))
    return net, X, U


def rollout(net, y, U):
    A, out = net.A(), []
    for m in range(U.shape[1]):
        y = net.step(y, U[:, m], A)
        out.append(y)
    return torch.stack(out, 1)


def test_lin_scale_weights_each_lifted_component_by_its_spread(case):
    net, X, U = case
    T = 3
    Y = net.encode(X[:, :T + 1].reshape(-1, 2)).reshape(6, T + 1, -1)
    err = Y[:, 1:] - rollout(net, Y[:, 0], U[:, :T])
    s = Y.reshape(-1, Y.shape[-1]).std(0)
    for c in (0.0, 0.1, 2.0):
        got = koopman_losses(net, X, U, num_shifts=2, num_shifts_middle=T, lin_scale=c)
        assert float(got.lin) == pytest.approx(float(((err * (1 + c) / (s + c)) ** 2).mean()), rel=1e-12)
    absolute = koopman_losses(net, X, U, num_shifts=2, num_shifts_middle=T)
    assert float(absolute.lin) == pytest.approx(float((err ** 2).mean()), rel=1e-12)
    # a large c is the absolute units again
    far = koopman_losses(net, X, U, num_shifts=2, num_shifts_middle=T, lin_scale=1e9)
    assert float(far.lin) == pytest.approx(float(absolute.lin), rel=1e-6)
    # c = 0 is scale-free: features 10 times larger (the same predictions) leave it, not the absolute L_lin
    scale_free = koopman_losses(net, X, U, num_shifts=2, num_shifts_middle=T, lin_scale=0.0)
    with torch.no_grad():
        net.encoder[-1].weight.mul_(10)
        net.encoder[-1].bias.mul_(10)
        net.B[net.nx:].mul_(10)
        net.A_xz.div_(10)
    assert float(koopman_losses(net, X, U, num_shifts=2, num_shifts_middle=T).pred) == \
        pytest.approx(float(absolute.pred), rel=1e-12)
    assert float(koopman_losses(net, X, U, num_shifts=2, num_shifts_middle=T, lin_scale=0.0).lin) == \
        pytest.approx(float(scale_free.lin), rel=1e-12)
    assert float(koopman_losses(net, X, U, num_shifts=2, num_shifts_middle=T).lin) > 10 * float(absolute.lin)


def test_relift_compares_the_continued_rollout_with_the_lift_of_its_read_out(case):
    net, X, U = case
    S, E = 4, 3
    off = net.nx
    base = koopman_losses(net, X, U, num_shifts=2, num_shifts_middle=2, rollout_shifts=S, a4=1.0)
    assert float(base.relift) == 0.0
    got = koopman_losses(net, X, U, num_shifts=2, num_shifts_middle=2, rollout_shifts=S, a4=1.0, a5=0.5,
                         relift_extend=E, relift_every=1)
    # by hand: the rollout over the window, then E steps with the inputs of the batch's previous window
    Y0 = net.encode(X[:, 0])
    y = rollout(net, Y0, U)
    ext = rollout(net, y[:, -1], torch.roll(U, 1, 0)[:, :E])
    full = torch.cat([y, ext], 1)
    err = net.encode(net.decode(full).reshape(-1, 2)).reshape(full.shape) - full
    want = float((err[..., off:] ** 2).mean())
    assert float(got.relift) == pytest.approx(want, rel=1e-12)
    assert float(got.total) == pytest.approx(float(base.total) + 0.5 * want, rel=1e-12)
    # the state rows are read out exactly, so only the features can disagree
    assert float((err[..., :off] ** 2).max()) < 1e-24
    chunked = evaluate_losses(net, X, U, num_shifts=2, num_shifts_middle=2, rollout_shifts=S, a4=1.0, a5=0.5,
                              relift_extend=E, relift_every=1)
    assert float(chunked.relift) == pytest.approx(want, rel=1e-12)


def test_the_options_are_checked_and_enter_fit_info_only_when_set():
    for kwargs in ({"lin_scale": -0.1}, {"lin_scale": "0.1"}, {"a5": -1.0}, {"a5": float("nan")},
                   {"relift_extend": -1}, {"relift_extend": 2.5}):
        with pytest.raises(kp.ArgumentError, match=next(iter(kwargs))):
            TrainOptions(**kwargs)
    data = kp.data.dubins_bezier(n_traj=3, n_points=40, seed=0)
    train, val = data.split((2 / 3, 1 / 3), seed=0)
    kw = {"num_real": 1, "num_complex_pairs": 1, "widths": (8,)}
    fit = {"epochs": 2, "min_epoch_batches": 0, "refit": False, "time_limit": None}
    plain = kp.DeepKoopman(4, 2, **kw).fit(train, val, **fit)
    assert not {"lin_scale", "a5", "relift_extend", "partial_windows"} & set(plain.fit_info)
    model = kp.DeepKoopman(4, 2, **kw).fit(train, val, lin_scale=0.1, a5=1.0, partial_windows=True, **fit)
    assert model.fit_info["lin_scale"] == 0.1 and model.fit_info["a5"] == 1.0 and model.fit_info["partial_windows"]
    steps = model.fit_info["rollout_shifts"]
    assert model.fit_info["relift_extend"] == steps // 2
    assert all(h["val"]["relift"] > 0 for h in model.history)


def test_partial_windows_cover_every_start_and_l_roll_sees_only_the_steps_that_exist(case):
    from koopoc.koopman.train import _partial_windows
    net, X, U = case
    data = kp.Trajectories(X.numpy()[:2], U.numpy()[:2], dt=0.1)     # two runs of 4 steps
    Xw, Uw, M = _partial_windows(data, steps=4, stride=1, min_steps=2)
    assert Xw.shape == (6, 5, 2) and M.sum(1).tolist() == [4, 3, 2] * 2   # starts 0, 1, 2 of each run
    assert np.array_equal(Xw[1, :4], X.numpy()[0, 1:]) and np.array_equal(Uw[2, 2:], np.zeros((2, 1)))
    Xw, Uw, M = (torch.as_tensor(a) for a in (Xw, Uw, M))
    got = koopman_losses(net, Xw, Uw, num_shifts=2, num_shifts_middle=2, rollout_shifts=4, a4=1.0, mask=M)
    y = rollout(net, net.encode(Xw[:, 0]), Uw)
    sq = ((net.decode_standardised(y) - net.standardise(Xw[:, 1:])) ** 2).mean(-1)
    assert float(got.rollout) == pytest.approx(float((sq * M).sum() / M.sum()), rel=1e-12)
    assert float(got.rollout) != pytest.approx(float(sq.mean()), rel=1e-3)
    with pytest.raises(kp.ArgumentError, match="partial_windows"):
        TrainOptions(partial_windows="yes")
