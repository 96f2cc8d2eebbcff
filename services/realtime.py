"""Real-time scheduling for the loops that are the plant (the world's physics, the head's
control loop), as ros2_control does: SCHED_FIFO for the calling thread where the process is
allowed it, else the plain policy and a log line that says why.

Measured on this 2-core machine with all seven services up: with the plain policy, a 1 deg,
1 s sinusoid run saw the world at a real-time factor of 0.6-0.84 with 16-36 slips; with the
physics and control threads at SCHED_FIFO 50, at 1.0 with none.
"""

from __future__ import annotations

import logging
import os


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
