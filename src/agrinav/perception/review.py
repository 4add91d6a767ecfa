"""The images a detector fails on, drawn: ground truth and detections with what became of each.

``agrinav eval --draw N`` writes ``worst/NN_<image>.png`` for the N images with the most errors at the
deployment call's floors (the ones ``per_image.csv`` counts). Everything drawn comes from
:func:`~agrinav.perception.evaluate.box_outcomes` and :func:`~agrinav.perception.evaluate.detection_kinds`,
the functions behind ``errors`` and ``detections`` in ``metrics.json``, so a figure and its picture
cannot disagree.

How to read one (the legend is drawn under each image too):

- **Ground truth: dashed.** White: found with the right class. Orange, tagged ``AS <other>``: only a
  detection of the other class lies on it (rice only as weed is the plant a rice veto would not see).
  Yellow, ``LOOSE <class>``: only a loose box (IoU 0.25 to 0.5). Magenta, ``MISSED <class>``: nothing
  on it. Grey: difficult (ignored by the metrics unless ``--every-box``).
- **Detections: solid**, in ``agrinav detect``'s colours (rice green, weed red); thick and untagged when
  true, thin otherwise and tagged with their class, score and what they are: ``dup`` (a second box on a
  found plant), ``diff`` (on a difficult box), ``on <other>`` (on a plant of the other class),
  ``loose``, ``loose on <other>``, ``bg`` (background). The plants' tags are drawn last, over all else.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from agrinav.perception.data.sample import CLASS_NAMES
from agrinav.perception.evaluate import box_outcomes, detection_kinds, difficult_flags, error_count, per_image

#: ground-truth outcome -> (RGB, tag format; ``{other}`` is the other class's name, ``{name}`` its own)
GT_STYLE = {
    "right_class": ((255, 255, 255), ""),
    "other_class_only": ((255, 150, 0), "AS {other}"),
    "loose_only": ((255, 235, 0), "LOOSE {name}"),
    "missed": ((255, 0, 255), "MISSED {name}"),
    "difficult": ((150, 150, 150), ""),
}
#: detection kind -> its tag (true detections carry none)
KIND_TAGS = {"true": "", "duplicate": "dup", "on_difficult": "diff", "other_class": "on {other}",
             "loose": "loose", "loose_other_class": "loose on {other}", "background": "bg"}
#: the long side of a drawn image: small frames are enlarged to it, large ones shrunk to it
MIN_SIDE, MAX_SIDE = 768, 1600


def worst_rows(rows: Sequence[dict], n: int) -> list[int]:
    """Indices of the ``n`` rows with the most errors (:func:`error_count`), most first; on a tie the one
    with more rice only as weed first, then the earlier row. Images without an error are not listed."""
    order = sorted(range(len(rows)), key=lambda i: (-error_count(rows[i]), -int(rows[i]["rice_only_as_weed"]), i))
    return [i for i in order if error_count(rows[i]) > 0][:max(0, int(n))]


def _scale_for(h: int, w: int) -> float:
    long_side = max(h, w)
    if long_side < MIN_SIDE:
        return MIN_SIDE / long_side
    return min(1.0, MAX_SIDE / long_side)


def _dashed_rect(img, p1, p2, colour, thickness: int, dash: int) -> None:
    import cv2

    (x1, y1), (x2, y2) = p1, p2
    for a, b in (((x1, y1), (x2, y1)), ((x2, y1), (x2, y2)), ((x2, y2), (x1, y2)), ((x1, y2), (x1, y1))):
        length = max(abs(b[0] - a[0]), abs(b[1] - a[1]))
        steps = max(1, length // dash)
        for k in range(0, steps, 2):
            t0, t1 = k / steps, min(1.0, (k + 1) / steps)
            q0 = (int(round(a[0] + (b[0] - a[0]) * t0)), int(round(a[1] + (b[1] - a[1]) * t0)))
            q1 = (int(round(a[0] + (b[0] - a[0]) * t1)), int(round(a[1] + (b[1] - a[1]) * t1)))
            cv2.line(img, q0, q1, colour, thickness, cv2.LINE_8)  # crisp, even over a detection's edge


def _tag(img, text: str, x: int, y: int, colour, scale: float) -> None:
    import cv2

    if not text:
        return
    font = cv2.FONT_HERSHEY_SIMPLEX
    (tw, th), base = cv2.getTextSize(text, font, scale, 1)
    y = min(max(th + 2, y), img.shape[0] - base)  # inside the frame, also for a box at its edge
    x = max(0, min(x, img.shape[1] - tw - 2))
    cv2.rectangle(img, (x, y - th - 2), (x + tw + 2, y + base - 1), (0, 0, 0), -1)
    cv2.putText(img, text, (x + 1, y - 1), font, scale, colour, 1, cv2.LINE_AA)


def _wrapped(lines: Sequence[str], width: int, scale: float) -> list[str]:
    """``lines`` broken at spaces so that each fits ``width`` px in the legend's font (a word longer than
    the width, e.g. a long path, keeps a line of its own)."""
    import cv2

    out = []
    for text in lines:
        words, line = text.split(" "), ""
        for w in words:
            trial = f"{line} {w}" if line else w
            if line and cv2.getTextSize(trial, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] > width - 12:
                out.append(line)
                line = "  " + w
            else:
                line = trial
        out.append(line)
    return out


def _legend(width: int, lines: Sequence[str], scale: float):
    import cv2

    lines = _wrapped(lines, width, scale)
    line_h = int(round(22 * scale / 0.5))
    band = np.zeros((line_h * len(lines) + 8, width, 3), np.uint8)
    for k, text in enumerate(lines):
        cv2.putText(band, text, (6, line_h * (k + 1)), cv2.FONT_HERSHEY_SIMPLEX, scale, (235, 235, 235), 1,
                    cv2.LINE_AA)
    return band


def count_lines(outcome: Sequence[str], hard: np.ndarray, kinds: Sequence[str]) -> list[str]:
    """The legend's two count lines for one image: its ordinary plants by outcome (:func:`box_outcomes`
    with the difficult flags ``hard``) and its detections by kind (:func:`detection_kinds`), counted as
    ``per_image.csv`` counts them: a detection on a difficult box is neither true nor an error."""
    hard = np.asarray(hard, bool).reshape(-1)
    ordinary = [o for o, h in zip(outcome, hard) if not h]
    true, on_hard = list(kinds).count("true"), list(kinds).count("on_difficult")
    return [f"plants {len(ordinary)}: {ordinary.count('right_class')} found; "
            + ", ".join(f"{ordinary.count(k)} {t}" for k, t in (("other_class_only", "only as the other class"),
                                                               ("loose_only", "only loose"), ("missed", "missed")))
            + (f"; {int(hard.sum())} difficult" if hard.any() else ""),
            f"detections {len(kinds)}: {true} true, " + (f"{on_hard} on a difficult box, " if on_hard else "")
            + f"{len(kinds) - true - on_hard} not"]


def draw_review(image: np.ndarray, g: dict, p: dict | None, min_score, iou: float = 0.5,
                class_names: dict[int, str] | None = None, title: str = "") -> np.ndarray:
    """One image (H x W x 3 uint8 RGB, the pixels ``g`` and ``p`` are in) with its ground truth ``g`` and
    the detections ``p`` at or above ``min_score`` drawn as the module docstring says, resized so that its
    long side is between 768 and 1600 px, and a legend under it. Returns a new RGB array."""
    import cv2

    from agrinav.perception.detect import COLORS_RGB

    names = dict(class_names or CLASS_NAMES)

    def other(lab) -> str:
        rest = [v for k, v in names.items() if k != int(lab)]
        return rest[0] if len(rest) == 1 else "other class"

    h, w = image.shape[:2]
    f = _scale_for(h, w)
    out = cv2.resize(np.ascontiguousarray(image), (max(1, round(w * f)), max(1, round(h * f))),
                     interpolation=cv2.INTER_LINEAR if f > 1 else cv2.INTER_AREA)
    text = 0.4

    def px(b):
        return [int(round(v * f)) for v in b]

    labels, scores, boxes, kinds = detection_kinds(g, p, min_score, iou)
    for lab, s, b, kind in zip(labels, scores, boxes, kinds):  # detections under the ground truth
        x1, y1, x2, y2 = px(b)
        c = COLORS_RGB.get(int(lab), (255, 255, 0))
        cv2.rectangle(out, (x1, y1), (x2, y2), c, 2 if kind == "true" else 1)
    outcome = box_outcomes(g, p, min_score, iou)
    hard = difficult_flags(g)
    gl = np.asarray(g["labels"]).reshape(-1)
    gt = [("difficult" if hard[i] else outcome[i], px(b))
          for i, b in enumerate(np.asarray(g["boxes"], np.float64).reshape(-1, 4))]
    for key, (x1, y1, x2, y2) in gt:  # the ground truth over the detections
        _dashed_rect(out, (x1, y1), (x2, y2), GT_STYLE[key][0], 2 if key in ("missed", "other_class_only") else 1, 5)
    for lab, s, b, kind in zip(labels, scores, boxes, kinds):  # tags over every line: the false detections'
        if kind == "true":
            continue
        x1, y1, _, _ = px(b)
        _tag(out, f"{names.get(int(lab), lab)} {s:.2f} {KIND_TAGS[kind].format(other=other(lab))}", x1, y1 - 2,
             COLORS_RGB.get(int(lab), (255, 255, 0)), text)
    for i, (key, (x1, y1, x2, y2)) in enumerate(gt):  # then the plants', on top: a missed one stays legible
        c, fmt = GT_STYLE[key]
        _tag(out, fmt.format(name=names.get(int(gl[i]), str(gl[i])), other=other(gl[i]).upper()), x1, y2 + 12,
             c, text)
    lines = [title, *count_lines(outcome, hard, kinds),
             "ground truth dashed: white found, orange only as the other class, yellow only loose, magenta missed, "
             "grey difficult",
             "detections solid (rice green, weed red): thick true; thin tagged dup / diff / on <other class> / loose / bg"]
    legend = _legend(out.shape[1], [t for t in lines if t], 0.5 if out.shape[1] >= 1000 else 0.4)
    return np.concatenate([out, legend], axis=0)


def clear_worst(folder: str | Path) -> None:
    """Remove an earlier run's drawings (``<rank>_<image>.png``) from ``folder``; other files stay."""
    import re

    folder = Path(folder)
    if folder.is_dir():
        for old in folder.iterdir():
            if old.is_file() and re.fullmatch(r"\d+_.*\.png", old.name):
                old.unlink()


def save_worst(dataset, gts: Sequence[dict], preds: Sequence[dict], rows: Sequence[dict], out_dir: str | Path,
               n: int, min_score, call: str = "") -> list[Path]:
    """Draw the ``n`` images of ``rows`` (``per_image.csv``'s, in the order of ``gts`` and of
    ``dataset.samples``) with the most errors (:func:`worst_rows`) into ``out_dir`` as
    ``NN_<image id>.png`` (NN the rank, 01 the worst, zero-padded to sort as the ranks do); ``preds`` are the detections the rows count (the
    ``--outcomes`` call's), ``min_score`` its floors. Returns the files written (none when ``n`` is 0 or
    no image has an error)."""
    from PIL import Image

    picks = worst_rows(rows, n)
    if not picks:
        return []
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    pmap = {p["image_id"]: p for p in per_image(gts, preds)}
    written = []
    digits = max(2, len(str(len(picks))))
    for rank, i in enumerate(picks, 1):
        g, row = gts[i], rows[i]
        sample = dataset.samples[i]
        title = (f"#{rank} {sample.source or sample.image_id}: {error_count(row)} errors"
                 + (f" at the {call} call's floors" if call else ""))
        img = draw_review(dataset.load_image(i), g, pmap.get(g["image_id"]), min_score, title=title)
        safe = "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in str(sample.image_id))[:80]
        path = out_dir / f"{rank:0{digits}d}_{safe}.png"
        Image.fromarray(img).save(path)
        written.append(path)
    return written
