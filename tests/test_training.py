"""The one training path (koopoc.app.training): ``koopoc run`` and a ``koopoc sweep`` trial with the
problem's own settings train the same weights, ensemble members and mirror image included."""
from pathlib import Path

import numpy as np
import optuna
import pytest
import torch

import koopoc as kp
from koopoc.app.cache import cached_data
from koopoc.app.run import closed_loop_error, fit_models
from koopoc.app.sweep import TrialObjective
from koopoc.app.training import (
    DEEP,
    judged_label,
    lift_settings,
    refit_label,
    train_lifts,
)
from koopoc.problem import member_folder

# the Dubins car is its own mirror image under y -> -y, theta -> -theta, omega -> -omega
SYMMETRY = ((1.0, -1.0, -1.0, 1.0), (-1.0, 1.0))
SETTINGS = {"num_real": 2, "num_shifts": 3, "lr": 2e-3}


def tiny(**model):
    spec = dict(deep={"num_real": 2, "num_complex_pairs": 1, "widths": (8,)},
                training={"epochs": 2, "batch_size": 64, "min_epoch_batches": 0, "num_shifts": 3, "lr": 2e-3},
                refit=True, bilinear_refit=True, ensemble_seeds=(1,), symmetry=SYMMETRY,
                controllers={1: (refit_label(kp.ModelSpec(bilinear_refit=True, ensemble_seeds=(1,))), "no-such-folder")},
                baselines=(("DMDc", kp.dictionaries.Identity),))
    spec.update(model)
    return kp.Problem(
        name="tiny", plant=kp.plants.DubinsCar, dt=0.01,
        data=kp.DataSpec(kp.data.dubins_bezier, params={"n_traj": 10, "n_points": 60}, seed=0),
        model=kp.ModelSpec(**spec),
        mpc=kp.MPCSpec(horizon=5, Q=(100.0, 100.0, 10.0, 10.0), R=(1e-2, 1e-2), use_input_reference=True),
        task=kp.TrackingTask(n_references=1, mae_max=0.05),
        search_space={"num_real": (1, 3), "num_shifts": (1, 4), "lr": (1e-3, 1e-2)})


def weights(folder):
    return torch.load(Path(folder, "weights.pt"), weights_only=True)


def assert_same_weights(a, b):
    a, b = Path(a), Path(b)
    wa, wb = weights(a), weights(b)
    assert sorted(wa) == sorted(wb)
    for name in wa:
        assert torch.equal(wa[name], wb[name]), name
    with np.load(a / "matrices.npz") as ma, np.load(b / "matrices.npz") as mb:
        assert sorted(ma.files) == sorted(mb.files)
        for name in ma.files:
            np.testing.assert_array_equal(ma[name], mb[name], err_msg=name)


def test_a_sweep_trial_with_the_problems_settings_trains_what_koopoc_run_trains(tmp_path):
    problem = tiny()
    train, val, _ = cached_data(problem, 1).split(problem.data.split, seed=problem.data.seed)
    models = fit_models(problem, 1, train, val, tmp_path / "run", retrain=True, progress=False)
    assert list(models) == [DEEP, "Deep Koopman, bilinear refit, average of 2", "DMDc"]

    trial = optuna.trial.FixedTrial(SETTINGS)
    objective = TrialObjective(problem, tmp_path / "sweep", ("control",))
    control_error = objective(trial)
    run_lift, sweep_lift = tmp_path / "run" / "models" / "tiny-x1", tmp_path / "sweep" / "trials" / "0000"
    for run_folder, sweep_folder in ((run_lift, sweep_lift),
                                     (member_folder(run_lift, 1), member_folder(sweep_lift, 1))):
        assert_same_weights(run_folder, sweep_folder)
    # the trial judged the model the problem's controller of record plans on, as koopoc run fits it
    assert judged_label(problem) == "Deep Koopman, bilinear refit, average of 2"
    assert trial.user_attrs["judged_model"] == judged_label(problem)
    assert control_error == closed_loop_error(problem, models[judged_label(problem)], val)[0]
    # and the two are not the same by accident: the member is a lift of its own, and the lift
    # trained without the mirror image (as the sweep used to train it) has other weights
    first = lambda folder: next(iter(weights(folder).values()))  # noqa: E731
    assert not torch.equal(first(run_lift), first(member_folder(run_lift, 1)))
    plain = tiny(symmetry=None, ensemble_seeds=())
    deep, training = lift_settings(plain, 1)
    unmirrored = train_lifts(plain.model, train, val, tmp_path / "plain", deep=deep, training=training)[0].folder
    assert not torch.equal(first(run_lift), first(unmirrored))


def test_a_trials_settings_reach_the_lifts_and_unknown_names_are_refused():
    problem = tiny()
    deep, training = lift_settings(problem, 1, {"num_real": 3, "lr": 5e-3}, training={"epochs": 1})
    assert deep == {**problem.model.deep, "num_real": 3}
    assert training == {**problem.model.training, "epochs": 1, "lr": 5e-3}
    assert lift_settings(problem, 2)[1]["epochs"] == 4          # training_at: twice the epochs at twice the dt
    with pytest.raises(kp.KoopocError, match="'colour' is neither"):
        lift_settings(problem, 1, {"colour": 1})


def test_a_run_that_asks_for_the_lift_alone_trains_no_ensemble_member(tmp_path):
    """The members only feed the bilinear refit's average: ``koopoc run --train --controllers
    "Deep Koopman"`` trains the lift alone, the same lift as a run of every controller."""
    problem = tiny()
    train, val, _ = cached_data(problem, 1).split(problem.data.split, seed=problem.data.seed)
    alone = fit_models(problem, 1, train, val, tmp_path / "alone", retrain=True, progress=False, only={DEEP})
    assert list(alone) == [DEEP]
    lift = tmp_path / "alone" / "models" / "tiny-x1"
    assert (lift / "model.json").exists() and not Path(member_folder(lift, 1)).exists()
    every = fit_models(problem, 1, train, val, tmp_path / "every", retrain=True, progress=False)
    assert Path(member_folder(tmp_path / "every" / "models" / "tiny-x1", 1)).exists()
    assert_same_weights(lift, tmp_path / "every" / "models" / "tiny-x1")
    np.testing.assert_array_equal(alone[DEEP].A, every[DEEP].A)
