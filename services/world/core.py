"""What the world publishes, from the simulated world's state (sim.world.SimWorld); shared
by the real-time world service and the virtual-time runner so both say the same thing."""

from __future__ import annotations

from collections.abc import Callable

from protocol.backend import Field
from protocol.messages import CameraField, TruthSample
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
