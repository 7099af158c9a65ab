"""Every shipped model loads without torch's help and its card's metrics hold on the problem's own
held-out data, regenerated from the card's seed."""
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

import koopoc as kp
from koopoc.app.cache import cached_data
from koopoc.app.cards import model_metrics
from koopoc.app.problems import load_problem

pytestmark = pytest.mark.slow     # end-to-end: trains, generates data or runs whole jobs

MODELS = sorted(p.parent for p in (Path(__file__).resolve().parent.parent / "models").glob("*/card.json"))


def test_the_main_problems_ship_models():
    assert {p.name for p in MODELS} >= {"dubins", "cartpole"}
    from koopoc.problem import member_folder

    for name in ("dubins", "cartpole"):     # and every ensemble member beside the model
        spec = load_problem(name).model
        for folder in spec.shipped.values():
            root = Path(__file__).resolve().parent.parent
            assert all((root / member_folder(folder, s) / "card.json").exists() for s in spec.ensemble_seeds), name


def _card_problem(folder):
    """The problem a card's model was learned for (a pipeline model's own line-up's)."""
    card = json.loads((folder / "card.json").read_text())
    problem = load_problem(card["problem"])
    lineup = card.get("data", {}).get("historian", {}).get("lineup") if isinstance(problem, kp.PipelineProblem) else None
    if lineup:
        problem = problem.for_lineup([s.station for s in kp.pipeline.names.stations_of(lineup)])
    return card, problem


def _synthesize_historian(folder):
    """In a worker process: the card's historian into the session's cache (KOOPOC_CACHE is inherited)."""
    from koopoc.app.cache import historian_frame

    historian_frame(_card_problem(Path(folder))[1])


@pytest.fixture(scope="module")
def pipeline_historians():
    """The pipeline models' historians (one a distinct record: the line-up models share theirs),
    synthesized side by side in two processes before the first pipeline card is judged: each is
    minutes of sequential simulation, and the suite otherwise keeps one of CI's two cores busy."""
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    records = {}
    for folder in MODELS:
        problem = _card_problem(folder)[1]
        if isinstance(problem, kp.PipelineProblem):
            records.setdefault(repr(replace(problem.historian, lineup=None)), folder)
    with ProcessPoolExecutor(max_workers=2, mp_context=multiprocessing.get_context("spawn")) as pool:
        for done in [pool.submit(_synthesize_historian, str(f)) for f in records.values()]:
            done.result()


@pytest.mark.parametrize("folder", MODELS, ids=[p.name for p in MODELS])
def test_card_metrics_hold(folder, request):
    """The data come from the session's own cache (tests/conftest.py), filled by whichever test of
    this session generated them first with the same generator, settings and seed: the models of
    one problem (an ensemble's members, a problem's intervals) and the other tests that run the
    shipped problems share one generation."""
    card, problem = _card_problem(folder)
    model = kp.load(folder)
    assert model.dt == pytest.approx(card["dt"])
    if isinstance(problem, kp.PipelineProblem):   # learned from a historian, judged on its held-out days
        from koopoc.app.pipeline_job import historian_splits
        from koopoc.koopman.evaluate import koopman_loss

        request.getfixturevalue("pipeline_historians")
        _, val, test = historian_splits(problem)
        training = card["settings"]["training"]
        for name, data in (("val", val), ("test", test)):
            loss = koopman_loss(model, data, training["num_shifts"], training["num_shifts_middle"])
            np.testing.assert_allclose(loss["total"], card["metrics"][name]["total"], rtol=1e-6)
        return
    data = cached_data(problem, card["interval_multiple"])
    test = data.split(problem.data.split, seed=problem.data.seed)[2]
    assert len(test) == card["data"]["n_test"]
    training = card["settings"]["training"]
    metrics = model_metrics(model, test, training["num_shifts"], training["num_shifts_middle"])
    np.testing.assert_allclose(metrics["test_loss"], card["metrics"]["test_loss"], rtol=1e-6)
    for h, mae in card["metrics"]["prediction_mae"].items():
        np.testing.assert_allclose(metrics["prediction_mae"][h], mae, rtol=1e-6)
