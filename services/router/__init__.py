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
from services import security
from services.runner import ServiceContext, run_service, service_main, service_parser

NAME = "router"


def main(config: ServiceConfig, log: logging.Logger) -> int:
    """Serve as the lab's router until SIGTERM/SIGINT."""
    if not config.listen:
        config = msgspec.structs.replace(config, listen=(DEFAULT_ROUTER_ENDPOINT,))

    def setup(context: ServiceContext) -> None:
        context.log.info("router listening on %s (multicast scouting off)",
                         ", ".join(config.listen))
        if config.tls_dir:
            rules = security.access_control(config.prefix)["rules"]
            context.log.info("mutual TLS (certificates in %s), access control on: default "
                             "deny, %d allow rules", config.tls_dir, len(rules))
            if unowned := security.unowned_keys():  # denied to everyone: say so
                context.log.warning("no owner in services/security.py for %s: nobody may "
                                    "publish or serve them", ", ".join(unowned))

    return run_service(NAME, config, setup, mode="router", log=log)


def _zenohd_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--no-multicast-scouting", action="store_true",
                        help="accepted for zenohd compatibility; scouting is always off")


def parser() -> argparse.ArgumentParser:
    return service_parser(NAME, __doc__ or "", _zenohd_flags)


def cli(argv: Sequence[str] | None = None) -> int:
    return service_main(parser(), argv, main)
