"""weed_detection node: /camera/image -> rice / weed boxes on /weeddet/detections.

The detector is injected as ``predict(image HxWx3 uint8 RGB) -> {"boxes" (N, 4) xyxy px, "scores",
"labels"}`` in the image's own pixels (``LoadedDetector.predict`` with its deployment thresholds, rice
0.25 / weed 0.15), so the node needs no deep-learning import itself. The output's header is the
image's header (stamp = time of exposure). A malformed image (wrong encoding, shape or size, a size
other than the calibrated camera's ``image_size`` - the boom would place its boxes with the wrong
intrinsics -, a
non-finite value or mismatched lengths in the output, an output that reached the detection cap and
so may have lost low-score rice) produces no message at all: downstream, no message means no spray.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from agrinav.config import check
from agrinav.labels import CLASS_NAMES, RICE, WEED
from agrinav.msgs import (BoundingBox2D, Detection2D, Detection2DArray, Image, LabelInfo, ObjectHypothesisWithPose,
                          VisionClass, topics)
from agrinav.perception.thresholds import (SCORE_THRESHOLDS, SPRAY_MAX_CANDIDATES, SPRAY_MAX_DETECTIONS,
                                           SPRAY_RICE_THRESHOLD, detection_problem)
from agrinav.runtime.node import Node

Predict = Callable[[np.ndarray], dict]


@dataclass
class WeedDetectionParams:
    """The detector the node runs and the scores it publishes at."""

    enabled: bool = True  # run the camera -> detector -> spray boom path in the simulation
    model: str = "bundled"  # "bundled" or "bundled-accurate" (docs/MODEL_CARD.md), a .pt weights / checkpoint
    # path, an .onnx file; "oracle" (simulation: true boxes)
    rice_threshold: float = SPRAY_RICE_THRESHOLD  # every rice box at or above this is published, and vetoes (spec tau_rice 0.25)
    weed_threshold: float = SCORE_THRESHOLDS[WEED]  # weed boxes at or above this are published (spec tau_weed 0.15)
    max_detections: int = SPRAY_MAX_DETECTIONS  # per image, after NMS; an output that reaches it is refused (no spray)
    max_candidates: int = SPRAY_MAX_CANDIDATES  # (anchor, class) pairs above the thresholds before NMS; more: refused (no spray)

    def validate(self) -> None:
        from pathlib import Path

        from agrinav.weights import BUNDLED_MODELS

        check(self.model in BUNDLED_MODELS or self.model == "oracle" or Path(self.model).expanduser().is_file(),
              "model", f"{self.model!r}: no such model file, and not a model name (give {', '.join(BUNDLED_MODELS)}, "
                       f"oracle, a .pt weights file or an exported .onnx)")
        check(0.0 <= self.rice_threshold <= SCORE_THRESHOLDS[RICE], "rice_threshold",
              f"must be in [0, {SCORE_THRESHOLDS[RICE]}]: the rice veto may see more rice than the spec's tau_rice, "
              f"never less")
        check(0.0 <= self.weed_threshold <= 1.0, "weed_threshold", "must be in [0, 1]")
        check(self.max_detections >= 1, "max_detections", "must be >= 1")
        check(self.max_candidates >= 1, "max_candidates", "must be >= 1")


def image_problem(msg: Image, image_size: tuple[int, int] | None = None) -> str | None:
    """Why an Image message cannot be run through the detector, or None. ``image_size``: (width, height)
    of the calibrated camera (``camera.width``, ``camera.height``); None: any size."""
    if msg.encoding != "rgb8":
        return f"encoding {msg.encoding!r} (need rgb8)"
    a = msg.data
    if not isinstance(a, np.ndarray) or a.dtype != np.uint8 or a.ndim != 3 or a.shape[2] != 3:
        return "data is not an HxWx3 uint8 array"
    if a.shape[0] != msg.height or a.shape[1] != msg.width or a.shape[0] < 8 or a.shape[1] < 8:
        return f"data shape {a.shape[:2]} does not match height x width {msg.height} x {msg.width} (or < 8 px)"
    if image_size is not None and (msg.width, msg.height) != tuple(image_size):
        return (f"image {msg.width} x {msg.height} px, but the camera calibration (camera.width, camera.height) "
                f"is {image_size[0]} x {image_size[1]} px")
    return None


def to_detection_array(header, det: dict) -> Detection2DArray:
    """Detector output -> Detection2DArray (class ids "1" rice / "2" weed; header = the image's)."""
    out = Detection2DArray(header=header)
    for box, score, label in zip(np.asarray(det["boxes"]).reshape(-1, 4), np.asarray(det["scores"]).reshape(-1),
                                 np.asarray(det["labels"]).reshape(-1)):
        out.detections.append(Detection2D(header=header, bbox=BoundingBox2D.from_xyxy(*map(float, box)),
                                          results=[ObjectHypothesisWithPose(str(int(label)), float(score))]))
    return out


class WeedDetectionNode(Node):
    """``threshold``: the lowest score the detector publishes (announced in ``/weeddet/label_info``);
    ``image_size``: (width, height) of the calibrated camera, any other size is refused (None: any)."""

    def __init__(self, predict: Predict, max_detections: int | None = None, threshold: float = 0.0,
                 max_candidates: int | None = None, image_size: tuple[int, int] | None = None):
        super().__init__("weed_detection")
        self.predict = predict
        self.max_detections = max_detections  # the detector's cap; an output that reaches it is not published
        self.max_candidates = max_candidates  # the pre-NMS limit; an output with more candidates is not published
        self.threshold = float(threshold)
        self.image_size = None if image_size is None else (int(image_size[0]), int(image_size[1]))
        self.label_info_sent = False
        self.pub = self.create_publisher(Detection2DArray, topics.DETECTIONS)
        self.pub_labels = self.create_publisher(LabelInfo, topics.LABEL_INFO)
        self.create_subscription(Image, topics.CAMERA_IMAGE, self.on_image)
        self.latency_ms: list[float] = []
        self.rejected: dict[str, int] = {}

    @classmethod
    def from_params(cls, params: WeedDetectionParams | None = None,
                    image_size: tuple[int, int] | None = None) -> "WeedDetectionNode":
        """A node running the saved detector ``params.model`` at ``params``' thresholds (``image_size``: the
        calibrated camera's (width, height), other images are refused)."""
        from agrinav.perception.detect import load_detector

        p = params or WeedDetectionParams()
        p.validate()
        det = load_detector(p.model)
        thr = {RICE: p.rice_threshold, WEED: p.weed_threshold}
        # up to max_candidates pairs go through NMS, and a frame with more is refused (a capped frame would
        # drop low-score rice unseen); so is one that reaches max_detections after NMS
        return cls(lambda image: det.predict(image, score_threshold=thr, max_detections=p.max_detections,
                                             candidate_limit=p.max_candidates),
                   max_detections=p.max_detections, threshold=min(thr.values()), max_candidates=p.max_candidates,
                   image_size=image_size)

    def _reject(self, why: str, t) -> None:
        self.rejected[why] = self.rejected.get(why, 0) + 1
        self.logger.warning("image at t=%r not processed: %s", t, why)

    def on_image(self, msg: Image) -> None:
        if not self.label_info_sent:  # once, before the first detections (vision_msgs convention)
            self.pub_labels.publish(LabelInfo(msg.header, [VisionClass(k, v) for k, v in CLASS_NAMES.items()],
                                              self.threshold))
            self.label_info_sent = True
        why = image_problem(msg, self.image_size)
        if why is not None:
            return self._reject(why, msg.header.stamp)
        t0 = time.perf_counter()
        det = self.predict(msg.data)
        self.latency_ms.append((time.perf_counter() - t0) * 1e3)
        why = detection_problem(det, self.max_detections, self.max_candidates)
        if why is not None:
            return self._reject(why, msg.header.stamp)
        self.pub.publish(to_detection_array(msg.header, det))
