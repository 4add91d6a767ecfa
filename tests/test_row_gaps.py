"""Gaps in the crop rows: the row tracker refuses lines inconsistent with its tracked corridor (a jump
toward the neighbouring corridor, a corridor of the wrong width, rows that are not parallel, a tiny
segment restarting a lost row) and reports the rows lost - so the tractor stops - instead of locking
onto the next corridor. See docs/ROWS.md, "Gaps in the rows"."""

from __future__ import annotations

import logging
import math

import numpy as np
import pytest

from agrinav.navigation.row_tracker import RowTracker, RowTrackerParams
from agrinav.navigation.rows import LineFit, RowDetection, RowDetectorParams
from agrinav.scenario import load_scenario
from agrinav.simjob import run_scenario

SPACING = 0.76


def fit(d: float, phi: float = 0.0, inliers: int = 80, extent: tuple[float, float] = (-0.3, 4.0)) -> LineFit:
    return LineFit(d=d, phi=phi, inliers=inliers, rms=0.01, n_points=inliers, covariance=np.diag([1e-6, 1e-6]),
                   extent=extent)


def det(left=None, right=None) -> RowDetection:
    width = (left.d - right.d) if (left and right) else 0.0
    return RowDetection(left=left, right=right, confidence=1.0 if (left and right) else 0.5, row_width=width,
                        support_left=min(1.0, left.inliers / 40) if left else 0.0,
                        support_right=min(1.0, right.inliers / 40) if right else 0.0)


def tracking(n: int = 10, step: float = 0.03) -> tuple[RowTracker, float]:
    """A tracker that has followed a 0.76 m corridor (faces at +-0.36) for n scans at 10 Hz."""
    trk = RowTracker(RowTrackerParams(), RowDetectorParams(expected_row_spacing_m=SPACING))
    t = 0.0
    for k in range(n):
        t = 0.1 * k
        if k:
            trk.predict(step, 0.0, 0.0)
        assert trk.update(det(fit(0.36), fit(-0.36)), t) == (True, True)
    return trk, t


# ---------------------------------------------------------------- the tracker alone


def test_rows_shifted_by_one_spacing_are_refused_and_the_corridor_is_lost_not_jumped():
    trk, t = tracking()
    # the scanner sees only the next corridor's rows (both lines one spacing to the right), for 2 s:
    # before the fix the row EKFs re-initialised on them after 5 gated-out scans
    for k in range(1, 21):
        trk.predict(0.03, 0.0, 0.0)
        acc = trk.update(det(fit(0.36 - SPACING), fit(-0.36 - SPACING)), t + 0.1 * k)
        assert acc == (False, False)
        assert trk.left.x[0] == pytest.approx(0.36, abs=0.01) and trk.right.x[0] == pytest.approx(-0.36, abs=0.01)
        st = trk.crop_row_state()
        assert not st.left.detected and not st.right.detected  # refused lines count as not detected
        assert st.lost or abs(st.centerline_offset) < 0.01  # never the next corridor's centreline (-0.76)
    st = trk.crop_row_state()
    assert st.lost and st.confidence == 0.0
    assert trk.lost_reason.startswith("rows lost: no consistent row line for")
    assert "offset jump" in trk.lost_reason
    # lost rows are not re-started on the wrong corridor either
    trk.predict(0.03, 0.0, 0.0)
    assert trk.update(det(fit(0.36 - SPACING), fit(-0.36 - SPACING)), t + 2.2) == (False, False)
    # the right corridor seen again: re-acquired
    trk.predict(0.03, 0.0, 0.0)
    assert trk.update(det(fit(0.36), fit(-0.36)), t + 2.3) == (True, True)
    assert not trk.crop_row_state().lost and trk.lost_reason == ""


def test_one_row_jumping_to_the_neighbouring_row_is_refused():
    trk, t = tracking()
    trk.predict(0.03, 0.0, 0.0)
    ok_l, ok_r = trk.update(det(fit(0.36), fit(-0.36 - SPACING)), t + 0.1)  # right line on the next row
    assert ok_l and not ok_r
    assert trk.right.x[0] == pytest.approx(-0.36, abs=0.01)
    assert trk.row_width == pytest.approx(0.72)  # the wrong width was not learnt
    assert trk.crop_row_state().centerline_offset == pytest.approx(0.0, abs=0.01)


def test_pair_of_the_wrong_width_keeps_the_consistent_line():
    trk, t = tracking()
    trk.predict(0.03, 0.0, 0.0)
    # right line 0.17 m further out: inside the per-row jump gate (0.19 m) but the corridor would be
    # 0.89 m wide instead of 0.72 m (gate 0.15 m)
    ok_l, ok_r = trk.update(det(fit(0.36), fit(-0.53)), t + 0.1)
    assert ok_l and not ok_r
    assert "width" in trk.refused_since["right"]


def test_line_not_parallel_to_the_other_row_is_refused():
    trk, t = tracking()
    trk.predict(0.03, 0.0, 0.0)
    # a line through corridor weeds, 0.12 rad off the rows (inside the 0.15 rad turn gate)
    ok_l, ok_r = trk.update(det(fit(0.37, 0.12), fit(-0.36)), t + 0.1)
    assert not ok_l and ok_r
    assert "parallel" in trk.refused_since["left"]
    assert trk.left.x[1] == pytest.approx(0.0, abs=1e-3)


def test_a_tiny_segment_does_not_restart_a_lost_row():
    trk, t = tracking()
    for k in range(1, 13):  # 1.2 s without lines: both rows lost
        trk.predict(0.03, 0.0, 0.0)
        trk.update(det(), t + 0.1 * k)
    assert trk.crop_row_state().lost
    t += 1.3
    trk.predict(0.03, 0.0, 0.0)
    # one clump of plants (3 cm of row), where the rows should be: not enough to restart a row
    assert trk.update(det(fit(0.36, 0.1, 23, (0.1, 0.13)), None), t) == (False, False)
    assert trk.crop_row_state().lost
    trk.predict(0.03, 0.0, 0.0)
    assert trk.update(det(fit(0.36, 0.0, 60, (0.0, 2.5)), fit(-0.36, 0.0, 60, (0.0, 2.5))), t + 0.1) == (True, True)
    assert not trk.crop_row_state().lost


def test_confidence_low_over_a_distance_reports_the_rows_lost():
    trk, t = tracking()
    # one row with poor support (12 inliers) while driving 0.1 m per scan: for 1 s (1 m) the other row is
    # predicted and the corridor confidence is sqrt(0.3 * 1) = 0.55; then that row is lost and the
    # confidence is 0.5 * 0.3 = 0.15 < low_confidence / 2 (0.225, one row): lost 1 m (max_low_confidence_m)
    # later, though the poor row is still tracked
    lost_at = None
    for k in range(1, 30):
        trk.predict(0.1, 0.0, 0.0)
        trk.update(det(fit(0.36, 0.0, 12), None), t + 0.1 * k)
        if trk.crop_row_state().lost and lost_at is None:
            lost_at = k
    assert lost_at is not None and 20 <= lost_at <= 22
    assert trk.left.tracked and "confidence below 0.225 for" in trk.lost_reason and "one row" in trk.lost_reason
    trk.predict(0.1, 0.0, 0.0)
    trk.update(det(fit(0.36), fit(-0.36)), t + 3.0)
    assert not trk.crop_row_state().lost


def test_one_row_of_sparse_plants_is_followed_not_reported_lost():
    """A field edge or a missing row: one row with 30 inliers (support 0.75) rates the corridor 0.375,
    above the controller's min_confidence 0.3; it is followed, not latched as lost after 1 m (a review
    caught the first version doing so, at 5.9 s)."""
    trk, t = tracking()
    for k in range(1, 60):
        trk.predict(0.033, 0.0, 0.0)
        trk.update(det(fit(0.36, 0.0, 30), None), t + 0.1 * k)
    assert not trk.crop_row_state().lost and trk.lost_reason == ""
    assert trk.crop_row_state().confidence == pytest.approx(0.375, abs=0.01)


def test_normal_noisy_rows_are_all_accepted():
    rng = np.random.default_rng(3)
    trk, t = tracking()
    for k in range(1, 200):
        trk.predict(0.033, 0.0, 0.0)
        dl, dr = 0.36 + rng.normal(0, 0.01), -0.36 + rng.normal(0, 0.01)
        pl, pr = rng.normal(0, 0.01), rng.normal(0, 0.01)
        assert trk.update(det(fit(dl, pl), fit(dr, pr)), t + 0.1 * k) == (True, True)
    assert trk.refused == {"left": 0, "right": 0}
    assert trk.confidence() == pytest.approx(1.0)


def test_params_validate():
    from agrinav.config import ConfigError, validate

    for kw in ({"max_offset_jump_frac": 0.5}, {"max_offset_jump_frac": 0.0}, {"max_width_change_frac": 0.6},
               {"max_angle_jump_rad": 0.0}, {"max_angle_gap_rad": 2.0}, {"max_prediction_m": 0.0},
               {"min_init_extent_m": -1.0}, {"low_confidence": 1.5}, {"max_low_confidence_m": 0.0}):
        with pytest.raises(ConfigError):
            validate(RowTrackerParams(**kw))


# ---------------------------------------------------------------- closed loop (short, detection disabled)


def _gap_run(gap_m: float, seed: int, duration_s: float = 36.0):
    sc = load_scenario("gap", [f"field.gap_length_m={gap_m}", f"seed={seed}", "detection.enabled=false",
                               f"duration_s={duration_s}"])
    res = run_scenario(sc, out_dir=None, report=False)
    s, m = res.series, res.metrics
    v, tv = s["cmd.v"], s["cmd.t"]
    moving = np.abs(v) > 1e-6
    first = int(np.argmax(moving))
    stops = np.nonzero(~moving[first:])[0]
    x_stop = float(np.interp(tv[first + stops[0]], s["pose.t"], s["truth.x"])) if len(stops) else math.nan
    return sc, m, x_stop


def test_closed_loop_3m_gap_never_crosses_into_the_next_corridor(caplog):
    """The audit's case (seed 1: cross-track 0.79 m, the next corridor, before the fix)."""
    caplog.set_level(logging.WARNING, logger="agrinav.navigation.row_tracker")
    sc, m, x_stop = _gap_run(3.0, 1)
    half = 0.5 * sc.field.row_spacing_m
    assert m["control"]["cross_track_max_m"] < half
    assert m["control"]["cross_track_max_m"] < 0.05
    bridged = m["control"]["distance_travelled_m"] > sc.field.gap_start_m + sc.field.gap_length_m + 0.5
    stopped = m["safety"]["stop_reasons"].get("stop: rows lost", 0) > 0
    assert bridged or stopped
    if stopped:
        assert m["rows"]["lost_fraction"] > 0.0
        assert any(r.getMessage().startswith("rows lost: no consistent row line for") for r in caplog.records)


def test_closed_loop_long_gap_stops_before_the_row_line():
    """8 m gap (seed 0 reached 0.44 m cross-track, past the row line, before the fix)."""
    sc, m, x_stop = _gap_run(8.0, 0)
    assert m["safety"]["stop_reasons"].get("stop: rows lost", 0) > 0
    assert m["control"]["cross_track_max_m"] < 0.1  # the row line is at 0.38 m, its plants' face at 0.34 m
    assert x_stop < sc.field.gap_start_m + 1.5  # stopped soon after the rows ran out
    assert m["rows"]["lost_fraction"] > 0.2  # the scans in the gap count as lost ...
    assert m["rows"]["detection_rate"] < 0.6  # ... and not as detected rows


def test_closed_loop_short_gap_is_bridged_unchanged():
    sc, m, _ = _gap_run(1.0, 0)
    assert m["safety"]["stop_reasons"].get("stop: rows lost", 0) == 0
    assert m["control"]["stop_episodes"] == 0
    assert m["rows"]["lost_fraction"] == 0.0
    assert m["rows"]["detection_rate"] > 0.99
    assert m["control"]["cross_track_max_m"] < 0.02
