"""Koopman MPC across line-ups: what stopping stations where the dispatch does gains in energy,
and what the switches cost in pressure.

    .venv/bin/python benchmarks/pipeline_lineups.py [--out runs]

The shipped pipeline problem with two changes: the synthesized operators follow a line-up table
(`synthesize(lineup_table=True)`: at each schedule change the cheapest line-up, its speeds with a
PI correction), and a model is learned for each line-up the optimum uses (all five; NB stopped;
SF stopped), each from the historian's stretches that ran it. Koopman MPC then takes each target's
line-up from the dispatch table (`dispatch_lineups`) and runs its speeds on that line-up's model.
Everything is trained here (about 10 minutes on 2 cores); the report is `koopoc run`'s.
"""
from __future__ import annotations

import argparse
from dataclasses import replace

from koopoc import pipeline_job
from koopoc.problem import load_problem


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="runs")
    parser.add_argument("--reuse", help="a folder this script wrote before: take its three models instead of training")
    args = parser.parse_args()
    base = load_problem("pipeline")
    historian = replace(base.historian, synthesize={**base.historian.synthesize, "lineup_table": True})
    folders = [None, None, None] if args.reuse is None else [f"{args.reuse}/model", f"{args.reuse}/model-1",
                                                             f"{args.reuse}/model-2"]
    problem = replace(base, name="pipeline-lineups", historian=historian,
                      model=replace(base.model, shipped={1: folders[0]} if folders[0] else {}),
                      lineups=((("HS", "WR", "GL", "SF"), folders[1]), (("HS", "WR", "GL", "NB"), folders[2])),
                      scenarios=tuple(s for s in base.scenarios if not s.preview))
    report, results = pipeline_job.run(problem, out=args.out, progress=True)
    for label, runs in results.items():
        for name, run in runs.items():
            m = run.metrics
            settling = ", ".join(f"{p['settling_s']:.0f}" for p in m["periods"])
            print(f"{label:>40} | {name:<36} | settling {settling} | "
                  f"{m['energy_kwh']:.0f} kWh | beyond MAOP {m['maop_violation_s']} s (worst {m['maop_worst_kpa']:.0f} kPa)"
                  f" | below min suction {m['suction_violation_s']} s (worst {m['suction_worst_kpa']:.0f} kPa)")
    print(f"report: {report}")


if __name__ == "__main__":
    main()
