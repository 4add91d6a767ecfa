"""Which frames to label next: how unsure a detector is of one frame, from its own detections.

``agrinav detect FRAMES --rank`` writes ``rank.csv``: the frames, most uncertain first. Label those
first (with ``--voc`` their pre-labels are already written) and each labelled frame teaches the model
more than a frame it already gets right: uncertainty sampling, the simplest active-learning rule for
detectors (Brust, Käding and Denzler, "Active learning for deep object detection", VISAPP 2019, sum
over the detections of a per-detection uncertainty).

Per frame, from the detections the call returned (``agrinav detect``'s: the deployment thresholds rice
0.25 / weed 0.15 unless ``--score-threshold``):

- ``uncertainty`` = :math:`\\sum_i H(s_i)`, the binary entropy of each detection's score in bits,
  :math:`H(s) = -s \\log_2 s - (1 - s) \\log_2 (1 - s)`: 1 for a score of 0.5, 0.08 for 0.99, 0 for 0 or
  1. A frame full of boxes near 0.5 ranks first; a frame of confident boxes, or an empty one, last.
- ``unsure``: its detections scored below 0.5;
- ``twins``: its weed boxes that have a rice box on the same plant (IoU >= 0.5; each weed box counted
  once, however many rice boxes lie on it): where the rice veto has to decide, and what a labeller
  should settle first.

A frame the detector sees nothing in scores 0, so a field the model misses entirely does not rank:
look at those frames too (``agrinav detect`` writes an annotated image of each).
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

from agrinav.labels import RICE, WEED

#: IoU at or above which a rice box is a weed box's twin (one plant, both classes)
TWIN_IOU = 0.5
#: a detection scored below this is counted as ``unsure``
UNSURE_BELOW = 0.5
RANK_COLUMNS = ("rank", "image", "frame", "json", "uncertainty", "unsure", "twins", "detections")


def binary_entropy(scores) -> np.ndarray:
    """H(s) in bits of each score (0 at 0 and 1, 1 at 0.5)."""
    s = np.clip(np.asarray(scores, np.float64), 0.0, 1.0)
    with np.errstate(divide="ignore", invalid="ignore"):
        h = -(s * np.log2(s) + (1 - s) * np.log2(1 - s))
    return np.nan_to_num(h, nan=0.0)


def frame_entropy(scores) -> float:
    """A frame's ``uncertainty``: the sum of its detection scores' binary entropies, bits (4 decimals)."""
    return round(float(binary_entropy(np.asarray(scores, np.float64).reshape(-1)).sum()), 4)


def frame_uncertainty(boxes, scores, labels) -> dict:
    """``{"uncertainty", "unsure", "twins", "detections"}`` of one frame's detections (module docstring)."""
    import torch
    from torchvision.ops import box_iou

    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    s = np.asarray(scores, np.float64).reshape(-1)
    lab = np.asarray(labels).reshape(-1)
    rice, weed = b[lab == RICE], b[lab == WEED]
    twins = 0
    if len(rice) and len(weed):
        twins = int((box_iou(torch.from_numpy(weed), torch.from_numpy(rice)) >= TWIN_IOU).any(dim=1).sum())
    return {"uncertainty": frame_entropy(s), "unsure": int((s < UNSURE_BELOW).sum()),
            "twins": twins, "detections": int(len(s))}


def rank_rows(docs: Sequence[dict]) -> list[dict]:
    """``rank.csv``'s rows (:data:`RANK_COLUMNS`) for ``agrinav detect``'s per-frame entries (each with its
    ``uncertainty`` block): the most uncertain first; on a tie more twins first, then the order given."""
    order = sorted(range(len(docs)), key=lambda i: (-docs[i]["uncertainty"]["uncertainty"],
                                                    -docs[i]["uncertainty"]["twins"], i))
    rows = []
    for rank, i in enumerate(order, 1):
        d, u = docs[i], docs[i]["uncertainty"]
        rows.append({"rank": rank, "image": d.get("video") or d["image"], "frame": d.get("frame", ""),
                     "json": d["outputs"][0], "uncertainty": u["uncertainty"], "unsure": u["unsure"],
                     "twins": u["twins"], "detections": u["detections"]})
    return rows
