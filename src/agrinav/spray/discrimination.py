"""Weed / rice discrimination and the rice veto: ground footprints in, one decision per nozzle out.

The spec's "inverted-logic" discrimination: rice is the protected class, so a nozzle may open only
where everything below agrees, and the rice veto is applied last, unconditionally:

1. **observed** - the nozzle's footprint lies wholly inside the ground footprint of a valid camera frame
   (ground nobody looked at is never sprayed: missing, stale or malformed perception means no spray);
2. **gate** - a weed detection with score ``>= weed_gate`` (spec: > 0.5) overlaps the footprint;
3. **rice veto** - no rice detection, *at any score* the detector reported, comes within
   ``rice_margin_m`` of the footprint. :func:`rice_veto` runs after every other rule and
   :func:`spray_command` - the only function here that produces valve states - always calls it, so no
   parameter, message or caller can open a valve over rice.

All footprints are convex quadrilaterals (N, 4, 2) in one ground frame (:mod:`.geometry`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from agrinav.config import check

from . import geometry

RICE = 1
WEED = 2

SPRAY = "spray: weed"
NO_WEED = "closed: no weed"
UNOBSERVED = "closed: unobserved"
VETO = "closed: rice veto"


@dataclass
class DiscriminationParams:
    """Confidence gate and rice veto."""

    weed_gate: float = 0.5  # 1; weed detections below this score are not targets (spec: IoU-aware score > 0.5)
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
        """Footprints of the weed detections that pass the confidence gate."""
        return self.footprints[(self.labels == WEED) & (self.scores >= gate)]


def validate_detections(labels, scores, footprints) -> str | None:
    """Why a frame's detections are malformed (so the whole frame counts as unobserved), or None."""
    labels = np.asarray(labels)
    scores = np.asarray(scores, dtype=np.float64)
    if not np.isin(labels, (RICE, WEED)).all():
        return f"unknown class id(s) {sorted(set(labels.tolist()) - {RICE, WEED})}"
    if not (np.isfinite(scores).all() and ((scores >= 0) & (scores <= 1)).all()):
        return "score outside [0, 1] or not finite"
    fp = np.asarray(footprints, dtype=np.float64).reshape(-1, 4, 2)
    # a weed box that misses the ground cannot be aimed at; a rice box that does is still vetoed (overlaps all)
    if (~np.isfinite(fp[labels == WEED]).all(axis=(1, 2))).any():
        return "a weed box does not project onto the ground"
    return None


def candidates(nozzles: np.ndarray, observed: np.ndarray, weeds: np.ndarray) -> tuple[np.ndarray, list[str]]:
    """Rules 1-2: (open?, reason) per nozzle footprint, before the rice veto."""
    nozzles = np.asarray(nozzles, dtype=np.float64).reshape(-1, 4, 2)
    seen = geometry.contains(observed, nozzles).any(axis=0) if len(observed) else np.zeros(len(nozzles), bool)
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
    want, reasons = candidates(nozzles, observed, detections.weeds(params.weed_gate))
    return rice_veto(nozzles, want, reasons, detections.rice(), params.rice_margin_m)
