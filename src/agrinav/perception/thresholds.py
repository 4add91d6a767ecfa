"""The deployment post-processing values of every detector, spelled in one place (the spec's).

Per-class score thresholds (label 1 = rice: tau_rice 0.25; label 2 = weed: tau_weed 0.15) and the
class-wise NMS overlap (IoU 0.45). The models' post-processing, ``agrinav detect``, the evaluation's
deployment-threshold figures and the metadata saved with trained weights read them from here. This
module imports nothing heavy, so that torch-free code can use it too.
"""

from __future__ import annotations

from agrinav.labels import RICE, WEED

SCORE_THRESHOLDS: dict[int, float] = {RICE: 0.25, WEED: 0.15}  # label -> minimum score (tau_rice, tau_weed)
NMS_IOU: float = 0.45  # IoU; class-wise NMS overlap above which the lower-scoring box is suppressed
