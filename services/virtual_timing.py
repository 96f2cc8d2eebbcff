"""The per-message timing the virtual runner models (a value apart from the runner, so that
identification can take a live lab's plant delay from it without importing SAPIEN)."""

from __future__ import annotations

from dataclasses import dataclass

from analysis.model import SampledLoop
from protocol.config import PHYSICS_RATE_HZ, ServiceConfig


@dataclass(frozen=True, slots=True, kw_only=True)
class VirtualTiming:
    """The per-message timing of the virtual lab, taken from the real lab on this machine
    (FIELD-NOTES and bench/): a hop through the router, a field's render and readout, the
    matcher's time per field, and where in their periods the loops start."""

    transport_s: float = 0.00025
    # How late, besides the hop, the loops of the live lab on this 2-core machine take up
    # the encoder (head) and the pan command (world): loops that poll once a cycle and wake
    # late for want of the CPU. Set so that a virtual Table 1 fitted in the paper's form
    # gives the live lab's T_A (README, "How the world's motor constants were chosen").
    scheduling_s: float = 0.00065
    render_s: float = 0.0025
    processing_s: float = 0.0004
    head_phase_s: float = 0.0009
    robot_phase_s: float = 0.0013

    def __post_init__(self) -> None:
        if not 0.0 < self.head_phase_s < 1.0 / PHYSICS_RATE_HZ:
            raise ValueError("virtual timing: the head's cycles must start between two of "
                             "the world's steps")

    @property
    def plant_delay_s(self) -> float:
        """The mean delay from the head's record to the motion, besides the controller's
        hold: the encoder's age when the head records it (its latency plus, on average,
        half a step) and the command's latency less the half step by which the world
        applies it early (from the start of the step in which it arrives). The head's clock
        drifts (CLOCKS), so the two loops' phases take every value in turn, and on average
        these add up to the two latencies."""
        return 2.0 * (self.transport_s + self.scheduling_s)


def modelled_loop(analysis: ServiceConfig, world: ServiceConfig, *, transport_s: float,
                  plant_delay_s: float) -> SampledLoop:
    """How the lab closes the loop as configured: the world's field rate and exposure, the
    vision latency and head rate of `analysis` (the lab's shared configuration), and the
    given transports (a virtual runner's, or VirtualTiming's model of this machine's lab)."""
    return SampledLoop(field_rate_hz=world.world.field_rate_hz,
                       exposure_s=world.world.exposure_s,
                       latency_s=analysis.vision.latency_s, vision_transport_s=transport_s,
                       control_rate_hz=analysis.head.rate_hz, plant_delay_s=plant_delay_s)
