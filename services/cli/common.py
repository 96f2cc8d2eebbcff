"""What the command groups share: where the lab is, a client to it, the client flags."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import TypeAlias

import zenoh

from protocol.codec import decode
from protocol.keys import DEFAULT_PREFIX, DEFAULT_ROUTER_ENDPOINT, Keys
from services import lab
from services.client import NoRouter, error_text, open_client, query


def endpoint_and_prefix(args: argparse.Namespace) -> tuple[str, str]:
    state = lab.LabState.load(lab.fixlab_home())
    endpoint = args.connect or (state.router_endpoint if state else DEFAULT_ROUTER_ENDPOINT)
    prefix = args.prefix or (state.prefix if state else DEFAULT_PREFIX)
    return endpoint, prefix


def lab_client(command: str, endpoint: str, alternative: str = "") -> zenoh.Session | None:
    """A client session to the running lab, or None (and the reason on stderr)."""
    try:
        return open_client(endpoint)
    except NoRouter:
        print(f"fixlab {command}: the lab is down (no router at {endpoint}); start it with "
              f"`fixlab up`{alternative}", file=sys.stderr)
        return None


def session_path(name: str) -> Path:
    from services.recorder.store import resolve, sessions_dir

    return resolve(name, sessions_dir(lab.fixlab_home()))


def serve_model(args: argparse.Namespace, folder: Path) -> int:
    """Have the running lab's analysis service answer from the model identified in
    `folder` (its model.json)."""
    from protocol.messages import ModelReply

    if not (folder / "model.json").exists():
        print("fixlab: no model was identified (no converged fit of G(s)): nothing to serve",
              file=sys.stderr)
        return 1
    endpoint, prefix = endpoint_and_prefix(args)
    # The service reads models only under the lab's folders: one written elsewhere is
    # copied into $FIXLAB_HOME/models first.
    model_file, home = (folder / "model.json").resolve(), lab.fixlab_home().resolve()
    if not model_file.is_relative_to(home):
        copy = home / "models" / f"{time.strftime('%Y%m%dT%H%M%S')}-{folder.name}-model.json"
        copy.parent.mkdir(parents=True, exist_ok=True)
        copy.write_bytes(model_file.read_bytes())
        model_file = copy
    session = lab_client("analyze", endpoint)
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


# (a string: argparse's class is not subscriptable at run time)
Subcommands: TypeAlias = "argparse._SubParsersAction[argparse.ArgumentParser]"


def command(sub: Subcommands, name: str, summary: str, *examples: str, details: str = "",
            add_help: bool = True) -> argparse.ArgumentParser:
    """A subcommand: `summary` is its line in `fixlab --help`; its own --help opens with the
    summary and `details` (already wrapped) and ends with the examples."""
    description = summary[0].upper() + summary[1:] + "." + (f"\n\n{details}" if details else "")
    return sub.add_parser(name, help=summary, description=description,
                          epilog="examples:\n" + "\n".join(f"  {e}" for e in examples),
                          formatter_class=argparse.RawDescriptionHelpFormatter,
                          add_help=add_help)


def client_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--connect", metavar="ENDPOINT",
                        help="router endpoint (default: the running lab's, else "
                             f"{DEFAULT_ROUTER_ENDPOINT})")
    parser.add_argument("--prefix", help="key prefix (default: the running lab's, else "
                        f"{DEFAULT_PREFIX})")


def serve_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--serve", action="store_true", help="then have the running lab's "
                        "analysis service answer bounds and zoom from the identified model")
    client_flags(parser)
