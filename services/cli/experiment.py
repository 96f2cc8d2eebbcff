"""Experiments: `fixlab bounds` and `zoom` (what can be tracked), `fixlab run` (one run)."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence

import msgspec

from protocol.codec import decode, to_builtins
from protocol.config import ServiceConfig
from protocol.keys import Keys
from protocol.messages import BoundsReply, ZoomReply
from protocol.paper import PAPER
from services.cli.common import (
    Subcommands,
    client_flags,
    command,
    endpoint_and_prefix,
    lab_client,
)
from services.client import NoRouter, error_text, open_client, query
from services.params import QueryError


def _ask(args: argparse.Namespace, what: str, params: dict[str, str],
         reply_type: type[BoundsReply] | type[ZoomReply]) -> tuple[msgspec.Struct, str]:
    """Ask the running lab; compute locally when none answers. Returns (reply, where)."""
    endpoint, prefix = endpoint_and_prefix(args)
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
    from services.analysis_service.core import AnalysisCore  # SciPy: only for an answer made here

    lab = ServiceConfig()  # what the lab's analysis service would answer with by default
    core = AnalysisCore(lab.model, lab.optics)
    answer_locally = core.bounds if what == "bounds" else core.zoom
    reason = "--local" if args.local else f"no analysis service answered at {endpoint}"
    return answer_locally(params, stamp_s=time.monotonic(), seq=0), f"computed locally ({reason})"


def _params(args: argparse.Namespace, names: Sequence[str]) -> dict[str, str]:
    return {n: repr(getattr(args, n)) for n in names if getattr(args, n) is not None}


def _print_reply(reply: msgspec.Struct, where: str, title: str,
                 rows: list[tuple[str, str, str]], as_json: bool) -> None:
    """The reply as a titled table, or (--json) only the JSON."""
    if as_json:
        print(json.dumps({"source": where, **to_builtins(reply)}, indent=2))
        return
    print(title)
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
    _print_reply(reply, where, title, rows, args.json)
    return 0


def cmd_zoom(args: argparse.Namespace) -> int:
    params = _params(args, ["amplitude_deg", "freq_hz", "velocity_dps", "margin"])
    reply, where = _ask(args, "zoom", params, ZoomReply)
    assert isinstance(reply, ZoomReply)
    if reply.motion == "sinusoid":
        title = f"zoom for a {reply.amplitude_deg:g} deg sinusoid at {reply.freq_hz:g} Hz:"
    else:
        title = f"zoom for a constant velocity of {reply.velocity_dps:g} deg/s:"
    rows = [("focal length", f"{reply.focal_mm:.2f}",
             "mm (the lens's longest)" if reply.lens_limited else "mm"),
            ("field of view", f"{reply.fov_deg:.3f}", "deg"),
            ("predicted visual error", f"{reply.predicted_error_deg:.3f}", "deg"),
            (f"limit ({reply.margin:g} x FOV/2)", f"{reply.limit_deg:.3f}", "deg")]
    _print_reply(reply, where, title, rows, args.json)
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from services.experiment import RunError, report, run_experiment

    endpoint, prefix = endpoint_and_prefix(args)
    params = {"kind": args.motion}
    for name in _MOTION_PARAMS[args.motion]:
        value = getattr(args, name)
        params[name] = (",".join(repr(v) for v in value) if isinstance(value, list)
                        else str(value) if isinstance(value, int) else repr(value))
    if args.radius_m is not None:
        params["radius_m"] = repr(args.radius_m)
    session = lab_client("run", endpoint)
    if session is None:
        return 2
    frames = 0 if args.frames in (None, "none") else 1 if args.frames == "all" else int(
        args.frames)
    try:
        result = run_experiment(session, Keys(prefix), params, focal_mm=args.focal_mm,
                                progress=not args.quiet, record=not args.no_record,
                                frames=frames, law=args.law,
                                zoom_margin=None if args.zoom != "auto" else args.margin)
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


def _margin(text: str) -> float:
    """A margin in (0, 1] (argparse says what is wrong)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 < value <= 1.0:
        raise argparse.ArgumentTypeError(f"{text} is not in (0, 1]")
    return value


# The target robot's parameters each motion of `fixlab run` passes (as its flags' names).
_MOTION_PARAMS = {"sinusoid": ("amplitude_deg", "period_s", "cycles"),
                  "ramp": ("velocity_dps", "arc_deg"),
                  "steps": ("amplitudes_deg", "period_s", "cycles"),
                  "chirp": ("amplitude_deg", "f0_hz", "f1_hz", "duration_s"),
                  "ramps": ("velocities_dps", "arc_deg"),
                  "manoeuvre": ("seed", "duration_s", "amplitude_deg")}


def _numbers(text: str) -> list[float]:
    """A comma-separated list of numbers, such as 1,3,1.5 (the target robot checks them)."""
    try:
        return [float(piece) for piece in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: give numbers separated by commas, "
                                         "such as 1,3,1.5") from None


def _motion_flags(parser: argparse.ArgumentParser) -> None:
    """The motion a bounds or zoom question is about: a sinusoid's frequency or a velocity."""
    motion = parser.add_mutually_exclusive_group(required=True)
    motion.add_argument("--freq-hz", type=float, help="sinusoid frequency, in Hz")
    motion.add_argument("--velocity-dps", type=float, help="constant velocity, in deg/s")


def _query_flags(parser: argparse.ArgumentParser) -> None:
    client_flags(parser)
    parser.add_argument("--margin", type=float, help="the fraction of FOV/2 the visual error "
                        "may reach, in (0, 1] (default: the analysis service's)")
    parser.add_argument("--local", action="store_true",
                        help="compute here with the paper's model; do not ask the lab")
    parser.add_argument("--timeout-s", type=float, default=2.0,
                        help="how long to wait for the lab's answer, in s (default 2)")
    parser.add_argument("--json", action="store_true", help="print only the reply, as JSON")


def add_commands(sub: Subcommands) -> None:
    bounds = command(sub, "bounds", "what is trackable at a focal length",
                     "fixlab bounds --focal-mm 24.5 --freq-hz 1",
                     "fixlab bounds --focal-mm 50 --velocity-dps 20 --json",
                     details="The largest sinusoid amplitude, or constant velocity, that keeps "
                     "the visual error\nwithin the margin of FOV/2 (the running lab's analysis "
                     "service answers, else\nit is computed here with the paper's model).")
    bounds.add_argument("--focal-mm", type=float, required=True, help="focal length, in mm")
    _motion_flags(bounds)
    _query_flags(bounds)
    bounds.set_defaults(run=cmd_bounds)

    zoom = command(sub, "zoom", "the longest focal length that keeps a motion in view",
                   "fixlab zoom --amplitude-deg 5 --freq-hz 1",
                   "fixlab zoom --velocity-dps 30 --json")
    zoom.add_argument("--amplitude-deg", type=float,
                      help="sinusoid amplitude, in deg (with --freq-hz)")
    _motion_flags(zoom)
    _query_flags(zoom)
    zoom.set_defaults(run=cmd_zoom)

    run = command(sub, "run", "run one experiment against the running lab",
                  "fixlab run sinusoid --amplitude-deg 5 --period-s 1",
                  "fixlab run ramp --velocity-dps 20 --frames 4",
                  "fixlab run chirp --amplitude-deg 1 --f0-hz 0.2 --f1-hz 1 --duration-s 8",
                  details="The target robot moves the target, the recorder records the run "
                  "as a session, and\nthe run's summary (visual error, gain, phase) is printed."
                  "\nsteps, chirp, ramps and manoeuvre change during the run: for them the "
                  "largest\nvisual error and whether the target was lost are printed.")
    motions = run.add_subparsers(dest="motion", required=True, metavar="MOTION")
    sine = command(motions, "sinusoid", "a sinusoidal target motion (section 4)",
                   "fixlab run sinusoid --amplitude-deg 5 --period-s 1 --cycles 6")
    sine.add_argument("--amplitude-deg", type=float, required=True,
                      help="amplitude of the target's angle, in deg")
    sine.add_argument("--period-s", type=float, required=True, help="period, in s")
    sine.add_argument("--cycles", type=int, default=4,
                      help="how many periods the motion lasts (default 4)")
    ramp = command(motions, "ramp", "constant velocity through an arc and back (5.3)",
                   "fixlab run ramp --velocity-dps 20 --arc-deg 30")
    ramp.add_argument("--velocity-dps", type=float, required=True,
                      help="the target's angular velocity, in deg/s")
    ramp.add_argument("--arc-deg", type=float, default=20.0,
                      help="the arc it sweeps each way, in deg (default 20)")
    steps = command(motions, "steps", "a sinusoid whose amplitude steps during the run",
                    "fixlab run steps --amplitudes-deg 1,3,1.5 --period-s 1 --cycles 2")
    steps.add_argument("--amplitudes-deg", type=_numbers, required=True,
                       help="the amplitudes in turn, in deg, separated by commas")
    steps.add_argument("--period-s", type=float, required=True, help="period, in s")
    steps.add_argument("--cycles", type=int, default=4,
                       help="periods at each amplitude (default 4; each change takes one more)")
    chirp = command(motions, "chirp", "a sinusoid whose frequency sweeps from f0 to f1",
                    "fixlab run chirp --amplitude-deg 1 --f0-hz 0.2 --f1-hz 1 --duration-s 8")
    chirp.add_argument("--amplitude-deg", type=float, required=True,
                       help="amplitude of the target's angle, in deg")
    chirp.add_argument("--f0-hz", type=float, required=True, help="the starting frequency, in Hz")
    chirp.add_argument("--f1-hz", type=float, required=True, help="the final frequency, in Hz")
    chirp.add_argument("--duration-s", type=float, required=True,
                       help="how long the sweep lasts, in s (rounded to whole cycles)")
    ramps = command(motions, "ramps", "constant velocity, a new one on each leg of the arc",
                    "fixlab run ramps --velocities-dps 5,15,8 --arc-deg 20")
    ramps.add_argument("--velocities-dps", type=_numbers, required=True,
                       help="one velocity per leg, in deg/s, separated by commas")
    ramps.add_argument("--arc-deg", type=float, default=20.0,
                       help="the arc each leg sweeps, in deg (default 20)")
    manoeuvre = command(motions, "manoeuvre", "a random-but-seeded manoeuvring target",
                        "fixlab run manoeuvre --seed 3 --duration-s 8 --amplitude-deg 2")
    manoeuvre.add_argument("--seed", type=int, required=True,
                           help="the seed (same seed, same trajectory)")
    manoeuvre.add_argument("--duration-s", type=float, required=True,
                           help="how long the motion lasts, in s (faded in and out)")
    manoeuvre.add_argument("--amplitude-deg", type=float, required=True,
                           help="the furthest the target goes from 0, in deg")
    for motion_parser in (sine, ramp, steps, chirp, ramps, manoeuvre):
        motion_parser.add_argument("--focal-mm", type=float, default=PAPER.focal_mm,
                                   help=f"focal length, in mm (default {PAPER.focal_mm:g}, "
                                        "the paper's)")
        motion_parser.add_argument("--radius-m", type=float,
                                   help="radius of the target's circle, in m (default "
                                        f"{PAPER.sinusoid_radius_m:g} sinusoid, "
                                        f"{PAPER.ramp_radius_m:g} ramp and ramps)")
        motion_parser.add_argument("--frames", default="none",
                                   help="camera fields to record: none (default), all, or N "
                                        "(every N-th)")
        motion_parser.add_argument("--law", choices=("p", "predictive"),
                                   help="the head's control law for this run: p (the paper's "
                                        "u = K_C e) or predictive (default: the one the head "
                                        "runs, its [head] law); recorded in the session")
        motion_parser.add_argument("--zoom", choices=("fixed", "auto"), default="fixed",
                                   help="fixed (default): the whole run at --focal-mm; auto: "
                                        "the zoom controller zooms during the motion, from "
                                        "--focal-mm, keeping the visual error within --margin "
                                        "x FOV/2")
        motion_parser.add_argument("--margin", type=_margin, default=0.7,
                                   help="with --zoom auto: the fraction of FOV/2 the predicted "
                                        "visual error may use, in (0, 1] (default 0.7)")
        motion_parser.add_argument("--no-record", action="store_true",
                                   help="do not record this run as a session")
        motion_parser.add_argument("--quiet", action="store_true", help="no progress display")
        client_flags(motion_parser)
    run.set_defaults(run=cmd_run)
