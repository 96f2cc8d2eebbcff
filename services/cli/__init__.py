"""`fixlab`: the lab's command line.

    fixlab up | down | status | certs      start, stop and look at the lab
    fixlab bounds | zoom | run             what can be tracked, and one experiment
    fixlab sessions | analyze | replay | repair   the recorded sessions
    fixlab campaign | validate             the paper's tables, and the bounds checked
    fixlab service NAME [flags]            run one service in the foreground
"""

# One module per command group, each with `add_commands(sub)` registering its subcommands
# (and the function each one runs): a new command goes in its group's module, a new group in
# a new module listed in GROUPS.

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
from collections.abc import Sequence
from types import ModuleType

from services import lab, security
from services.cli import experiment, lab_commands, sessions, studies
from services.cli.common import command
from services.params import QueryError

GROUPS: tuple[ModuleType, ...] = (lab_commands, experiment, sessions, studies)


# Every service `fixlab service NAME` can run: a module with `parser()` and `cli(argv)`,
# imported only when it runs (the world's SAPIEN and the analysis's SciPy take seconds).
SERVICE_MODULES: dict[str, str] = {
    "router": "services.router", "analysis": "services.analysis_service",
    "world": "services.world",
    "vision": "services.vision", "head-controller": "services.head",
    "target-robot": "services.target_robot", "recorder": "services.recorder",
    "zoom-controller": "services.zoom_control"}


def service_module(name: str) -> ModuleType:
    return importlib.import_module(SERVICE_MODULES[name])


def service_modules() -> dict[str, ModuleType]:
    """Every service's module, imported."""
    return {name: service_module(name) for name in SERVICE_MODULES}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fixlab", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for group in GROUPS:
        group.add_commands(sub)
    service = command(sub, "service", "run one service in the foreground",
                      "fixlab service analysis --connect tcp/127.0.0.1:7447",
                      "fixlab service world --help", add_help=False,
                      details="What `fixlab up` and compose run for each service; the "
                      "service's own flags follow\nits name.")
    service.add_argument("name", choices=sorted(SERVICE_MODULES), help="the service")
    service.add_argument("service_args", nargs=argparse.REMAINDER,
                         help="the service's flags (`fixlab service NAME --help` lists them)")
    service.set_defaults(run=None)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """The `fixlab` command; its exit code."""
    try:
        try:
            return _main(argv)
        finally:
            sys.stdout.flush()  # so that a closed pipe shows here, not at interpreter exit
    except BrokenPipeError:
        # The reader went away (`fixlab sessions --json | head`): end quietly, as cat does;
        # what is still buffered goes to /dev/null when Python flushes at exit.
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 128 + signal.SIGPIPE


def _main(argv: Sequence[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "service":
        service_code: int = service_module(args.name).cli(args.service_args)
        return service_code
    try:
        code: int = args.run(args)
        return code
    except QueryError as exc:
        print(f"fixlab {args.command}: {exc}", file=sys.stderr)
        return 2
    except (lab.LabError, security.CertError) as exc:
        print(f"fixlab {args.command}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
