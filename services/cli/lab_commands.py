"""The lab itself: `fixlab up`, `down`, `status`, `certs` (the supervisor is services/lab.py)."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict
from pathlib import Path

from protocol.keys import DEFAULT_PREFIX, DEFAULT_ROUTER_ENDPOINT, KEY_TABLE, Keys, markdown_table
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


def cmd_view(args: argparse.Namespace) -> int:
    from protocol.config import ServiceConfig
    from services.view import view_main
    from services.view_core import ViewRates

    endpoint, prefix = endpoint_and_prefix(args)
    try:
        rates = ViewRates(field_hz=args.field_hz, field_scale=args.field_scale)
    except ValueError as exc:
        print(f"fixlab view: {exc}", file=sys.stderr)
        return 2
    try:
        session = open_client(endpoint)
    except NoRouter:
        print(f"fixlab view: the lab is down (no router at {endpoint}); start it with "
              "`fixlab up`", file=sys.stderr)
        return 2
    port = args.port or (8765 if args.foxglove else 9090)
    try:
        return view_main(session, Keys(prefix), foxglove=args.foxglove, port=port,
                         grpc_port=args.grpc_port, rates=rates, config=ServiceConfig(),
                         duration_s=args.duration_s, trace=args.trace)
    finally:
        session.close()


def cmd_keys(args: argparse.Namespace) -> int:
    prefix = args.prefix or DEFAULT_PREFIX
    if args.markdown:
        print(markdown_table(prefix), end="")
    elif args.json:
        print(json.dumps([{**asdict(spec), "key": f"{prefix}/{spec.suffix}"}
                          for spec in KEY_TABLE], indent=2))
    else:
        for spec in KEY_TABLE:
            print(f"{prefix}/{spec.suffix:<22} {spec.kind:<10} {spec.publisher:<16} -> "
                  + ", ".join(spec.subscribers))
    return 0


def add_commands(sub: Subcommands) -> None:
    from services.view_core import ViewRates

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

    keys = command(sub, "keys", "the lab's key space: each key, who publishes it and who "
                   "subscribes", "fixlab keys", "fixlab keys --markdown > keys.md",
                   details="From the one key table, protocol/keys.py (the README's table is "
                   "its --markdown).")
    keys.add_argument("--prefix", help=f"key prefix (default {DEFAULT_PREFIX})")
    form = keys.add_mutually_exclusive_group()
    form.add_argument("--markdown", action="store_true",
                      help="print the table as Markdown, as the README has it")
    form.add_argument("--json", action="store_true", help="print only the table, as JSON")
    keys.set_defaults(run=cmd_keys)

    view = command(sub, "view", "watch the running lab (or a replay) live in the browser",
                   "fixlab view", "fixlab view --prefix fixlab-replay",
                   "fixlab view --foxglove --port 8765",
                   details="Rerun's web viewer, served on 127.0.0.1 (open the URL it prints): "
                   "the camera field\nwith the matcher's window, the target found and the "
                   "+-FOV/2 frame; pan, reconstructed\ntarget and visual error against time; "
                   "focal length, loop timing, services alive.\nIt subscribes as a client of "
                   "its own and shows fewer fields than the lab sends\n(it says how many): it "
                   "never holds the loop back. --foxglove serves the same over\nFoxglove's "
                   "WebSocket protocol instead.")
    view.add_argument("--foxglove", action="store_true",
                      help="serve Foxglove's WebSocket protocol instead of Rerun's viewer")
    view.add_argument("--port", type=int, default=0,
                      help="the viewer's port on 127.0.0.1 (default 9090, --foxglove 8765)")
    view.add_argument("--grpc-port", type=int, default=9876,
                      help="the Rerun gRPC server's port on 127.0.0.1 (default 9876)")
    view.add_argument("--field-hz", type=float, default=ViewRates().field_hz,
                      help="camera fields shown a second, in Hz (default "
                           f"{ViewRates().field_hz:g}, of 59.94)")
    view.add_argument("--field-scale", type=int, default=ViewRates().field_scale,
                      help="fields shown this many times smaller each way (default "
                           f"{ViewRates().field_scale})")
    view.add_argument("--duration-s", type=float, default=float("inf"),
                      help="end after this long, in s (default: at Ctrl-C)")
    view.add_argument("--trace", action="store_true",
                      help="print a JSON line per shown field: its exposure and when shown "
                           "(epoch s)")
    client_flags(view)
    view.set_defaults(run=cmd_view)
