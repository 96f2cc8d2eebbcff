"""A run that never saw the target: the summary says so instead of dividing by zero."""

from __future__ import annotations

import numpy as np
import pytest

from analysis.summary import acquired, gain_phase, summarize_run


def test_gain_against_a_target_that_did_not_move_is_an_error_not_a_division_by_zero() -> None:
    t = np.arange(0.0, 3.0, 1 / 565)
    with pytest.raises(ValueError, match="did not move"):
        gain_phase(t, np.zeros_like(t), np.zeros_like(t), 1.0)


def test_a_run_whose_head_never_tracked_is_not_acquired() -> None:
    t = np.arange(0.0, 6.0, 1 / 565)
    still = np.zeros_like(t)  # the pan never moved, the target (as truth) neither
    never = np.zeros_like(t, dtype=bool)
    summary = summarize_run(kind="sinusoid", freq_hz=1.0, velocity_dps=None, truth_t_s=t,
                            truth_target_deg=still, truth_pan_deg=still, record_t_s=t,
                            record_pan_deg=still, record_error_deg=still,
                            record_tracking=never, motion_window_truth_s=(1.0, 5.0),
                            motion_window_record_s=(1.0, 5.0))
    assert summary.acquired is False and summary.gain is None and summary.lost
    tracking = t > 2.0
    assert acquired(t, tracking, (1.0, 5.0)) and not acquired(t, tracking, (0.0, 1.5))
