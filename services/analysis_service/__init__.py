"""The analysis service: answers bounds, zoom and model queries over Zenoh.

Queryables `<prefix>/analysis/bounds`, `/zoom` and `/model` reply on their own keys with
JSON (protocol.messages); bad parameters get `reply_err` with an ErrorReply that names the
parameter and its allowed range. The model is the paper's (protocol.messages.FixationModel,
overridable in the `[model]` table of the config file) until `analysis/load?path=...` loads
one identified from sessions (a model.json from `fixlab analyze` or `fixlab campaign`);
`analysis/load?paper=1` goes back. Bounds and zoom answers name the model they used.
`load` reads only model files under $FIXLAB_HOME or `[analysis] models_dir`
(services/analysis_service/models.py), checks the model (a stable loop, positive constants), and
remembers the choice in $FIXLAB_HOME, so that a restarted service answers from it again.
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

import msgspec
import zenoh

from analysis.predictive import Predictor
from protocol.codec import encode
from protocol.config import ServiceConfig
from protocol.messages import FixationModel
from services.analysis_service.core import AnalysisCore, QueryError, parse_model_file
from services.analysis_service.models import model_roots, read_model_file, save_choice, saved_choice
from services.home import fixlab_home
from services.params import only
from services.runner import (
    ServiceContext,
    query_params,
    run_service,
    service_main,
    service_parser,
)

NAME = "analysis"

Answer = Callable[..., msgspec.Struct]


def main(config: ServiceConfig, log: logging.Logger) -> int:
    """Serve the analysis queryables until SIGTERM/SIGINT."""
    core = AnalysisCore(config.model, config.optics, Predictor.from_head(config.head))
    home = fixlab_home()
    roots = model_roots(home, config.analysis.models_dir)
    max_bytes = config.analysis.max_model_bytes

    def read(given: str) -> tuple[Path, FixationModel]:
        path, raw = read_model_file(given, roots, max_bytes)
        return path, parse_model_file(raw, str(path))

    def remember(path: Path | None) -> None:
        try:
            save_choice(home, path)
        except OSError as exc:
            log.warning("cannot remember the model in %s: %s (a restart forgets it)", home,
                        exc.strerror or exc)

    def load(params: Mapping[str, str], *, stamp_s: float, seq: int) -> msgspec.Struct:
        only(params, ("path", "paper"))
        if params.get("paper") == "1":
            core.model = config.model
            remember(None)
        elif "path" in params:
            path, core.model = read(params["path"])
            remember(path)
        else:
            raise QueryError("give path=<model.json or its folder>, or paper=1",
                             parameter="path")
        log.info("model now: %s", core.model.source)
        return core.model_info({}, stamp_s=stamp_s, seq=seq)

    if (previous := saved_choice(home)) is not None:  # checked again, as a load is
        try:
            _, model = read(previous)
            core.model = model
            log.info("model loaded before the restart: %s (%s)", model.source, previous)
        except QueryError as exc:
            log.warning("the model loaded before the restart is not usable now: %s; "
                        "answering from %s", exc, config.model.source)

    def setup(context: ServiceContext) -> None:
        keys = context.keys
        for key, answer in ((keys.analysis_bounds, core.bounds), (keys.analysis_zoom, core.zoom),
                            (keys.analysis_model, core.model_info), (keys.analysis_load, load)):
            context.declare_queryable(key, _answering(context, key, answer))
        context.log.info("model: %s", config.model.source)

    return run_service(NAME, config, setup, log=log)


def _answering(context: ServiceContext, key: str, answer: Answer) -> Callable[[zenoh.Query], None]:
    def handle(query: zenoh.Query) -> None:
        params = query_params(query)
        stamp_s, seq = context.stamper.next(key)
        # (a QueryError becomes the reply_err, logged shortened: ServiceContext.declare_queryable)
        query.reply(key, encode(answer(params, stamp_s=stamp_s, seq=seq)))

    return handle


def parser() -> argparse.ArgumentParser:
    return service_parser(NAME, __doc__ or "")


def cli(argv: Sequence[str] | None = None) -> int:
    return service_main(parser(), argv, main)
