"""The deployment post-processing values of every detector, spelled in one place (the spec's).

Per-class score thresholds (label 1 = rice: tau_rice 0.25; label 2 = weed: tau_weed 0.15) and the
class-wise NMS overlap (IoU 0.45). The models' post-processing, ``agrinav detect``, the evaluation's
deployment-threshold figures and the metadata saved with trained weights read them from here. So do
the spraying path's defaults (the detection node's, ``nodes.weed_detection.WeedDetectionParams``), and
the benchmark that times that path. This module imports nothing heavy, so that torch-free code can use
it too.
"""

from __future__ import annotations

from agrinav.labels import RICE, WEED

SCORE_THRESHOLDS: dict[int, float] = {RICE: 0.25, WEED: 0.15}  # label -> minimum score (tau_rice, tau_weed)
NMS_IOU: float = 0.45  # IoU; class-wise NMS overlap above which the lower-scoring box is suppressed

# The spraying path (nodes.weed_detection): rice is published from a lower score than tau_rice, so that
# the veto sees more rice than the spec would; and a frame is refused, not truncated, above these counts.
SPRAY_RICE_THRESHOLD: float = 0.05  # rice boxes at or above this veto (<= tau_rice)
SPRAY_SCORE_THRESHOLDS: dict[int, float] = {RICE: SPRAY_RICE_THRESHOLD, WEED: SCORE_THRESHOLDS[WEED]}  # label -> score
SPRAY_MAX_DETECTIONS: int = 1000  # per image after NMS; an output that reaches it is refused (no spray)
SPRAY_MAX_CANDIDATES: int = 20000  # (anchor, class) pairs above the thresholds before NMS; more: refused
