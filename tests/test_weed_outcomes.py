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
               {})                                     # no command reached it
    hit = np.array([False, False, False, False, True, False, False])
    assert weed_outcomes(met, hit) == {VETO: 1, NO_WEED: 1, UNOBSERVED: 1, "opened, missed": 1, "sprayed": 1,
                                       PERCEPTION_STALE: 1, "no command": 1}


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
