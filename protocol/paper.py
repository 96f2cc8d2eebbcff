"""The paper's numbers, once (Cahn von Seelen & Bajcsy 1997; /work/shared/paper.md).

Every default that is the paper's reads it from `PAPER`: the model's constants
(protocol/messages.py FixationModel), the lab's rates, focal length and radii
(protocol/config.py), the sampled loop (analysis/model.py) and what identification and the
command line compare against. A value that is only the lab's own choice (the lens, the
sensor, the world's motor constants) is not here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final


@dataclass(frozen=True, slots=True, kw_only=True)
class PaperNumbers:
    """What the paper states or measured, with its section."""

    # The continuous model G(s), section 4.1.
    K_V: float = 0.9  # the visual error's scaling by the lens's nodal offset
    K_C: float = 0.2  # the head controller's proportional gain
    K_A: float = 55.0  # the pan motor's gain, 1/s
    T_A_s: float = 0.025  # the pan motor's lag
    T_V_s: float = 0.050  # the vision delay, from the start of a field's exposure
    # The discrete model G(z) = K / (z^3 - z^2 + K), section 5.1.
    field_rate_hz: float = 59.94  # T = 1 / 59.94 s, one video field
    discrete_gain: float = 0.2  # K, as sections 5.2-5.4 use it
    # The lab, section 4.2.
    encoder_rate_hz: float = 565.0  # the head controller's loop and its encoder record
    focal_mm: float = 24.5  # Table 1's sinusoid runs
    sinusoid_radius_m: float = 1.34  # the target's distance in the sinusoid runs
    ramp_radius_m: float = 1.37  # and in the constant-velocity runs (section 5.3)
    target_pose_rate_hz: float = 50.0  # the robot's independent log of the target
    # What the paper reads off its figures 4 and 5.
    gain_at_1hz: float = 1.15
    phase_at_1hz_deg: float = -37.0
    resonance_hz: float = 2.0
    source: str = "Cahn von Seelen & Bajcsy 1997"


PAPER: Final = PaperNumbers()
