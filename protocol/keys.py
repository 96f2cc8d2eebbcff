"""The Zenoh key space: one table, every key built from the prefix.

No key string is typed anywhere else in fixlab. Each row also says who publishes on the key
(or serves it, or holds its token) and who subscribes (or asks, or watches): the router's
access rules are built from the publishers (services/security.py), and the README's key
table is generated from this one (`fixlab keys --markdown`; tests/protocol/test_keys.py).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Final, Literal

DEFAULT_PREFIX: Final = "fixlab"
REPLAY_PREFIX: Final = "fixlab-replay"
DEFAULT_ROUTER_ENDPOINT: Final = "tcp/127.0.0.1:7447"

KeyKind = Literal["liveliness", "queryable", "pub"]


# Who stands on either side of a key besides the services themselves.
EVERY_SERVICE: Final = "every service"
ADMIN: Final = "admin"  # the command line's identity: `fixlab run`, `campaign`, `sessions`, ...
RUN: Final = ("fixlab run", "fixlab campaign")  # a run's client (services/experiment.py)


@dataclass(frozen=True, slots=True)
class KeySpec:
    """One row of the key table: a key below the prefix, what kind it is, what it carries,
    who publishes it (serves the queryable, holds the token) and who subscribes to it (asks
    the queryable, watches the token). The recorder records every `pub` key while a
    session is open (camera fields only when the session asks for them)."""

    name: str
    suffix: str
    kind: KeyKind
    what: str
    publisher: str
    subscribers: tuple[str, ...]


KEY_TABLE: Final[tuple[KeySpec, ...]] = (
    KeySpec("alive", "alive/<service>", "liveliness",
            "one token per running service (router, analysis, world, ...)",
            EVERY_SERVICE, ("fixlab up", "fixlab status", *RUN)),
    KeySpec("analysis_bounds", "analysis/bounds", "queryable",
            "`focal_mm` + `freq_hz` or `velocity_dps`, optional `margin` -> BoundsReply JSON",
            "analysis", ("fixlab bounds",)),
    KeySpec("analysis_zoom", "analysis/zoom", "queryable",
            "`amplitude_deg` + `freq_hz`, or `velocity_dps`, optional `margin` -> ZoomReply JSON",
            "analysis", ("fixlab zoom",)),
    KeySpec("analysis_model", "analysis/model", "queryable",
            "the model in use and where it came from -> ModelReply JSON",
            "analysis", RUN),
    KeySpec("analysis_load", "analysis/load", "queryable",
            "`path` (an identified model.json, or the folder holding it, under $FIXLAB_HOME "
            "or `[analysis] models_dir`), or `paper=1`: use that model from now on -> "
            "ModelReply JSON",
            "analysis", ("fixlab analyze --serve", "fixlab campaign --serve")),
    KeySpec("recorder_sessions", "recorder/sessions", "queryable",
            "JSON list of recorded sessions (SessionInfo)",
            "recorder", ("fixlab sessions",)),
    KeySpec("recorder_fetch", "recorder/fetch", "queryable",
            "`name`, optional `file` (mcap, summary), `offset`, `size` (bytes): a piece of a "
            "recorded session's file (payload) with its SessionChunk (attachment: the file's "
            "size and SHA-256)",
            "recorder", ("fixlab sessions --fetch",)),
    KeySpec("recorder_start", "recorder/start", "queryable",
            "`name`, `experiment` (JSON), optional `frames` (0 none, 1 all, n every n-th), "
            "optional `client` (the id of a recorder/client token the caller holds): start "
            "a session -> SessionInfo",
            "recorder", RUN),
    KeySpec("recorder_stop", "recorder/stop", "queryable",
            "`outcome` (completed, failed, aborted), optional `reason`, optional `name` (only "
            "that session; an error says how it ended if it has): end it -> SessionInfo",
            "recorder", (*RUN, "fixlab sessions --close")),
    KeySpec("recorder_client", "recorder/client/<id>", "liveliness",
            "held by the client that started a session or the zoom controller with "
            "`client=<id>`: when it goes, the recorder closes the session as failed and the "
            "zoom controller stops",
            ADMIN, ("recorder", "zoom-controller")),
    KeySpec("recorder_status", "recorder/status", "pub",
            "a session opened or ended (and how: completed, failed with its reason, closed "
            "by timeout): SessionInfo",
            "recorder", RUN),
    KeySpec("config", "config/<service>", "queryable",
            "each service's configuration (ServiceConfig JSON, and what it chose at start-up)",
            EVERY_SERVICE, ("recorder",)),
    KeySpec("world_truth", "world/truth", "pub",
            "ground truth at 113 Hz, for tests and validation only: TruthSample (world clock)",
            "world", ("recorder", *RUN)),
    KeySpec("world_encoder", "world/encoder", "pub",
            "the pan encoder at 565 Hz: EncoderSample (world clock)",
            "world", ("head-controller", "recorder")),
    # `@field` is a verbatim chunk: wildcards do not match it, so a subscriber to `fixlab/**`
    # does not pull 18 MB/s of pixels it did not ask for by name.
    KeySpec("world_field", "world/@field", "pub",
            "camera fields at 59.94 Hz: raw mono8 payload, CameraField JSON attachment "
            "(a verbatim `@` chunk: `**` does not match it)",
            "world", ("vision", "recorder")),
    KeySpec("world_events", "world/events", "pub",
            "refused commands, dead-man stops, dropped fields: WorldEvent",
            "world", ("recorder",)),
    KeySpec("world_status", "world/status", "pub",
            "the world's health once a second (world clock): `renderer` and `renderer_reason` "
            "(chosen at start-up by measured cost), `render_ms_p50` (a field, all sub-steps, "
            "last second), `real_time_factor` (since start) and `window_real_time_factor` "
            "over `window_s`, `sim_time_s`, `steps`, `slips`, `fields`, `fields_dropped` "
            "(since start), `step_late_ms_p99` (last second), `step_late` and each pan "
            "command's age when taken (`head_to_world`, since start), the commands it refused "
            "by kind (`refused`, since start: a run during which any were fails), its "
            "`clock`: WorldStatus",
            "world", ("recorder", *RUN)),
    KeySpec("head_status", "head/status", "pub",
            "the head's timing once a second (head clock), since start: its loop's `period` "
            "and `missed` cycles, each visual error's age when taken (`vision_to_head`), its "
            "`clock`: HeadStatus",
            "head-controller", ("recorder", *RUN)),
    KeySpec("vision_status", "vision/status", "pub",
            "vision's timing once a second (vision clock), since start: each field's age at "
            "arrival (`world_to_vision`), its `clock`: VisionStatus",
            "vision", ("recorder", *RUN)),
    KeySpec("world_cmd_pan", "world/cmd/pan", "pub",
            "pan command to the world (the world subscribes): PanCommand",
            "head-controller", ("world", "recorder")),
    KeySpec("world_cmd_zoom", "world/cmd/zoom", "pub",
            "zoom command to the world: ZoomCommand",
            "head-controller", ("world", "recorder")),
    KeySpec("world_cmd_arc", "world/cmd/arc", "pub",
            "target-arm arc setpoint to the world: ArcSetpoint",
            "target-robot", ("world", "recorder")),
    KeySpec("head_record", "head/record", "pub",
            "the paper's 565 Hz data record: HeadRecord (head clock)",
            "head-controller", ("recorder", "zoom-controller", *RUN)),
    KeySpec("head_events", "head/events", "pub",
            "the head stops or resumes commanding, and why: HeadEvent",
            "head-controller", ("recorder", *RUN)),
    KeySpec("head_zoom", "head/zoom", "queryable",
            "`focal_mm`: set the zoom through the head (refused outside the lens)",
            "head-controller", (*RUN, "zoom-controller")),
    KeySpec("head_law", "head/law", "queryable",
            "`law=p|predictive`: the head's control law from now on (its parameters the "
            "head's [head] configuration)",
            "head-controller", RUN),
    KeySpec("zoom_auto", "zoom/auto", "queryable",
            "`margin` (0, 1] [`focal_mm` to start from] [`hold_s`] [`client`: the id of a "
            "recorder/client token the caller holds, which it stops with]: the zoom "
            "controller zooms from now on (`off=1`: it stops) -> ZoomControlStatus JSON",
            "zoom-controller", RUN),
    KeySpec("zoom_status", "zoom/status", "pub",
            "the zoom controller's estimate and decision, 10 Hz while active: "
            "ZoomControlStatus", "zoom-controller", ("recorder", *RUN)),
    KeySpec("vision_error", "vision/error", "pub",
            "visual error per field: VisionError (vision clock)",
            "vision", ("head-controller", "recorder")),
    KeySpec("target_pose", "target/pose", "pub",
            "the robot's independent 50 Hz log: TargetPose (robot clock)",
            "target-robot", ("recorder",)),
    KeySpec("target_motion", "target/motion", "queryable",
            "`kind=sinusoid;amplitude_deg;period_s[;cycles]` or `kind=ramp;velocity_dps"
            "[;arc_deg]`, optional `radius_m` -> MotionPlan JSON, or an error",
            "target-robot", RUN),
    KeySpec("target_stop", "target/stop", "queryable", "abort the running motion",
            "target-robot", RUN),
    KeySpec("target_status", "target/status", "pub",
            "a motion started, finished or was aborted: MotionStatus",
            "target-robot", ("recorder", *RUN)),
)


def markdown_table(prefix: str = DEFAULT_PREFIX) -> str:
    """The key table as the README shows it (`fixlab keys --markdown` prints it)."""
    def who(name: str) -> str:
        if name == ADMIN:
            return "admin (the command line)"
        return f"`{name}`" if name.startswith("fixlab ") else name

    lines = ["| key | kind | published / served by | subscribed / asked by | what |",
             "| --- | --- | --- | --- | --- |"]
    for spec in KEY_TABLE:
        cells = (f"`{prefix}/{spec.suffix}`", spec.kind, who(spec.publisher),
                 ", ".join(who(s) for s in spec.subscribers), spec.what)
        lines.append("| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |")
    return "\n".join(lines) + "\n"


_SUFFIX_BY_NAME: Final = {spec.name: spec.suffix for spec in KEY_TABLE}


@functools.cache
def _named_key(prefix: str, name: str) -> str:
    # Cached: the services' loops look their keys up on every message.
    return f"{prefix}/{_SUFFIX_BY_NAME[name]}"


@dataclass(frozen=True, slots=True)
class Keys:
    """The concrete key expressions under one prefix (`fixlab` live, `fixlab-replay` replays)."""

    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        if not self.prefix or self.prefix.startswith("/") or self.prefix.endswith("/") or any(
            c in self.prefix for c in "*$?#"
        ):
            raise ValueError(f"invalid key prefix {self.prefix!r}: need a key without wildcards")

    def _key(self, suffix: str) -> str:
        return f"{self.prefix}/{suffix}"

    def _named(self, name: str) -> str:
        return _named_key(self.prefix, name)

    def alive(self, service: str) -> str:
        """The liveliness token of one service."""
        if not service or "/" in service or "*" in service:
            raise ValueError(f"invalid service name {service!r}")
        return self._key(f"alive/{service}")

    def config(self, service: str) -> str:
        """The queryable with a service's configuration."""
        return self._key(f"config/{service}")

    @property
    def config_all(self) -> str:
        return self._key("config/*")

    @property
    def alive_all(self) -> str:
        """Matches every service's liveliness token."""
        return self._key("alive/*")

    @property
    def all(self) -> str:
        """Matches every key of the lab (what the recorder subscribes to)."""
        return self._key("**")

    @property
    def analysis_bounds(self) -> str:
        return self._named("analysis_bounds")

    @property
    def analysis_zoom(self) -> str:
        return self._named("analysis_zoom")

    @property
    def analysis_model(self) -> str:
        return self._named("analysis_model")

    @property
    def analysis_load(self) -> str:
        return self._named("analysis_load")

    @property
    def recorder_sessions(self) -> str:
        return self._named("recorder_sessions")

    @property
    def recorder_fetch(self) -> str:
        return self._named("recorder_fetch")

    @property
    def recorder_start(self) -> str:
        return self._named("recorder_start")

    @property
    def recorder_stop(self) -> str:
        return self._named("recorder_stop")

    def recorder_client(self, client_id: str) -> str:
        """The liveliness token a run's client holds while its session records."""
        return self._key(f"recorder/client/{client_id}")

    @property
    def recorder_client_all(self) -> str:
        return self._key("recorder/client/*")

    def with_prefix(self, key: str, prefix: str) -> str:
        """The same key under another prefix (for replays)."""
        head = self._key("")
        if not key.startswith(head):
            raise ValueError(f"{key!r} is not under {self.prefix!r}")
        return f"{prefix}/{key[len(head):]}"

    def name_of(self, key: str) -> str | None:
        """The key table's name for a concrete key of this prefix (None if not in the table)."""
        for spec in KEY_TABLE:
            if "<" not in spec.suffix and self._key(spec.suffix) == key:
                return spec.name
        return None

    @property
    def world_truth(self) -> str:
        return self._named("world_truth")

    @property
    def world_encoder(self) -> str:
        return self._named("world_encoder")

    @property
    def world_field(self) -> str:
        return self._named("world_field")

    @property
    def world_events(self) -> str:
        return self._named("world_events")

    @property
    def world_status(self) -> str:
        return self._named("world_status")

    @property
    def head_status(self) -> str:
        return self._named("head_status")

    @property
    def vision_status(self) -> str:
        return self._named("vision_status")

    @property
    def recorder_status(self) -> str:
        return self._named("recorder_status")

    @property
    def world_cmd_pan(self) -> str:
        return self._named("world_cmd_pan")

    @property
    def world_cmd_zoom(self) -> str:
        return self._named("world_cmd_zoom")

    @property
    def world_cmd_arc(self) -> str:
        return self._named("world_cmd_arc")

    @property
    def head_record(self) -> str:
        return self._named("head_record")

    @property
    def head_events(self) -> str:
        return self._named("head_events")

    @property
    def head_zoom(self) -> str:
        return self._named("head_zoom")

    @property
    def zoom_auto(self) -> str:
        return self._named("zoom_auto")

    @property
    def zoom_status(self) -> str:
        return self._named("zoom_status")

    @property
    def head_law(self) -> str:
        return self._named("head_law")

    @property
    def target_motion(self) -> str:
        return self._named("target_motion")

    @property
    def target_stop(self) -> str:
        return self._named("target_stop")

    @property
    def target_status(self) -> str:
        return self._named("target_status")

    @property
    def vision_error(self) -> str:
        return self._named("vision_error")

    @property
    def target_pose(self) -> str:
        return self._named("target_pose")

    def service_of_alive_key(self, key: str) -> str:
        """The service name in a liveliness key (`fixlab/alive/world` -> `world`)."""
        head = self._key("alive/")
        if not key.startswith(head):
            raise ValueError(f"{key!r} is not a liveliness key under {self.prefix!r}")
        return key[len(head):]
