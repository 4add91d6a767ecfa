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


def test_a_stray_line_of_the_lost_row_does_not_cost_the_tracked_row_its_line():
    """One row tracked, the other lost in a gap: a stray line on the lost side that breaks the pair checks
    is refused, and the tracked row's own line is still accepted (before, both were refused and the
    corridor was reported lost after max_prediction_m)."""
    trk, t = tracking()
    for k in range(1, 13):  # the right row's plants are gone: right row lost after 1 m / 1 s
        trk.predict(0.1, 0.0, 0.0)
        assert trk.update(det(fit(0.36), None), t + 0.1 * k) == (True, False)
    t += 1.2
    assert trk.left.tracked and not trk.right.tracked
    # the wrong width (inside the 0.19 m jump gate of the lost row's prediction, 0.17 m off the tracked
    # width: the pair check refuses it); not parallel
    for stray in (fit(-0.53), fit(-0.36, 0.12)):
        for k in range(1, 13):
            trk.predict(0.1, 0.0, 0.0)
            t += 0.1
            assert trk.update(det(fit(0.36), stray), t) == (True, False)
        assert not trk.corridor_lost and trk.crop_row_state().left.detected
    assert trk.refused["right"] == 24 and trk.refused["left"] == 0
    assert "width" in trk.refused_since["right"] or "parallel" in trk.refused_since["right"]


def test_on_a_tie_the_tracked_row_keeps_its_line():
    """The right row tracked, the left lost; a left line that fits the tracked right row exactly and a
    right line that breaks the width check: the tracked row's own line is kept (it passed its jump
    gates), the restart refused - whatever the order of the sides."""
    trk, t = tracking()
    for k in range(1, 13):  # the left row's plants are gone: left row lost
        trk.predict(0.1, 0.0, 0.0)
        assert trk.update(det(None, fit(-0.36)), t + 0.1 * k) == (False, True)
    t += 1.2
    assert trk.right.tracked and not trk.left.tracked
    trk.predict(0.1, 0.0, 0.0)
    before = dict(trk.refused)
    left_ok, _right = trk.update(det(fit(0.36), fit(-0.52)), t + 0.1)  # (the row EKF may still gate it)
    assert not left_ok and not trk.left.tracked  # not restarted from the disagreeing pair
    assert trk.refused == {"left": before["left"] + 1, "right": before["right"]}


def test_a_line_without_d_is_rejected_not_a_crash():
    class NoD:
        phi, inliers, rms, n_points, extent = 0.0, 80, 0.01, 80, (-0.3, 4.0)
        covariance = np.diag([1e-6, 1e-6])

    trk = RowTracker(RowTrackerParams(), RowDetectorParams(expected_row_spacing_m=SPACING))
    assert trk.update(_pair(fit(0.36), NoD()), 0.1) == (True, False)


def test_a_line_that_is_not_numbers_is_left_to_the_row_ekf_not_a_crash(caplog):
    """d or phi None, a string or NaN: no exception out of the corridor checks; the row EKF rejects the
    line with its own log line, and the other side's good line is still accepted."""
    bad_lines = [fit(0.0), fit(0.0), fit(0.0)]
    bad_lines[0].d, bad_lines[1].phi, bad_lines[2].d = None, "x", math.nan
    for bad in bad_lines:
        trk = RowTracker(RowTrackerParams(), RowDetectorParams(expected_row_spacing_m=SPACING))
        with caplog.at_level(logging.WARNING):
            assert trk.update(_pair(fit(0.36), bad), 0.1) == (True, False)
        trk2, t = tracking()
        trk2.predict(0.03, 0.0, 0.0)
        assert trk2.update(_pair(bad, fit(-0.36)), t + 0.1) == (False, True)
    assert any("malformed" in r.getMessage() for r in caplog.records)


def _pair(left, right) -> RowDetection:
    return RowDetection(left=left, right=right, confidence=1.0, row_width=0.72, support_left=1.0, support_right=1.0)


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


# ---------------------------------------------------------------- agrinav bench gaps


def test_first_stop_is_the_first_zero_speed_after_the_tractor_moved():
    from agrinav.bench.gaps import first_stop

    series = {"cmd.t": np.array([0.0, 1.0, 2.0, 3.0, 4.0, 5.0]), "cmd.v": np.array([0.0, 0.0, 0.3, 0.3, 0.0, 0.3]),
              "pose.t": np.array([0.0, 5.0]), "truth.x": np.array([0.0, 10.0])}
    assert first_stop(series) == (4.0, 8.0)  # not the start-up wait at t = 0-1 s
    series["cmd.v"] = np.array([0.0, 0.3, 0.3, 0.3, 0.3, 0.3])
    assert all(math.isnan(v) for v in first_stop(series))


def test_bench_gaps_writes_its_table(tmp_path):
    """`agrinav bench gaps --quick`: a 1 m gap bridged, a 5 m gap stopped with the reason named, the worst
    cross-track maximum against the bound, the JSON beside the Markdown."""
    import json

    from agrinav.cli import main

    assert main(["bench", "gaps", "--quick", "--out", str(tmp_path)]) == 0
    r = json.loads((tmp_path / "bench_gaps.json").read_text())
    one, five = r["runs"]
    assert one["gap_m"] == 1.0 and one["stop_episodes"] == 0 and one["distance_travelled_m"] > 14.0
    assert five["gap_m"] == 5.0 and five["stop_episodes"] >= 1 and "stop: rows lost" in five["stop_reasons"]
    assert 6.0 < five["first_stop_x_m"] < 7.0  # within a metre of the gap's start, at 6 m
    assert r["pass"] and r["cross_track_max_worst_m"] < 0.05
    md = (tmp_path / "BENCH_GAPS.md").read_text()
    assert five["stops_in_order"][-1] == "stop: rows lost"
    assert "| 5 m | 0 |" in md and "rows lost)" in md and "bound 19 cm: met" in md


def test_a_long_gap_run_lists_its_stop_in_the_status_changes():
    """metrics safety.status_changes: the run waits, follows, and stops (rows lost) within a metre of the
    5 m gap's start, with the stop's reason as it began."""
    sc = load_scenario("gap", ["field.gap_length_m=5.0", "detection.enabled=false", "duration_s=40"])
    ch = run_scenario(sc, out_dir=None, report=False).metrics["safety"]["status_changes"]
    assert [c["state"] for c in ch[:2]] == ["WAITING", "FOLLOWING"]
    stops = [c for c in ch if c["state"] == "STOPPED"]
    # the confidence falls to the controller's floor first (a standstill, named), then the rows are lost
    assert stops and stops[0]["reason"].startswith(("stop: low row confidence (", "stop: rows lost ("))
    assert stops[-1]["reason"].startswith("stop: rows lost (no usable row state for")
    assert 6.0 / 0.3 < stops[0]["t_s"] < 8.0 / 0.3  # the tractor reaches the gap (6 m at 0.3 m/s) first
