"""The ``driverstyle`` command line: a thin layer over the Python API.

Every command exits 0 on success and 2 on bad input, with one line on stderr naming the file,
field or value; outputs are written atomically.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from driverstyle import __version__

EXIT_BAD_INPUT = 2


class _Parser(argparse.ArgumentParser):
    """argparse that reports usage errors as one line and exit status 2."""

    def error(self, message: str):  # pragma: no cover - exercised through the CLI tests
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message}\n")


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
    print(
        f"wrote {args.out}: {len(result.table)} rows, {len(result.drivers)} drivers, "
        f"{len(changes)} episodes; background lane changes per episode: "
        f"mean {sum(changes) / len(changes):.1f}, min {min(changes)}, max {max(changes)}; "
        f"hardest braking imposed on a new follower: {-min(result.follower_accels, default=0.0):.2f} m/s²"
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


def _cmd_demo(args) -> int:
    from driverstyle.demo import run_demo

    report = run_demo(Path(args.out), seed=args.seed, progress=not args.quiet)
    print(report)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="driverstyle", description="Driver profiles from driving demonstrations.")
    parser.add_argument("--version", action="version", version=f"driverstyle {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("generate", help="record styled IDM expert drivers in a SUMO scenario",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("--scenario", default="car_following", help="built-in scenario name or a folder with scenario.toml")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--styles", help="comma-separated built-in styles (default: aggressive,conservative,keep_speed)")
    group.add_argument("--style-file", help="TOML file with [styles.<name>] tables; all its styles are generated")
    p.add_argument("--drivers-per-style", type=int, default=4, help="drivers drawn per style")
    p.add_argument("--episodes", type=int, default=5, help="episodes per driver")
    p.add_argument("--duration", type=float, default=20.0, help="episode length, s")
    p.add_argument("--seed", type=int, default=0, help="seed of every random choice")
    p.add_argument("--out", required=True, help="output table (.parquet or .csv)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_cmd_generate)

    p = sub.add_parser("stats", help="Table-2 statistics per style or driver")
    p.add_argument("table", help="trajectory table (.parquet or .csv)")
    p.add_argument("--by", choices=("style", "driver"), default="style", help="group by (default: style)")
    p.add_argument("--json", action="store_true", help="print a JSON list, one object per group")
    p.set_defaults(func=_cmd_stats)

    p = sub.add_parser("demo", help="the whole pipeline on the built-in scenario at a small size")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--seed", type=int, default=0, help="seed of every random choice (default: 0)")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(func=_cmd_demo)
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


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
