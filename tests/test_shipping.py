"""Training and shipping a model: folder, card, and the card's metrics recomputed from kp.load."""
import json

import numpy as np
import pytest

import koopoc as kp
from koopoc.app.cache import cached_data
from koopoc.app.cards import model_metrics
from koopoc.app.shipping import train_and_ship


@pytest.mark.slow
def test_train_and_ship_writes_a_card_whose_metrics_hold(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    problem = kp.Problem(
        name="tiny", plant=kp.plants.DubinsCar, dt=0.01,
        data=kp.DataSpec(kp.data.dubins_bezier, params={"n_traj": 10, "n_points": 60}, seed=2),
        model=kp.ModelSpec(deep={"num_real": 2, "num_complex_pairs": 1, "widths": (8,)},
                           training={"num_shifts": 3, "num_shifts_middle": 3, "epochs": 2}, refit=True),
        mpc=kp.MPCSpec(horizon=5, Q=(1.0,) * 4, R=(1.0, 1.0)), task=kp.TrackingTask())
    (folder, card), = train_and_ship(problem, 1, tmp_path / "m", progress=False)
    assert folder == tmp_path / "m"
    assert (tmp_path / "m" / "CARD.md").read_text().startswith("# Model card: tiny")
    assert json.loads((tmp_path / "m" / "card.json").read_text())["metrics"] == card["metrics"]
    assert card["metrics_before_refit"]["test_loss"] > 0
    # issue 21: the card states the model beside DMDc and RBF EDMD fitted on the same data
    baselines = card["baselines"]
    assert list(baselines["errors"]) == ["Deep Koopman", "DMDc", "RBF EDMD"]
    assert baselines["dropped_horizons"] == [100, 300] and baselines["horizons"] == [1, 10]   # 60-point runs
    assert ("loses" in baselines["verdict"]) == bool(baselines["loses_to"])
    assert baselines["verdict"] in (tmp_path / "m" / "CARD.md").read_text()
    test = cached_data(problem, 1).split(problem.data.split, seed=2)[2]
    again = model_metrics(kp.load(tmp_path / "m"), test, 3, 3)
    np.testing.assert_allclose(again["test_loss"], card["metrics"]["test_loss"], rtol=1e-9)
