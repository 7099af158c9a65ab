"""Model accuracy: Deep Koopman (thesis tables 4.1, 4.2) against Polynomial(3) and RBF EDMD.

    .venv/bin/python benchmarks/train.py [--problems dubins cartpole] [--time-limit 300] [--shipped]

For each problem: wall time of training (to the best validation epoch and in all), the test loss
(eq. 3.26 without the a3 weight penalty, on standardised states, held-out test split) and
open-loop prediction errors at several horizons. ``--shipped`` evaluates the models in models/
instead of training new ones (their training times come from their cards).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import koopoc as kp
from koopoc.app.cache import cached_data
from koopoc.app.problems import load_problem
from koopoc.app.report import plain_table
from koopoc.koopman.evaluate import koopman_loss, prediction_errors

HORIZONS = (1, 10, 50)
THESIS = {"dubins": 8.7e-5, "cartpole": 7.35e-3}


def evaluate(model, test, Sp, T):
    loss = koopman_loss(model, test, Sp, T)["total"]
    mae = prediction_errors(model, test, horizons=HORIZONS)["mae"]
    return loss, mae


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", nargs="+", default=["dubins", "cartpole"])
    parser.add_argument("--time-limit", type=float, help="training seconds (default: the problem's)")
    parser.add_argument("--shipped", action="store_true", help="evaluate the shipped models instead of training")
    args = parser.parse_args()

    rows = [("problem", "model", "k", "train time [s]", "to best epoch [s]", "test loss", "thesis",
             *[f"MAE h={h}" for h in HORIZONS])]
    for name in args.problems:
        problem = load_problem(name)
        data = cached_data(problem, 1)
        train, val, test = data.split(problem.data.split, seed=problem.data.seed)
        training = dict(problem.model.training)
        if args.time_limit:
            training["time_limit"] = args.time_limit
        Sp, T = training["num_shifts"], training["num_shifts_middle"]
        if args.shipped:
            folder = Path(problem.model.shipped[1])
            card = json.loads((folder / "card.json").read_text())
            model, total = kp.load(folder), card["training"]["wall_time_s"]
            history = json.loads((folder / "history.json").read_text())
        else:
            deep = kp.DeepKoopman(train.nx, train.nu, **problem.model.deep).fit(train, val, **training)
            model, total, history = deep.to_lifted(), deep.fit_info["train_time"], deep.history
        best = min(history, key=lambda h: h["val"]["unregularised"] if h["phase"] == "total" else float("inf"))
        loss, mae = evaluate(model, test, Sp, T)
        rows.append((name, "Deep Koopman", str(model.k), f"{total:.0f}", f"{best['time']:.0f}", f"{loss:.2e}",
                     f"{THESIS[name]:.2e}", *[f"{v:.2e}" for v in mae]))
        for label, dictionary in (("Polynomial(3) EDMD", kp.dictionaries.Polynomial(3)),
                                  ("RBF(50) EDMD", kp.dictionaries.ThinPlateRBF(50, seed=0))):
            start = time.perf_counter()
            edmd = kp.EDMD(dictionary).fit(train)
            fit_time = time.perf_counter() - start
            loss, mae = evaluate(edmd, test, Sp, T)
            rows.append((name, label, str(edmd.k), f"{fit_time:.1f}", "-", f"{loss:.2e}", "-",
                         *[f"{v:.2e}" for v in mae]))

    print(plain_table(rows))


if __name__ == "__main__":
    main()
