"""CWFID (Haug & Ostermann 2014) reader: crop/weed polygons -> axis-aligned boxes.

Layout (``$AGRINAV_DATA_DIR/cwfid``): ``images/NNN_image.png`` (1296 x 966 RGB),
``annotations/NNN_annotation.yaml`` (``annotation: [{type: crop|weed, points: {x: [...], y: [...]}}]``),
``train_test_split.yaml``.

* box = (min x, min y, max x, max y) of each polygon, clamped to [0, W-1] x [0, H-1] (vertices reach
  y = H, one past the last row); then the common box rules (degenerate -> dropped, counted).
* ``crop`` (carrot) -> label 1 (the protected class), ``weed`` -> 2.
* Split quirk: upstream lists image 28 in both ``train`` and ``test``. We keep it in **test only**:
  39 train / 21 test images, so no test image is trained on.

Licence: non-commercial research only; cite Haug & Ostermann, CVPPP 2014 / ECCV 2014 Workshops,
doi:10.1007/978-3-319-16220-1_8.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import yaml

from .sample import RICE, WEED, CLASS_NAMES, DatasetError, DetectionDataset, DropReport, Sample, clean_boxes, collect_samples, image_size
from .voc import ReadParams

log = logging.getLogger("agrinav.perception.data.cwfid")

CWFID_CITATION = ("S. Haug, J. Ostermann, A Crop/Weed Field Image Dataset for the Evaluation of Computer "
                  "Vision Based Precision Agriculture Tasks, CVPPP 2014 / ECCV 2014 Workshops, "
                  "doi:10.1007/978-3-319-16220-1_8")
CWFID_LABELS = {"crop": RICE, "weed": WEED}
#: image numbers listed in both upstream lists, assigned to test only
CWFID_TEST_ONLY = (28,)

try:  # the C loader is ~10x faster on the 60 polygon files
    _Loader = yaml.CSafeLoader
except AttributeError:  # pragma: no cover
    _Loader = yaml.SafeLoader


def cwfid_split(root: str | Path) -> dict[str, list[int]]:
    """``{"train": [...], "test": [...]}`` image numbers, with image 28 (in both upstream) in test only."""
    p = Path(root) / "train_test_split.yaml"
    try:
        data = yaml.load(p.read_text(), Loader=_Loader)
        train = [int(v) for v in data["train"]]
        test = [int(v) for v in data["test"]]
    except FileNotFoundError:
        raise DatasetError(p, "file not found") from None
    except (yaml.YAMLError, KeyError, TypeError, ValueError) as e:
        raise DatasetError(p, f"expected 'train:' and 'test:' lists of integers ({e})") from None
    both = sorted(set(train) & set(test))
    if both:
        log.info("CWFID: images %s are in both train and test upstream; kept in test only", both)
    train = [v for v in train if v not in set(test)]
    return {"train": sorted(set(train)), "test": sorted(set(test))}


def read_cwfid(root: str | Path, split: str | None = None, skip_bad: bool = False,
               params: ReadParams | None = None) -> DetectionDataset:
    """Read CWFID; ``split`` in (None = all 60, "train" = 39, "test" = 21)."""
    params = params or ReadParams()
    params.validate()
    root = Path(root)
    if not (root / "annotations").is_dir() or not (root / "images").is_dir():
        raise DatasetError(root, "not a CWFID folder (needs images/ and annotations/)")
    if split is None:
        numbers = sorted(int(p.name[:3]) for p in (root / "annotations").glob("[0-9][0-9][0-9]_annotation.yaml"))
    elif split in ("train", "test"):
        numbers = cwfid_split(root)[split]
    else:
        raise DatasetError(root, f"unknown CWFID split {split!r} (use train or test)")
    report = DropReport()
    samples, skipped = collect_samples(numbers, lambda n: _cwfid_sample(root, n, params, report), skip_bad, report, log)
    if not samples:
        raise DatasetError(root, f"no usable CWFID samples ({report.summary()})")
    return DetectionDataset(samples, name=f"cwfid:{split or 'all'}", class_names=CLASS_NAMES,
                            skipped=skipped, report=report)


def _cwfid_sample(root: Path, n: int, params: ReadParams, report: DropReport) -> Sample | None:
    ann = root / "annotations" / f"{n:03d}_annotation.yaml"
    try:
        data = yaml.load(ann.read_text(), Loader=_Loader)
    except FileNotFoundError:
        raise DatasetError(ann, "annotation file not found") from None
    except yaml.YAMLError as e:
        raise DatasetError(ann, f"YAML does not parse ({e})") from None
    if not isinstance(data, dict) or "filename" not in data:
        raise DatasetError(ann, "missing field 'filename'")
    img = root / "images" / str(data["filename"])
    w, h = image_size(img)
    boxes, labels = [], []
    for k, obj in enumerate(data.get("annotation") or []):
        try:
            kind = obj["type"]
            xs = np.asarray(obj["points"]["x"], dtype=np.float64)
            ys = np.asarray(obj["points"]["y"], dtype=np.float64)
        except (KeyError, TypeError, ValueError) as e:
            raise DatasetError(ann, f"polygon {k}: missing or bad field ({e})") from None
        if kind not in CWFID_LABELS:
            raise DatasetError(ann, f"polygon {k}: unknown class {kind!r} (expected crop or weed)")
        if xs.size == 0 or xs.size != ys.size:
            raise DatasetError(ann, f"polygon {k}: {xs.size} x values but {ys.size} y values")
        x1, x2 = np.clip([xs.min(), xs.max()], 0, w - 1)
        y1, y2 = np.clip([ys.min(), ys.max()], 0, h - 1)
        boxes.append([x1, y1, x2, y2])
        labels.append(CWFID_LABELS[kind])
    b, lab, _, problems = clean_boxes(np.asarray(boxes).reshape(-1, 4), np.asarray(labels), w, h, ann, report,
                                      params.min_box_size_px)
    if problems:
        raise DatasetError(ann, "; ".join(problems))
    if len(b) == 0 and not params.keep_empty:
        report.add(ann, "no_valid_box", "image excluded")
        return None
    meta = {"source": "cwfid", "crop": "carrot", "growth_stage": "seedling", "camera_angle_deg": 90.0,
            "view": "top", "number": n, "licence": "non-commercial research only; cite " + CWFID_CITATION}
    return Sample(image_id=f"cwfid_{n:03d}", path=img, image=None, width=w, height=h, boxes=b, labels=lab,
                  meta=meta)
