"""The head controller's pure core: the paper's proportional law (section 4.1).

Each cycle (565 Hz) it takes the latest encoder reading and the latest visual error and
commands a position increment of K_C x visual error (the pan motor turns it into a
velocity, see protocol.messages.PanCommand). K_V is not a controller gain: it is what the
optics do to the error before the controller sees it. With no fresh visual error for
`hold_after_s`, or the target reported lost, it commands nothing (0) and says so.
"""

from __future__ import annotations

from dataclasses import dataclass

from protocol.messages import EncoderSample, HeadRecord, VisionError


@dataclass(frozen=True, slots=True)
class Command:
    increment_deg: float
    tracking: bool
    visual_error_deg: float
    visual_error_age_s: float
    event: tuple[str, str] | None  # ("holding" | "tracking", why), when the state changes


class HeadController:
    def __init__(self, *, K_C: float, hold_after_s: float) -> None:
        self.K_C = K_C
        self.hold_after_s = hold_after_s
        self.pan_deg = 0.0
        self._error: VisionError | None = None
        self._error_received_s = float("-inf")
        self._tracking = False

    def on_encoder(self, pan_deg: float) -> None:
        self.pan_deg = pan_deg

    def on_visual_error(self, error: VisionError, received_s: float) -> None:
        self._error = error
        self._error_received_s = received_s

    def step(self, now_s: float) -> Command:
        """The command for this cycle, at `now_s` on the head's clock."""
        error = self._error
        age_s = now_s - self._error_received_s
        if error is None:
            tracking, why = False, "no visual error yet"
        elif error.lost:
            tracking, why = False, f"the vision server lost the target (score {error.score:.2f})"
        elif age_s > self.hold_after_s:
            tracking, why = False, (f"no visual error for {age_s * 1e3:.0f} ms "
                                    f"(> {self.hold_after_s * 1e3:.0f} ms)")
        else:
            tracking, why = True, "visual errors arriving"
        event = None
        if tracking != self._tracking:
            event = ("tracking" if tracking else "holding", why)
            self._tracking = tracking
        value = error.visual_error_deg if error is not None and not error.lost else 0.0
        return Command(increment_deg=self.K_C * value if tracking else 0.0, tracking=tracking,
                       visual_error_deg=value, visual_error_age_s=age_s if error else 0.0,
                       event=event)


def head_record(command: Command, pan_deg: float, stamp_s: float, seq: int) -> HeadRecord:
    """The paper's data record of one cycle."""
    return HeadRecord(stamp_s=stamp_s, seq=seq, pan_deg=pan_deg,
                      visual_error_deg=command.visual_error_deg,
                      visual_error_age_s=command.visual_error_age_s,
                      increment_deg=command.increment_deg, tracking=command.tracking)


def take_newest(controller: HeadController, encoder: list[EncoderSample],
                errors: list[VisionError], now_s: float) -> None:
    """Hand the controller the newest encoder reading and visual error that arrived since
    the last cycle (the error counts as received now), and empty both lists."""
    if encoder:
        controller.on_encoder(encoder[-1].pan_deg)
    if errors:
        controller.on_visual_error(errors[-1], now_s)
    encoder.clear()
    errors.clear()
