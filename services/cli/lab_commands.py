"""The lab itself: `fixlab up`, `down`, `status`, `certs` (the supervisor is services/lab.py)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from protocol.keys import DEFAULT_PREFIX, DEFAULT_ROUTER_ENDPOINT, Keys
from services import lab, security
from services.cli.common import Subcommands, client_flags, command, endpoint_and_prefix
from services.client import NoRouter, alive_services, open_client


def cmd_up(args: argparse.Namespace) -> int:
    return lab.up(lab.fixlab_home(), compose_file=args.compose,
                  router_endpoint=args.router_endpoint, prefix=args.prefix,
                  timeout_s=args.timeout_s, secure=args.secure)


def cmd_down(args: argparse.Namespace) -> int:
    return lab.down(lab.fixlab_home(), grace_s=args.grace_s)


def cmd_status(args: argparse.Namespace) -> int:
    endpoint, prefix = endpoint_and_prefix(args)
    state = lab.LabState.load(lab.fixlab_home())
    compose_file = Path(state.compose_file if state else lab.default_compose_file())
    expected = list(lab.load_compose(compose_file)["services"])
    try:
        session = open_client(endpoint)
    except NoRouter:
        print(f"the lab is down: no Zenoh router answers at {endpoint}")
        return 1
    try:
        alive = alive_services(session, Keys(prefix))
    finally:
        session.close()
    pids = {s.name: s.pid for s in state.running()} if state else {}
    for name in [*expected, *sorted(alive - set(expected))]:
        pid = f"pid {pids[name]}" if name in pids else ""
        print(f"  {name:<16} {'alive' if name in alive else 'DOWN':<6} {pid}")
    up = sum(name in alive for name in expected)
    print(f"{up} of {len(expected)} services alive (liveliness at {endpoint}, prefix {prefix!r})")
    return 0 if up == len(expected) else 1


def cmd_certs(args: argparse.Namespace) -> int:
    out = args.out or security.default_certs_dir()
    try:
        written = security.make_certs(out, hosts=args.hosts, force=args.force)
        if args.uid is not None:
            security.give_service_keys(out, args.uid)
    except (security.CertError, OSError) as exc:
        print(f"fixlab certs: {exc}", file=sys.stderr)
        return 1
    print(f"wrote the lab CA and {len(security.IDENTITIES)} certificates to {out}: "
          + ", ".join(p.name for p in written if p.suffix == ".crt"))
    owner = "" if args.uid is None else f", the services' owned by uid {args.uid}"
    names = ", ".join((*security.ROUTER_HOSTS, *args.hosts))
    print(f"keys are mode 0600{owner}; the router's certificate names {names}")
    return 0


def add_commands(sub: Subcommands) -> None:
    up = command(sub, "up", "start the services compose.yaml lists, as local processes",
                 "fixlab up", "fixlab up --router-endpoint tcp/127.0.0.1:7448 --secure",
                 details="Each service runs in its own process, its output in "
                 "$FIXLAB_HOME/logs/<service>.log;\nit returns once every service's liveliness "
                 "token is seen. When the lab is up,\nit starts only the services that are not "
                 "running.")
    up.add_argument("--compose", type=Path,
                    help="compose file (default ./compose.yaml, else this checkout's)")
    up.add_argument("--router-endpoint", default=DEFAULT_ROUTER_ENDPOINT,
                    help=f"where the local router listens (default {DEFAULT_ROUTER_ENDPOINT})")
    up.add_argument("--prefix", default=DEFAULT_PREFIX,
                    help=f"key prefix of the services (default {DEFAULT_PREFIX})")
    up.add_argument("--timeout-s", type=float, default=lab.ALIVE_TIMEOUT_S,
                    help="how long to wait for every liveliness token, in s "
                         f"(default {lab.ALIVE_TIMEOUT_S:g})")
    up.add_argument("--secure", action="store_true",
                    help="every link mutual TLS, the router's access rules on (certificates "
                         "from $FIXLAB_HOME/certs, made if missing); the CLI connects as admin")
    up.set_defaults(run=cmd_up)

    certs = command(sub, "certs", "make the lab CA and a certificate per service and for "
                    "admin (the CLI), for `fixlab up --secure` and compose",
                    "fixlab certs", "fixlab certs --out certs --hosts lab-pc 192.168.1.20 "
                    "--uid 10001")
    certs.add_argument("--out", type=Path, help="folder (default $FIXLAB_HOME/certs)")
    certs.add_argument("--hosts", nargs="+", default=[], metavar="NAME",
                       help="more names or IP addresses clients dial the router by")
    certs.add_argument("--uid", type=int, help="give the services' keys to this user (compose's "
                       "containers run as 10001); admin's and the CA's stay yours")
    certs.add_argument("--force", action="store_true", help="replace existing certificates")
    certs.set_defaults(run=cmd_certs)

    down = command(sub, "down", "stop the lab (SIGTERM, then SIGKILL after a grace period)",
                   "fixlab down", "fixlab down --grace-s 1")
    down.add_argument("--grace-s", type=float, default=lab.STOP_GRACE_S,
                      help="how long each service has to exit after SIGTERM, in s "
                           f"(default {lab.STOP_GRACE_S:g})")
    down.set_defaults(run=cmd_down)

    status = command(sub, "status", "which services are alive (from liveliness)",
                     "fixlab status", "fixlab status --connect tcp/192.168.1.20:7447")
    client_flags(status)
    status.set_defaults(run=cmd_status)
