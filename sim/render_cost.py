"""What a field costs to render: the measurement behind the live world's choice of renderer.

A field is the mean of the sub-step renders of its exposure (sim.render.expose); a target
that moves renders as many sub-steps as the renderer's blur_step_px asks, so the cost that
matters is that of all of them. Here a field is the head panning at 30 deg/s through one
exposure at the physics rate, rendered by `expose` (every sub-step at blur_step_px = 1;
the virtual runner's SAPIEN settings render fewer, sim/renderers.py).

SAPIEN's renderer is measured in a child process (`python -m sim.render_cost`): creating a
render system where there is no usable device can abort the process that tried, and the
live world should not hold a render system (and its driver's threads) it will not use.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import math
import os
import queue
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from protocol.messages import Optics
from sim.camera import Intrinsics, intrinsics
from sim.render import (
    BLUR_STEP_PX,
    SAPIEN_SHADERS,
    FloatArray,
    Renderer,
    expose,
    exposure_plan,
)
from sim.scene import FixationScene

PAN_RATE_DPS = 30.0  # fast enough that every sub-step is worth rendering (blur_samples)
# The first SAPIEN render compiles its shaders and uploads the scene (0.5 s on a GPU; 20-70 s
# on lavapipe on this 2-core machine under load). A renderer that has not drawn a field by
# then cannot hold any field rate: the world's start-up does not wait longer for it.
PROBE_TIMEOUT_S = 6.0
# Before that, importing SAPIEN and asking Vulkan for a device: seconds, more under load.
STARTUP_TIMEOUT_S = 60.0


def exposure_samples(scene: FixationScene, exposure_s: float,
                     pan_rate_dps: float = PAN_RATE_DPS) -> list[tuple[FloatArray, FloatArray]]:
    """The (camera, target) poses of one exposure's physics steps while the head pans at
    `pan_rate_dps` (the scene's pan angle is left as it was)."""
    steps = max(1, math.floor(exposure_s / scene.dt_s) + 1)
    was = scene.pan_deg
    target = scene.target_pose()
    samples = []
    for i in range(steps):
        scene.set_pan(was + pan_rate_dps * scene.dt_s * (i - (steps - 1) / 2))
        samples.append((scene.camera_pose(), target))
    scene.set_pan(was)
    return samples


def field_costs_s(renderer: Renderer, samples: Sequence[tuple[FloatArray, FloatArray]],
                  k: Intrinsics, fields: int, *, give_up_above_s: float = math.inf
                  ) -> list[float]:
    """Wall time of each of `fields` fields of this exposure (sim.render.expose, noiseless);
    stops early after a field that took longer than `give_up_above_s`."""
    costs: list[float] = []
    for _ in range(fields):
        t0 = time.perf_counter()
        expose(renderer, samples, k, noise_dn=0.0, noise=None)
        costs.append(time.perf_counter() - t0)
        if costs[-1] > give_up_above_s:
            break
    return costs


@dataclass(frozen=True, slots=True, kw_only=True)
class SapienCost:
    """What the probe found: a device (its name) or why not, and what fields cost on it."""

    device: bool
    detail: str  # the device's name, or the error SAPIEN gave
    shader: str = ""
    sub_steps: int = 0  # physics steps in the exposure
    renders: int = 0  # of them rendered per field (sim.render.exposure_plan)
    blur_step_px: float = BLUR_STEP_PX
    window_margin_deg: float | None = None  # None: the whole field rendered
    first_render_s: float = 0.0  # shader compilation, not counted in field_s
    field_s: list[float] = field(default_factory=list)
    timed_out_s: float = 0.0  # the probe was stopped after this long (before any field, or
    # before it named a device)


def probe_sapien(fields: int, *, exposure_s: float = 0.0167, focal_mm: float = 24.5,
                 shader: str = "minimal", give_up_above_s: float = math.inf,
                 blur_step_px: float = BLUR_STEP_PX, window_margin_deg: float | None = None,
                 timeout_s: float = PROBE_TIMEOUT_S, env: dict[str, str] | None = None
                 ) -> SapienCost:
    """Measure SAPIEN's renderer in a child process (see the module's docstring)."""
    command = [sys.executable, "-m", "sim.render_cost", "--fields", str(fields),
               "--exposure-s", repr(exposure_s), "--focal-mm", repr(focal_mm),
               "--shader", shader, "--give-up-above-s", repr(give_up_above_s),
               "--blur-step-px", repr(blur_step_px)]
    if window_margin_deg is not None:
        command += ["--window-margin-deg", repr(window_margin_deg)]
    lines, stderr, code, late_s = _run_probe(command, env, timeout_s)
    said: dict[str, Any] = {}
    fields_s: list[float] = []
    for line in lines:
        record = json.loads(line)
        fields_s += record.pop("field_s", [])
        said.update(record)
    if late_s is not None:
        # The child names its device before it renders, then what each render took as it
        # goes: what it measured before it was stopped is kept.
        if not said.get("device"):
            return SapienCost(device=False, detail=f"the SAPIEN probe named no device within "
                                                   f"{late_s:.0f} s (stopped)",
                              timed_out_s=late_s)
        return SapienCost(device=True, detail=str(said["detail"]), shader=shader,
                          sub_steps=int(said.get("sub_steps", 0)),
                          renders=int(said.get("renders", 0)), blur_step_px=blur_step_px,
                          window_margin_deg=window_margin_deg,
                          first_render_s=float(said.get("first_render_s", 0.0)),
                          field_s=fields_s, timed_out_s=timeout_s)
    if code is None or not lines or "shader" not in json.loads(lines[-1]):
        tail = (stderr.strip().splitlines() or ["no output"])[-1]
        return SapienCost(device=False, detail=f"the SAPIEN probe failed (exit {code}): {tail}")
    found = json.loads(lines[-1])
    return SapienCost(**{**asdict(SapienCost(device=False, detail="")), **found})


def _run_probe(command: list[str], env: dict[str, str] | None, timeout_s: float
               ) -> tuple[list[str], str, int | None, float | None]:
    """Run the probe: its JSON lines, stderr, exit code, and how long it ran if it was
    stopped. Importing SAPIEN and making a render system may take STARTUP_TIMEOUT_S on a
    loaded machine; the renders, `timeout_s` from the moment the device is named."""
    try:
        proc = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, env=env)
    except OSError as exc:
        return [], f"could not run the SAPIEN probe: {exc}", None, None
    assert proc.stdout is not None and proc.stderr is not None
    said: queue.Queue[str | None] = queue.Queue()
    errors: list[str] = []
    stdout, stderr = proc.stdout, proc.stderr

    def pump() -> None:
        for line in stdout:
            said.put(line)
        said.put(None)

    threading.Thread(target=pump, daemon=True).start()
    threading.Thread(target=lambda: errors.extend(stderr), daemon=True).start()
    start = time.monotonic()
    deadline = start + STARTUP_TIMEOUT_S
    lines: list[str] = []
    while True:
        try:
            line = said.get(timeout=max(0.0, deadline - time.monotonic()))
        except queue.Empty:
            proc.kill()
            proc.wait()
            return lines, "".join(errors), None, time.monotonic() - start
        if line is None:
            break
        if line.startswith("{"):
            lines.append(line)
            if '"device": true' in line:
                deadline = time.monotonic() + timeout_s
    return lines, "".join(errors), proc.wait(), None


# A SAPIEN probe costs up to PROBE_TIMEOUT_S of a core at every world start, and its answer
# changes only with the machine: it is kept this long, per machine and setting.
PROBE_CACHE_S = 24 * 3600.0
PROBE_VERSION = 2  # a kept answer from another version of the probe is measured again


def probe_cache_path() -> Path:
    """$XDG_CACHE_HOME/fixlab/sapien-probe.json (default ~/.cache)."""
    root = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(root) / "fixlab" / "sapien-probe.json"


def probe_sapien_cached(fields: int, *, now_s: float, **settings: Any) -> tuple[SapienCost, str]:
    """probe_sapien, its answer kept for PROBE_CACHE_S (wall clock `now_s`) for the same
    settings, SAPIEN version and Vulkan device selection; and where the figure came from."""
    key = json.dumps({"fields": fields, **settings, "sapien": _sapien_version(),
                      "icd": os.environ.get("VK_ICD_FILENAMES", ""), "probe": PROBE_VERSION},
                     sort_keys=True, default=str)
    path = probe_cache_path()
    try:
        entries = dict(json.loads(path.read_text(encoding="utf-8"))["entries"])
    except (OSError, ValueError, KeyError, TypeError):
        entries = {}  # none kept yet (or in an older layout): measure
    kept = entries.get(key)
    try:
        if kept is not None and 0 <= now_s - float(kept["at_s"]) < PROBE_CACHE_S:
            age_min = (now_s - float(kept["at_s"])) / 60
            return SapienCost(**kept["cost"]), f"measured {age_min:.0f} min ago, kept in {path}"
    except (ValueError, KeyError, TypeError):
        pass  # a damaged entry: measure
    cost = probe_sapien(fields, **settings)
    if not cost.device and cost.timed_out_s:
        return cost, "measured now (not kept: the probe was stopped before it named a device)"
    # One entry per setting (the world's, and doctor's for the live and virtual settings).
    fresh = {k: v for k, v in entries.items() if isinstance(v, dict)
             and 0 <= now_s - float(v.get("at_s", -math.inf)) < PROBE_CACHE_S}
    fresh[key] = {"at_s": now_s, "cost": asdict(cost)}
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".tmp")
        tmp.write_text(json.dumps({"entries": fresh}), encoding="utf-8")
        tmp.replace(path)
    except OSError:
        pass  # a read-only home: measure again next time
    return cost, "measured now"


def _sapien_version() -> str:
    try:
        return importlib.metadata.version("sapien")
    except importlib.metadata.PackageNotFoundError:
        return "none"


def _device_name(sapien: object) -> str:
    """The first supported device of SAPIEN's summary ("GPU: llvmpipe (LLVM 15.0.6, 256
    bits)\n  Supported: 1\n ...", one block per device)."""
    summary: str = sapien.render.get_device_summary()  # type: ignore[attr-defined]
    blocks = summary.replace("\n  ", " ").splitlines()
    for block in blocks:
        if "Supported: 1" in block:
            return block.split("Supported:")[0].removeprefix("GPU:").strip()
    return "a Vulkan device"


def _probe(fields: int, exposure_s: float, focal_mm: float, shader: str,
           give_up_above_s: float, blur_step_px: float, window_margin_deg: float | None
           ) -> SapienCost:
    import sapien

    from sim.render import SapienRenderer

    try:
        system = sapien.render.RenderSystem()
    except RuntimeError as exc:
        return SapienCost(device=False, detail=f"SAPIEN finds no Vulkan device ({exc})")
    name = _device_name(sapien)
    print(json.dumps({"device": True, "detail": name}), flush=True)
    optics = Optics()
    scene = FixationScene(render_system=system)
    renderer = SapienRenderer(scene, optics.width_px, optics.height_px, shader=shader,
                              blur_step_px=blur_step_px, window_margin_deg=window_margin_deg)
    k = intrinsics(optics, focal_mm)
    samples = exposure_samples(scene, exposure_s)
    t0 = time.perf_counter()
    renderer.render_into(np.zeros((k.height_px, k.width_px), np.float32), *samples[0], k)
    first_s = time.perf_counter() - t0
    renders = len(exposure_plan(samples, k, blur_step_px))
    print(json.dumps({"sub_steps": len(samples), "renders": renders,
                      "first_render_s": first_s}), flush=True)
    costs: list[float] = []
    for _ in range(fields):  # one line a field: a parent that stops waiting keeps them
        costs += field_costs_s(renderer, samples, k, 1)
        print(json.dumps({"field_s": costs[-1:]}), flush=True)
        if costs[-1] > give_up_above_s:
            break
    return SapienCost(device=True, detail=name, shader=shader, sub_steps=len(samples),
                      renders=renders, blur_step_px=blur_step_px,
                      window_margin_deg=window_margin_deg, first_render_s=first_s,
                      field_s=costs)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Measure SAPIEN's cost per field here.")
    parser.add_argument("--fields", type=int, default=5)
    parser.add_argument("--exposure-s", type=float, default=0.0167)
    parser.add_argument("--focal-mm", type=float, default=24.5)
    parser.add_argument("--shader", default="minimal", choices=SAPIEN_SHADERS)
    parser.add_argument("--give-up-above-s", type=float, default=math.inf)
    parser.add_argument("--blur-step-px", type=float, default=BLUR_STEP_PX)
    parser.add_argument("--window-margin-deg", type=float, default=None)
    args = parser.parse_args(argv)
    cost = _probe(args.fields, args.exposure_s, args.focal_mm, args.shader,
                  args.give_up_above_s, args.blur_step_px, args.window_margin_deg)
    print(json.dumps(asdict(cost)), flush=True)
    # A process that failed to make a render system can abort in SAPIEN's exit handlers:
    # the answer is out, so leave without them.
    os._exit(0)


if __name__ == "__main__":
    sys.exit(main())
