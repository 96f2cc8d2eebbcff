"""The lab's Zenoh router: a router-mode session of eclipse-zenoh (no zenohd binary here).

Compose runs the `eclipse/zenoh` image instead; this module takes the zenohd flags that
compose.yaml gives it (`--listen`, `--no-multicast-scouting`), so `fixlab up` runs the same
command as a local process.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence

import msgspec

from protocol.config import ServiceConfig
from protocol.keys import DEFAULT_ROUTER_ENDPOINT
from services.runner import ServiceContext, run_service, service_main, service_parser

NAME = "router"


def main(config: ServiceConfig, log: logging.Logger) -> int:
    """Serve as the lab's router until SIGTERM/SIGINT."""
    if not config.listen:
        config = msgspec.structs.replace(config, listen=(DEFAULT_ROUTER_ENDPOINT,))

    def setup(context: ServiceContext) -> None:
        context.log.info("router listening on %s (multicast scouting off)",
                         ", ".join(config.listen))

    return run_service(NAME, config, setup, mode="router", log=log)


def _zenohd_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--no-multicast-scouting", action="store_true",
                        help="accepted for zenohd compatibility; scouting is always off")


def parser() -> argparse.ArgumentParser:
    return service_parser(NAME, __doc__ or "", _zenohd_flags)


def cli(argv: Sequence[str] | None = None) -> int:
    return service_main(parser(), argv, main)
