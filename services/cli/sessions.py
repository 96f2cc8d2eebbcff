"""Recorded sessions: `fixlab sessions`, `analyze`, `replay`, `repair`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import msgspec

from protocol.codec import decode
from protocol.keys import Keys
from services import lab
from services.cli.common import (
    Subcommands,
    client_flags,
    command,
    endpoint_and_prefix,
    lab_client,
    serve_flags,
    serve_model,
    session_path,
)
from services.client import NoRouter, error_text, open_client, query


def cmd_sessions(args: argparse.Namespace) -> int:
    from protocol.messages import SessionInfo
    from services.recorder.store import list_sessions, sessions_dir

    endpoint, prefix = endpoint_and_prefix(args)
    if args.close is not None:
        return _close_session(endpoint, prefix, args.close)
    if args.fetch is not None:
        return _fetch_session(endpoint, prefix, args.fetch, args.out)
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

    session = lab_client("sessions", endpoint)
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


def _fetch_session(endpoint: str, prefix: str, name: str, out: Path | None) -> int:
    """`fixlab sessions --fetch NAME`: copy a session from the recorder over Zenoh (from
    whichever host it runs on), checked by SHA-256, into this machine's sessions folder."""
    from services.recorder.store import sessions_dir
    from services.session_fetch import fetch_session
    from services.sessions import SessionError

    session = lab_client("sessions", endpoint)
    if session is None:
        return 2
    key = Keys(prefix).recorder_fetch

    def ask(params: str) -> tuple[bytes, bytes]:
        for reply in session.get(f"{key}?{params}", timeout=30.0):
            if reply.ok is not None and reply.ok.attachment is not None:
                return reply.ok.payload.to_bytes(), reply.ok.attachment.to_bytes()
            if reply.err is not None:
                raise SessionError(f"the recorder refused: "
                                   f"{error_text(reply.err.payload.to_bytes())}")
        raise SessionError(f"no recorder answered on {key}")

    def progress(done: int, total: int) -> None:
        if sys.stderr.isatty():
            print(f"\r{name}: {done / 1e6:.1f} of {total / 1e6:.1f} MB", end="",
                  file=sys.stderr, flush=True)

    folder = out or sessions_dir(lab.fixlab_home())
    try:
        path, sha256 = fetch_session(ask, name, folder, progress)
    except (SessionError, OSError) as exc:
        print(f"\nfixlab sessions: fetching {name}: {exc}", file=sys.stderr)
        return 1
    finally:
        session.close()
    if sys.stderr.isatty():
        print(file=sys.stderr)
    print(f"fetched {name} to {path} ({path.stat().st_size / 1e6:.1f} MB, SHA-256 {sha256}, "
          "the recorder's)")
    return 0


def cmd_analyze(args: argparse.Namespace) -> int:
    from services.campaign import campaign_sessions
    from services.recorder.store import SessionError
    from services.run_result import RunError, analyze_session, report
    from services.session_analysis import (
        identify_by_law,
        recorded_law,
        summary_table,
        write_results,
    )

    try:
        if args.campaign is None and len(args.sessions) == 1 and args.out is None:
            path = session_path(args.sessions[0])
            result = analyze_session(path)
            if not result.summary.acquired:  # nothing it could print measured tracking
                print(f"fixlab analyze: {args.sessions[0]}: the target was never acquired "
                      "(the head did not track it at any time during the motion)",
                      file=sys.stderr)
                return 1
            print(f"control law: {recorded_law(path)}")
            print(report(result))
            return 0
        if args.campaign is not None:
            paths = campaign_sessions(Path(args.campaign))
            out = Path(args.out) if args.out else Path(args.campaign) / "report"
        elif args.sessions:
            paths = [session_path(name) for name in args.sessions]
            out = Path(args.out) if args.out else Path("fixlab-analysis")
        else:
            print("fixlab analyze: give sessions or --campaign DIR", file=sys.stderr)
            return 2
        found = identify_by_law(paths)
        # Runs of several laws: each law's results in a folder of its own.
        outs = [out] if len(found) == 1 else [out / ident.law for ident in found]
        written = [write_results(ident, folder) for ident, folder in zip(found, outs,
                                                                         strict=True)]
    except (SessionError, RunError, ValueError) as exc:
        print(f"fixlab analyze: {exc}", file=sys.stderr)
        return 1
    for ident, folder, files in zip(found, outs, written, strict=True):
        print(summary_table(ident))
        print(f"wrote {len(files)} files to {folder}: " + ", ".join(p.name for p in files))
    if args.serve and len(found) > 1:
        print(f"fixlab analyze: --serve takes one model; these sessions hold one per law "
              f"({', '.join(str(f) for f in outs)}): serve one folder with --campaign or "
              "analyze each law's sessions apart", file=sys.stderr)
        return 2
    return serve_model(args, out) if args.serve else 0


def cmd_replay(args: argparse.Namespace) -> int:
    from protocol.keys import REPLAY_PREFIX
    from services.recorder.store import SessionError
    from services.replay import ReplayRefused, plan_replay, replay

    endpoint, prefix = endpoint_and_prefix(args)
    target = prefix if args.live else (args.to_prefix or REPLAY_PREFIX)
    try:  # refused before anything is sent, and before connecting
        plan = plan_replay(session_path(args.session), prefix=target, topics=args.topics or (),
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


def cmd_repair(args: argparse.Namespace) -> int:
    from services.recorder.store import SessionError, repair

    try:
        path, info = repair(session_path(args.session))
    except SessionError as exc:
        print(f"fixlab repair: {exc}", file=sys.stderr)
        return 1
    gaps, resets = sum(info.gaps.values()), sum(info.seq_resets.values())
    print(f"repaired {path}: {sum(info.message_counts.values())} messages kept, {gaps} gaps, "
          f"{resets} sequence resets, marked truncated ({info.reason})")
    return 0


def add_commands(sub: Subcommands) -> None:
    sessions = command(sub, "sessions", "list the recorded sessions",
                       "fixlab sessions", "fixlab sessions --json | jq -r '.[].name'",
                       "fixlab sessions --close NAME", "fixlab sessions --fetch NAME",
                       details="The recorder answers when the lab is up; else the sessions "
                       "folder of $FIXLAB_HOME is read.\n--fetch copies a session from the "
                       "recorder, wherever it runs, over Zenoh (checked by SHA-256).")
    client_flags(sessions)
    what = sessions.add_mutually_exclusive_group()
    what.add_argument("--json", action="store_true", help="print only the list, as JSON")
    what.add_argument("--close", metavar="NAME", help="end the session NAME the recorder "
                      "still records (it is marked failed, \"closed by hand\")")
    what.add_argument("--fetch", metavar="NAME", help="copy the session NAME from the "
                      "recorder over Zenoh into this machine's sessions folder (or --out)")
    sessions.add_argument("--out", type=Path, metavar="DIR",
                          help="with --fetch: the folder to copy into")
    sessions.set_defaults(run=cmd_sessions)

    analyze = command(sub, "analyze", "summarize a session, or identify the system from "
                      "several (figures 4, 5, 7 and results.json)",
                      "fixlab analyze NAME",
                      "fixlab analyze --campaign ~/.fixlab/campaigns/table1-virtual --serve",
                      details="One session: its summary. Several, or a campaign: the fit of "
                      "G(s), results.json,\nmodel.json and the figures, in --out.")
    analyze.add_argument("sessions", nargs="*", help="session names or .mcap files")
    analyze.add_argument("--campaign", metavar="DIR", help="every session of a campaign folder")
    analyze.add_argument("--out", metavar="DIR", help="where to write the results and figures "
                         "(default DIR/report with --campaign, else ./fixlab-analysis)")
    serve_flags(analyze)
    analyze.set_defaults(run=cmd_analyze)

    replay = command(sub, "replay", "republish a session with its recorded timing",
                     "fixlab replay NAME", "fixlab replay NAME --speed 0 --topics head/record")
    replay.add_argument("session", help="a session's name or its .mcap file")
    replay.add_argument("--speed", type=float, default=1.0,
                        help="time scale: 1 as recorded (default), 2 twice as fast, 0 as fast "
                             "as possible")
    replay.add_argument("--topics", nargs="+", metavar="KEY",
                        help="only these keys (below the prefix, e.g. head/record)")
    target = replay.add_mutually_exclusive_group()
    target.add_argument("--to-prefix", help="publish under this prefix (default fixlab-replay)")
    target.add_argument("--live", action="store_true",
                        help="publish under the live lab's prefix (careful: services act on it)")
    replay.add_argument("--allow-commands", action="store_true",
                        help="with --live, also replay the keys services act on (world/cmd/*, "
                             "vision/error, world/encoder, world/@field): this drives the lab")
    replay.add_argument("--quiet", action="store_true", help="no progress display")
    client_flags(replay)
    replay.set_defaults(run=cmd_replay)

    repair = command(sub, "repair", "make a session whose recorder died readable",
                     "fixlab repair NAME",
                     details="It keeps every complete message and marks the session "
                     "truncated.")
    repair.add_argument("session", help="a session's name or its .mcap file")
    repair.set_defaults(run=cmd_repair)
