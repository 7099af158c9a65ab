"""The ``koopoc`` command: the main job (run), model training, sweeps, data generation.

Bad input ends the command with exit code 2 and a one-line reason on stderr.
"""
from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import replace

from ..errors import KoopocError
from ..mpc.options import MAX_HORIZON
from . import cli_types as T

PLANTS = ("dubins", "cartpole", "vanderpol")
CONTROLLERS_HELP = (
    "compare only these controllers (repeatable; default: every one of the problem's). A name is a label of the "
    "report (e.g. 'NMPC (true model)'), the model a Koopman MPC plans on (e.g. 'DMDc'), or one of: nmpc (NMPC on "
    "the true model, with the problem's horizon and weights), koopman (Koopman MPC on every model), deep (on the "
    "Deep Koopman models), edmd (on the EDMD baselines), model-free (the problem's baseline controllers); for the "
    "pipeline: rule, koopman, nmpc. A model no chosen controller plans on is neither trained nor fitted")


def _plant(name: str):
    from .. import plants

    return {"dubins": plants.DubinsCar, "cartpole": plants.CartPole, "vanderpol": plants.VanDerPol}[name]()


def _run_pipeline(problem, args) -> int:
    from .pipeline_job import run

    if args.schedule:
        labels = [s.label for s in problem.scenarios]
        unknown = [name for name in args.schedule if name not in labels]
        if unknown:
            raise KoopocError(f"--schedule: {problem.name} has no schedule {unknown[0]!r}; it has {labels}")
        problem = replace(problem, scenarios=tuple(s for s in problem.scenarios if s.label in args.schedule))
    path, results = run(problem, out=args.out, retrain=args.train, nmpc=args.nmpc, progress=not args.quiet,
                        controllers=args.controllers)
    for label, runs in results.items():
        for name, result in runs.items():
            m = result.metrics
            print(f"{label:>16} | {name:<36} | settled {str(m['all_settled']):<5} | error {m['mean_abs_error_pct']:.3f} % | "
                  f"{m['energy_kwh']:.0f} kWh, {m['energy_kwh'] / m['volume_m3']:.4f} kWh/m3 | MAOP {m['maop_violation_s']} s | suction {m['suction_violation_s']} s | "
                  f"solve p50 {m['solve_ms_p50']:.2f} ms")
    print(f"report: {path}")
    return 0


def _cmd_run(args) -> int:
    from ..problem import PipelineProblem
    from .problems import load_problem
    from .report import text_table
    from .run import run

    problem = load_problem(args.problem)
    if isinstance(problem, PipelineProblem):
        return _run_pipeline(problem, args)
    for option in ("nmpc", "schedule"):
        if getattr(args, option):
            raise KoopocError(f"--{option}: only the pipeline problems take it, not `koopoc run {args.problem}`")
    path, rows = run(problem, out=args.out, retrain=args.train, progress=not args.quiet, controllers=args.controllers)
    print(text_table(rows))
    print(f"\n{sum(bool(r.passed) for r in rows)} of {len(rows)} runs pass.")
    print(f"report: {path}")
    return 0


def _cmd_train(args) -> int:
    from ..problem import PipelineProblem
    from .problems import load_problem
    from .shipping import train_and_ship

    problem = load_problem(args.problem)
    out = args.out or problem.model.shipped.get(args.interval) or f"models/{problem.name}-x{args.interval}"
    if isinstance(problem, PipelineProblem):   # the main model, then one per extra line-up
        from .pipeline_job import train_model

        for i, (lineup_problem, shipped) in enumerate(problem.models()):
            folder = out if i == 0 else shipped or f"models/{problem.name}-{'-'.join(lineup_problem.running)}"
            card = train_model(lineup_problem, folder, progress=not args.quiet,
                               command=f"koopoc train {args.problem}" + (f" --out {out}" if args.out else ""))
            print(f"{folder}: eq. 3.26 on held-out days: " +
                  ", ".join(f"{k} {v['total']:.4f}" for k, v in card["metrics"].items()))
        return 0
    command = f"koopoc train {args.problem} --interval {args.interval} --out {out}"
    # the model, then each ensemble member beside it (one command rebuilds them all)
    for folder, card in train_and_ship(problem, args.interval, out, progress=not args.quiet, command=command):
        m = card["metrics"]
        print(f"test loss {m['test_loss']:.3e}; prediction MAE " +
              ", ".join(f"h={h}: {v:.2e}" for h, v in m["prediction_mae"].items()))
        print(card["baselines"]["verdict"])
        print(f"saved: {folder} (model card: {folder}/CARD.md)")
    return 0


def _cmd_sweep(args) -> int:
    from .sweep import SweepConfig, sweep

    objectives = tuple(o.strip() for o in args.objectives.split(","))
    config = SweepConfig(problem=args.problem, trials=args.trials, storage=args.storage, study=args.study,
                         workers=args.workers, objectives=objectives, seed=args.seed, out=args.out,
                         export=args.export, heartbeat=args.heartbeat, progress=not args.quiet)
    path, results = sweep(config)
    sp, best = results["spearman"], results["best"]
    states = [r["state"] for r in results["trials"]]
    print(f"{len(states)} trials: " + ", ".join(f"{states.count(s)} {s.lower()}" for s in sorted(set(states))))
    print(f"Spearman rank correlation (training error vs closed-loop error): rho = {sp['rho']:.3f} over {sp['n']} trials")
    if best is not None:
        card = results["card"]["sweep"]
        print(f"best: trial {best['number']} {best['params']}, validation closed-loop error {best['control_error']:.3e}, "
              f"test: {card['test_cases_passed']} cases pass; model: {results['exported']}")
    print(f"report: {path}")
    return 0


def _cmd_data(args) -> int:
    from .. import data

    plant = _plant(args.plant) if args.plant else None
    only_excitation = {"x0_low": args.x0_low, "x0_high": args.x0_high, "u_low": args.u_low, "u_high": args.u_high}
    if args.generator != "excitation":
        for option, value in only_excitation.items():
            if value is not None:
                raise KoopocError(f"--{option.replace('_', '-')}: only the excitation generator takes it")
    if args.generator == "cartpole-ocp" and args.n_points is not None:
        raise KoopocError("--n-points: the OCP sampler's trajectories have T / dt + 1 points (T = 5 s)")
    n_points = 1000 if args.n_points is None else args.n_points
    if args.generator == "dubins-bezier":
        traj = data.dubins_bezier(plant, n_traj=args.n_traj, n_points=n_points, seed=args.seed,
                                  progress=not args.quiet)
    elif args.generator == "cartpole-ocp":
        from ..plants import CartPole

        traj = data.ocp_sample(plant or CartPole(), args.n_traj, horizon_time=5.0,
                               sample_boundary=data.cartpole_swingup_boundary, seed=args.seed,
                               workers=args.workers, progress=not args.quiet)
    else:
        if plant is None:
            raise KoopocError("--plant: random excitation needs a plant, one of " + ", ".join(PLANTS))
        if args.x0_low is None or args.x0_high is None:
            raise KoopocError("--x0-low/--x0-high: random excitation needs the initial-state box")
        traj = data.random_excitation(plant, args.n_traj, n_points - 1, x0_low=args.x0_low,
                                      x0_high=args.x0_high, u_low=args.u_low, u_high=args.u_high,
                                      seed=args.seed)
    path = traj.save(args.out)
    print(f"{len(traj)} trajectories, {traj.n_samples} transitions, dt = {traj.dt} s")
    rejected = {k: v for k, v in traj.meta.items() if k in ("rejected", "failed")}
    if rejected:
        print(f"excluded: {rejected}")
    print(f"saved: {path}")
    return 0


def _cmd_advise(args) -> int:
    from ..pipeline.advisor import advise

    advice = advise(args.model, args.historian, args.schedule, now=args.now, max_age=args.max_age,
                    horizon=args.horizon, lineup=args.lineup.split(",") if args.lineup else None,
                    time_column=args.time_column, time_zone=args.time_zone,
                    **({} if args.pressure_margin is None else {"pressure_margin": args.pressure_margin}))
    print(f"Advisory set points from {advice.as_of} (model {advice.model_folder}); nothing is sent to any control system.")
    print(advice.table())
    for w in advice.warnings:
        print(f"warning: the target of {w['target_m3h']:.0f} m3/h from {w['time']} is above the highest achievable "
              f"flow, {w['achievable_m3h']:.0f} m3/h, with this line-up")
    paths = advice.save(args.out)
    print("written: " + ", ".join(str(p) for p in paths))
    return 0


def _cmd_ship_controller(args) -> int:
    from .problems import load_problem
    from .run import ship_controller

    problem = load_problem(args.problem)
    multiples = [args.interval] if args.interval else sorted(problem.model.controllers)
    if not multiples:
        raise KoopocError(f"{args.problem}: the problem names no controllers to ship (ModelSpec.controllers)")
    for multiple in multiples:
        print(f"shipped: {ship_controller(problem, multiple, progress=not args.quiet)}")
    return 0


def _export_c_controller(args):
    """The KoopmanMPC that ``koopoc export-c`` writes: a controller folder's, or the problem's on a model."""
    from pathlib import Path

    from ..koopman import load
    from ..mpc.artifact import (
        CONTROLLER_FILE,
        MODEL_FOLDER,
        controller_settings,
        load_controller,
    )
    from ..mpc.export_c import BILINEAR_REFUSAL
    from ..problem import PipelineProblem
    from .problems import load_problem
    from .run import koopman_mpc

    folder = Path(args.model)
    if (folder / CONTROLLER_FILE).is_file():
        if args.problem:
            raise KoopocError(f"--problem: {folder} is a controller folder, which holds its own settings; leave "
                              "--problem out")
        controller_settings(folder)
        if load(folder / MODEL_FOLDER).bilinear:     # refused before a re-lifted controller is built
            raise KoopocError(f"{folder}: cannot export as C: {BILINEAR_REFUSAL}")
        return load_controller(folder)
    if not args.problem:
        raise KoopocError(f"--problem: {folder} is a model folder; name the problem whose MPC settings to export "
                          "(e.g. --problem dubins)")
    problem = load_problem(args.problem)
    if isinstance(problem, PipelineProblem):
        raise KoopocError(f"--problem: {problem.name} runs schedule MPCs on its line, not one KoopmanMPC; export-c "
                          "takes the tracking and set-point problems")
    model = load(folder)
    if model.bilinear:
        raise KoopocError(f"{folder}: cannot export as C: {BILINEAR_REFUSAL}")
    multiple = round(model.dt / problem.dt)
    if multiple < 1 or abs(multiple * problem.dt - model.dt) > 1e-9 * model.dt:
        raise KoopocError(f"{folder}: expected a model sampled at a whole multiple of {problem.name}'s dt = "
                          f"{problem.dt:g} s, got dt = {model.dt:g} s")
    return koopman_mpc(problem, problem.plant_at(multiple), model)


def _cmd_export_c(args) -> int:
    from ..mpc.export_c import export_c

    mpc = _export_c_controller(args)
    out = export_c(mpc, args.out, name=args.name, daqp_setup=args.daqp_setup,
                   warm_start=False if args.cold_start else None)
    sizes = mpc.qp_size
    print(f"exported: {out} ({mpc.model.kind} model, {mpc.model.k} lifted states, horizon {mpc.horizon}, "
          f"{sizes['variables']} QP variables, {sizes['constraints']} constraints)")
    print(f"build: make -C {out}   (interface: {out}/{args.name}.h, {out}/README.md)")
    return 0


def _cmd_convert_model(args) -> int:
    from ..koopman.folder import convert_legacy

    for folder in args.folder:
        convert_legacy(folder)
        print(f"converted: {folder}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = T.Parser(prog="koopoc", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="log solver warnings and progress details")
    parser.add_argument("--debug", action="store_true", help="show the traceback of an error")
    sub = parser.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="the main job: Koopman MPC against NMPC and EDMD on a problem")
    run.add_argument("problem", help="a shipped problem (dubins, cartpole, pipeline) or the path of a problem file")
    run.add_argument("--out", default="runs", type=T.out_folder, help="folder for the run's report (default: runs)")
    run.add_argument("--train", action="store_true", help="train the Deep Koopman model instead of loading the shipped one")
    run.add_argument("--controllers", action="extend", nargs="+", metavar="NAME", help=CONTROLLERS_HELP)
    run.add_argument("--nmpc", action="store_true", help="pipeline: also NMPC on the line's equations (slow: ~1 s a "
                     "step); the same as --controllers rule koopman nmpc")
    run.add_argument("--schedule", action="append", metavar="LABEL",
                     help="pipeline: run only this schedule of the problem (repeatable; default all)")
    run.add_argument("--quiet", action="store_true", help="no progress bars")
    run.set_defaults(func=_cmd_run)

    train = sub.add_parser("train", help="train a problem's Deep Koopman model and save it with its model card")
    train.add_argument("problem", help="a shipped problem (dubins, cartpole, pipeline) or the path of a problem file")
    train.add_argument("--interval", type=T.integer(1, 1000), default=1, help="control interval as a multiple of the data's dt")
    train.add_argument("--out", help="model folder (default: the problem's shipped folder for that interval)")
    train.add_argument("--quiet", action="store_true", help="no progress bars")
    train.set_defaults(func=_cmd_train)

    sw = sub.add_parser("sweep", help="hyperparameter search judged by closed-loop control (Optuna)")
    sw.add_argument("problem", help="a shipped problem (dubins, cartpole) or the path of a problem file")
    sw.add_argument("--trials", type=T.integer(1), default=40, help="finished trials the study should have (default 40)")
    sw.add_argument("--storage", help="database URL (sqlite:///..., postgresql://user@host/db); "
                    "default: SQLite in the sweep folder")
    sw.add_argument("--study", type=T.plain_name, help="study name (default: <problem>-sweep); same name and storage resume it")
    sw.add_argument("--workers", type=T.integer(1, 64), default=1, help="local worker processes on the study (default 1)")
    sw.add_argument("--objectives", default="control", help="control (default) or control,training")
    sw.add_argument("--seed", type=int, default=0, help="sampler seed")
    sw.add_argument("--out", default="runs", type=T.out_folder, help="folder under which sweep-<study>/ is kept (default: runs)")
    sw.add_argument("--export", help="folder for the best model (default: models/<problem>-sweep)")
    sw.add_argument("--heartbeat", type=T.integer(1, 3600), default=10, help="seconds between worker heartbeats; a trial "
                    "silent for twice that is marked failed")
    sw.add_argument("--quiet", action="store_true", help="no progress bars")
    sw.set_defaults(func=_cmd_sweep)

    adv = sub.add_parser("advise", help="pipeline: recommended speed set points for the next horizon (advisory only)")
    adv.add_argument("--model", required=True, nargs="+",
                     help="model folder learned from the historian (e.g. models/pipeline), or one per line-up: "
                          "the advice uses the one learned for the line-up in force")
    adv.add_argument("--historian", required=True, help="recent historian, CSV or Parquet")
    adv.add_argument("--schedule", required=True, help="schedule CSV: columns time (ISO 8601 or seconds from now), flow")
    adv.add_argument("--now", type=T.timestamp, help="the time the advice is for, ISO 8601 (default: the historian's last sample)")
    adv.add_argument("--time-column", default="time", help="the historian's time column (default: time)")
    adv.add_argument("--time-zone", help="IANA zone of historian times written without one, e.g. Europe/Berlin or UTC")
    adv.add_argument("--max-age", type=T.number(0.0, strict=True), default=300.0, help="seconds the newest clean sample may be old")
    adv.add_argument("--horizon", type=T.integer(1, MAX_HORIZON), help="control intervals planned (default 60)")
    adv.add_argument("--lineup", help="running stations, comma separated (default: those whose set point is not 0)")
    adv.add_argument("--pressure-margin", type=T.number(0.0),
                     help="kPa the plan keeps inside the MAOP and the minimum suction (default: koopoc.defaults.PRESSURE_MARGIN, "
                          "problems/pipeline.py's margin)")
    adv.add_argument("--out", default="advice", type=T.out_folder, help="folder for advice.csv, advice.json, advice.png")
    adv.set_defaults(func=_cmd_advise)

    ship = sub.add_parser("ship-controller", help="save a problem's Koopman controllers of record (model and "
                          "settings) as folders that kp.load_controller reads without torch or data")
    ship.add_argument("problem", help="a shipped problem or the path of a problem file")
    ship.add_argument("--interval", type=T.integer(1, 1000), help="only this interval multiple (default: all)")
    ship.add_argument("--quiet", action="store_true", help="no progress bars")
    ship.set_defaults(func=_cmd_ship_controller)

    exp = sub.add_parser("export-c", help="write a linear Koopman MPC as C (lift, QP, daqp solve) with a header, "
                         "a Makefile and daqp, to build into a controller without Python")
    exp.add_argument("model", help="a model folder (with --problem) or a controller folder (kp.save_controller)")
    exp.add_argument("--problem", help="the problem whose MPC settings the model is controlled with (a shipped "
                     "name such as dubins, or the path of a problem file)")
    exp.add_argument("--out", required=True, type=T.out_folder, help="folder to write (replaced when it holds an "
                     "earlier export)")
    exp.add_argument("--name", default="koopman_mpc", help="C prefix of the interface's symbols and files "
                     "(default koopman_mpc)")
    exp.add_argument("--daqp-setup", choices=("once", "every_step"), default="once",
                     help="daqp set up once in init on the constant QP matrices (default), or in every step as "
                          "CasADi's generated conic does")
    exp.add_argument("--cold-start", action="store_true",
                     help="with daqp set up once: start every solve from an empty working set instead of the last "
                          "solved step's (the warm start, default there; every_step has none)")
    exp.set_defaults(func=_cmd_export_c)

    conv = sub.add_parser("convert-model", help="rewrite a model folder of format 1 in the current, data-only "
                          "format, from its weights or dictionary and C (its CasADi files are never read)")
    conv.add_argument("folder", nargs="+", help="model folders to convert in place")
    conv.set_defaults(func=_cmd_convert_model)

    gen = sub.add_parser("data", help="generate trajectories and save them (npz + json)")
    gen.add_argument("generator", choices=("dubins-bezier", "cartpole-ocp", "excitation"))
    gen.add_argument("--out", required=True, help="path of the data set (without suffix)")
    gen.add_argument("--plant", choices=PLANTS, help="plant (default: the generator's own)")
    gen.add_argument("--n-traj", type=T.integer(1), default=70)
    gen.add_argument("--n-points", type=T.integer(2), help="samples per trajectory (Bezier, excitation; default 1000)")
    gen.add_argument("--seed", type=int, default=0)
    gen.add_argument("--workers", type=T.integer(1, 64), default=1, help="processes for the OCP sampler")
    gen.add_argument("--x0-low", type=T.number(), nargs="+", help="excitation: lower corner of the initial states")
    gen.add_argument("--x0-high", type=T.number(), nargs="+", help="excitation: upper corner of the initial states")
    gen.add_argument("--u-low", type=T.number(), nargs="+", help="excitation: lower input bound (default: the plant's)")
    gen.add_argument("--u-high", type=T.number(), nargs="+", help="excitation: upper input bound (default: the plant's)")
    gen.add_argument("--quiet", action="store_true", help="no progress bars")
    gen.set_defaults(func=_cmd_data)
    return parser


def main(argv=None) -> int:
    """Run the command line; every error ends in one line on stderr (a traceback with --debug).

    Exit codes: 0 done, 2 bad input (options, files, paths, a koopoc error), 130 interrupted,
    1 an unexpected error inside koopoc.
    """
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.ERROR, format="%(levelname)s %(name)s: %(message)s")
    try:
        return args.func(args)
    except KeyboardInterrupt:
        if args.debug:
            raise
        print("koopoc: interrupted", file=sys.stderr)
        return 130
    except (KoopocError, OSError) as exc:
        if args.debug:
            raise
        print(f"koopoc: error: {_one_line(exc)}", file=sys.stderr)
        return 2
    except Exception as exc:  # a bug: say so in one line, keep the traceback for --debug
        if args.debug:
            raise
        print(f"koopoc: error: unexpected {type(exc).__name__}: {_one_line(exc)} (rerun with --debug for the "
              "traceback, and please report it)", file=sys.stderr)
        return 1


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.strerror:
        where = f"{exc.filename}: " if exc.filename else ""
        return f"{where}{exc.strerror}"
    return " ".join(str(exc).split()) or type(exc).__name__


if __name__ == "__main__":
    sys.exit(main())
