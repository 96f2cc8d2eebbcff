"""`fixlab view`: the running lab (or a replay, `--prefix fixlab-replay`) in the browser.

A client of its own, in its own process: Zenoh callbacks only keep the newest samples
(fields thinned as they arrive, ViewRates), and a display thread turns them into what is
shown (services/view_core.py) and sends it as one batch per field shown (--field-hz).
Nothing the loop waits for passes through it. Three ways to show it:

- its own page (default, services/view_web.py): http://127.0.0.1:PORT, drawn with canvas 2D
  from a Server-Sent-Events stream; it keeps up in a software-rendered browser.
- `--rerun`: Rerun's web viewer, `rerun --serve-web`, bound to 127.0.0.1, from the rerun-sdk
  package (works offline); this process logs to it over gRPC. WebGL: for a machine with a GPU.
- `--foxglove`: Foxglove's WebSocket protocol (foxglove-sdk), for Foxglove's app to connect
  to at ws://127.0.0.1:PORT: the field as foxglove.RawImage, the rest as JSON.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol

import cv2
import msgspec
import numpy as np
import numpy.typing as npt
import zenoh

from protocol.codec import DecodeError, decode
from protocol.config import ServiceConfig
from protocol.keys import Keys
from protocol.messages import (
    CameraField,
    FixationModel,
    HeadRecord,
    ModelReply,
    Optics,
    VisionError,
    WorldStatus,
)
from services.bus import utc_clock
from services.client import AliveWatcher, query
from services.sessions import hlc_epoch_ns
from services.view_core import (
    PLOT_WINDOW_S,
    STATUS_DELAY,
    STATUS_OVERLAY,
    STATUS_SHOWN,
    FieldOverlay,
    Frame,
    HeadHistory,
    Throttle,
    ViewRates,
    exposure_end_epoch_s,
    field_overlay,
    shrink,
    template_px,
)
from sim.assets import TARGET_PLATE_M

LAB_SERVICES = ("world", "target-robot", "vision", "head-controller", "recorder", "analysis")
FIELD_WAIT_S = 0.25  # how long a field waits for its match before it is shown without it


def _epoch_s(sample: zenoh.Sample) -> float:
    ns = hlc_epoch_ns(str(sample.timestamp)) if sample.timestamp is not None else None
    return ns / 1e9 if ns is not None else time.time()


@dataclass
class _Field:
    pixels: bytes
    meta: CameraField
    epoch_s: float  # the router's HLC time of the field
    arrived_s: float  # monotonic


@dataclass
class _Feed:
    """What the callbacks keep, under one lock; the display thread takes it."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    newest: _Field | None = None
    matches: dict[int, VisionError] = field(default_factory=dict)  # by field seq
    records: deque[tuple[float, HeadRecord]] = field(default_factory=lambda: deque(maxlen=5000))
    world: WorldStatus | None = None
    malformed: int = 0


class Sink(Protocol):
    def show(self, frame: Frame) -> None: ...
    def close(self) -> None: ...


class LabView:
    """Subscribes to a lab and makes a Frame per display tick."""

    def __init__(self, session: zenoh.Session, keys: Keys, rates: ViewRates, *,
                 model: FixationModel, optics: Optics, model_source: str,
                 config: ServiceConfig) -> None:
        self.keys, self.rates, self.model, self.optics = keys, rates, model, optics
        self.model_source = model_source
        self.config = config
        self.feed = _Feed()
        self.history = HeadHistory(rates.window_s)
        # Twice the rate shown: a field kept always has a newer one behind it, so a field
        # that arrives just before each tick (its match not yet in) cannot lock out the rest.
        self._field_gate = Throttle(2 * rates.field_hz)
        self._plot_gate = Throttle(rates.plot_hz)
        self._target_gate = Throttle(rates.plot_hz)
        self._head_to_epoch_s = 0.0  # epoch minus the head's clock, from the newest record
        self._shown_seq: int | None = None
        self._last_u: float | None = None
        self.alive = AliveWatcher(session, keys)
        self._subscribers = [
            session.declare_subscriber(keys.world_field, self._on_field),
            session.declare_subscriber(keys.vision_error, self._on_vision),
            session.declare_subscriber(keys.head_record, self._on_record),
            session.declare_subscriber(keys.world_status, self._on_world),
        ]

    # --- callbacks: keep, never compute -----------------------------------------------------

    def _on_field(self, sample: zenoh.Sample) -> None:
        now = time.monotonic()
        if not self._field_gate.due(now) or sample.attachment is None:
            return  # thinned before its bytes are copied
        try:
            meta = decode(sample.attachment.to_bytes(), CameraField)
        except DecodeError:
            self.feed.malformed += 1
            return
        got = _Field(sample.payload.to_bytes(), meta, _epoch_s(sample), now)
        with self.feed.lock:
            self.feed.newest = got

    def _on_vision(self, sample: zenoh.Sample) -> None:
        try:
            error = decode(sample.payload.to_bytes(), VisionError)
        except DecodeError:
            self.feed.malformed += 1
            return
        with self.feed.lock:
            self.feed.matches[error.field_seq] = error
            while len(self.feed.matches) > 120:
                del self.feed.matches[next(iter(self.feed.matches))]

    def _on_record(self, sample: zenoh.Sample) -> None:
        try:
            record = decode(sample.payload.to_bytes(), HeadRecord)
        except DecodeError:
            self.feed.malformed += 1
            return
        with self.feed.lock:
            self.feed.records.append((_epoch_s(sample), record))

    def _on_world(self, sample: zenoh.Sample) -> None:
        try:
            status = decode(sample.payload.to_bytes(), WorldStatus)
        except DecodeError:
            self.feed.malformed += 1
            return
        with self.feed.lock:
            self.feed.world = status

    # --- the display tick -------------------------------------------------------------------

    def frame(self) -> Frame:
        with self.feed.lock:
            records = list(self.feed.records)
            self.feed.records.clear()
            got = self.feed.newest
            match = self.feed.matches.get(got.meta.seq) if got is not None else None
            before = (max((s for s in self.feed.matches if got and s < got.meta.seq),
                          default=None))
            previous = self.feed.matches.get(before) if before is not None else None
            world = self.feed.world
        for epoch_s, record in records:
            self.history.add(record)
            self._head_to_epoch_s = epoch_s - record.stamp_s
        shown = [(t, r) for t, r in records if self._plot_gate.due(t)]
        t_rec, target = self.history.new_target(self.model.T_V_s, self.model.K_V)
        targets = [(float(t) + self._head_to_epoch_s, float(v)) for t, v in
                   zip(t_rec, target, strict=True) if self._target_gate.due(float(t))]
        image = overlay = None
        field_epoch = exposure = None
        focal = None
        rates_line = ""
        fresh = got is not None and got.meta.seq != self._shown_seq
        if got is not None and fresh and (
                match is not None or time.monotonic() - got.arrived_s > FIELD_WAIT_S):
            self._shown_seq = got.meta.seq
            last_u = previous.u_px if previous is not None and not previous.lost else None
            size = template_px(self.optics, got.meta.focal_mm, TARGET_PLATE_M,
                               self.config.vision.target_distance_m)
            try:
                image = shrink(got.pixels, got.meta.width_px, got.meta.height_px,
                               self.rates.field_scale)
                overlay = field_overlay(got.meta, match, last_u, self.optics,
                                        search_margin_deg=self.config.vision.search_margin_deg,
                                        template_px=size, scale=self.rates.field_scale)
            except ValueError:
                image = None
            field_epoch = got.epoch_s
            exposure = exposure_end_epoch_s(got.epoch_s, got.meta)
            focal = got.meta.focal_mm
            rates_line = self.rates.brief(self.config.world.field_rate_hz,
                                          got.meta.width_px, got.meta.height_px)
            if image is not None:
                image = _stamped(image, exposure)
        status = self._status(world, got, match)
        return Frame(now_epoch_s=time.time(), field_image=image, field_epoch_s=field_epoch,
                     exposure_end_epoch_s=exposure, overlay=overlay, records=shown,
                     target=targets, status_markdown=status, focal_mm=focal,
                     rates_line=rates_line)

    def _status(self, world: WorldStatus | None, got: _Field | None,
                match: VisionError | None) -> str:
        alive = self.alive.alive
        services = " · ".join(f"{'●' if s in alive else '○ DOWN'} {s}" for s in LAB_SERVICES)
        lines = [f"**services** {services}"]
        if got is not None:
            k = got.meta
            fov = 2 * math.degrees(math.atan(self.optics.sensor_width_mm / 2 / k.focal_mm))
            age_ms = (time.time() - exposure_end_epoch_s(got.epoch_s, k)) * 1e3
            lines.append(f"**focal length** {k.focal_mm:.1f} mm (FOV {fov:.2f}°, ±FOV/2 "
                         f"{fov / 2:.2f}°) · renderer {k.renderer}")
            lines.append(f"**{STATUS_DELAY}** exposure end → this view sent it: {age_ms:.0f} ms "
                         "(the field's stamp is its exposure end, epoch)")
            lines.append(f"**{STATUS_SHOWN}** " + self.rates.describe(
                self.config.world.field_rate_hz, k.width_px, k.height_px))
            lines.append(f"**{STATUS_OVERLAY}** red the ±FOV/2 frame, yellow the matcher's "
                         "window (around its last match), green the target found")
        if match is not None:
            lines.append(f"**match** score {match.score:.2f}, visual error "
                         f"{match.visual_error_deg:+.3f}° {'LOST' if match.lost else ''}")
        period = self.history.period_ms()
        if period is not None:
            lines.append(f"**head loop** period p50 {period[0]:.2f} ms, p99 {period[1]:.2f} "
                         "ms (its record's stamps, last second)")
        if world is not None:
            lines.append(f"**world** real time x{world.window_real_time_factor:.2f}, field "
                         f"render {world.render_ms_p50:.1f} ms, slips {world.slips}, fields "
                         f"dropped {world.fields_dropped}")
        lines.append(f"**target** reconstructed as pan + error(t+T_V)/K_V, T_V "
                     f"{self.model.T_V_s * 1e3:.0f} ms, K_V {self.model.K_V:g} "
                     f"({self.model_source}) · prefix {self.keys.prefix}")
        return "\n\n".join(lines)

    def close(self) -> None:
        for subscriber in self._subscribers:
            subscriber.undeclare()
        self.alive.close()


def _stamped(image: npt.NDArray[np.uint8], exposure_end_epoch_s: float
             ) -> npt.NDArray[np.uint8]:
    """The image with its exposure time written in (read off a screenshot, against the time
    it was taken: the delay from exposure to the browser)."""
    out = image.copy()
    text = utc_clock(exposure_end_epoch_s)
    cv2.rectangle(out, (0, 0), (min(out.shape[1] - 1, 150), 14), 0, -1)
    cv2.putText(out, "exp " + text, (2, 11), cv2.FONT_HERSHEY_SIMPLEX, 0.38, 255, 1,
                cv2.LINE_AA)
    return out


# --- Rerun ----------------------------------------------------------------------------------


# RGB, Rerun's order (cv2 draws a colour tuple as given).
_FRAME_RGB, _WINDOW_RGB, _TARGET_RGB = (230, 60, 60), (240, 200, 40), (40, 220, 90)


def with_overlay(image: npt.NDArray[np.uint8], overlay: FieldOverlay | None
                  ) -> npt.NDArray[np.uint8]:
    """The shown field as RGB with the overlay drawn in: red the +-FOV/2 frame, yellow the
    matcher's window, green the target found."""
    rgb = np.ascontiguousarray(np.repeat(image[:, :, None], 3, axis=2))
    if overlay is None:
        return rgb
    boxes = [(overlay.frame, _FRAME_RGB), (overlay.window, _WINDOW_RGB),
             (overlay.target, _TARGET_RGB)]
    for box, color in boxes:
        if box is not None:
            corners = np.round(np.array(box.corners()[:4])).astype(np.int32)
            cv2.polylines(rgb, [corners], isClosed=True, color=color, thickness=1)
    return rgb


class RerunSink:
    """Rerun's web viewer, served on loopback by the `rerun` binary of rerun-sdk. Each batch
    is a few messages: a column per plot, the field and its overlay, the text. The viewer
    takes in messages for ~10 ms per frame it draws; in a software-rendered browser on a
    loaded CPU, a frame every few seconds, so every message counts (ViewRates)."""

    def __init__(self, web_port: int, grpc_port: int, rates: ViewRates) -> None:
        import rerun as rr
        import rerun.blueprint as rrb

        self.rr = rr
        binary = shutil.which("rerun", path=str(Path(sys.executable).parent)) or "rerun"
        # Its own process group: the `rerun` script starts the viewer's binary as a child.
        # The server keeps what was sent for viewers that connect later and replays it first,
        # oldest first; 32 MiB (two minutes at the default rates; 256 MiB was a quarter of an
        # hour) bounds what a browser that connects late must take in first.
        # (`--newest-first` replayed the buffer newest first, then went back through it: the
        # time cursor stopped at the moment the browser connected while the viewer spent
        # minutes taking in older data.)
        self.server = subprocess.Popen(
            [binary, "--serve-web", "--bind", "127.0.0.1", "--port", str(grpc_port),
             "--web-viewer-port", str(web_port), "--server-memory-limit", "32MiB"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
        self.url = (f"http://127.0.0.1:{web_port}/?url=rerun%2Bhttp%3A%2F%2F127.0.0.1%3A"
                    f"{grpc_port}%2Fproxy")
        rr.init("fixlab view", spawn=False)
        deadline = time.monotonic() + 30
        while True:  # the server takes a moment to listen
            try:
                rr.connect_grpc(f"rerun+http://127.0.0.1:{grpc_port}/proxy")
                break
            except Exception:
                if time.monotonic() > deadline or self.server.poll() is not None:
                    self.close()
                    raise
                time.sleep(0.2)
        # The plots show the last PLOT_WINDOW_S: drawing all of a long run would slow each
        # software-rendered frame, and with it the viewer's intake.
        recent = rrb.VisibleTimeRange("time", start=rrb.TimeRangeBoundary.cursor_relative(
            seconds=-PLOT_WINDOW_S), end=rrb.TimeRangeBoundary.cursor_relative())
        rr.send_blueprint(rrb.Blueprint(
            rrb.Horizontal(
                rrb.Vertical(
                    rrb.Spatial2DView(name="camera field", origin="camera"),
                    rrb.TextDocumentView(name="lab", origin="status"),
                    row_shares=[3, 2]),
                # One plot, all in degrees (the focal length is in the text): each view
                # more is drawing time per frame, each entity more a message per batch.
                rrb.TimeSeriesView(name="pan, reconstructed target, visual error, ±FOV/2 "
                                   "(deg)", origin="plots", time_ranges=recent),
                column_shares=[1, 1]),
            rrb.TimePanel(state="collapsed"), collapse_panels=True))
        # pan, visual error and +-FOV/2 as four series of one entity (one message a batch);
        # the target, reconstructed at other stamps, its own.
        rr.log("plots/head", rr.SeriesLines(
            names=["pan", "visual error", "+FOV/2", "-FOV/2"],
            colors=[[40, 170, 160], [230, 200, 60], [200, 60, 60], [200, 60, 60]]),
            static=True)
        rr.log("plots/target", rr.SeriesLines(names="reconstructed target",
                                              colors=[150, 190, 60]), static=True)
        self._fov_half_deg: float | None = None

    def _column(self, entity: str, times_s: list[float],
                values: list[float] | list[list[float]]) -> None:
        if times_s:
            rr = self.rr
            rr.send_columns(entity, indexes=[rr.TimeColumn("time", timestamp=times_s)],
                            columns=rr.Scalars.columns(scalars=values))

    def show(self, frame: Frame) -> None:
        rr = self.rr
        if frame.overlay is not None:
            self._fov_half_deg = frame.overlay.fov_half_deg
        half = self._fov_half_deg
        if half is not None:  # from the first field on
            self._column("plots/head", [t for t, _ in frame.records],
                         [[r.pan_deg, r.visual_error_deg, half, -half]
                          for _, r in frame.records])
        self._column("plots/target", [t for t, _ in frame.target],
                     [v for _, v in frame.target])
        if frame.field_image is not None and frame.field_epoch_s is not None:
            rr.set_time("time", timestamp=frame.field_epoch_s)
            # The overlay drawn into the image: one message a field, not two. Static, as the
            # text: the viewer shows the newest it has taken in wherever its time cursor is
            # (a software-rendered viewer's cursor, playing rather than following, lagged
            # the data), and keeps only that one.
            rr.log("camera/field", rr.Image(with_overlay(frame.field_image, frame.overlay)),
                   static=True)
        rr.log("status", rr.TextDocument(frame.status_markdown,
                                         media_type=rr.MediaType.MARKDOWN), static=True)

    def close(self) -> None:
        try:
            self.rr.disconnect()
        finally:
            try:
                os.killpg(self.server.pid, signal.SIGTERM)
                self.server.wait(5)
            except subprocess.TimeoutExpired:
                os.killpg(self.server.pid, signal.SIGKILL)
                self.server.wait(5)
            except ProcessLookupError:
                pass


# --- Foxglove -------------------------------------------------------------------------------


class FoxgloveSink:
    """Foxglove's WebSocket protocol on loopback (foxglove-sdk): `/camera` (RawImage),
    `/head` and `/target` (JSON, thinned), `/status` (JSON)."""

    def __init__(self, port: int) -> None:
        import foxglove
        from foxglove.channels import RawImageChannel

        self.fg = foxglove
        self.server = foxglove.start_server(name="fixlab", host="127.0.0.1", port=port)
        self.url = f"ws://127.0.0.1:{port}"
        self.camera = RawImageChannel("/camera")
        self.head = foxglove.Channel("/head", message_encoding="json", schema=_schema(
            "fixlab.view.Head",
            {"pan_deg": "number", "visual_error_deg": "number", "fov_half_deg": "number"}))
        self.target = foxglove.Channel("/target", message_encoding="json", schema=_schema(
            "fixlab.view.Target", {"target_deg": "number"}))
        self.status = foxglove.Channel("/status", message_encoding="json", schema=_schema(
            "fixlab.view.Status", {"text": "string", "focal_mm": "number"}))
        self._fov_half = math.nan

    def show(self, frame: Frame) -> None:
        from foxglove.messages import RawImage, Timestamp

        for t, record in frame.records:
            self.head.log({"pan_deg": record.pan_deg, "visual_error_deg":
                           record.visual_error_deg, "fov_half_deg": self._fov_half},
                          log_time=int(t * 1e9))
        for t, target in frame.target:
            self.target.log({"target_deg": target}, log_time=int(t * 1e9))
        if frame.field_image is not None and frame.field_epoch_s is not None:
            if frame.overlay is not None:
                self._fov_half = frame.overlay.fov_half_deg
            ns = int(frame.field_epoch_s * 1e9)
            h, w = frame.field_image.shape
            self.camera.log(RawImage(timestamp=Timestamp(sec=ns // 10**9, nsec=ns % 10**9),
                                     frame_id="camera", width=w, height=h, encoding="mono8",
                                     step=w, data=frame.field_image.tobytes()), log_time=ns)
        self.status.log({"text": frame.status_markdown, "focal_mm": frame.focal_mm or 0.0},
                        log_time=int(frame.now_epoch_s * 1e9))

    def close(self) -> None:
        self.server.stop()


def _schema(name: str, fields: dict[str, str]) -> Any:
    """A named JSON Schema for a foxglove-sdk channel."""
    import foxglove

    body = {"type": "object", "properties": {k: {"type": v} for k, v in fields.items()}}
    return foxglove.Schema(name=name, encoding="jsonschema", data=json.dumps(body).encode())


# --- running it -----------------------------------------------------------------------------


def lab_model(session: zenoh.Session, keys: Keys, config: ServiceConfig
              ) -> tuple[FixationModel, Optics, str]:
    """The model and optics the lab's analysis service uses (else the configuration's)."""
    for answer in query(session, keys.analysis_model, timeout_s=2.0):
        if answer.ok is not None:
            try:
                reply = msgspec.json.decode(answer.ok, type=ModelReply)
                return reply.model, reply.optics, "the lab's analysis service"
            except (msgspec.DecodeError, msgspec.ValidationError):
                break
    return config.model, config.optics, "the default model (no analysis service answered)"


def run_view(session: zenoh.Session, keys: Keys, sink: Sink, rates: ViewRates, *,
             config: ServiceConfig, stop: threading.Event, duration_s: float = math.inf,
             log: Any = None) -> int:
    """Show the lab until `stop` is set (or duration_s has passed); returns the frames
    shown."""
    model, optics, source = lab_model(session, keys, config)
    view = LabView(session, keys, rates, model=model, optics=optics, model_source=source,
                   config=config)
    shown = 0
    started = time.monotonic()
    try:
        while not stop.is_set() and time.monotonic() - started < duration_s:
            tick = time.monotonic()
            frame = view.frame()
            sink.show(frame)
            if log is not None and frame.exposure_end_epoch_s is not None:
                log(json.dumps({"shown_epoch_s": frame.now_epoch_s,
                                "exposure_end_epoch_s": frame.exposure_end_epoch_s,
                                "field_epoch_s": frame.field_epoch_s}))
            shown += 1
            stop.wait(max(0.0, rates.send_period_s - (time.monotonic() - tick)))
    finally:
        view.close()
    return shown


VIEWERS = ("page", "rerun", "foxglove")


def open_sink(viewer: str, *, port: int, grpc_port: int, rates: ViewRates,
              prefix: str) -> Sink:
    """`viewer` one of VIEWERS: the view's own page (services/view_web.py), Rerun's web
    viewer, or Foxglove's WebSocket protocol."""
    if viewer == "foxglove":
        return FoxgloveSink(port)
    if viewer == "rerun":
        return RerunSink(port, grpc_port, rates)
    if viewer == "page":
        from services.view_web import WebSink  # it imports this module

        return WebSink(port, prefix=prefix)
    raise ValueError(f"viewer {viewer!r} is not one of {', '.join(VIEWERS)}")


def sink_url(sink: Sink) -> str:
    url: str = getattr(sink, "url", "")
    return url


def view_main(session: zenoh.Session, keys: Keys, *, viewer: str, port: int,
              grpc_port: int, rates: ViewRates, config: ServiceConfig,
              duration_s: float = math.inf, trace: bool = False) -> int:
    """`fixlab view`: serve until interrupted (Ctrl-C) or duration_s has passed; with
    `trace`, one JSON line per shown field on stdout (when it was exposed and shown)."""
    try:
        sink = open_sink(viewer, port=port, grpc_port=grpc_port, rates=rates,
                         prefix=keys.prefix)
    except OSError as exc:
        print(f"fixlab view: cannot serve on 127.0.0.1:{port}: {exc}", file=sys.stderr)
        return 2
    what = {"page": "the lab's page", "rerun": "Rerun's viewer",
            "foxglove": "Foxglove (open connection: Foxglove WebSocket)"}[viewer]
    print(f"fixlab view: {what} at {sink_url(sink)} (lab prefix {keys.prefix}); Ctrl-C ends",
          file=sys.stderr, flush=True)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())  # `kill` ends it as Ctrl-C does
    try:
        run_view(session, keys, sink, rates, config=config, stop=stop, duration_s=duration_s,
                 log=(lambda line: print(line, flush=True)) if trace else None)
    except KeyboardInterrupt:
        pass
    finally:
        sink.close()
    return 0
