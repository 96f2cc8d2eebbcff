"""What the rest of fixlab needs from a world: the simulated one (sim.world.SimWorld)
implements it, and a real lab would implement it with hardware drivers (bluesky-style
small runtime-checkable protocols)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from protocol.messages import Optics

FloatArray = npt.NDArray[np.float64]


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


# --- a world the world service steps itself (sim.world.SimWorld) ----------------------------

@dataclass(frozen=True, slots=True)
class Exposure:
    """The poses (camera, target) at each physics step of one field's exposure."""

    index: int
    start_s: float
    end_s: float
    focal_mm: float
    samples: Sequence[tuple[FloatArray, FloatArray]]


@dataclass(frozen=True, slots=True)
class ArcGoal:
    """An arc setpoint solved to the target arm's joints: where (rad) and how fast (rad/s)."""

    arc_deg: float
    radius_m: float
    velocity_dps: float
    q: FloatArray
    qd: FloatArray
    dq_per_deg: FloatArray


@dataclass(slots=True)
class StepResult:
    """One physics step: the world's time and pan after it, the exposure that ended in it
    (to render), and what happened (kind, detail) for the world's events."""

    time_s: float
    pan_deg: float
    exposure: Exposure | None = None
    events: list[tuple[str, str]] = field(default_factory=list)
    pan_saturated: bool = False  # a motor limit held the pan back in this step


class Named(Protocol):
    @property
    def name(self) -> str:
        """What it is called (a renderer: in every CameraField)."""


@runtime_checkable
class SteppedBackend(Backend, Protocol):
    """The whole of what the world service (services.world.core.WorldLoop and its two
    runners) needs of a world it steps itself: time in physics steps, the camera's
    exposures rendered apart from the step (so a slow render never stalls physics), the
    ground truth, and the arm's and pan's commands checked before they are carried out."""

    @property
    def dt_s(self) -> float:
        """One physics step, in seconds."""

    @property
    def tick(self) -> int:
        """Physics steps taken."""

    @property
    def time_s(self) -> float:
        """The world's time: physics steps taken times dt_s."""

    @property
    def optics(self) -> Optics:
        """The camera's sensor and lens."""

    @property
    def focal_mm(self) -> float:
        """The lens's focal length now."""

    @property
    def renderer(self) -> Named:
        """What draws the fields."""

    def step(self, *, render_inline: bool = True) -> StepResult:
        """Advance one physics step (with render_inline, render its exposure now too)."""

    def render(self, exposure: Exposure) -> Field:
        """The field an exposure produced."""

    def truth(self) -> tuple[float, float, float]:
        """True target angle (deg), its radius (m), and the pan angle (deg)."""

    def arc_goal(self, arc_deg: float, radius_m: float, velocity_dps: float = 0.0
                 ) -> ArcGoal:
        """An arc setpoint solved to joints; CommandRefused if it cannot be."""

    def check_arc_rates(self, goal: ArcGoal, since_accepted_s: float = 0.0) -> None:
        """CommandRefused if the setpoint asks a joint for more than the arm's limits."""

    def drive_arc(self, goal: ArcGoal) -> None:
        """Hold the target arm's drives on a solved setpoint."""

    def hold_pan(self) -> None:
        """Command the pan motor to zero velocity."""
