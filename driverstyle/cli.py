"""The ``driverstyle`` command line: a thin layer over the Python API.

Every command exits 0 on success and 2 on bad input, with one line on stderr naming the file,
field or value (a flag as the user typed it, with its valid range); ``batch`` exits 1 when some of
its runs failed, ``calibrate`` and ``profile`` when some drivers failed (the others are written).
Any unexpected error is one line on stderr naming it (no traceback), exit status 1. Outputs are
written atomically.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from driverstyle import __version__
from driverstyle.ranges import COUNT, COUNT_OR_ZERO, FRACTION, NON_NEGATIVE, POSITIVE, SEED, Range
from driverstyle.types import DESIRED_SPEED_MODES

EXIT_BAD_INPUT = 2
EXIT_RUNS_FAILED = 1  # batch: the grid ran, but some of its runs failed (the summary is written)
#: An unexpected error (a bug, a crash inside a library): one line on stderr naming it, no traceback.
#: Also calibrate and profile when some drivers failed (every other driver's result is written).
EXIT_FAILED = 1


def _unexpected(exc: BaseException) -> str:
    """An unexpected error on one line, and where it was raised (file:line of the innermost frame)."""
    from driverstyle.types import one_line

    tb = exc.__traceback__
    while tb is not None and tb.tb_next is not None:
        tb = tb.tb_next
    where = f" (at {Path(tb.tb_frame.f_code.co_filename).name}:{tb.tb_lineno})" if tb is not None else ""
    return one_line(exc) + where


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """``--help`` with each flag's default once: not after a help text that states its own
    default, nor for flags without one (``None``, a switch's ``False``)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "(default:" in text or action.default is None or action.default is False or action.default == argparse.SUPPRESS:
            return text
        return super()._get_help_string(action)


class _Parser(argparse.ArgumentParser):
    """argparse that reports usage errors as one line and exit status 2; every command's
    ``--help`` shows the defaults (once) by :class:`_HelpFormatter`."""

    def __init__(self, *args, **kwargs):
        kwargs["formatter_class"] = _HelpFormatter
        super().__init__(*args, **kwargs)

    def error(self, message: str):  # pragma: no cover - exercised through the CLI tests
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


def _in(valid: Range):
    """An argparse ``type``: the flag's value if it lies in ``valid``. argparse's message names
    the flag as typed (``argument --episodes: must be a whole number ≥ 1, got '0'``)."""

    def parse(text: str):
        try:
            return valid.parse(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parse.__name__ = valid.describe()
    parse.valid = valid  # for the tests that check every flag's range
    return parse


def _env_steps(text: str) -> int:
    """``--env-steps``: more steps than the critic's warm-up takes, so that PPO updates at least once."""
    from driverstyle.learn.gail import AdversarialConfig

    config = AdversarialConfig()
    return _in(Range(integer=True, low=config.critic_warmup * config.rollout_steps + 1))(text)


def _cmd_generate(args) -> int:
    from driverstyle.generate import generate_to_file

    styles = args.styles.split(",") if args.styles else None
    result = generate_to_file(
        args.out,
        scenario=args.scenario,
        styles=[s.strip() for s in styles] if styles else None,
        style_file=args.style_file,
        drivers_per_style=args.drivers_per_style,
        episodes=args.episodes,
        duration=args.duration,
        seed=args.seed,
        progress=not args.quiet,
    )
    changes = result.lane_changes
    own = ""
    if "lane_change" in result.table:
        from driverstyle.lanes import lane_change_stats

        own = "; the egos' lane changes per km: " + ", ".join(
            f"{r['group']} {r['per_km']:.2f}" for r in lane_change_stats(result.table, by="style"))
    print(
        f"wrote {args.out}: {len(result.table)} rows, {len(result.drivers)} drivers, "
        f"{len(changes)} episodes; background lane changes per episode: "
        f"mean {sum(changes) / len(changes):.1f}, min {min(changes)}, max {max(changes)}; "
        f"hardest braking imposed on a new follower: {-min(result.follower_accels, default=0.0):.2f} m/s²{own}"
    )
    return 0


def _cmd_stats(args) -> int:
    from driverstyle.metrics import format_stats, group_stats
    from driverstyle.table import read_table

    rows = group_stats(read_table(args.table), by=args.by)
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        print(format_stats(rows, args.by))
    return 0


def _with_warmup(config):
    """Eq. 6 warm-up epochs only matter with --styles; keep them below a short --epochs."""
    from dataclasses import replace

    return replace(config, warmup_epochs=max(0, min(config.warmup_epochs, config.epochs - 1)))


def _cmd_train(args) -> int:
    from dataclasses import replace

    from driverstyle.types import DriverstyleError

    from driverstyle.learn.model import ADVERSARIAL_ALGOS, STYLED_ALGOS, TrainConfig, save
    from driverstyle.table import read_table

    out = Path(args.out)
    if not out.parent.is_dir():
        raise _bad_path(out)
    table = read_table(args.table)
    # Flags left unset take the defaults for this table (driverstyle.learn.recipe.default_config).
    given = {k: getattr(args, k) for k in ("style_dim", "k", "lr", "style_lr", "epochs", "batch_size", "seed", "prior", "lane_changes", "lane_prior")}
    given = {k: v for k, v in given.items() if v is not None}
    given["shared_sizes"] = tuple(args.shared_sizes)
    given["policy_sizes"] = tuple(args.policy_sizes)
    adversarial_algo = args.algo in ADVERSARIAL_ALGOS
    if args.styles is not None and args.algo not in STYLED_ALGOS:
        raise DriverstyleError(f"--styles N goes with --algo stylebc (N style vectors) or infogail (N latent codes), not {args.algo}")
    if args.finetune_replay and adversarial_algo:
        raise DriverstyleError(f"--finetune-replay fine-tunes a Style BC or BC policy; it does not go with --algo {args.algo}")
    if not adversarial_algo and (args.env_steps is not None or args.scenario is not None):
        raise DriverstyleError(f"--env-steps and --scenario set the simulator that gail and infogail learn in; {args.algo} learns from the table alone")
    if adversarial_algo:
        from driverstyle.envs import CarFollowingEnv

        config = _with_warmup(replace(TrainConfig(), **given))
        from driverstyle.learn.gail import AdversarialConfig, train_adversarial

        adversarial = {"seed": args.seed}
        if args.env_steps is not None:
            adversarial["env_steps"] = args.env_steps
        if args.algo == "infogail":
            if args.styles is not None and args.styles < 2:
                raise DriverstyleError(f"--styles must be a whole number ≥ 2 with --algo infogail (its latent codes), got {args.styles}")
            adversarial["n_codes"] = args.styles if args.styles is not None else _n_labelled_styles(table)
        if args.history is not None:
            config = replace(config, history=args.history)
        adversarial = AdversarialConfig(**adversarial)  # checked before SUMO starts
        with CarFollowingEnv(scenario=args.scenario or "car_following") as env:
            result = train_adversarial(table, algo=args.algo, env=env, config=config, adversarial=adversarial, progress=not args.quiet)
        model = result.model
        save(model, out)
        codes = f"{model.n_styles} latent codes, " if model.uses_styles else ""
        print(f"wrote {out}: {model.algo}, {len(model.driver_ids)} drivers, {codes}{result.env_steps} environment steps in {result.seconds:.0f} s")
        return 0
    from driverstyle.learn.recipe import default_config, default_finetune_config, is_real, learn

    config = _with_warmup(default_config(table, algo=args.algo, n_styles=args.styles, **given))
    finetune_config = default_finetune_config(table, config, **({} if args.finetune_steps is None else {"steps": args.finetune_steps}))
    model = learn(table, algo=args.algo, n_styles=args.styles, config=config, history=args.history, finetune=args.finetune_replay,
                  finetune_config=finetune_config, progress=not args.quiet)
    save(model, out)
    kind = "real drivers" if is_real(table) else "simulated drivers"
    tuned = f", fine-tuned by leader replay ({model.finetune_config['steps']} steps)" if model.finetune_config else ""
    print(f"wrote {out}: {model.algo} for {kind}, {len(model.driver_ids)} drivers, {model.n_styles} style vectors, "
          f"history {model.config.history}{tuned}{', with the lane-change head' if model.has_lane_head else ''}")
    return 0


def _cmd_profile(args) -> int:
    from driverstyle.learn.model import load, save
    from driverstyle.learn.profile import ProfileConfig, profile
    from driverstyle.table import check_output_path, read_table

    from driverstyle.types import DriversFailedError

    check_output_path(args.out, (".pt",))
    model = load(args.model)
    table = read_table(args.table)
    failed = None
    try:
        result = profile(model, table, config=ProfileConfig(steps=args.steps, seed=args.seed), progress=not args.quiet,
                         workers=args.workers or (os.cpu_count() or 1), ray=args.ray)
    except DriversFailedError as exc:
        result, failed = exc.results, exc
    if result.skipped:
        print(f"kept the vectors of {len(result.skipped)} driver(s) the model already knew: {', '.join(result.skipped[:5])}", file=sys.stderr)
    save(result.model, args.out)
    print(f"wrote {args.out}: {len(result.profiled)} new driver(s) profiled, {len(result.model.driver_ids)} known in all")
    if failed is not None:
        print(f"driverstyle profile: error: {failed} (the model written knows the other {len(result.profiled)} new driver(s))", file=sys.stderr)
        return EXIT_FAILED
    return 0


def _n_labelled_styles(table) -> int:
    """InfoGAIL's default number of codes: the styles the table names."""
    from driverstyle.types import DriverstyleError

    styles = table["style"].dropna().astype(str) if "style" in table.columns else []
    n = len(set(styles) - {""})
    if n < 2:
        raise DriverstyleError("the table names fewer than 2 styles: give InfoGAIL's number of latent codes with --styles N")
    return n


def _bad_path(path: Path):
    from driverstyle.types import DriverstyleError

    return DriverstyleError(f"{path}: folder {path.parent} does not exist")


def _cmd_drive(args) -> int:
    from driverstyle.drive import drive, population_drivers
    from driverstyle.learn.model import load
    from driverstyle.table import check_output_path, write_table

    out = check_output_path(args.out)
    model = load(args.model)
    if args.driver is not None and population_drivers(model, [args.driver]):
        print(f"the model does not know driver {args.driver!r}: it drives by its population policy", file=sys.stderr)
    result = drive(
        model, driver=args.driver, style=args.style, all_drivers=args.all, scenario=args.scenario,
        episodes=args.episodes, duration=args.duration, seed=args.seed, controlled=args.controlled,
        sample=args.sample, progress=not args.quiet,
    )
    write_table(result.table, out)
    print(f"wrote {out}: {result.table['episode_id'].nunique()} episodes, {result.collisions} collisions")
    return 0


def _cmd_platoon(args) -> int:
    from driverstyle.platoon import load_driver_model, platoon_replay
    from driverstyle.table import check_chain_columns, read_table

    table = read_table(args.table)
    check_chain_columns(table, args.table)  # before the model is loaded
    result = platoon_replay(table, min_overlap=args.min_overlap, progress=not args.json, **load_driver_model(args.model))
    if result.population:
        print(f"{len(result.population)} driver(s) the model does not know were driven by its population policy "
              f"(fit them vectors with `driverstyle profile`): {', '.join(result.population[:5])}{', …' if len(result.population) > 5 else ''}", file=sys.stderr)
    summary = result.summary()
    if args.json:
        print(json.dumps(summary, indent=2))
        return 0
    sizes = [len(c.segments) for c in result.chains]
    print(f"{summary['chains']} chain(s) of {min(sizes)}–{max(sizes)} cars behind a replayed head, "
          f"≥ {args.min_overlap:g} s of common time; collision-free: {summary['collision_free']:.0%} of chains")
    fmt = lambda v, spec: "—" if v is None else format(v, spec)  # noqa: E731
    print(f"{'position':>8} {'chains':>6} {'spacing RMSE':>13} {'NRMSE':>7} {'speed RMSE':>11} {'collisions':>10} {'speed std sim':>14} {'recorded':>9} {'ratio':>6}")
    for r in summary["positions"]:
        label = "head" if r["position"] == 0 else str(r["position"])
        print(f"{label:>8} {r['chains']:>6} {fmt(r['spacing_rmse'], '.2f'):>13} {fmt(r['spacing_nrmse'], '.3f'):>7} {fmt(r['speed_rmse'], '.2f'):>11} "
              f"{r['collisions']:>10} {fmt(r['speed_std_sim'], '.2f'):>14} {r['speed_std_obs']:>9.2f} {fmt(r['speed_std_ratio'], '.2f'):>6}")
    return 0


def _cmd_evaluate(args) -> int:
    from driverstyle.evaluate import evaluate
    from driverstyle.table import read_table

    rows = evaluate(args.model, read_table(args.table), progress=not args.json)
    strangers = [r["driver_id"] for r in rows if r["population"]]
    if strangers:
        print(f"{len(strangers)} driver(s) the model does not know were driven by its population policy "
              f"(fit them vectors with `driverstyle profile`): {', '.join(strangers[:5])}{', …' if len(strangers) > 5 else ''}", file=sys.stderr)
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        fmt = lambda v, spec: "—" if v is None else format(v, spec)  # noqa: E731
        print(f"{'driver':<20} {'episodes':>8} {'accel RMSE':>11} {'spacing RMSE':>13} {'NRMSE':>7} {'speed RMSE':>11} {'collisions':>10}")
        for r in rows:
            print(f"{r['driver_id']:<20} {r['episodes']:>8} {fmt(r['accel_rmse'], '.3f'):>11} {fmt(r['spacing_rmse'], '.2f'):>13} "
                  f"{fmt(r['spacing_nrmse'], '.3f'):>7} {fmt(r['speed_rmse'], '.2f'):>11} {fmt(r['collisions'], 'd'):>10}")
    return 0


def _cmd_calibrate(args) -> int:
    from driverstyle.calibrate import calibrate, store_path, write_profiles
    from driverstyle.table import read_table
    from driverstyle.types import DriversFailedError, DriverstyleError

    out = Path(args.out)
    if out.suffix.lower() != ".xml" or not out.parent.is_dir():
        raise DriverstyleError(f"{out}: --out must be a .xml file in an existing folder")
    table = read_table(args.table)
    store = None if args.no_resume else store_path(out)
    failed = None
    try:
        profiles = calibrate(table, pooled=args.pooled, fit_delta=args.fit_delta, workers=args.workers,
                             seed=args.seed, progress=not args.quiet, ray=args.ray, store=store,
                             desired_speed=args.desired_speed, reference_speed=args.reference_speed)
    except DriversFailedError as exc:
        profiles, failed = exc.results, exc
    if profiles:
        xml, js = write_profiles(profiles, out, desired_speed=args.desired_speed)
        rmse = sorted(p.spacing_rmse for p in profiles)
        print(f"wrote {xml} and {js}: {len(profiles)} drivers; leader-replay spacing RMSE in SUMO: "
              f"median {rmse[len(rmse) // 2]:.2f} m, max {rmse[-1]:.2f} m")
    if failed is not None:
        kept = f"; the fits made are kept in {store}, a rerun resumes from them" if store is not None else ""
        print(f"driverstyle calibrate: error: {failed} (the other {len(profiles)} driver(s) written{kept})", file=sys.stderr)
        return EXIT_FAILED
    return 0


def _cmd_import(args) -> int:
    from driverstyle.importers import import_fcd, import_levelx, import_ngsim
    from driverstyle.table import check_output_path, write_table

    out = check_output_path(args.out)
    if args.format == "ngsim":
        result = import_ngsim(args.file, min_duration=args.min_duration, period=args.period, episodes=args.episodes,
                              reference_speed=args.reference_speed)
    elif args.format == "levelx":
        result = import_levelx(args.file, min_duration=args.min_duration, reference_speed=args.reference_speed)
    else:
        result = import_fcd(args.file, by=args.by, vtypes=args.vtypes, reference_speed=args.reference_speed)
    write_table(result.table, out)
    print(result.summary())
    print(f"wrote {out}")
    return 0


def _cmd_identify(args) -> int:
    from driverstyle.identify import identify
    from driverstyle.learn.model import load
    from driverstyle.table import read_table

    demos = read_table(args.demos) if args.demos else None
    rows = identify(load(args.model), read_table(args.table), method=args.method, demos=demos)
    if args.json:
        print(json.dumps(rows, indent=2))
    else:
        print(f"{'episode':<32} {'driver':<22} {'style':<14} {'score':>8}  top 5")
        for r in rows:
            print(f"{r['episode_id']:<32} {r['driver_id']:<22} {str(r['style']):<14} {r['score']:>8.3f}  {' '.join(r['top'])}")
    return 0


def _cmd_crosscheck(args) -> int:
    from driverstyle.crosscheck import crosscheck, format_crosscheck, write_crosscheck
    from driverstyle.learn.model import load
    from driverstyle.types import DriverstyleError

    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise DriverstyleError(f"{out}: exists and is not a folder")
    results, rows = crosscheck(load(args.model), driver=args.driver, style=args.style, scenario=args.scenario,
                               episodes=args.episodes, duration=args.duration, seed=args.seed, progress=not args.quiet)
    path = write_crosscheck(results, rows, out)
    print(format_crosscheck(results))
    print(f"wrote {path}")
    return 0


def _cmd_batch(args) -> int:
    from driverstyle.batch import run_batch

    summary = run_batch(args.grid, args.out, workers=args.workers, timeout=args.timeout, backend=args.backend,
                        address=args.address, progress=not args.quiet)
    counts = summary["status"].value_counts().to_dict()
    print(f"wrote {Path(args.out) / 'summary.parquet'}: {len(summary)} runs, "
          + ", ".join(f"{n} {status}" for status, n in sorted(counts.items())))
    failed = counts.get("failed", 0)
    if failed:
        print(f"driverstyle batch: {failed} of {len(summary)} runs failed; their errors are in the summary's 'error' column",
              file=sys.stderr)
        return EXIT_RUNS_FAILED
    return 0


def _cmd_report(args) -> int:
    import warnings

    from driverstyle.report import ReportWarning, build_report

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always", ReportWarning)
        page = build_report(
            demos=Path(args.demos), model=Path(args.model),
            profiles=Path(args.profiles) if args.profiles else None,
            crosscheck=Path(args.crosscheck) if args.crosscheck else None,
            traffic=Path(args.traffic) if args.traffic else None,
            out=Path(args.out), seed=args.seed, rollout_episodes=args.episodes,
            bc_model=Path(args.bc_model) if args.bc_model else None, train_bc=not args.no_bc,
            command=" ".join(["driverstyle", *sys.argv[1:]]),
        )
    for w in caught:  # the report's own warnings as one line each; any other as Python shows it
        if issubclass(w.category, ReportWarning):
            print(f"driverstyle report: warning: {w.message}", file=sys.stderr)
        else:
            warnings.showwarning(w.message, w.category, w.filename, w.lineno)
    print(f"wrote {page} and {page.with_name('report.json')}")
    return 0


def _cmd_demo(args) -> int:
    from driverstyle.demo import run_demo

    report = run_demo(Path(args.out), seed=args.seed, progress=not args.quiet)
    print(report)
    return 0


def _cmd_simulate(args) -> int:
    from driverstyle.learn.model import load
    from driverstyle.simulate import assignment_from_flags, load_assignment, simulate
    from driverstyle.types import DriverstyleError

    if args.assign and (args.share is not None or args.drivers is not None):
        raise DriverstyleError("--assign A.toml says who is learned; it does not go with --share or --drivers")
    assignment = load_assignment(args.assign) if args.assign else assignment_from_flags(share=args.share, drivers=args.drivers)
    info = simulate(args.scenario, load(args.model), args.out, assignment=assignment, record=args.record,
                    record_every=args.record_every, seed=args.seed, end=args.end, reference_speed=args.reference_speed,
                    desired_speed=args.desired_speed, sumo_safety=args.safety == "sumo", lane_changes=args.lane_changes,
                    model_path=str(args.model), progress=not args.quiet)
    print(f"wrote {args.out}: {info['inserted']} vehicles inserted, {info['arrived']} arrived, {info['learned']} learned; "
          f"{info['collisions']} collisions, {info['teleports']} teleports, {info['emergency_braking_warnings']} emergency-braking warnings; "
          f"{info['vehicle_updates_per_second']:.0f} vehicle updates/s")
    return 0


def _ray_flag(p) -> None:
    p.add_argument("--ray", default=None, metavar="local|auto|ADDRESS",
                   help="run the drivers on Ray: local starts a Ray instance for this run (--workers CPUs) and stops it "
                        "after, auto joins the running cluster, ADDRESS a cluster's address (default: local processes)")


def _cmd_traffic(args) -> int:
    from driverstyle.traffic import TrafficSettings, parse_experiments, run_traffic

    experiments = parse_experiments(args.experiment)
    settings = TrafficSettings(ring_cars=args.ring_cars, ring_length=args.ring_length, speed_limit=args.speed_limit,
                               reference_speed=args.reference_speed, ring_duration=args.ring_duration)
    result = run_traffic(args.model, args.out, experiments=experiments, profiles=args.profiles, drivers=args.drivers or "all",
                         share=args.share, seed=args.seed, settings=settings, table=args.table, sumo_default=not args.no_sumo)
    for name, figures in result["experiments"].items():
        parts = []
        for column in result["columns"]:
            f = figures.get(column, {})
            if name == "ring":
                parts.append(f"{column} wave {f.get('wave_speed_kmh')} km/h, spread {f.get('speed_spread', float('nan')):.2f} m/s, "
                             f"{f.get('collisions')} collisions")
            elif name == "platoon":
                parts.append(f"{column} std growth {f.get('growth_last_over_first')}, {f.get('collisions')} collisions")
            elif name == "bottleneck":
                parts.append(f"{column} discharge {f.get('discharge_flow_veh_h_lane')} veh/h/lane, "
                             f"{f.get('emergency_braking_warnings')} emergency brakings, {f.get('collisions')} collisions")
            else:
                parts.append(f"{column} capacity {f.get('capacity_veh_h_lane')} veh/h/lane at {f.get('critical_density_veh_km')} veh/km")
        print(f"{name}: " + "; ".join(parts))
    print(f"wrote {Path(args.out) / 'traffic.json'} and {len(result['figures'])} figures")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="driverstyle", description="Driver profiles from driving demonstrations.")
    parser.add_argument("--version", action="version", version=f"driverstyle {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("generate", help="record styled IDM expert drivers in a SUMO scenario")
    p.add_argument("--scenario", default="car_following", help="built-in scenario name or a folder with scenario.toml")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--styles", help="comma-separated built-in styles (default: aggressive,conservative,keep_speed)")
    group.add_argument("--style-file", help="TOML file with [styles.<name>] tables; all its styles are generated")
    p.add_argument("--drivers-per-style", type=_in(COUNT), default=4, help="drivers drawn per style")
    p.add_argument("--episodes", type=_in(COUNT), default=5, help="episodes per driver")
    p.add_argument("--duration", type=_in(POSITIVE), default=20.0, help="episode length, s")
    p.add_argument("--seed", type=_in(SEED), default=0, help="seed of every random choice")
    p.add_argument("--out", required=True, help="output table (.parquet or .csv)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_generate)

    p = sub.add_parser("stats", help="Table-2 statistics per style or driver")
    p.add_argument("table", help="trajectory table (.parquet or .csv)")
    p.add_argument("--by", choices=("style", "driver"), default="style", help="group by (default: style)")
    p.add_argument("--json", action="store_true", help="print a JSON list, one object per group")
    p.set_defaults(func=_cmd_stats)

    from driverstyle.learn.config import LANE_PRIORS, LANE_STYLE_DIM
    from driverstyle.learn.model import ALGOS, PRIORS, TrainConfig

    defaults = TrainConfig()
    p = sub.add_parser("train", help="learn Style BC (one embedding per driver) or plain BC from a table")
    p.add_argument("table", help="trajectory table (.parquet or .csv)")
    p.add_argument("--out", required=True, help="model file to write (model.pt)")
    p.add_argument("--algo", choices=ALGOS, default="stylebc",
                   help="stylebc, bc: from the table; gail, infogail: BC, then adversarial imitation in SUMO")
    p.add_argument("--styles", type=_in(COUNT), default=None, metavar="N",
                   help="stylebc: N style vectors chosen per episode by Eq. 6, instead of one per driver id; "
                        "infogail: N latent codes (default: the styles the table names)")
    p.add_argument("--env-steps", type=_env_steps, default=None,
                   help="gail, infogail: simulator steps of rollouts, 0.1 s each, more than 2000 (default: 100000)")
    p.add_argument("--scenario", default=None, help="gail, infogail: the scenario they learn in (default: car_following)")
    p.add_argument("--finetune-replay", action=argparse.BooleanOptionalAction, default=None,
                   help="stylebc, bc: then fine-tune the policy in closed loop by a differentiable leader replay of the "
                        "table (default: on for real drivers, i.e. a source other than sumo or highway-env)")
    p.add_argument("--finetune-steps", type=_in(COUNT), default=None,
                   help="optimiser steps of --finetune-replay (default: 60 with the idm prior, 40 otherwise)")
    p.add_argument("--prior", choices=PRIORS, default=None,
                   help="policy: none (the paper's network) or idm (IDM plus a bounded learned residual, a style vector "
                        "is the driver's IDM parameters); default: idm for stylebc and bc with one vector per driver, none with --styles N")
    p.add_argument("--lane-changes", action=argparse.BooleanOptionalAction, default=None,
                   help="stylebc, bc: learn lane-change decisions too (a keep/left/right head beside accel; the table needs "
                        "the lane-change columns); default: on exactly when the table has lane changes")
    p.add_argument("--lane-prior", choices=LANE_PRIORS, default=None,
                   help=f"lane-change head: mobil (MOBIL's incentive criterion in each driver's politeness, threshold and "
                        f"keep-right bias, plus a bounded learned residual) or none (a network alone); default: {defaults.lane_prior}")
    p.add_argument("--style-dim", type=_in(COUNT), default=None,
                   help=f"d, length of a style vector (default: {defaults.style_dim}; with the idm prior 5, its IDM log-ratios, "
                        f"and {LANE_STYLE_DIM} more for the lane-change head when it has one)")
    p.add_argument("--shared-sizes", type=_in(COUNT), nargs="+", default=list(defaults.shared_sizes), metavar="W",
                   help="widths of the shared layers θ")
    p.add_argument("--policy-sizes", type=_in(COUNT), nargs="+", default=list(defaults.policy_sizes), metavar="W",
                   help="hidden widths of the policy layers ω")
    p.add_argument("--k", type=_in(FRACTION), default=defaults.k, help="Eq. 5 soft update: θ_style ← k·θ_style + (1−k)·θ_target")
    p.add_argument("--lr", type=_in(POSITIVE), default=defaults.lr, help="learning rate of the networks")
    p.add_argument("--style-lr", type=_in(POSITIVE), default=defaults.style_lr, help="learning rate of the style vectors")
    p.add_argument("--epochs", type=_in(COUNT), default=None,
                   help=f"passes over the table (default: {defaults.epochs}; 5 with the idm prior, before the closed loop)")
    p.add_argument("--batch-size", type=_in(COUNT), default=defaults.batch_size, help="rows per minibatch")
    p.add_argument("--history", type=_in(COUNT_OR_ZERO), default=None,
                   help="previous rows in the observation (default: 10 for real drivers, 0 for simulated ones)")
    p.add_argument("--seed", type=_in(SEED), default=defaults.seed, help="seed of initialisation and shuffling")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_train)

    p = sub.add_parser("profile", help="fit a style vector per new driver of a table, every network weight frozen")
    p.add_argument("model", help="Style BC model file from train")
    p.add_argument("table", help="trajectory table of the new drivers (with leaders)")
    p.add_argument("--out", required=True, help="model file to write: the old drivers and the new ones")
    p.add_argument("--steps", type=_in(COUNT), default=60, help="optimiser steps per new driver")
    p.add_argument("--seed", type=_in(SEED), default=0, help="seed")
    p.add_argument("--workers", type=_in(COUNT), default=None, help="parallel processes, or Ray CPUs with --ray local (default: all cores)")
    _ray_flag(p)
    p.add_argument("--quiet", action="store_true", help="no progress output")
    p.set_defaults(func=_cmd_profile)

    p = sub.add_parser("drive", help="drive SUMO vehicles with a learned driver's style (libsumo)")
    p.add_argument("model", help="model file from train")
    who = p.add_mutually_exclusive_group(required=True)
    who.add_argument("--driver", help="one driver id (one the model does not know drives by its population policy)")
    who.add_argument("--style", help="every driver of this style")
    who.add_argument("--all", action="store_true", help="every driver the model knows")
    p.add_argument("--scenario", default="car_following", help="built-in scenario name or folder")
    p.add_argument("--episodes", type=_in(COUNT), default=5, help="episodes per driver")
    p.add_argument("--duration", type=_in(POSITIVE), default=20.0, help="episode length, s")
    p.add_argument("--seed", type=_in(SEED), default=1, help="seed of the episodes' traffic")
    p.add_argument("--controlled", type=_in(COUNT), default=1, help="vehicles per simulation driven by the policy")
    p.add_argument("--sample", action="store_true", help="sample actions instead of the mean")
    p.add_argument("--out", required=True, help="rollouts table (.parquet or .csv)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_drive)

    p = sub.add_parser("evaluate", help="errors of a model per driver: open-loop accel RMSE, leader replay in SUMO")
    p.add_argument("model", help="model.pt from train, or profiles.json from calibrate")
    p.add_argument("table", help="trajectory table (.parquet or .csv)")
    p.add_argument("--json", action="store_true", help="print a JSON list, one object per driver")
    p.set_defaults(func=_cmd_evaluate)

    p = sub.add_parser("platoon", help="real chains of cars replayed in SUMO: the head recorded, every other car driven by the model")
    p.add_argument("model", help="model.pt from train, or profiles.json from calibrate (IDM followers as SUMO vTypes)")
    p.add_argument("table", help="trajectory table with vehicle_id and leader_id (driverstyle import ngsim|fcd)")
    p.add_argument("--min-overlap", type=_in(POSITIVE), default=10.0, help="common time a chain's cars must share, s")
    p.add_argument("--json", action="store_true", help="print a JSON object: per position, per chain")
    p.set_defaults(func=_cmd_platoon)

    p = sub.add_parser("crosscheck", help="the same learned drivers in highway-env and in SUMO")
    p.add_argument("model", help="model.pt from train")
    who = p.add_mutually_exclusive_group()
    who.add_argument("--driver", help="one driver id (default: every driver)")
    who.add_argument("--style", help="every driver of this style")
    p.add_argument("--scenario", default="car_following",
                   help="scenario of the free episodes, built-in name or folder (lane_changing: the learned lane changes too)")
    p.add_argument("--episodes", type=_in(COUNT), default=5, help="free episodes per driver and simulator")
    p.add_argument("--duration", type=_in(POSITIVE), default=20.0, help="free episode length, s")
    p.add_argument("--seed", type=_in(SEED), default=2, help="seed of the episodes and the replayed leader")
    p.add_argument("--out", required=True, help="output folder (crosscheck.json, episodes.parquet)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_crosscheck)

    p = sub.add_parser("identify", help="which known driver and style each episode of a table resembles")
    p.add_argument("model", help="Style BC model.pt")
    p.add_argument("table", help="trajectory table (.parquet or .csv)")
    p.add_argument("--method", choices=("nll", "replay"), default="nll",
                   help="nll: Eq. 6's likelihood of the recorded accel; replay: spacing RMSE of a leader replay under each driver")
    p.add_argument("--demos", default=None, metavar="TABLE",
                   help="the known drivers' demonstrations (e.g. the training table): where both tables have the lane-change "
                        "columns, each episode's lane-change rate and accepted gaps are weighed under each driver's (nll only)")
    p.add_argument("--json", action="store_true", help="print a JSON list, one object per episode")
    p.set_defaults(func=_cmd_identify)

    p = sub.add_parser("import", help="real or simulated trajectories (NGSIM, SUMO FCD, levelX/highD) into the table")
    p.add_argument("format", choices=("ngsim", "fcd", "levelx"), help="input format")
    p.add_argument("file", help="NGSIM trajectory file or extract (.csv/.txt/.parquet), SUMO FCD (.xml/.xml.gz), "
                                "or levelX: a folder of NN_tracks.csv recordings or one NN_tracks.csv")
    p.add_argument("--out", required=True, help="output table (.parquet or .csv)")
    p.add_argument("--min-duration", type=_in(NON_NEGATIVE), default=5.0,
                   help="ngsim, levelx: drop episodes (leader-follower pairs, or vehicles) shorter than this, s")
    p.add_argument("--period", default=None, help="ngsim: qualifier of the driver ids (default: from the file name)")
    p.add_argument("--episodes", choices=("pairs", "vehicles"), default="pairs",
                   help="ngsim: leader-follower pairs (car following), or whole vehicles with their lane changes "
                        "and the lane-change columns (original full files)")
    p.add_argument("--by", choices=("vehicle", "type"), default="vehicle", help="fcd: one driver per vehicle or per vType")
    p.add_argument("--vtypes", default=None, help="fcd: routes/additional file with the vTypes' lengths")
    p.add_argument("--reference-speed", type=_in(POSITIVE), default=None,
                   help="speed limit of the recorded road, m/s, kept in the table's reference_speed column "
                        "(default: the site's, known for NGSIM I-80: 29.06, levelX: each recording's speedLimit; none for FCD)")
    p.set_defaults(func=_cmd_import)

    p = sub.add_parser("calibrate", help="fit IDM per driver by leader replay; write SUMO vTypes (+ profiles.json)")
    p.add_argument("table", help="trajectory table with leaders (.parquet or .csv)")
    p.add_argument("--out", required=True, help="profiles.xml to write; profiles.json goes beside it")
    p.add_argument("--pooled", action="store_true", help="one parameter set for all drivers")
    p.add_argument("--fit-delta", action="store_true", help="fit the IDM exponent too (default: δ = 4)")
    p.add_argument("--workers", type=_in(COUNT), default=None, help="parallel processes, or Ray CPUs with --ray local (default: all cores)")
    p.add_argument("--seed", type=_in(SEED), default=0, help="seed of the optimiser")
    p.add_argument("--desired-speed", choices=DESIRED_SPEED_MODES, default="relative",
                   help="relative: vTypes want v0/V_ref times each lane's limit (SUMO's speedFactor; default); "
                        "absolute: v0 on any road, whatever its limit (studies on the recording road)")
    p.add_argument("--reference-speed", type=_in(POSITIVE), default=None,
                   help="V_ref, m/s: speed limit of the road the table was recorded on (default: the table's reference_speed column)")
    _ray_flag(p)
    p.add_argument("--no-resume", action="store_true",
                   help="neither keep each driver's fit in OUT's .calibration folder nor resume from the fits there")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_calibrate)

    p = sub.add_parser("batch", help="a grid of generate or drive runs on local cores or Ray")
    p.add_argument("grid", help="grid file (TOML), see demos/grid_example.toml")
    p.add_argument("--out", required=True, help="output folder; complete runs already there are skipped")
    p.add_argument("--backend", choices=("local", "ray"), default="local",
                   help="local: a process per run; ray: Ray tasks (pip install 'driverstyle[ray]')")
    p.add_argument("--address", default=None, help="ray: address of an existing cluster (default: a local instance)")
    p.add_argument("--workers", type=_in(COUNT), default=max(1, (os.cpu_count() or 1)), help="runs at once")
    p.add_argument("--timeout", type=_in(POSITIVE), default=600.0, help="seconds a run may take before it is killed")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_batch)

    p = sub.add_parser("report", help="one HTML page over demonstrations, a model, its calibration and crosscheck")
    p.add_argument("--demos", required=True, help="the demonstrations table the model learned from (another gives a warning)")
    p.add_argument("--model", required=True, help="model.pt from train")
    p.add_argument("--profiles", default=None, help="profiles.json (or .xml) from calibrate: adds the Calibration section")
    p.add_argument("--crosscheck", default=None, help="output folder of crosscheck: adds the cross-simulator section")
    p.add_argument("--traffic", default=None, help="output folder of traffic: adds the Traffic section")
    bc = p.add_mutually_exclusive_group()
    bc.add_argument("--bc-model", default=None, help="plain BC model.pt; without it, BC is trained on --demos with the model's settings")
    bc.add_argument("--no-bc", action="store_true", help="no BC baseline")
    p.add_argument("--episodes", type=_in(COUNT), default=3, help="rollout episodes per driver (free driving)")
    p.add_argument("--seed", type=_in(SEED), default=0,
                   help="seed of the rollouts, moved up until no rollout episode reuses a seed of the training table")
    p.add_argument("--out", required=True, help="output folder (index.html, report.json, figures)")
    p.set_defaults(func=_cmd_report)

    p = sub.add_parser("demo", help="the whole pipeline on the built-in scenario at a small size")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--seed", type=_in(SEED), default=0, help="seed of every random choice (default: 0)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_demo)

    p = sub.add_parser("simulate", help="learned drivers in a SUMO scenario of yours (.sumocfg), one batched policy step for all")
    p.add_argument("scenario", help="a .sumocfg file, or a built-in scenario name")
    p.add_argument("--model", required=True, help="model.pt from train")
    p.add_argument("--out", required=True, help="output folder (run.json, trajectories.parquet, SUMO's outputs)")
    p.add_argument("--share", type=_in(FRACTION), default=None, help="share of departing vehicles driven by learned drivers, in [0, 1] (default: 1)")
    p.add_argument("--drivers", default=None, help="all | style:NAME | ID,ID,... (default: all of the model's drivers, uniformly)")
    p.add_argument("--assign", default=None, help="assignment TOML ([default], [vtype.NAME] rules) instead of --share/--drivers")
    p.add_argument("--record", choices=("learned", "all", "none"), default="learned", help="vehicles written to trajectories.parquet (default: learned)")
    p.add_argument("--record-every", type=_in(COUNT), default=1, help="write every Nth step (decimation; default: 1)")
    p.add_argument("--seed", type=_in(SEED), default=0, help="seed of the assignment and of SUMO (default: 0)")
    p.add_argument("--end", type=_in(POSITIVE), default=None, help="stop at this simulation time, s (default: the config's end)")
    p.add_argument("--desired-speed", choices=DESIRED_SPEED_MODES, default="relative",
                   help="relative: slower lanes scale the policy's inputs by V_ref / V_lane (default; see README); absolute: no transfer")
    p.add_argument("--reference-speed", type=_in(POSITIVE), default=None,
                   help="V_ref, m/s: speed limit of the road the model learned on (default: the model's, from its training table)")
    p.add_argument("--safety", choices=("sumo", "none"), default="sumo",
                   help="sumo: SUMO's safe speed caps the policy (lights, right of way, collisions); "
                        "none: the policy's speeds as they are, its collisions its own (roads without junctions); default: sumo")
    p.add_argument("--lane-changes", action=argparse.BooleanOptionalAction, default=True,
                   help="a model with the lane-change head decides its vehicles' discretionary lane changes (default); "
                        "--no-lane-changes leaves them to SUMO's LC2013")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_simulate)

    p = sub.add_parser("traffic", help="the classic traffic experiments (ring, platoon, bottleneck, fundamental diagram) in SUMO")
    p.add_argument("model", help="model.pt from train (learned drivers), or calibrate's profiles.xml/.json (calibrated IDM)")
    p.add_argument("--experiment", default="all", help="ring | platoon | bottleneck | fd | all, or a comma-separated list (default: all)")
    p.add_argument("--out", required=True, help="output folder (traffic.json, time-space diagrams, platoon and FD plots)")
    p.add_argument("--profiles", default=None, help="with a model.pt: calibrate's profiles.xml/.json, adds the calibrated IDM column")
    p.add_argument("--drivers", default=None, help="all | style:NAME | ID,ID,... (default: all of the model's drivers, uniformly)")
    p.add_argument("--share", type=_in(FRACTION), default=None, help="share of the cars driven by learned drivers (default: 1); the rest SUMO's default car")
    p.add_argument("--seed", type=_in(SEED), default=0, help="seed of the drivers' draw and of SUMO (default: 0)")
    p.add_argument("--ring-cars", type=_in(COUNT), default=22, help="cars on the ring (default: 22, Sugiyama 2008)")
    p.add_argument("--ring-length", type=_in(POSITIVE), default=230.0, help="ring length, m (default: 230)")
    p.add_argument("--ring-duration", type=_in(POSITIVE), default=600.0, help="ring run, s (default: 600)")
    p.add_argument("--speed-limit", type=_in(POSITIVE), default=None,
                   help="speed limit of every experiment's road, m/s (default: ring 11.11, platoon and fd 30, bottleneck 33.33)")
    p.add_argument("--reference-speed", type=_in(POSITIVE), default=None,
                   help="speed limit of the road the model learned on, m/s, as in simulate (default: each road's own limit)")
    p.add_argument("--table", default=None, help="fd: a recorded table whose own flow-density points go beside the model's")
    p.add_argument("--no-sumo", action="store_true", help="leave out SUMO's default car")
    p.set_defaults(func=_cmd_traffic)
    return parser


def main(argv: list[str] | None = None) -> int:
    from driverstyle.types import DriverstyleError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except DriverstyleError as exc:
        print(f"driverstyle {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"driverstyle {args.command}: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # noqa: BLE001 - no traceback reaches a user: one line naming what failed
        print(f"driverstyle {args.command}: failed: {_unexpected(exc)}", file=sys.stderr)
        return EXIT_FAILED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
