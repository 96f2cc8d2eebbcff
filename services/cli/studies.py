"""Studies of many runs: `fixlab campaign` (the paper's tables) and `validate`."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import TYPE_CHECKING

import msgspec

from protocol.config import ConfigError, ServiceConfig, load_config
from protocol.keys import Keys
from protocol.paper import PAPER
from services import lab
from services.cli.common import (
    Subcommands,
    command,
    endpoint_and_prefix,
    lab_client,
    serve_flags,
    serve_model,
)

if TYPE_CHECKING:
    from services.campaign import Campaign


def _carry_out_campaign(campaign: Campaign, args: argparse.Namespace) -> int:
    """Run what is left of a campaign (virtual or live); 2 when the lab is down."""
    from services.campaign import carry_out, live_executor, virtual_executor
    from services.workpool import InProcessPool, open_pool

    t0 = time.monotonic()
    if args.virtual:
        task, _ = virtual_executor(args.seed, args.renderer, lab_config(args))
        with open_pool(args.jobs, args.cluster) as pool:
            campaign.sittings.append({**pool.execution(), "seed": args.seed,
                                      "renderer": args.renderer, "law": args.law})
            campaign.save()
            carry_out(campaign, task, pool=pool, progress=not args.quiet,
                      record_in=Path(args.sessions_dir) if args.sessions_dir else None,
                      files_back=bool(args.cluster) and not args.sessions_dir)
    else:
        endpoint, prefix = endpoint_and_prefix(args)
        session = lab_client("campaign", endpoint, ", or add --virtual")
        if session is None:
            return 2
        campaign.sittings.append({**InProcessPool().execution(), "cluster": endpoint})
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
    if args.renderer != "projection" and not args.virtual:
        print("fixlab campaign: --renderer is for --virtual runs; the live lab's renderer is "
              "world.renderer (see `fixlab doctor`)", file=sys.stderr)
        return 2
    if not args.virtual and (args.jobs is not None or args.cluster or args.sessions_dir):
        print("fixlab campaign: --jobs, --cluster and --sessions-dir are for --virtual runs "
              "(the live lab runs one motion at a time)", file=sys.stderr)
        return 2
    if problem := pool_problem(args):
        print(f"fixlab campaign: {problem}", file=sys.stderr)
        return 2
    if args.config and not args.virtual:
        print("fixlab campaign: --config is for --virtual runs (the live lab's configuration "
              "is its services' --config)", file=sys.stderr)
        return 2
    try:
        lab_config(args)
    except ConfigError as exc:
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
    except (RuntimeError, SessionError, ValueError, OSError) as exc:
        print(f"fixlab campaign: {exc}", file=sys.stderr)
        return 1
    print(summary)
    failed = [r for r in campaign.runs if r.state != "completed"]
    print(f"report: {page}" + (f"  ({len(failed)} runs not completed: "
                               + ", ".join(r.name for r in failed) + ")" if failed else ""))
    return serve_model(args, campaign.report_dir) if args.serve else 0


def cmd_validate(args: argparse.Namespace) -> int:
    from services.analysis_service.core import QueryError, parse_model_file
    from services.plans import TABLE2
    from services.validate import (
        GRID_FREQS_HZ,
        ProbeBudgetError,
        figure,
        grid_table,
        validations,
        virtual_probe,
    )

    try:  # the simulated lab's: its optics, field rate, matcher, motor, law
        config = lab_config(args)
    except ConfigError as exc:
        print(f"fixlab validate: {exc}", file=sys.stderr)
        return 2
    model = config.model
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
    focals_mm = [focal for focal, _ in TABLE2] if args.grid else [args.focal_mm]
    freqs_hz = list(args.freq_hz if args.freq_hz is not None else
                    GRID_FREQS_HZ if args.grid else (1.0, 2.0, 3.0))
    for focal_mm in focals_mm:
        if problem := config.optics.lens_problem(focal_mm):
            print(f"fixlab validate: --focal-mm: {problem}", file=sys.stderr)
            return 2
    if any(not 0 < f <= 10 for f in freqs_hz):
        print("fixlab validate: --freq-hz values must be in (0, 10] Hz", file=sys.stderr)
        return 2
    if args.probes is not None and args.probes < 1:
        print("fixlab validate: --probes must be at least 1", file=sys.stderr)
        return 2
    if problem := pool_problem(args):
        print(f"fixlab validate: {problem}", file=sys.stderr)
        return 2
    from services.workpool import open_pool

    try:
        with open_pool(args.jobs, args.cluster) as pool:
            execution = {**pool.execution(), "seed": args.seed, "renderer": args.renderer}
            found = validations(
                focals_mm, freqs_hz, ramps=not args.no_ramps, model=model, config=config,
                probe_at=lambda focal_mm: virtual_probe(
                    focal_mm, args.seed, args.renderer, config,
                    arm_limit_scale=args.arm_limit_scale),
                pool=pool, quiet=args.quiet, probes=args.probes,
                saturation=not args.no_saturation)
    except ProbeBudgetError as exc:  # raised before any probe ran
        print(f"fixlab validate: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("fixlab validate: interrupted", file=sys.stderr)
        return 130
    except (RuntimeError, OSError) as exc:  # a renderer that cannot run here, no cluster
        print(f"fixlab validate: {exc}", file=sys.stderr)
        return 2
    home = lab.fixlab_home() / "validation"
    out = Path(args.out) if args.out else home / ("grid" if args.grid else
                                                  f"{args.focal_mm:g}mm")
    written: list[Path] = []
    for result in found:
        result.execution = execution
        folder = out / f"{result.focal_mm:g}mm" if args.grid else out
        folder.mkdir(parents=True, exist_ok=True)
        (folder / "validation.json").write_text(json.dumps(result.to_json(), indent=2))
        written += [folder / "validation.json", *figure(result, model, folder / "validation")]
    if args.grid:
        table = grid_table(found)
        (out / "grid.json").write_text(json.dumps(
            {"execution": execution, "probes": args.probes, "freqs_hz": freqs_hz,
             "focals_mm": focals_mm, "validations": [r.to_json() for r in found]}, indent=2))
        (out / "summary.txt").write_text(table + "\n")
        print(table)
        print(f"wrote {out / 'grid.json'}, {out / 'summary.txt'} and, per focal length, "
              f"{out}/<F>mm/validation.json and its figure")
    else:
        print(found[0].table())
        print("wrote " + ", ".join(str(p) for p in written))
    return 0


def add_commands(sub: Subcommands) -> None:
    campaign = command(sub, "campaign", "run the paper's tables (or a TOML plan) and write "
                       "the report", "fixlab campaign table1 --virtual",
                       "fixlab campaign all --out runs/all-live --serve",
                       details="Runs what the campaign folder does not have yet (it resumes), "
                       "then identifies the\nsystem and writes report/index.html.")
    campaign.add_argument("plan", help="table1, table2, all, or a plan .toml file")
    campaign.add_argument("--virtual", action="store_true",
                          help="in virtual time, no lab needed: each run in its own virtual "
                               "lab, in worker processes here (--jobs N, default: the cores; "
                               "--jobs 1: in this process) or on a Dask --cluster")
    campaign.add_argument("--out", metavar="DIR", help="the campaign folder (default: "
                          "$FIXLAB_HOME/campaigns/<plan>-<live|virtual>; resumes if it exists)")
    campaign.add_argument("--seed", type=int, default=0,
                          help="the virtual world's seed (default 0)")
    campaign.add_argument("--quiet", action="store_true", help="no progress display")
    pool_flags(campaign, "--virtual runs")
    campaign.add_argument("--sessions-dir", metavar="DIR",
                          help="where the --virtual runs record (relative to the current "
                               "folder; with --cluster, a folder every worker and this machine "
                               "see at the same path); default: the campaign's sessions/, to "
                               "which a cluster's workers send each session back")
    renderer_flag(campaign)
    law_flag(campaign, "the head's control law in --virtual runs (the live lab's is its "
                       "[head] law)")
    config_flag(campaign, "the simulated lab's configuration in --virtual runs")
    serve_flags(campaign)
    campaign.set_defaults(run=cmd_campaign)

    check = command(sub, "validate", "drive the simulated system across the predicted bounds, "
                    "in virtual time, and compare", "fixlab validate",
                    "fixlab validate --focal-mm 50 --freq-hz 0.5 1 --model runs/all/report")
    check.add_argument("--focal-mm", type=float, default=PAPER.focal_mm,
                       help=f"focal length, in mm (default {PAPER.focal_mm:g}, the paper's)")
    check.add_argument("--freq-hz", type=float, nargs="*",
                       help="the sinusoid lines' frequencies, in Hz (default 1 2 3; with "
                            "--grid, 0.25 0.5 0.75 1 1.5 2 2.5 3)")
    check.add_argument("--grid", action="store_true",
                       help="every focal length of Table 2 (19.9-100.8 mm), each with its "
                            "lines, one figure per focal length and one summary table")
    check.add_argument("--probes", type=int, metavar="N",
                       help="at most N probes in all, split as evenly as the lines allow; "
                            "each line needs 2, so N below 2 x lines is refused (default: as "
                            "many as each line's search takes, about 8)")
    check.add_argument("--no-ramps", action="store_true", help="no constant-velocity line")
    check.add_argument("--no-saturation", action="store_true",
                       help="no motor line (by default, at each frequency where the pan "
                            "motor's limits bind before the field of view)")
    check.add_argument("--model", metavar="MODEL_JSON", help="predict with an identified model "
                       "(a model.json or its folder; default: the paper's)")
    check.add_argument("--seed", type=int, default=0, help="the virtual world's seed (default 0)")
    check.add_argument("--out", metavar="DIR", help="where to write validation.json and the "
                       "figure (default $FIXLAB_HOME/validation/<F>mm, or .../grid)")
    check.add_argument("--quiet", action="store_true", help="no progress display")
    pool_flags(check, "probes")
    renderer_flag(check)
    law_flag(check, "the head's control law whose boundary is predicted and driven across")
    config_flag(check, "the simulated lab's configuration, whose [model] predicts")
    check.add_argument("--arm-limit-scale", type=float, default=4.0,
                       help="how many times as fast as the Puma the idealized arm that carries "
                            "the target is (default 4, services.validate.ARM_LIMIT_SCALE; the "
                            "predictive law's boundary at 1 Hz needs about 3 times that)")
    check.set_defaults(run=cmd_validate)


def with_law(law: str, config: ServiceConfig | None = None) -> ServiceConfig:
    """`config` (None: the lab's defaults) with the head running `law`."""
    config = config or ServiceConfig()
    return msgspec.structs.replace(config, head=msgspec.structs.replace(config.head, law=law))


def lab_config(args: argparse.Namespace) -> ServiceConfig:
    """The simulated lab's configuration: the --config file's (the services' schema,
    protocol/config.py; none: the defaults), the head running --law. Raises ConfigError."""
    return with_law(args.law, load_config(args.config))


def config_flag(parser: argparse.ArgumentParser, what: str) -> None:
    parser.add_argument("--config", type=Path, metavar="FILE.toml",
                        help=f"{what}: a configuration TOML in the services' schema "
                             "(protocol/config.py), e.g. [world] and [model] "
                             "pan_max_velocity_dps / pan_max_acceleration_dps2 for a faster "
                             "pan motor (default: the lab's defaults; --law overrides its "
                             "[head] law)")


def pool_flags(parser: argparse.ArgumentParser, what: str) -> None:
    parser.add_argument("--jobs", type=int, metavar="N",
                        help=f"how many {what} at once, each in its own worker process "
                             "(default: this machine's cores; 1: in this process; with "
                             "--cluster: every worker thread of the cluster)")
    parser.add_argument("--cluster", metavar="tcp://HOST:8786",
                        help=f"send the {what} to a Dask scheduler and its workers (README, "
                             "\"Sweeps on a cluster\"; default: worker processes here)")


def pool_problem(args: argparse.Namespace) -> str | None:
    """What is wrong with --jobs/--cluster, if anything."""
    if args.jobs is not None and args.jobs < 1:
        return f"--jobs must be at least 1, not {args.jobs}"
    if args.cluster:
        try:
            import distributed  # noqa: F401
        except ImportError:
            return ("--cluster needs Dask's distributed package: "
                    "pip install 'dask[distributed]'")
    return None


def law_flag(parser: argparse.ArgumentParser, what: str) -> None:
    from protocol.config import HEAD_LAWS

    parser.add_argument("--law", choices=HEAD_LAWS, default="p",
                        help=f"{what}: p (the paper's u = K_C e, default) or predictive "
                             "(services/head/laws.py)")


def renderer_flag(parser: argparse.ArgumentParser) -> None:
    from sim.render import RENDERERS

    parser.add_argument("--renderer", choices=RENDERERS, default="projection",
                        help="what draws the virtual camera's fields: fixlab's projection "
                             "renderer (default, fast) or SAPIEN's (needs a Vulkan device, "
                             "see `fixlab doctor`; slow on a CPU)")
