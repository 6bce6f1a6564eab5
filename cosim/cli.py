"""`wmr-cosim` command line. User errors: one line on stderr, exit code 2."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path


class UserError(Exception):
    """A problem with the user's input: reported as one line, exit code 2."""


def _cmd_build_fmu(args: argparse.Namespace) -> int:
    from plant_fmus.build import build_fmu, validate

    path = build_fmu(Path(args.out), force=args.force)
    problems = validate(path)
    if problems:
        for p in problems:
            print(f"validation: {p}", file=sys.stderr)
        return 1
    print(f"{path}  (valid FMI 2.0 co-simulation FMU)")
    return 0


def _cmd_bus_load(args: argparse.Namespace) -> int:
    from bus.load import ScenarioReadError, bus_load_report

    try:
        text, fits = bus_load_report(args.scenario, as_json=args.json)
    except ScenarioReadError as exc:
        raise UserError(str(exc)) from None
    print(text)
    return 0 if fits else 1


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="wmr-cosim", description=__doc__)
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("build-fmu", help="build and validate DIR/WMRPlant.fmu")
    p.add_argument("--out", default="build", help="output directory (default: build)")
    p.add_argument("--force", action="store_true", help="rebuild even if sources are unchanged")
    p.set_defaults(func=_cmd_build_fmu)
    p = sub.add_parser("bus-load", help="worst-case CAN bus load of a scenario (exit 1 if over 50 %%)")
    p.add_argument("scenario", help="scenario TOML file")
    p.add_argument("--json", action="store_true", help="machine-readable output")
    p.set_defaults(func=_cmd_bus_load)
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = build_parser()
    args = ap.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UserError as exc:
        print(f"wmr-cosim: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
