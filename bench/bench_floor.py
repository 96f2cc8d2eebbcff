"""The virtual runner's floor: how much of a virtual campaign's time the libraries it calls
take on their own (OpenCV's rendering and NCC, PhysX's steps, pinocchio's kinematics,
msgspec's codec, zstd and crc32 for the MCAP chunks), timed call by call around each
call, against the whole run's wall time. What is left is Python: the services' cores,
the time line, the messages' routing and recording. The library time is a ceiling on the
speed-up any Python engine could reach doing the same work (numpy's calls count as Python
here, so the true ceiling is lower still). Prints figures; asserts nothing.

    .venv/bin/python bench/bench_floor.py [--plan all] [--steps 9,40]
"""

from __future__ import annotations

import argparse
import collections
import functools
import sys
import tempfile
import time
import types
import zlib
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

import cv2  # noqa: E402
import msgspec  # noqa: E402
import sapien  # noqa: E402
import zstandard  # noqa: E402

import protocol.codec as codec  # noqa: E402
import services.recorder.mcap_writer as mcap_writer  # noqa: E402
import services.vision.core as vision_core  # noqa: E402
import sim.render as render  # noqa: E402
from services.campaign import Campaign, carry_out, virtual_executor  # noqa: E402
from services.plans import plan_named  # noqa: E402

SPEED_UP_ASKED = 20.0  # issue 15: 20x real time on one core


class CallTimes:
    """Seconds and calls per library function."""

    def __init__(self) -> None:
        self.seconds: collections.defaultdict[str, float] = collections.defaultdict(float)
        self.calls: collections.defaultdict[str, int] = collections.defaultdict(int)

    def timed(self, name: str, function: Callable[..., Any]) -> Callable[..., Any]:
        seconds, calls, clock = self.seconds, self.calls, time.perf_counter

        def call(*args: Any, **kwargs: Any) -> Any:
            t0 = clock()
            try:
                return function(*args, **kwargs)
            finally:
                seconds[name] += clock() - t0
                calls[name] += 1

        return call


class _Module:
    """A module whose functions are timed (as the code that imported it calls them)."""

    def __init__(self, module: Any, prefix: str, times: CallTimes) -> None:
        self._module, self._prefix, self._times = module, prefix, times
        self._wrapped: dict[str, Any] = {}

    def __getattr__(self, name: str) -> Any:
        if name not in self._wrapped:
            value = getattr(self._module, name)
            if callable(value) and not isinstance(value, type) and name[:1].islower():
                value = self._times.timed(self._prefix + name, value)
            self._wrapped[name] = value
        return self._wrapped[name]


class _Encoder:
    """codec's encoder, timed."""

    def __init__(self, times: CallTimes) -> None:
        self.encode = times.timed("msgspec.encode", msgspec.json.Encoder().encode)


class _Decoder:
    """One of codec's decoders, timed."""

    def __init__(self, decoder: Any, times: CallTimes) -> None:
        self.decode = times.timed("msgspec.decode", decoder.decode)


class _Decoders(dict[Any, Any]):
    """codec's decoders, each timed as codec makes it."""

    def __init__(self, times: CallTimes) -> None:
        super().__init__()
        self._times = times

    def __setitem__(self, key: Any, value: Any) -> None:
        super().__setitem__(key, _Decoder(value, self._times))


class _Compressor:
    """The recorder's zstd compressor, timed."""

    def __init__(self, times: CallTimes, **settings: Any) -> None:
        self.compress = times.timed("zstd.compress",
                                    zstandard.ZstdCompressor(**settings).compress)


@contextmanager
def library_calls_timed(times: CallTimes) -> Iterator[None]:
    """Time the libraries' calls that a virtual run makes, while inside."""
    saved: list[tuple[Any, str, Any]] = []

    def swap(owner: Any, name: str, value: Any) -> None:
        saved.append((owner, name, getattr(owner, name)))
        setattr(owner, name, value)

    swap(render, "cv2", _Module(cv2, "cv2.", times))
    swap(vision_core, "cv2", _Module(cv2, "cv2.", times))
    swap(codec, "_ENCODER", _Encoder(times))
    swap(codec, "_DECODERS", _Decoders(times))
    swap(mcap_writer, "zlib", _Module(zlib, "zlib.", times))
    swap(mcap_writer, "zstandard", types.SimpleNamespace(
        ZstdCompressor=functools.partial(_Compressor, times)))
    for owner, names, prefix in (
            (sapien.Scene, ("step",), "physx."),
            (sapien.physx.PhysxArticulation, ("compute_passive_force", "set_qf", "set_qpos",
                                              "set_qvel"), "physx."),
            (sapien.physx.PhysxArticulationJoint, ("set_drive_target",
                                                   "set_drive_velocity_target"), "physx."),
            (sapien.pysapien_pinocchio.PinocchioModel, (
                "compute_inverse_kinematics", "compute_forward_kinematics",
                "get_link_pose"), "pinocchio.")):
        for name in names:
            swap(owner, name, times.timed(prefix + name, getattr(owner, name)))
    try:
        yield
    finally:
        for owner, name, value in reversed(saved):
            setattr(owner, name, value)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--plan", default="all")
    parser.add_argument("--steps", default="9,40",
                        help="which of the plan's steps to run, by index ('all': every one)")
    args = parser.parse_args()
    steps = plan_named(args.plan)
    if args.steps != "all":
        steps = [steps[int(i)] for i in args.steps.split(",")]
    times = CallTimes()
    with tempfile.TemporaryDirectory() as scratch:
        campaign = Campaign.open(Path(scratch) / "campaign", args.plan, steps, "virtual")
        execute, lab = virtual_executor(0)
        with library_calls_timed(times):
            t0, cpu0 = time.perf_counter(), time.process_time()
            carry_out(campaign, execute, progress=False)
            wall_s, cpu_s = time.perf_counter() - t0, time.process_time() - cpu0
    lab_s = lab.timings.lab_s
    library_s = sum(times.seconds.values())
    print(f"{len(steps)} runs ({', '.join(s.name for s in steps[:4])}"
          f"{', ...' if len(steps) > 4 else ''}): {lab_s:.1f} lab-s in {wall_s:.1f} s wall, "
          f"{cpu_s:.1f} s CPU ({lab_s / wall_s:.2f}x real time, with the timing around each "
          "library call)")
    print(f"{'library call':<46} {'calls':>8} {'ms/lab-s':>9} {'us/call':>8}")
    for name, seconds in sorted(times.seconds.items(), key=lambda item: -item[1]):
        print(f"  {name:<44} {times.calls[name]:8d} {seconds / lab_s * 1e3:9.2f} "
              f"{seconds / times.calls[name] * 1e6:8.1f}")
    budget_ms = 1e3 / SPEED_UP_ASKED
    print(f"libraries       {library_s / lab_s * 1e3:7.1f} ms per lab-second "
          f"({100 * library_s / wall_s:.0f} % of the wall time)")
    print(f"Python and numpy {(wall_s - library_s) / lab_s * 1e3:6.1f} ms per lab-second")
    print(f"{SPEED_UP_ASKED:g}x real time allows {budget_ms:.1f} ms per lab-second; the "
          f"libraries' calls alone allow at most {lab_s / library_s:.1f}x")


if __name__ == "__main__":
    main()
