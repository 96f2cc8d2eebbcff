"""The lab's Zenoh router: a router-mode session of eclipse-zenoh (no zenohd binary here).

It takes zenohd's flags (`--listen`, `--no-multicast-scouting`, and `--connect` for links to
other routers: a lab across hosts, each host's services on their own router), so compose and
`fixlab up` run the same command.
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
    if itself := set(config.router_connect) & set(config.listen):
        log.warning("not linking to %s: the router listens there itself", ", ".join(itself))
        config = msgspec.structs.replace(config, router_connect=tuple(
            e for e in config.router_connect if e not in itself))

    def setup(context: ServiceContext) -> None:
        context.log.info("router listening on %s (multicast scouting off)%s",
                         ", ".join(config.listen),
                         f"; linked to the routers at {', '.join(config.router_connect)}"
                         if config.router_connect else "")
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
    # A router's --connect names other routers: only those given here, never the services'
    # default router endpoint (config.connect), which would link a lab to whatever runs there.
    flags = parser()
    routers = tuple(flags.parse_known_args(argv)[0].connect or ())
    return service_main(flags, argv, lambda config, log: main(
        msgspec.structs.replace(config, router_connect=routers or config.router_connect), log))
