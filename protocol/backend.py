"""What the rest of fixlab needs from a world: the simulated one (sim.world.SimWorld)
implements it, and a real lab would implement it with hardware drivers (bluesky-style
small runtime-checkable protocols)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt


@dataclass(frozen=True, slots=True)
class Field:
    """One camera field: mono8 pixels and when the sensor integrated them (backend time)."""

    image: npt.NDArray[np.uint8]
    exposure_start_s: float
    exposure_end_s: float
    focal_mm: float
    sub_steps: int


class CommandRefused(ValueError):
    """A command the backend will not carry out (NaN, out of range, out of reach)."""


@runtime_checkable
class Backend(Protocol):
    def set_pan_command(self, increment_deg: float) -> None:
        """Command the pan axis (a position increment, see protocol.messages.PanCommand)."""

    def set_zoom(self, focal_mm: float) -> None:
        """Set the focal length."""

    def set_target_arc(self, arc_deg: float, radius_m: float, velocity_dps: float = 0.0
                       ) -> None:
        """Move the target to an arc point about the pan axis (moving at velocity_dps)."""

    def read_encoder(self) -> float:
        """The pan angle in degrees."""

    def grab_field(self) -> Field | None:
        """The newest completed camera field not yet grabbed, if any."""
