"""Weed / rice discrimination and the rice veto: ground footprints in, one decision per nozzle out.

The spec's "inverted-logic" discrimination: rice is the protected class, so a nozzle may open only
where everything below agrees, and the rice veto is applied last, unconditionally:

1. **observed** - the nozzle's footprint, grown by ``rice_margin_m``, lies wholly inside the ground
   footprint of a valid camera frame (ground nobody looked at is never sprayed, and the veto must have
   been able to see rice within the margin: missing, stale or malformed perception means no spray);
2. **gate** - a weed detection with score ``> weed_gate`` (spec: "must exceed 0.5") overlaps the footprint;
3. **rice veto** - no rice detection, *at any score* the detector reported, comes within
   ``rice_margin_m`` of the footprint. :func:`rice_veto` runs after every other rule and
   :func:`spray_command` - the only function here that produces valve states - always calls it, so no
   parameter, message or caller can open a valve over rice.

All footprints are convex quadrilaterals (N, 4, 2) in one ground frame (:mod:`.geometry`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from agrinav.config import check
from agrinav.labels import RICE, WEED

from . import geometry

SPRAY = "spray: weed"
NO_WEED = "closed: no weed"
UNOBSERVED = "closed: unobserved"
VETO = "closed: rice veto"


@dataclass
class DiscriminationParams:
    """Confidence gate and rice veto."""

    weed_gate: float = 0.5  # 1; a weed detection is a target only if its score exceeds this (spec: > 0.5)
    rice_margin_m: float = 0.05  # m; no nozzle opens within this distance of any rice footprint

    def validate(self) -> None:
        check(0.0 <= self.weed_gate <= 1.0, "weed_gate", "must be a score in [0, 1]")
        check(0.0 <= self.rice_margin_m <= 1.0, "rice_margin_m", "must be in [0, 1] m")


@dataclass
class GroundDetections:
    """Detections of one frame on the ground: footprints (N, 4, 2), labels (N,) 1 rice / 2 weed, scores (N,)."""

    footprints: np.ndarray
    labels: np.ndarray
    scores: np.ndarray

    @classmethod
    def empty(cls) -> "GroundDetections":
        return cls(np.zeros((0, 4, 2)), np.zeros(0, np.int64), np.zeros(0))

    def __len__(self) -> int:
        return len(self.labels)

    def rice(self) -> np.ndarray:
        """Footprints of every rice detection, whatever its score (the veto ignores scores)."""
        return self.footprints[self.labels == RICE]

    def weeds(self, gate: float) -> np.ndarray:
        """Footprints of the weed detections that pass the confidence gate (score > gate, placeable)."""
        finite = np.isfinite(self.footprints).all(axis=(1, 2)) if len(self.labels) else np.zeros(0, bool)
        return self.footprints[(self.labels == WEED) & (self.scores > gate) & finite]


@dataclass
class FrameBoxes:
    """One frame's boxes sorted for the boom: which may veto, which may be sprayed, and what was wrong.

    ``boxes`` (N, 4) xyxy px clipped to the image (NaN rows: unusable); ``rice`` (N,) True for a box the
    veto must see; ``weed_score`` (N,) the best weed score of a box that is not rice (0 otherwise);
    ``problem``: why the frame is malformed, or None.
    """

    boxes: np.ndarray
    rice: np.ndarray
    weed_score: np.ndarray
    problem: str | None


def sort_boxes(boxes, hypotheses, width: int, height: int) -> FrameBoxes:
    """Apply the rice-first reading of a frame's detections (``hypotheses``: [(class id, score)] per box).

    - A box with ANY rice hypothesis ("1"), at any score, is rice: a weed hypothesis on the same box
      never outweighs it. A box with an unknown class id is treated as rice too (veto only).
    - The frame is malformed (``problem`` set) for: a box without hypotheses, an unknown class id, a score
      outside [0, 1] or not finite, a non-finite box, or a box more than 1 px outside the image.
      A malformed frame must not add observed ground or weeds; its placeable rice still vetoes.
    """
    b = np.asarray(boxes, dtype=np.float64).reshape(-1, 4)
    n = len(b)
    rice = np.zeros(n, bool)
    weed_score = np.zeros(n)
    problems: list[str] = []
    finite = np.isfinite(b).all(axis=1)
    if not finite.all():
        problems.append("non-finite box")
    inside = finite & (b[:, 0] >= -1) & (b[:, 1] >= -1) & (b[:, 2] <= width + 1) & (b[:, 3] <= height + 1) & (
        b[:, 2] >= b[:, 0]) & (b[:, 3] >= b[:, 1])
    if (finite & ~inside).any():
        problems.append("box outside the image or inverted")
    for i, hyps in enumerate(hypotheses):
        if not hyps:
            problems.append("detection without a class")
            continue
        weed = 0.0
        for cid, score in hyps:
            ok = isinstance(score, (int, float)) and math.isfinite(score) and 0.0 <= score <= 1.0
            if not ok:
                problems.append("score outside [0, 1] or not finite")
            if cid == str(RICE):
                rice[i] = True
            elif cid == str(WEED):
                if ok:
                    weed = max(weed, float(score))
            else:
                rice[i] = True
                problems.append(f"unknown class id {cid!r}")
        weed_score[i] = 0.0 if rice[i] else weed
    clipped = np.where(finite[:, None], np.column_stack([np.clip(b[:, 0], 0, width), np.clip(b[:, 1], 0, height),
                                                         np.clip(b[:, 2], 0, width), np.clip(b[:, 3], 0, height)]),
                       np.nan)
    return FrameBoxes(clipped, rice, weed_score, "; ".join(dict.fromkeys(problems)) if problems else None)


def candidates(nozzles: np.ndarray, observed: np.ndarray, weeds: np.ndarray,
               margin_m: float = 0.0) -> tuple[np.ndarray, list[str]]:
    """Rules 1-2: (open?, reason) per nozzle footprint, before the rice veto.

    A nozzle counts as observed when its footprint grown by ``margin_m`` lies inside one frame's view.
    """
    nozzles = np.asarray(nozzles, dtype=np.float64).reshape(-1, 4, 2)
    grown = geometry.grow(nozzles, max(0.0, float(margin_m)))
    seen = geometry.contains(observed, grown).any(axis=0) if len(observed) else np.zeros(len(nozzles), bool)
    weed = geometry.overlaps(nozzles, weeds).any(axis=1) if len(weeds) else np.zeros(len(nozzles), bool)
    want = seen & weed
    reasons = [SPRAY if w else (UNOBSERVED if not s else NO_WEED) for s, w in zip(seen, want)]
    return want, reasons


def rice_veto(nozzles: np.ndarray, want_open: np.ndarray, reasons: list[str], rice: np.ndarray,
              margin_m: float) -> tuple[np.ndarray, list[str]]:
    """Rule 3, the last step before any valve: close every nozzle within ``margin_m`` of a rice footprint.

    Takes the decisions of everything upstream and can only close valves, never open one.
    """
    nozzles = np.asarray(nozzles, dtype=np.float64).reshape(-1, 4, 2)
    want_open = np.asarray(want_open, dtype=bool).reshape(-1)
    if len(want_open) != len(nozzles) or len(reasons) != len(nozzles):
        raise ValueError("rice_veto: one decision and one reason per nozzle")
    near_rice = geometry.overlaps(nozzles, rice, max(0.0, float(margin_m))).any(axis=1) if len(rice) else \
        np.zeros(len(nozzles), bool)
    final = want_open & ~near_rice
    out = [VETO if (w and r) else reason for w, r, reason in zip(want_open, near_rice, reasons)]
    return final, out


def spray_command(nozzles: np.ndarray, observed: np.ndarray, detections: GroundDetections,
                  params: DiscriminationParams) -> tuple[np.ndarray, list[str]]:
    """Valve states (K,) and reasons for nozzle footprints (K, 4, 2): observed + gate, then the rice veto."""
    want, reasons = candidates(nozzles, observed, detections.weeds(params.weed_gate), params.rice_margin_m)
    return rice_veto(nozzles, want, reasons, detections.rice(), params.rice_margin_m)
