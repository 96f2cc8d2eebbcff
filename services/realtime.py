"""Real-time scheduling for the loops that are the plant (the world's physics, the head's
control loop, vision's publication, and Zenoh's threads that carry their messages), as
ros2_control does: SCHED_FIFO for the calling thread and locked memory
where the process is allowed them, else the plain policy and a log line that says why; and a
sleep that ends in a short spin, since a sleeping thread wakes up late by the kernel's timer
slack and its wake-up latency.

Measured on this 2-core machine with all seven services up: with the plain policy, a 1 deg,
1 s sinusoid run saw the world at a real-time factor of 0.6-0.84 with 16-36 slips; with the
physics and control threads at SCHED_FIFO 50, at 1.0 with none.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os
import time

# The last part of a wait is spun, not slept: a thread woken from time.sleep starts 50-100 us
# late on an idle machine and more on a busy one; a spin of this much absorbs it. Longer
# spins hold the interpreter (and a core) from the process's other threads.
SPIN_S = 0.0002
# mlockall(2) flags (linux/mman.h).
MCL_CURRENT, MCL_FUTURE = 1, 2


def sleep_until(deadline_s: float, spin_s: float = SPIN_S) -> None:
    """Wait until time.monotonic() reaches `deadline_s`: sleep, then spin the last
    `spin_s` (a deadline already past returns at once)."""
    if (rest := deadline_s - time.monotonic() - spin_s) > 0:
        time.sleep(rest)
    while time.monotonic() < deadline_s:
        pass


def opencv_on_one_thread() -> None:
    """Keep OpenCV's work (rendering a field, matching it) on the calling thread. Its pool
    splits a warp or a match across the cores, and its workers, on the plain policy behind
    the lab's real-time loops, spin in sched_yield waiting for work. Measured live on this
    2-core machine, a 1 deg, 1 s run zoomed to 125 mm (two runs each): the world 77-80 ->
    57-58 % of a core, vision 19 -> 10 %, the lab 177-185 -> 147 %; the head missed 5-8
    cycles with the pool, 0 without.
    (A field's pixels are each computed alone: the same images either way.)"""
    import cv2  # (here: the services that draw or match no field do not load OpenCV)

    cv2.setNumThreads(1)


def lock_memory(what: str, log: logging.Logger) -> bool:
    """Lock the process's pages in RAM (mlockall, current and future), so that a loop never
    waits for a page to come back from swap or be faulted in; True if they are."""
    name = ctypes.util.find_library("c")
    libc = ctypes.CDLL(name, use_errno=True) if name else None
    if libc is None or not hasattr(libc, "mlockall"):
        log.warning("%s: memory not locked (no mlockall on this platform)", what)
        return False
    if libc.mlockall(MCL_CURRENT | MCL_FUTURE) != 0:
        errno = ctypes.get_errno()
        log.warning("%s: memory not locked (mlockall: %s; run as root, or grant "
                    "CAP_IPC_LOCK or a memlock limit)", what, os.strerror(errno))
        return False
    log.info("%s: memory locked (mlockall)", what)
    return True


# The world's render thread is the camera's readout, part of the plant: below the loops (a
# field costs milliseconds, a physics step must not wait for one) but above the lab's plain
# threads. On the plain policy, at 100.8 mm a field took 13-20 ms (3-5 ms alone) and the
# world dropped 5-20 % of its fields on this 2-core machine; at SCHED_FIFO 40, none.
RENDER_PRIORITY_BELOW = 10


def render_priority(realtime_priority: int) -> int:
    """The render thread's SCHED_FIFO priority for the loops' (0: the plain policy)."""
    return max(1, realtime_priority - RENDER_PRIORITY_BELOW) if realtime_priority > 0 else 0


# Zenoh's threads that carry the loop's messages (its rx and tx runtimes' workers). On the
# plain policy they wait on 2 cores behind the loops' spins and the renderer's fields: a
# visual error took 1.2-1.9 ms more than its cycle to reach the head, a pan command as long
# to reach the world. Below the loops (a burst of messages must not delay a cycle), above the
# renderer.
TRANSPORT_PRIORITY_BELOW = 5
TRANSPORT_THREADS = ("rx-", "tx-")


def transport_priority(realtime_priority: int) -> int:
    """The transport threads' SCHED_FIFO priority for the loops' (0: the plain policy)."""
    return (max(1, realtime_priority - TRANSPORT_PRIORITY_BELOW) if realtime_priority > 0
            else 0)


def make_transport_threads_realtime(priority: int) -> list[str]:
    """Put this process's Zenoh rx and tx threads that are not yet there on SCHED_FIFO at
    `priority` (Zenoh starts them as links open, so call again later); the names of those
    moved. PermissionError where SCHED_FIFO is not permitted."""
    moved = []
    for task in os.listdir("/proc/self/task"):
        try:
            with open(f"/proc/self/task/{task}/comm", encoding="ascii") as comm:
                name = comm.read().strip()
            tid = int(task)
            if name.startswith(TRANSPORT_THREADS) and os.sched_getscheduler(tid) != os.SCHED_FIFO:
                os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(priority))
                moved.append(name)
        except (FileNotFoundError, ProcessLookupError):  # the thread ended meanwhile
            continue
    return moved


def make_current_thread_realtime(priority: int, what: str, log: logging.Logger) -> bool:
    """Put the calling thread on SCHED_FIFO at `priority` (0: leave it); True if it is."""
    if priority <= 0:
        log.info("%s: plain scheduling (realtime_priority = 0)", what)
        return False
    if not hasattr(os, "sched_setscheduler"):
        log.warning("%s: plain scheduling (no SCHED_FIFO on this platform)", what)
        return False
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except PermissionError:
        log.warning("%s: plain scheduling (SCHED_FIFO not permitted: run as root, or grant "
                    "CAP_SYS_NICE or an rtprio limit; compose grants them)", what)
        return False
    except OSError as exc:
        log.warning("%s: plain scheduling (SCHED_FIFO %d refused: %s)", what, priority,
                    exc.strerror)
        return False
    log.info("%s: SCHED_FIFO priority %d", what, priority)
    return True
