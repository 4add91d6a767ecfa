"""Why each weed under the boom was or was not sprayed (``report.spray.weed_outcomes``)."""

import numpy as np

from agrinav.nodes.spray import COMMAND_REASONS, NODE_ERROR, PERCEPTION_STALE, reason_code, reason_codes
from agrinav.report.spray import outcome_text, weed_outcomes
from agrinav.spray.discrimination import NO_WEED, SPRAY, UNOBSERVED, VETO


def _met(*counts: dict) -> np.ndarray:
    m = np.zeros((len(counts), len(COMMAND_REASONS)), np.int64)
    for i, c in enumerate(counts):
        for r, n in c.items():
            m[i, COMMAND_REASONS.index(r)] = n
    return m


def test_reason_codes_round_trip_and_unknown_is_minus_one():
    for i, r in enumerate(COMMAND_REASONS):
        assert reason_code(r) == i
    assert reason_code("closed: something else") == -1
    assert len(set(COMMAND_REASONS)) == len(COMMAND_REASONS)


def test_the_furthest_step_of_the_decision_wins():
    met = _met({UNOBSERVED: 5, NO_WEED: 3, VETO: 1},  # a weed was seen once, and rice vetoed it
               {UNOBSERVED: 5, NO_WEED: 3},            # observed, never detected as a weed
               {UNOBSERVED: 2},                        # never observed
               {SPRAY: 1, VETO: 4},                    # its nozzle opened, but the liquid missed it
               {VETO: 2},                              # hit: the truth says sprayed, whatever the reasons
               {PERCEPTION_STALE: 3, NODE_ERROR: 1},   # only node-level reasons: the most frequent
               {})                                     # no reason we know reached it
    hit = np.array([False, False, False, False, True, False, False])
    assert weed_outcomes(met, hit) == {VETO: 1, NO_WEED: 1, UNOBSERVED: 1, "opened, missed": 1, "sprayed": 1,
                                       PERCEPTION_STALE: 1, "reason unknown": 1}


def test_outcome_text_orders_by_count():
    assert outcome_text({}) == ""
    assert outcome_text({"weed_outcomes": {"sprayed": 2, VETO: 9, NO_WEED: 6}}) == (
        "weeds under the boom: 9 closed: rice veto, 6 closed: no weed, 2 sprayed")


def test_reason_codes_of_a_command():
    from agrinav.msgs import Header, SprayCommand

    ours = SprayCommand(header=Header(0.0, "base_link"), nozzle_open=[True, False], reasons=[SPRAY, VETO])
    assert reason_codes(ours) == [0.0, 1.0]
    other = SprayCommand(header=Header(0.0, "base_link"), nozzle_open=[True, False], reasons=[])
    assert reason_codes(other) == [-1.0, -1.0]  # a publisher without reasons: unknown, same shape


def _straight_run(reason_of_nozzle, n_cmd: int = 200, speed: float = 0.3, rate: float = 10.0):
    """A tractor driving east along y = 0 at ``speed``; every command carries ``reason_of_nozzle``."""
    t = np.arange(n_cmd) / rate
    pose_t = np.arange(0.0, n_cmd / rate + 1.0, 0.02)
    codes = np.tile([float(reason_code(r)) for r in reason_of_nozzle], (n_cmd, 1))
    return {"spray.t": t, "spray.open": np.zeros_like(codes), "spray.reason": codes, "pose.t": pose_t,
            "truth.x": speed * pose_t, "truth.y": np.zeros_like(pose_t), "truth.yaw": np.zeros_like(pose_t),
            "pose.x": speed * pose_t, "pose.y": np.zeros_like(pose_t), "pose.yaw": np.zeros_like(pose_t)}


def test_each_weed_gets_the_reason_of_the_nozzle_it_passes_under():
    """Nozzle 0 is the leftmost (base_link y > 0): a weed left of the path meets nozzle 0's reason,
    one right of it the rightmost nozzle's; one beside the boom is not under it."""
    from agrinav.labels import WEED
    from agrinav.report.spray import spray_metrics
    from agrinav.spray.boom import BoomParams, nozzle_offsets
    from agrinav.spray.geometry import rectangles

    boom = BoomParams()
    y = nozzle_offsets(boom)
    assert y[0] > 0 > y[-1]
    reasons = [NO_WEED] * boom.nozzle_count
    reasons[0], reasons[-1] = VETO, UNOBSERVED
    series = _straight_run(reasons)
    quad = lambda cx, cy: rectangles(cx - 0.02, cx + 0.02, cy - 0.02, cy + 0.02)[0]
    fps = {1: (WEED, quad(3.0, y[0])), 2: (WEED, quad(3.0, y[-1])), 3: (WEED, quad(3.0, y[4])),
           4: (WEED, quad(3.0, 2.0))}  # left, right, middle, beside the swath
    m = spray_metrics(series, fps, boom)
    assert m["weeds_under_boom"] == 3
    assert m["weed_outcomes"] == {VETO: 1, UNOBSERVED: 1, NO_WEED: 1}
    # per plant, not only the counts: the left weed met nozzle 0's veto, the right one the last nozzle's
    from agrinav.report.spray import boom_passes

    quads = np.array([fps[i][1] for i in sorted(fps)])
    under, met = boom_passes(series, quads, boom)
    assert under.tolist() == [True, True, True, False]
    col = COMMAND_REASONS.index
    assert met[0, col(VETO)] > 0 and met[0, col(UNOBSERVED)] == 0 and met[0, col(NO_WEED)] == 0
    assert met[1, col(UNOBSERVED)] > 0 and met[1, col(VETO)] == 0
    assert met[2, col(NO_WEED)] > 0 and met[2, col(VETO)] == 0
    # a publisher without reasons, codes out of range or NaN: one unknown outcome per weed under the boom
    for bad in (-1.0, float(len(COMMAND_REASONS)), float("nan")):
        series["spray.reason"][:] = bad
        assert spray_metrics(series, fps, boom)["weed_outcomes"] == {"reason unknown": 3}, bad
    # reasons for another number of nozzles than the boom's: no outcomes rather than a wrong mapping
    series["spray.reason"] = series["spray.reason"][:, :4]
    assert "weed_outcomes" not in spray_metrics(series, fps, boom)
    series["spray.reason"] = series["spray.reason"].ravel()[:-1]  # not a whole number per command
    assert "weed_outcomes" not in spray_metrics(series, fps, boom)


def test_a_run_without_commands_scores_nothing():
    from agrinav.labels import RICE
    from agrinav.report.spray import spray_metrics
    from agrinav.spray.boom import BoomParams
    from agrinav.spray.geometry import rectangles

    series = {"spray.t": np.zeros(0), "pose.t": np.zeros(0)}  # the boom never published
    fps = {1: (RICE, rectangles(0.0, 0.1, 0.0, 0.1)[0])}
    m = spray_metrics(series, fps, BoomParams())
    assert m["commands"] == 0 and m["rice_plants_sprayed"] == 0 and m["weeds_under_boom"] == 0
