"""What the world publishes, from the simulated world's state (sim.world.SimWorld); shared
by the real-time world service and the virtual-time runner so both say the same thing."""

from __future__ import annotations

from collections.abc import Callable, Sequence

from protocol.backend import CommandRefused, Field
from protocol.messages import ArcSetpoint, CameraField, PanCommand, TruthSample, ZoomCommand
from sim.world import SimWorld

# Ground truth every 5th step (113 Hz): enough to validate against, and a fifth of the load
# it would put on the router, the recorder and every listener at 565 Hz.
TRUTH_EVERY = 5


def truth_sample(world: SimWorld, stamp_s: float, seq: int) -> TruthSample:
    target_deg, radius_m, pan_deg = world.truth()
    return TruthSample(stamp_s=stamp_s, seq=seq, target_deg=target_deg, pan_deg=pan_deg,
                       radius_m=radius_m)


def field_meta(world: SimWorld, frame: Field, stamp: Callable[[float], float], seq: int,
               readout_s: float) -> CameraField:
    """A field's metadata; `stamp` maps world time to the world's clock."""
    return CameraField(stamp_s=stamp(frame.exposure_end_s), seq=seq,
                       exposure_start_s=stamp(frame.exposure_start_s),
                       exposure_end_s=stamp(frame.exposure_end_s),
                       width_px=world.optics.width_px, height_px=world.optics.height_px,
                       focal_mm=frame.focal_mm, renderer=world.renderer.name,
                       sub_steps=frame.sub_steps, readout_s=readout_s)


def apply_commands(world: SimWorld, *, zooms: Sequence[ZoomCommand],
                   arcs: Sequence[ArcSetpoint], pans: Sequence[PanCommand],
                   refused: Callable[[str], None]) -> None:
    """Apply the commands that arrived since the last step, before the next one. Each zoom
    is applied; of the setpoints and pan increments only the newest matters (the world
    holds it until the next), so only it is applied. A refused command is reported and
    the last valid one held."""
    def attempt(command: Callable[..., None], *args: float) -> None:
        try:
            command(*args)
        except CommandRefused as exc:
            refused(str(exc))

    for zoom in zooms:
        attempt(world.set_zoom, zoom.focal_mm)
    if arcs:
        attempt(world.set_target_arc, arcs[-1].arc_deg, arcs[-1].radius_m, arcs[-1].velocity_dps)
    if pans:
        attempt(world.set_pan_command, pans[-1].increment_deg)
