"""The deployment post-processing values of every detector, spelled in one place (the spec's).

Per-class score thresholds (label 1 = rice: tau_rice 0.25; label 2 = weed: tau_weed 0.15) and the
class-wise NMS overlap (IoU 0.45). The models' post-processing, ``agrinav detect``, the evaluation's
deployment-threshold figures and the metadata saved with trained weights read them from here. So do
the spraying path's defaults (the detection node's, ``nodes.weed_detection.WeedDetectionParams``), and
the benchmark that times that path. This module imports nothing heavier than numpy, so that torch-free code can use
it too. :func:`detection_problem` is the spraying path's rule for refusing a detector output; the
detection node applies it, and the evaluation counts the frames it would refuse.
"""

from __future__ import annotations

import numpy as np

from agrinav.labels import RICE, WEED

SCORE_THRESHOLDS: dict[int, float] = {RICE: 0.25, WEED: 0.15}  # label -> minimum score (tau_rice, tau_weed)
NMS_IOU: float = 0.45  # IoU; class-wise NMS overlap above which the lower-scoring box is suppressed

# The spraying path (nodes.weed_detection): rice is published from a lower score than tau_rice, so that
# the veto sees more rice than the spec would; and a frame is refused, not truncated, above these counts.
SPRAY_RICE_THRESHOLD: float = 0.05  # rice boxes at or above this veto (<= tau_rice)
SPRAY_SCORE_THRESHOLDS: dict[int, float] = {RICE: SPRAY_RICE_THRESHOLD, WEED: SCORE_THRESHOLDS[WEED]}  # label -> score
SPRAY_MAX_DETECTIONS: int = 1000  # per image after NMS; an output that reaches it is refused (no spray)
SPRAY_MAX_CANDIDATES: int = 20000  # (anchor, class) pairs above the thresholds before NMS; more: refused


def detection_problem(det: dict, max_detections: int | None = None, max_candidates: int | None = None) -> str | None:
    """Why a detector output must not reach the rice veto, or None. ``max_detections``: the detector's cap
    after NMS (an output that reaches it may have lost low-score rice); ``max_candidates``: its limit
    before NMS (an output from more candidates, or one that does not report their count, may have too)."""
    boxes = np.asarray(det["boxes"], dtype=np.float64).reshape(-1, 4)
    scores = np.asarray(det["scores"], dtype=np.float64).reshape(-1)
    labels = np.asarray(det["labels"], dtype=np.float64).reshape(-1)
    if not (len(boxes) == len(scores) == len(labels)):
        return "detector output arrays differ in length"
    if not (np.isfinite(boxes).all() and np.isfinite(scores).all() and np.isfinite(labels).all()):
        return "non-finite detector output"
    if max_candidates is not None:
        n = det.get("num_candidates")
        if n is None:  # cannot tell whether the detector's cap dropped rice
            return "detector output without its candidate count"
        if int(n) > max_candidates:
            return "candidate limit reached"
    if max_detections is not None and len(scores) >= max_detections:
        # the cap drops the lowest scores first - low-score rice the veto must see: no output, no spray
        return "detection cap reached"
    return None
