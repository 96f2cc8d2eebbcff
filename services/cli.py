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
import zenoh

from protocol.codec import decode, to_builtins
from protocol.config import ServiceConfig
from protocol.keys import DEFAULT_PREFIX, DEFAULT_ROUTER_ENDPOINT, Keys
from protocol.messages import BoundsReply, ZoomReply
from services import campaign as campaigns
from services import lab, security
from services.analysis.core import AnalysisCore, QueryError
from services.client import (
    AliveWatcher,
    NoRouter,
    alive_services,
    error_text,
    open_client,
    query,
)


def service_modules() -> dict[str, ModuleType]:
    """Every service `fixlab service NAME` can run: a module with `parser()` and `cli(argv)`."""
    from services import analysis, head, recorder, router, target_robot, vision, world

    return {"router": router, "analysis": analysis, "world": world, "vision": vision,
            "head-controller": head, "target-robot": target_robot, "recorder": recorder}


# --- up / down / status -------------------------------------------------------------------


def cmd_up(args: argparse.Namespace) -> int:
    home = lab.fixlab_home()
    state = lab.LabState.load(home)
    if state and state.running():
        return _bring_back(state, home, args.timeout_s)
    endpoint, certs = _secure_endpoint(args.router_endpoint, args.secure)
    compose_file = Path(args.compose or lab.default_compose_file())
    plan = lab.plan_local_services(lab.load_compose(compose_file), home=home,
                                   router_endpoint=endpoint, certs=certs)
    for probe in dict.fromkeys((endpoint, "tcp/" + endpoint.split("/", 1)[1])):
        try:
            open_client(probe).close()
        except NoRouter:
            continue
        raise lab.LabError(f"a Zenoh router already answers at {endpoint} (another "
                           "lab?): stop it, or give --router-endpoint another port")
    state = lab.LabState(router_endpoint=endpoint, prefix=args.prefix,
                         compose_file=str(compose_file),
                         started_at=time.strftime("%Y-%m-%dT%H:%M:%S%z"), secure=args.secure)
    t0 = time.monotonic()
    print(f"starting {len(plan)} services from {compose_file} (logs in {home / 'logs'})")
    try:
        state.services.append(lab.start_process(plan[0]))  # the router, first
        state.save(home)
        session = open_client(endpoint, timeout_s=args.timeout_s)
    except NoRouter:
        return _abort_up(state, home, f"the router did not answer at {endpoint} "
                         f"within {args.timeout_s:g} s", [plan[0].name], state.services)
    try:
        failed = _start_and_wait(state, home, plan[1:], session, t0 + args.timeout_s,
                                 wait_also=[plan[0].name])
    finally:
        session.close()
    if failed:
        return _abort_up(state, home, *failed, state.services)
    for started in state.services:
        print(f"  {started.name:<16} alive  pid {started.pid:<8} log {started.log_path}")
    print(f"lab up: {len(plan)} services alive in {time.monotonic() - t0:.2f} s; router "
          f"{endpoint}, prefix {args.prefix!r}"
          + (f"; mutual TLS and access control, certificates in {certs}" if certs else ""))
    return 0


def _secure_endpoint(endpoint: str, secure: bool) -> tuple[str, Path | None]:
    """The router endpoint and certificate folder of `fixlab up [--secure]`: a secure lab
    listens on tls/ (its certificates are made in $FIXLAB_HOME/certs if missing)."""
    if not secure:
        if endpoint.startswith("tls/"):
            raise lab.LabError("a tls/ router endpoint is for `fixlab up --secure`")
        return endpoint, None
    endpoint = "tls/" + endpoint.split("/", 1)[1]
    certs = security.default_certs_dir()
    missing = [name for name in security.IDENTITIES
               if security.Identity.in_folder(certs, name).missing()]
    if len(missing) == len(security.IDENTITIES) and not (certs / "ca.crt").exists():
        security.make_certs(certs)
        print(f"made the lab CA and {len(security.IDENTITIES)} certificates in {certs}")
    elif missing:
        raise lab.LabError(f"{certs} lacks certificates for {', '.join(missing)}: "
                           f"`fixlab certs --out {certs} --force` makes a new set")
    return endpoint, certs


def _bring_back(state: lab.LabState, home: Path, timeout_s: float) -> int:
    """The lab is up: start only the services of its compose file that are not running."""
    running = {s.name for s in state.running()}
    plan = lab.plan_local_services(lab.load_compose(Path(state.compose_file)), home=home,
                                   router_endpoint=state.router_endpoint,
                                   certs=_secure_endpoint(state.router_endpoint,
                                                          state.secure)[1])
    missing = [s for s in plan if s.name not in running]
    if not missing:
        print(f"the lab is already up ({', '.join(sorted(running))}; router "
              f"{state.router_endpoint}). `fixlab status` shows it, `fixlab down` stops it.")
        return 0
    if plan[0] in missing:
        raise lab.LabError("the router of the running lab is gone: `fixlab down`, then "
                           "`fixlab up`")
    print(f"the lab is up; starting what is missing: {', '.join(s.name for s in missing)}")
    state.services = [s for s in state.services if s.name in running]
    before = list(state.services)
    t0 = time.monotonic()
    session = open_client(state.router_endpoint, timeout_s=timeout_s)
    try:
        failed = _start_and_wait(state, home, missing, session, t0 + timeout_s)
    finally:
        session.close()
    if failed:
        return _abort_up(state, home, *failed, [s for s in state.services if s not in before],
                         keep_state=True)
    print(f"back up in {time.monotonic() - t0:.2f} s: {', '.join(s.name for s in missing)}")
    return 0


def _start_and_wait(state: lab.LabState, home: Path, services: list[lab.LocalService],
                    session: zenoh.Session, deadline: float, wait_also: Sequence[str] = ()
                    ) -> tuple[str, list[str]] | None:
    """Start services and wait for their liveliness tokens; (why, which) if some failed."""
    watcher = AliveWatcher(session, Keys(state.prefix))
    try:
        for service in services:
            state.services.append(lab.start_process(service))
            state.save(home)
        names = [*wait_also, *(service.name for service in services)]
        missing = set(names)
        while missing and time.monotonic() < deadline:
            missing = watcher.wait_for(names, min(0.2, max(0.0, deadline - time.monotonic())))
            exited = [s.name for s in state.services if s.process() is None and s.name in missing]
            if exited:
                return "exited during start-up", exited
    finally:
        watcher.close()
    if missing:
        return "no liveliness token within the time allowed", sorted(missing)
    return None


def _abort_up(state: lab.LabState, home: Path, why: str, culprits: list[str],
              to_stop: Sequence[lab.RunningService], *, keep_state: bool = False) -> int:
    print(f"fixlab up failed: {', '.join(culprits)}: {why}", file=sys.stderr)
    for service in state.services:
        if service.name in culprits:
            print(f"--- last lines of {service.log_path}:\n{lab.tail(service.log_path)}",
                  file=sys.stderr)
    outcome = lab.stop_processes(list(reversed(to_stop)))
    if keep_state:
        state.services = [s for s in state.services if s not in to_stop]
        state.save(home)
    else:
        lab.LabState.path(home).unlink(missing_ok=True)
    print("stopped: " + ", ".join(f"{n} {o}" for n, o in outcome.items()), file=sys.stderr)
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
                    raise QueryError(error_text(answer.error))
                assert answer.ok is not None
                return decode(answer.ok, reply_type), f"from the running lab at {endpoint}"
    defaults = ServiceConfig()
    core = AnalysisCore(defaults.model, defaults.optics)
    answer_locally = core.bounds if what == "bounds" else core.zoom
    reason = "--local" if args.local else f"no analysis service answered at {endpoint}"
    return answer_locally(params, stamp_s=time.monotonic(), seq=0), f"computed locally ({reason})"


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
        title = f"sinusoid at {reply.freq_hz:g} Hz, {reply.focal_mm:g} mm:"
        rows += [("camera gain |G|", f"{reply.gain:.4f}", ""),
                 ("camera phase", f"{reply.phase_deg:.2f}", "deg"),
                 ("visual error / amplitude", f"{reply.error_per_amplitude:.4f}", ""),
                 ("max amplitude", f"{reply.max_amplitude_deg:.3f}", "deg")]
    else:
        title = f"constant velocity {reply.velocity_dps:g} deg/s, {reply.focal_mm:g} mm:"
        rows += [("steady-state visual error", f"{reply.predicted_error_deg:.3f}", "deg"),
                 ("max velocity", f"{reply.max_velocity_dps:.2f}", "deg/s"),
                 ("trackable", "yes" if reply.trackable else "NO", "")]
    if not args.json:  # --json prints nothing but the JSON
        print(title)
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


# --- run ----------------------------------------------------------------------------------


def _lab_client(command: str, endpoint: str, alternative: str = "") -> zenoh.Session | None:
    """A client session to the running lab, or None (and the reason on stderr)."""
    try:
        return open_client(endpoint)
    except NoRouter:
        print(f"fixlab {command}: the lab is down (no router at {endpoint}); start it with "
              f"`fixlab up`{alternative}", file=sys.stderr)
        return None


def cmd_run(args: argparse.Namespace) -> int:
    from services.experiment import RunError, report, run_experiment

    endpoint, prefix = _endpoint_and_prefix(args)
    if args.motion == "sinusoid":
        params = {"kind": "sinusoid", "amplitude_deg": repr(args.amplitude_deg),
                  "period_s": repr(args.period_s), "cycles": str(args.cycles)}
    else:
        params = {"kind": "ramp", "velocity_dps": repr(args.velocity_dps),
                  "arc_deg": repr(args.arc_deg)}
    if args.radius_m is not None:
        params["radius_m"] = repr(args.radius_m)
    session = _lab_client("run", endpoint)
    if session is None:
        return 2
    frames = 0 if args.frames in (None, "none") else 1 if args.frames == "all" else int(
        args.frames)
    try:
        result = run_experiment(session, Keys(prefix), params, focal_mm=args.focal_mm,
                                progress=not args.quiet, record=not args.no_record,
                                frames=frames)
    except RunError as exc:
        print(f"fixlab run: FAILED: {exc}" if exc.exit_code == 1 else f"fixlab run: {exc}",
              file=sys.stderr)
        if exc.problems:
            kinds = ", ".join(sorted({p.kind for p in exc.problems}))
            print(f"fixlab run: failed checks: {kinds}", file=sys.stderr)
        for note in exc.notes:
            print(f"fixlab run: {note}", file=sys.stderr)
        if exc.result is not None:  # what it measured, for the record: not a result
            print("what the failed run measured (not a valid result):\n" + report(exc.result))
        return exc.exit_code
    except KeyboardInterrupt:
        print("fixlab run: aborted; the target robot was told to stop", file=sys.stderr)
        return 130
    finally:
        session.close()
    print(report(result))
    return 0


# --- sessions ------------------------------------------------------------------------------


def _session_path(name: str) -> Path:
    from services.recorder.store import resolve, sessions_dir

    return resolve(name, sessions_dir(lab.fixlab_home()))


def cmd_sessions(args: argparse.Namespace) -> int:
    from protocol.messages import SessionInfo
    from services.recorder.store import list_sessions, sessions_dir

    endpoint, prefix = _endpoint_and_prefix(args)
    if args.close is not None:
        return _close_session(endpoint, prefix, args.close)
    listed: list[SessionInfo] | None = None
    where = ""
    try:
        session = open_client(endpoint)
    except NoRouter:
        session = None
    if session is not None:
        try:
            answers = query(session, Keys(prefix).recorder_sessions, timeout_s=2.0)
        finally:
            session.close()
        if answers and answers[0].ok is not None:
            listed = msgspec.json.decode(answers[0].ok, type=list[SessionInfo])
            where = "from the recorder"
    if listed is None:
        folder = sessions_dir(lab.fixlab_home())
        listed = list_sessions(folder) if folder.is_dir() else []
        where = f"from {folder} (no recorder answered)"
    if args.json:
        print(msgspec.json.format(msgspec.json.encode(listed)).decode())
        return 0
    for info in listed:
        gaps, resets = sum(info.gaps.values()), sum(info.seq_resets.values())
        print(f"{info.name:<60} {info.state:<10} {info.duration_s:7.1f} s "
              f"{sum(info.message_counts.values()):8d} msgs  "
              + (f"GAPS {gaps}" if gaps else "no gaps")
              + (f", SEQUENCE RESETS {resets}" if resets else "")
              + (f"  ({info.reason})" if info.reason and info.state != "completed" else ""))
    print(f"{len(listed)} sessions ({where})")
    return 0


def _close_session(endpoint: str, prefix: str, name: str) -> int:
    """`fixlab sessions --close NAME`: the recorder ends that session as failed."""
    from protocol.messages import SessionInfo

    session = _lab_client("sessions", endpoint)
    if session is None:
        return 2
    try:
        answers = query(session, f"{Keys(prefix).recorder_stop}?name={name};outcome=failed;"
                        "reason=closed by hand", timeout_s=10.0)
    finally:
        session.close()
    if not answers:
        print("fixlab sessions: no recorder answers; a session its recorder left open is "
              f"`unclosed`: `fixlab repair {name}` makes it readable", file=sys.stderr)
        return 1
    if answers[0].ok is None:
        print(f"fixlab sessions: {error_text(answers[0].error)}", file=sys.stderr)
        return 1
    info = decode(answers[0].ok, SessionInfo)
    print(f"closed {info.name}: {info.state} ({info.reason}), {info.duration_s:.1f} s, "
          f"{sum(info.message_counts.values())} messages")
    return 0


def cmd_analyze(args: argparse.Namespace) -> int:
    from services.experiment import RunError, analyze_session, report
    from services.identification import identify_sessions, summary_table, write_results
    from services.recorder.store import SessionError

    try:
        if args.campaign is None and len(args.sessions) == 1 and args.out is None:
            result = analyze_session(_session_path(args.sessions[0]))
            if not result.summary.acquired:  # nothing it could print measured tracking
                print(f"fixlab analyze: {args.sessions[0]}: the target was never acquired "
                      "(the head did not track it at any time during the motion)",
                      file=sys.stderr)
                return 1
            print(report(result))
            return 0
        if args.campaign is not None:
            paths = campaigns.campaign_sessions(Path(args.campaign))
            out = Path(args.out) if args.out else Path(args.campaign) / "report"
        elif args.sessions:
            paths = [_session_path(name) for name in args.sessions]
            out = Path(args.out) if args.out else Path("fixlab-analysis")
        else:
            print("fixlab analyze: give sessions or --campaign DIR", file=sys.stderr)
            return 2
        ident = identify_sessions(paths)
        written = write_results(ident, out)
    except (SessionError, RunError, ValueError) as exc:
        print(f"fixlab analyze: {exc}", file=sys.stderr)
        return 1
    print(summary_table(ident))
    print(f"wrote {len(written)} files to {out}: " + ", ".join(p.name for p in written))
    return _serve_model(args, out) if args.serve else 0


def _serve_model(args: argparse.Namespace, folder: Path) -> int:
    """Have the running lab's analysis service answer from the model identified in
    `folder` (its model.json)."""
    from protocol.messages import ModelReply

    if not (folder / "model.json").exists():
        print("fixlab: no model was identified (no converged fit of G(s)): nothing to serve",
              file=sys.stderr)
        return 1
    endpoint, prefix = _endpoint_and_prefix(args)
    # The service reads models only under the lab's folders: one written elsewhere is
    # copied into $FIXLAB_HOME/models first.
    model_file, home = (folder / "model.json").resolve(), lab.fixlab_home().resolve()
    if not model_file.is_relative_to(home):
        copy = home / "models" / f"{time.strftime('%Y%m%dT%H%M%S')}-{folder.name}-model.json"
        copy.parent.mkdir(parents=True, exist_ok=True)
        copy.write_bytes(model_file.read_bytes())
        model_file = copy
    session = _lab_client("analyze", endpoint)
    if session is None:
        return 2
    try:
        answers = query(session, f"{Keys(prefix).analysis_load}?path={model_file}",
                        timeout_s=5.0)
    finally:
        session.close()
    if not answers or answers[0].ok is None:
        print(f"fixlab: the analysis service did not load the model: "
              f"{error_text(answers[0].error if answers else None)}", file=sys.stderr)
        return 1
    model = decode(answers[0].ok, ModelReply).model
    print(f"the analysis service now answers from: {model.source}")
    return 0


def _carry_out_campaign(campaign: campaigns.Campaign, args: argparse.Namespace) -> int:
    """Run what is left of a campaign (virtual or live); 2 when the lab is down."""
    from services.campaign import carry_out, live_executor, virtual_executor

    t0 = time.monotonic()
    if args.virtual:
        execute, virtual_lab = virtual_executor(args.seed)
        carry_out(campaign, execute, progress=not args.quiet)
        t = virtual_lab.timings
        campaign.add_timings({"wall_s": time.monotonic() - t0, "lab_s": t.lab_s,
                              "physics_s": t.physics_s, "render_s": t.render_s,
                              "ncc_s": t.ncc_s, "recording_s": t.recording_s,
                              "scheduling_s": t.scheduling_s(), "events": t.events})
    else:
        endpoint, prefix = _endpoint_and_prefix(args)
        session = _lab_client("campaign", endpoint, ", or add --virtual")
        if session is None:
            return 2
        try:
            carry_out(campaign, live_executor(session, Keys(prefix), progress=not args.quiet),
                      progress=not args.quiet)
        finally:
            session.close()
        campaign.add_timings({"wall_s": time.monotonic() - t0})
    campaign.save()
    return 0


def cmd_campaign(args: argparse.Namespace) -> int:
    from services.campaign import Campaign, write_report
    from services.plans import PlanError, plan_named
    from services.recorder.store import SessionError

    try:
        steps = plan_named(args.plan)
    except PlanError as exc:
        print(f"fixlab campaign: {exc}", file=sys.stderr)
        return 2
    stem = Path(args.plan).stem if args.plan.endswith(".toml") else args.plan
    out = Path(args.out) if args.out else lab.fixlab_home() / "campaigns" / (
        f"{stem}-{'virtual' if args.virtual else 'live'}")
    try:
        campaign = Campaign.open(out, args.plan, steps, "virtual" if args.virtual else "live")
    except ValueError as exc:
        print(f"fixlab campaign: {exc}", file=sys.stderr)
        return 2
    print(f"fixlab campaign: {args.plan}, {len(steps)} runs ({len(campaign.pending())} to do),"
          f" {'virtual time' if args.virtual else 'real time'}, in {out}", file=sys.stderr)
    try:
        if campaign.pending() and _carry_out_campaign(campaign, args) == 2:
            return 2
        page, summary = write_report(campaign)
    except KeyboardInterrupt:
        print(f"fixlab campaign: interrupted; finished sessions are kept in {out}; run the "
              "same command again to resume", file=sys.stderr)
        return 130
    except (RuntimeError, SessionError, ValueError) as exc:
        print(f"fixlab campaign: {exc}", file=sys.stderr)
        return 1
    print(summary)
    failed = [r for r in campaign.runs if r.state != "completed"]
    print(f"report: {page}" + (f"  ({len(failed)} runs not completed: "
                               + ", ".join(r.name for r in failed) + ")" if failed else ""))
    return _serve_model(args, campaign.report_dir) if args.serve else 0


def cmd_validate(args: argparse.Namespace) -> int:
    from services.analysis.core import QueryError, parse_model_file
    from services.validate import figure, validate, virtual_probe

    model = ServiceConfig().model
    if args.model:
        path = Path(args.model)
        path = path / "model.json" if path.is_dir() else path
        try:
            model = parse_model_file(path.read_bytes(), str(path))
        except OSError as exc:
            print(f"fixlab validate: cannot read the model {path}: {exc.strerror}",
                  file=sys.stderr)
            return 2
        except QueryError as exc:
            print(f"fixlab validate: {exc}", file=sys.stderr)
            return 2
    optics = ServiceConfig().optics
    if not optics.focal_min_mm <= args.focal_mm <= optics.focal_max_mm:
        print(f"fixlab validate: --focal-mm {args.focal_mm:g} is outside the lens's "
              f"{optics.focal_min_mm:g}-{optics.focal_max_mm:g} mm", file=sys.stderr)
        return 2
    if any(not 0 < f <= 10 for f in args.freq_hz):
        print("fixlab validate: --freq-hz values must be in (0, 10] Hz", file=sys.stderr)
        return 2
    try:
        result = validate(args.focal_mm, args.freq_hz, ramps=not args.no_ramps, model=model,
                          probe=virtual_probe(args.focal_mm, args.seed), quiet=args.quiet)
    except KeyboardInterrupt:
        print("fixlab validate: interrupted", file=sys.stderr)
        return 130
    out = Path(args.out) if args.out else lab.fixlab_home() / "validation" / f"{args.focal_mm:g}mm"
    out.mkdir(parents=True, exist_ok=True)
    (out / "validation.json").write_text(json.dumps(result.to_json(), indent=2))
    written = figure(result, model, out / "validation")
    print(result.table())
    print(f"wrote {out / 'validation.json'}, " + ", ".join(str(p) for p in written))
    return 0


def cmd_replay(args: argparse.Namespace) -> int:
    from protocol.keys import REPLAY_PREFIX
    from services.recorder.store import SessionError
    from services.replay import ReplayRefused, plan_replay, replay

    endpoint, prefix = _endpoint_and_prefix(args)
    target = prefix if args.live else (args.to_prefix or REPLAY_PREFIX)
    try:  # refused before anything is sent, and before connecting
        plan = plan_replay(_session_path(args.session), prefix=target, topics=args.topics or (),
                           live_prefix=prefix, live=args.live,
                           allow_commands=args.allow_commands)
        session = open_client(endpoint)
    except ReplayRefused as exc:
        print(f"fixlab replay: refused: {exc}", file=sys.stderr)
        return 2
    except SessionError as exc:
        print(f"fixlab replay: {exc}", file=sys.stderr)
        return 1
    except NoRouter:
        print(f"fixlab replay: no router at {endpoint} (`fixlab up`)", file=sys.stderr)
        return 1
    if args.live and endpoint.startswith("tls/"):
        print("fixlab replay: warning: on a secure lab only each key's owner may publish on the "
              "live prefix; the router drops what admin replays there", file=sys.stderr)
    try:
        stats = replay(session, plan, speed=args.speed, progress=not args.quiet)
    except SessionError as exc:
        print(f"fixlab replay: {exc}", file=sys.stderr)
        return 1
    finally:
        session.close()
    print(f"replayed {stats.messages} messages of {plan.path.name} under {stats.prefix!r}: "
          f"{stats.recorded_span_s:.2f} s recorded in {stats.wall_s:.2f} s")
    return 0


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


def cmd_repair(args: argparse.Namespace) -> int:
    from services.recorder.store import SessionError, repair

    try:
        path, info = repair(_session_path(args.session))
    except SessionError as exc:
        print(f"fixlab repair: {exc}", file=sys.stderr)
        return 1
    gaps, resets = sum(info.gaps.values()), sum(info.seq_resets.values())
    print(f"repaired {path}: {sum(info.message_counts.values())} messages kept, {gaps} gaps, "
          f"{resets} sequence resets, marked truncated ({info.reason})")
    return 0


# --- the parser -------------------------------------------------------------------------


def _client_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--connect", metavar="ENDPOINT",
                        help="router endpoint (default: the running lab's, else "
                             f"{DEFAULT_ROUTER_ENDPOINT})")
    parser.add_argument("--prefix", help=f"key prefix (default {DEFAULT_PREFIX})")


def _serve_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--serve", action="store_true", help="then have the running lab's "
                        "analysis service answer bounds and zoom from the identified model")
    _client_flags(parser)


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
    up.add_argument("--secure", action="store_true",
                    help="every link mutual TLS, the router's access rules on (certificates "
                         "from $FIXLAB_HOME/certs, made if missing); the CLI connects as admin")
    up.set_defaults(run=cmd_up)

    certs = sub.add_parser("certs", help="make the lab CA and a certificate per service and "
                           "for admin (the CLI), for `fixlab up --secure` and compose")
    certs.add_argument("--out", type=Path, help="folder (default $FIXLAB_HOME/certs)")
    certs.add_argument("--hosts", nargs="+", default=[], metavar="NAME",
                       help="more names or IP addresses clients dial the router by")
    certs.add_argument("--uid", type=int, help="give the services' keys to this user (compose's "
                       "containers run as 10001); admin's and the CA's stay yours")
    certs.add_argument("--force", action="store_true", help="replace existing certificates")
    certs.set_defaults(run=cmd_certs)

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

    run = sub.add_parser("run", help="run one experiment against the running lab")
    motions = run.add_subparsers(dest="motion", required=True, metavar="MOTION")
    sine = motions.add_parser("sinusoid", help="a sinusoidal target motion (section 4)")
    sine.add_argument("--amplitude-deg", type=float, required=True)
    sine.add_argument("--period-s", type=float, required=True)
    sine.add_argument("--cycles", type=int, default=4)
    sine.add_argument("--focal-mm", type=float, default=24.5,
                      help="focal length (default 24.5 mm, the paper's)")
    ramp = motions.add_parser("ramp", help="constant velocity through an arc and back (5.3)")
    ramp.add_argument("--velocity-dps", type=float, required=True)
    ramp.add_argument("--arc-deg", type=float, default=20.0)
    ramp.add_argument("--focal-mm", type=float, default=24.5)
    for motion_parser in (sine, ramp):
        motion_parser.add_argument("--radius-m", type=float,
                                   help="target radius (default 1.34 m sinusoid, 1.37 m ramp)")
        motion_parser.add_argument("--frames", default="none",
                                   help="camera fields to record: none (default), all, or N "
                                        "(every N-th)")
        motion_parser.add_argument("--no-record", action="store_true",
                                   help="do not record this run as a session")
        motion_parser.add_argument("--quiet", action="store_true", help="no progress display")
        _client_flags(motion_parser)
    run.set_defaults(run=cmd_run)

    sessions = sub.add_parser("sessions", help="list the recorded sessions")
    _client_flags(sessions)
    sessions.add_argument("--json", action="store_true")
    sessions.add_argument("--close", metavar="NAME", help="end the session NAME the recorder "
                          "still records (it is marked failed, \"closed by hand\")")
    sessions.set_defaults(run=cmd_sessions)

    analyze = sub.add_parser("analyze", help="summarize a session, or identify the system "
                             "from several (figures 4, 5, 7 and results.json)")
    analyze.add_argument("sessions", nargs="*", help="session names or .mcap files")
    analyze.add_argument("--campaign", metavar="DIR", help="every session of a campaign folder")
    analyze.add_argument("--out", metavar="DIR", help="where to write the results and figures")
    _serve_flags(analyze)
    analyze.set_defaults(run=cmd_analyze)

    campaign = sub.add_parser("campaign", help="run the paper's tables (or a TOML plan) and "
                              "write the report")
    campaign.add_argument("plan", help="table1, table2, all, or a plan .toml file")
    campaign.add_argument("--virtual", action="store_true",
                          help="in virtual time, in this process (no lab needed)")
    campaign.add_argument("--out", metavar="DIR", help="the campaign folder (default: "
                          "$FIXLAB_HOME/campaigns/<plan>-<live|virtual>; resumes if it exists)")
    campaign.add_argument("--seed", type=int, default=0, help="the virtual world's seed")
    campaign.add_argument("--quiet", action="store_true", help="no progress display")
    _serve_flags(campaign)
    campaign.set_defaults(run=cmd_campaign)

    check = sub.add_parser("validate", help="drive the simulated system across the predicted "
                           "bounds, in virtual time, and compare")
    check.add_argument("--focal-mm", type=float, default=24.5)
    check.add_argument("--freq-hz", type=float, nargs="*", default=[1.0, 2.0, 3.0],
                       help="the sinusoid lines (default 1 2 3)")
    check.add_argument("--no-ramps", action="store_true", help="no constant-velocity line")
    check.add_argument("--model", metavar="MODEL_JSON",
                       help="predict with an identified model (default: the paper's)")
    check.add_argument("--seed", type=int, default=0)
    check.add_argument("--out", metavar="DIR", help="default $FIXLAB_HOME/validation/<F>mm")
    check.add_argument("--quiet", action="store_true", help="no progress display")
    check.set_defaults(run=cmd_validate)

    replay = sub.add_parser("replay", help="republish a session with its recorded timing")
    replay.add_argument("session", help="a session's name or its .mcap file")
    replay.add_argument("--speed", type=float, default=1.0,
                        help="time scale (default 1; 0: as fast as possible)")
    replay.add_argument("--topics", nargs="+", metavar="KEY",
                        help="only these keys (below the prefix, e.g. head/record)")
    target = replay.add_mutually_exclusive_group()
    target.add_argument("--to-prefix", help="publish under this prefix (default fixlab-replay)")
    target.add_argument("--live", action="store_true",
                        help="publish under the live lab's prefix (careful: services act on it)")
    replay.add_argument("--allow-commands", action="store_true",
                        help="with --live, also replay the keys services act on (world/cmd/*, "
                             "vision/error, world/encoder, world/@field): this drives the lab")
    replay.add_argument("--quiet", action="store_true")
    _client_flags(replay)
    replay.set_defaults(run=cmd_replay)

    repair = sub.add_parser("repair", help="make a session whose recorder died readable")
    repair.add_argument("session")
    repair.set_defaults(run=cmd_repair)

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
    except (lab.LabError, security.CertError) as exc:
        print(f"fixlab {args.command}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
