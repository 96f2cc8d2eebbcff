"""`fixlab`: the lab's command line.

    fixlab up | down | status              start, stop and look at the lab
    fixlab bounds / fixlab zoom            what can be tracked, and at which zoom
    fixlab service NAME [flags]            run one service in the foreground
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from types import ModuleType

import msgspec

from protocol.codec import DecodeError, decode, to_builtins
from protocol.config import ServiceConfig
from protocol.keys import DEFAULT_PREFIX, DEFAULT_ROUTER_ENDPOINT, Keys
from protocol.messages import BoundsReply, ErrorReply, ZoomReply
from services import lab
from services.analysis.core import AnalysisCore, QueryError
from services.client import AliveWatcher, NoRouter, alive_services, open_client, query


def service_modules() -> dict[str, ModuleType]:
    """Every service `fixlab service NAME` can run: a module with `parser()` and `cli(argv)`."""
    from services import analysis, router, world

    return {"router": router, "analysis": analysis, "world": world}


# --- up / down / status -------------------------------------------------------------------


def cmd_up(args: argparse.Namespace) -> int:
    home = lab.fixlab_home()
    state = lab.LabState.load(home)
    if state and state.running():
        running = ", ".join(s.name for s in state.running())
        print(f"the lab is already up ({running}; router {state.router_endpoint}). "
              "`fixlab status` shows it, `fixlab down` stops it.")
        return 0
    compose_file = Path(args.compose or lab.default_compose_file())
    plan = lab.plan_local_services(lab.load_compose(compose_file), home=home,
                                   router_endpoint=args.router_endpoint)
    try:
        open_client(args.router_endpoint).close()
    except NoRouter:
        pass
    else:
        raise lab.LabError(f"a Zenoh router already answers at {args.router_endpoint} (another "
                           "lab?): stop it, or give --router-endpoint another port")
    keys = Keys(args.prefix)
    state = lab.LabState(router_endpoint=args.router_endpoint, prefix=args.prefix,
                         compose_file=str(compose_file),
                         started_at=time.strftime("%Y-%m-%dT%H:%M:%S%z"))
    t0 = time.monotonic()
    deadline = t0 + args.timeout_s
    print(f"starting {len(plan)} services from {compose_file} (logs in {home / 'logs'})")
    try:
        router, rest = plan[0], plan[1:]
        state.services.append(lab.start_process(router))
        state.save(home)
        session = open_client(args.router_endpoint, timeout_s=args.timeout_s)
    except NoRouter:
        return _abort_up(state, home, f"the router did not answer at {args.router_endpoint} "
                         f"within {args.timeout_s:g} s", [plan[0].name])
    try:
        watcher = AliveWatcher(session, keys)
        for service in rest:
            state.services.append(lab.start_process(service))
            state.save(home)
        names = [service.name for service in plan]
        missing = set(names)
        while missing and time.monotonic() < deadline:
            missing = watcher.wait_for(names, min(0.2, max(0.0, deadline - time.monotonic())))
            exited = [s for s in state.services if s.process() is None and s.name in missing]
            if exited:
                return _abort_up(state, home, "exited during start-up", [s.name for s in exited])
        watcher.close()
    finally:
        session.close()
    if missing:
        return _abort_up(state, home, f"no liveliness token within {args.timeout_s:g} s",
                         sorted(missing))
    elapsed = time.monotonic() - t0
    for started in state.services:
        print(f"  {started.name:<16} alive  pid {started.pid:<8} log {started.log_path}")
    print(f"lab up: {len(names)} services alive in {elapsed:.2f} s; router "
          f"{args.router_endpoint}, prefix {args.prefix!r}")
    return 0


def _abort_up(state: lab.LabState, home: Path, why: str, culprits: list[str]) -> int:
    print(f"fixlab up failed: {', '.join(culprits)}: {why}", file=sys.stderr)
    for service in state.services:
        if service.name in culprits:
            print(f"--- last lines of {service.log_path}:\n{lab.tail(service.log_path)}",
                  file=sys.stderr)
    outcome = lab.stop_processes(reversed(state.services))
    lab.LabState.path(home).unlink(missing_ok=True)
    print("stopped the rest: " + ", ".join(f"{n} {o}" for n, o in outcome.items()),
          file=sys.stderr)
    return 1


def cmd_down(args: argparse.Namespace) -> int:
    home = lab.fixlab_home()
    state = lab.LabState.load(home)
    if state is None or not state.running():
        lab.LabState.path(home).unlink(missing_ok=True)
        print("the lab is not up: nothing to stop")
        return 0
    outcome = lab.stop_processes(reversed(state.services), grace_s=args.grace_s)
    lab.LabState.path(home).unlink(missing_ok=True)
    for name, how in outcome.items():
        print(f"  {name:<16} {how}")
    print("lab down")
    return 0


def _endpoint_and_prefix(args: argparse.Namespace) -> tuple[str, str]:
    state = lab.LabState.load(lab.fixlab_home())
    endpoint = args.connect or (state.router_endpoint if state else DEFAULT_ROUTER_ENDPOINT)
    prefix = args.prefix or (state.prefix if state else DEFAULT_PREFIX)
    return endpoint, prefix


def cmd_status(args: argparse.Namespace) -> int:
    endpoint, prefix = _endpoint_and_prefix(args)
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


# --- bounds / zoom ------------------------------------------------------------------------


def _ask(args: argparse.Namespace, what: str, params: dict[str, str],
         reply_type: type[BoundsReply] | type[ZoomReply]) -> tuple[msgspec.Struct, str]:
    """Ask the running lab; compute locally when none answers. Returns (reply, where)."""
    endpoint, prefix = _endpoint_and_prefix(args)
    keys = Keys(prefix)
    key = keys.analysis_bounds if what == "bounds" else keys.analysis_zoom
    if not args.local:
        try:
            session = open_client(endpoint)
        except NoRouter:
            pass
        else:
            try:
                selector = key + "?" + ";".join(f"{k}={v}" for k, v in params.items())
                answers = query(session, selector, timeout_s=args.timeout_s)
            finally:
                session.close()
            for answer in answers:
                if answer.error is not None:
                    raise QueryError(_error_text(answer.error))
                assert answer.ok is not None
                return decode(answer.ok, reply_type), f"from the running lab at {endpoint}"
    core = AnalysisCore(ServiceConfig().model, ServiceConfig().optics)
    answer_locally = core.bounds if what == "bounds" else core.zoom
    reason = "--local" if args.local else f"no analysis service answered at {endpoint}"
    return answer_locally(params, stamp_s=time.monotonic(), seq=0), f"computed locally ({reason})"


def _error_text(payload: bytes) -> str:
    try:
        return decode(payload, ErrorReply).error
    except DecodeError:
        return payload.decode(errors="replace")


def _params(args: argparse.Namespace, names: Sequence[str]) -> dict[str, str]:
    return {n: repr(getattr(args, n)) for n in names if getattr(args, n) is not None}


def _print_reply(reply: msgspec.Struct, where: str, rows: list[tuple[str, str, str]],
                 as_json: bool) -> None:
    if as_json:
        print(json.dumps({"source": where, **to_builtins(reply)}, indent=2))
        return
    for label, value, unit in rows:
        print(f"  {label:<28} {value} {unit}".rstrip())
    print(f"  ({where}; model: {reply.model.source})")  # type: ignore[attr-defined]


def cmd_bounds(args: argparse.Namespace) -> int:
    params = _params(args, ["focal_mm", "freq_hz", "velocity_dps", "margin"])
    reply, where = _ask(args, "bounds", params, BoundsReply)
    assert isinstance(reply, BoundsReply)
    rows = [("focal length", f"{reply.focal_mm:g}", "mm"),
            ("field of view", f"{reply.fov_deg:.3f}", "deg"),
            (f"limit ({reply.margin:g} x FOV/2)", f"{reply.limit_deg:.3f}", "deg")]
    if reply.motion == "sinusoid":
        print(f"sinusoid at {reply.freq_hz:g} Hz, {reply.focal_mm:g} mm:")
        rows += [("camera gain |G|", f"{reply.gain:.4f}", ""),
                 ("camera phase", f"{reply.phase_deg:.2f}", "deg"),
                 ("visual error / amplitude", f"{reply.error_per_amplitude:.4f}", ""),
                 ("max amplitude", f"{reply.max_amplitude_deg:.3f}", "deg")]
    else:
        print(f"constant velocity {reply.velocity_dps:g} deg/s, {reply.focal_mm:g} mm:")
        rows += [("steady-state visual error", f"{reply.predicted_error_deg:.3f}", "deg"),
                 ("max velocity", f"{reply.max_velocity_dps:.2f}", "deg/s"),
                 ("trackable", "yes" if reply.trackable else "NO", "")]
    _print_reply(reply, where, rows, args.json)
    return 0


def cmd_zoom(args: argparse.Namespace) -> int:
    params = _params(args, ["amplitude_deg", "freq_hz", "velocity_dps", "margin"])
    reply, where = _ask(args, "zoom", params, ZoomReply)
    assert isinstance(reply, ZoomReply)
    if reply.motion == "sinusoid":
        print(f"zoom for a {reply.amplitude_deg:g} deg sinusoid at {reply.freq_hz:g} Hz:")
    else:
        print(f"zoom for a constant velocity of {reply.velocity_dps:g} deg/s:")
    rows = [("focal length", f"{reply.focal_mm:.2f}",
             "mm (the lens's longest)" if reply.lens_limited else "mm"),
            ("field of view", f"{reply.fov_deg:.3f}", "deg"),
            ("predicted visual error", f"{reply.predicted_error_deg:.3f}", "deg"),
            (f"limit ({reply.margin:g} x FOV/2)", f"{reply.limit_deg:.3f}", "deg")]
    _print_reply(reply, where, rows, args.json)
    return 0


# --- the parser -------------------------------------------------------------------------


def _client_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--connect", metavar="ENDPOINT",
                        help="router endpoint (default: the running lab's, else "
                             f"{DEFAULT_ROUTER_ENDPOINT})")
    parser.add_argument("--prefix", help=f"key prefix (default {DEFAULT_PREFIX})")


def _query_flags(parser: argparse.ArgumentParser) -> None:
    _client_flags(parser)
    parser.add_argument("--margin", type=float, help="fraction of FOV/2 to stay within (0, 1]")
    parser.add_argument("--local", action="store_true",
                        help="compute here with the paper's model; do not ask the lab")
    parser.add_argument("--timeout-s", type=float, default=2.0, help="query timeout")
    parser.add_argument("--json", action="store_true", help="print the reply as JSON")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="fixlab", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    up = sub.add_parser("up", help="start the services compose.yaml lists, as local processes")
    up.add_argument("--compose", type=Path, help="compose file (default ./compose.yaml)")
    up.add_argument("--router-endpoint", default=DEFAULT_ROUTER_ENDPOINT,
                    help=f"where the local router listens (default {DEFAULT_ROUTER_ENDPOINT})")
    up.add_argument("--prefix", default=DEFAULT_PREFIX, help="key prefix of the services")
    up.add_argument("--timeout-s", type=float, default=lab.ALIVE_TIMEOUT_S,
                    help="how long to wait for every liveliness token")
    up.set_defaults(run=cmd_up)

    down = sub.add_parser("down", help="stop the lab (SIGTERM, then SIGKILL after a grace period)")
    down.add_argument("--grace-s", type=float, default=lab.STOP_GRACE_S)
    down.set_defaults(run=cmd_down)

    status = sub.add_parser("status", help="which services are alive (from liveliness)")
    _client_flags(status)
    status.set_defaults(run=cmd_status)

    bounds = sub.add_parser("bounds", help="what is trackable at a focal length")
    bounds.add_argument("--focal-mm", type=float, required=True)
    motion = bounds.add_mutually_exclusive_group(required=True)
    motion.add_argument("--freq-hz", type=float, help="sinusoid frequency")
    motion.add_argument("--velocity-dps", type=float, help="constant velocity")
    _query_flags(bounds)
    bounds.set_defaults(run=cmd_bounds)

    zoom = sub.add_parser("zoom", help="the longest focal length that keeps a motion in view")
    zoom.add_argument("--amplitude-deg", type=float, help="sinusoid amplitude (with --freq-hz)")
    zmotion = zoom.add_mutually_exclusive_group(required=True)
    zmotion.add_argument("--freq-hz", type=float, help="sinusoid frequency")
    zmotion.add_argument("--velocity-dps", type=float, help="constant velocity")
    _query_flags(zoom)
    zoom.set_defaults(run=cmd_zoom)

    service = sub.add_parser("service", help="run one service in the foreground",
                             add_help=False)
    service.add_argument("name", choices=sorted(service_modules()))
    service.add_argument("service_args", nargs=argparse.REMAINDER)
    service.set_defaults(run=None)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "service":
        service_code: int = service_modules()[args.name].cli(args.service_args)
        return service_code
    try:
        code: int = args.run(args)
        return code
    except QueryError as exc:
        print(f"fixlab {args.command}: {exc}", file=sys.stderr)
        return 2
    except lab.LabError as exc:
        print(f"fixlab {args.command}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
