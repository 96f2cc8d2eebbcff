"""The lab itself: `fixlab up`, `down`, `status`, `certs`, `doctor` (the supervisor is
services/lab.py)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

from protocol.keys import DEFAULT_PREFIX, DEFAULT_ROUTER_ENDPOINT, KEY_TABLE, Keys, markdown_table
from services import lab, security
from services.cli.common import Subcommands, client_flags, command, endpoint_and_prefix
from services.client import NoRouter, alive_services, open_client


def cmd_up(args: argparse.Namespace) -> int:
    return lab.up(lab.fixlab_home(), compose_file=args.compose,
                  router_endpoint=args.router_endpoint, prefix=args.prefix,
                  timeout_s=args.timeout_s, secure=args.secure,
                  peer_links=not args.no_peer_links)


def cmd_down(args: argparse.Namespace) -> int:
    return lab.down(lab.fixlab_home(), grace_s=args.grace_s)


def cmd_status(args: argparse.Namespace) -> int:
    endpoint, prefix = endpoint_and_prefix(args)
    state = lab.LabState.load(lab.fixlab_home())
    compose_file = Path(state.compose_file if state else lab.default_compose_file())
    expected = list(lab.lab_services(lab.load_compose(compose_file)))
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
    viewer = "foxglove" if args.foxglove else "rerun" if args.rerun else "page"
    port = args.port or (8765 if args.foxglove else 9090)
    try:
        return view_main(session, Keys(prefix), viewer=viewer, port=port,
                         grpc_port=args.grpc_port, rates=rates, config=ServiceConfig(),
                         duration_s=args.duration_s, trace=args.trace)
    finally:
        session.close()


def _cost_ms(field_s: list[float]) -> dict[str, Any]:
    from services.world.core import percentile

    ms = [v * 1000.0 for v in field_s]
    return {"fields": len(ms), "median_ms": round(percentile(ms, 0.5), 2) if ms else None,
            "p99_ms": round(percentile(ms, 0.99), 2) if ms else None}


def doctor_report(config_path: Path | None, fields: int, timeout_s: float) -> dict[str, Any]:
    """What `fixlab doctor` says: SAPIEN's device (or why none), what a field costs with the
    live lab's and the virtual runner's settings (sim.render_cost, cached a day), and the
    renderer each will use (the live one by services.world.core.choose_renderer)."""
    from protocol.config import load_config
    from services.world import LIVE_SHADER
    from services.world.core import choose_renderer
    from sim.render_cost import exposure_samples, field_costs_s, probe_sapien_cached
    from sim.renderers import virtual_sapien
    from sim.world import SimWorld

    config = load_config(config_path)
    settings = config.world
    exposure_s = min(settings.exposure_s, 1.0 / settings.field_rate_hz)
    world = SimWorld(settings, config.optics)
    projection_s = field_costs_s(world.renderer, exposure_samples(world.scene, exposure_s),
                                 world.intrinsics, max(fields, 20))
    common = {"exposure_s": exposure_s, "focal_mm": settings.focal_mm, "timeout_s": timeout_s}
    live, live_from = probe_sapien_cached(fields, now_s=time.time(), shader=LIVE_SHADER,
                                          **common)
    chosen = virtual_sapien(config.vision.search_margin_deg)
    virtual, virtual_from = (live, live_from) if not live.device else probe_sapien_cached(
        fields, now_s=time.time(), shader=chosen.shader, blur_step_px=chosen.blur_step_px,
        window_margin_deg=chosen.window_margin_deg, **common)
    try:
        choice: dict[str, Any] = choose_renderer(
            settings.renderer, field_rate_hz=settings.field_rate_hz, projection_s=projection_s,
            sapien=live).details()
    except ValueError as exc:  # RendererRefused: world.renderer = sapien cannot run here
        choice = {"renderer": None, "renderer_reason": f"the world would not start: {exc}"}

    def sapien_cost(cost: Any, measured: str) -> dict[str, Any]:
        return {"shader": cost.shader, "sub_steps": cost.sub_steps, "renders": cost.renders,
                "blur_step_px": cost.blur_step_px, "window_margin_deg": cost.window_margin_deg,
                "first_render_s": round(cost.first_render_s, 2),
                "timed_out_s": cost.timed_out_s, "measured": measured, **_cost_ms(cost.field_s)}

    return {
        "sapien": {"device": live.device, "detail": live.detail},
        "settings": {"focal_mm": settings.focal_mm, "exposure_s": exposure_s,
                     "pan_rate_dps": 30.0, "width_px": config.optics.width_px,
                     "height_px": config.optics.height_px,
                     "field_rate_hz": settings.field_rate_hz},
        "projection": _cost_ms(projection_s),
        "live": {"asked": settings.renderer, **choice,
                 "sapien_cost": sapien_cost(live, live_from) if live.device else None},
        "virtual": {"default": "projection",
                    "sapien": "available with --renderer sapien" if live.device
                    else f"unavailable: {live.detail}",
                    "sapien_cost": sapien_cost(virtual, virtual_from) if live.device else None},
    }


def cmd_doctor(args: argparse.Namespace) -> int:
    if args.fresh:
        from sim.render_cost import probe_cache_path

        probe_cache_path().unlink(missing_ok=True)
    report = doctor_report(args.config, args.fields, args.timeout_s)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0

    def cost(c: dict[str, Any]) -> str:
        if not c["fields"]:
            return "no field measured"
        return f"median {c['median_ms']:.1f} ms, p99 {c['p99_ms']:.1f} ms ({c['fields']} fields)"

    def sapien_line(c: dict[str, Any]) -> str:
        if c["timed_out_s"] and not c["fields"]:
            return f"no field within {c['timed_out_s']:g} s (its first render compiles shaders)"
        window = ("the whole field" if c["window_margin_deg"] is None
                  else f"a window +-{c['window_margin_deg']:g} deg about the plate")
        return (f"{cost(c)}; {c['shader']} shader, {c['renders']} of {c['sub_steps']} sub-steps "
                f"rendered, {window}; first render {c['first_render_s']:.1f} s ({c['measured']}"
                + (f"; stopped at the {c['timed_out_s']:g} s timeout)" if c["timed_out_s"]
                   else ")"))

    s, live, virtual = report["settings"], report["live"], report["virtual"]
    device = report["sapien"]
    print("SAPIEN's renderer: " + (f"yes, on {device['detail']}" if device["device"]
                                   else f"no: {device['detail']}"))
    print(f"a field: {s['width_px']}x{s['height_px']} px, {s['exposure_s'] * 1000:.1f} ms "
          f"exposure, {s['focal_mm']:g} mm, the head panning at {s['pan_rate_dps']:g} deg/s")
    print(f"  projection renderer:     {cost(report['projection'])}")
    if live["sapien_cost"]:
        print(f"  SAPIEN, live settings:   {sapien_line(live['sapien_cost'])}")
        print(f"  SAPIEN, virtual runner:  {sapien_line(virtual['sapien_cost'])}")
    print(f"live lab (world.renderer = {live['asked']}): {live['renderer'] or 'none'}: "
          f"{live['renderer_reason']}")
    print(f"virtual runner: projection unless --renderer sapien (SAPIEN: {virtual['sapien']})")
    return 0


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
    up.add_argument("--no-peer-links", action="store_true",
                    help="every link through the router (by default world, vision and the "
                         "head controller of a plain lab link to each other directly, as "
                         "Zenoh peers: shorter hops)")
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

    doctor = command(sub, "doctor", "which renderer this machine has, what a field costs "
                     "with it, and which the live lab and the virtual runner use",
                     "fixlab doctor", "fixlab doctor --json", "fixlab doctor --fresh",
                     details="SAPIEN's renderer is measured in a child process (sim/render_cost.py)"
                     "; the figure is\nkept a day in ~/.cache/fixlab/sapien-probe.json per "
                     "setting. The live lab's\nchoice is services.world.core.choose_renderer's "
                     "on these measurements.")
    doctor.add_argument("--config", type=Path, help="the lab's configuration TOML (default: "
                        "the defaults)")
    doctor.add_argument("--fields", type=int, default=20,
                        help="fields measured per renderer and setting (default 20)")
    doctor.add_argument("--timeout-s", type=float, default=180.0,
                        help="how long SAPIEN's probe may take, its first render included, in "
                             "s (default 180)")
    doctor.add_argument("--fresh", action="store_true", help="measure again (drop the cache)")
    doctor.add_argument("--json", action="store_true", help="print only JSON")
    doctor.set_defaults(run=cmd_doctor)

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
                   "fixlab view", "fixlab view --prefix fixlab-replay", "fixlab view --rerun",
                   "fixlab view --foxglove --port 8765",
                   details="A page of its own, served on 127.0.0.1 (open the URL it prints): "
                   "the camera field\nwith the matcher's window, the target found and the "
                   "+-FOV/2 frame; pan, reconstructed\ntarget and visual error against time; "
                   "focal length, loop timing, services alive;\nthe delay from the field's "
                   "exposure to the browser. It subscribes as a client of\nits own and shows "
                   "fewer fields than the lab sends (it says how many): it never\nholds the "
                   "loop back. The page draws with canvas 2D, so a browser without a GPU\n"
                   "keeps up; --rerun shows the same in Rerun's web viewer (WebGL: for a "
                   "machine\nwith a GPU), --foxglove over Foxglove's WebSocket protocol.")
    viewer = view.add_mutually_exclusive_group()
    viewer.add_argument("--rerun", action="store_true",
                        help="Rerun's web viewer instead of the page (WebGL: on a machine "
                             "without a GPU it falls minutes behind)")
    viewer.add_argument("--foxglove", action="store_true",
                        help="serve Foxglove's WebSocket protocol instead of the page")
    view.add_argument("--port", type=int, default=0,
                      help="the TCP port on 127.0.0.1 of the page (default 9090), of Rerun's "
                           "viewer with --rerun (9090), of the WebSocket with --foxglove "
                           "(8765)")
    view.add_argument("--grpc-port", type=int, default=9876,
                      help="with --rerun: the TCP port on 127.0.0.1 of Rerun's gRPC server "
                           "(default 9876)")
    view.add_argument("--field-hz", type=float, default=ViewRates().field_hz,
                      help="camera fields shown a second, in Hz (default "
                           f"{ViewRates().field_hz:g}, of 59.94)")
    view.add_argument("--field-scale", type=int, default=ViewRates().field_scale,
                      help="fields shown this many times smaller each way, a factor "
                           f"(default {ViewRates().field_scale})")
    view.add_argument("--duration-s", type=float, default=float("inf"),
                      help="end after this long, in s (default: at Ctrl-C)")
    view.add_argument("--trace", action="store_true",
                      help="print a JSON line per shown field: its exposure and when shown "
                           "(epoch s)")
    client_flags(view)
    view.set_defaults(run=cmd_view)
