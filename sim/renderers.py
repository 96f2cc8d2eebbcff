"""Which renderer draws a simulated world's fields, and how it is built: the one place that
makes a SimWorld on SAPIEN's camera (the virtual runner, `fixlab doctor`, the tests).

The projection renderer needs nothing. SAPIEN's needs a Vulkan device (sim.render
.vulkan_device_available), a render system in the world's scene (so the URDFs keep their
visuals) and a camera; a virtual run renders it at any cost, so its settings trade cost
against nothing the matcher can see:
- the `minimal` shader: with the scene's fixed ambient-only lighting it draws what the
  default one does (tests/sim/test_render.py), at a fraction of the cost;
- sub-steps up to VIRTUAL_BLUR_STEP_PX apart in the image, each swept over the samples it
  stands for (sim.render.exposure_plan): the blur of every sub-step rendered, to within
  the tests' tolerance, at one render for most fields of a tracking run;
- only a window about the plate, as wide as the matcher's search window about its last
  position (vision.search_margin_deg each side, services/vision/core.py): where it
  tracks, the matcher reads nothing outside it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

from protocol.config import WorldConfig
from protocol.messages import Optics
from sim.render import RENDERERS, SapienRenderer, vulkan_device_available
from sim.world import SimWorld

# Sub-steps this far apart (px of the target's motion in the image) and swept between: at
# 30 deg/s and 24.5 mm (19 px of blur) 4 renders instead of 10.
VIRTUAL_BLUR_STEP_PX: Final = 8.0
VIRTUAL_SHADER: Final = "minimal"


class RendererUnavailable(RuntimeError):
    """SAPIEN's renderer was asked for where it cannot run."""


@dataclass(frozen=True, slots=True, kw_only=True)
class SapienSettings:
    """How SAPIEN's renderer draws a field (sim.render.SapienRenderer's choices)."""

    shader: str = VIRTUAL_SHADER
    blur_step_px: float = VIRTUAL_BLUR_STEP_PX
    window_margin_deg: float | None = None  # None: the whole field


def virtual_sapien(search_margin_deg: float) -> SapienSettings:
    """The virtual runner's SAPIEN settings for a matcher searching this far about its last
    position."""
    return SapienSettings(window_margin_deg=search_margin_deg)


def sim_world(settings: WorldConfig, optics: Optics, renderer: str = "projection",
              sapien: SapienSettings | None = None) -> SimWorld:
    """A simulated world drawing its fields with `renderer` ("projection" or "sapien");
    RendererUnavailable where SAPIEN's cannot run."""
    if renderer == "projection":
        return SimWorld(settings, optics)
    if renderer != "sapien":
        raise ValueError(f"renderer {renderer!r}: one of {', '.join(RENDERERS)}")
    if not vulkan_device_available():
        raise RendererUnavailable(
            "SAPIEN's renderer needs a Vulkan device and none is here (`fixlab doctor` says "
            "why; scripts/setup installs Mesa >= 25's lavapipe where it can)")
    import sapien as sp

    chosen = sapien or SapienSettings()
    return SimWorld(settings, optics, render_system=sp.render.RenderSystem(),
                    renderer_factory=lambda scene: SapienRenderer(
                        scene, optics.width_px, optics.height_px, shader=chosen.shader,
                        blur_step_px=chosen.blur_step_px,
                        window_margin_deg=chosen.window_margin_deg))
