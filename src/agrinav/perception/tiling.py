"""Tiled inference: a detector run on the overlapping tiles of an image, its boxes merged onto the image.

The tiles are those of :mod:`agrinav.perception.data.tiles` (``2x2``, ``640px@0.25``, ...). Each tile is
resized to the network's input like any image, so its plants reach the network larger than in the
whole frame (SAHI, Akyon et al. 2022). The merge (:func:`merge_tile_detections`):

1. each tile's boxes move by the tile's offset onto the image;
2. a tile's box that comes within ``edge_px`` (2 px of the network's input, so that many tile pixels
   times the tile's downscale: 8.7 px for a 2223-px tile at 512) of one of its tile's edges that is not
   an edge of the image may be a cut piece of a plant. It is left out where another part (the next tile, when the
   overlap is wider than the plant, or the whole frame) has a box of the same class, not cut itself,
   that covers at least ``COVER`` (0.6) of it: that part saw the plant whole, and the piece would stand
   beside its box as a second, smaller detection that NMS does not always remove. Otherwise the piece
   stays (no other part found that plant; a plant larger than the overlap, without the whole frame,
   stays as its pieces);
3. with ``whole_frame`` the image's own detections join them (boxes larger than a tile);
4. class-wise NMS (``torchvision.ops.batched_nms``) at the model's overlap (0.45), then the
   ``max_detections`` highest scores.

A model trained on whole frames learnt its plants at one scale: on the CWFID test images the bundled
model gives mAP50 0.614 on whole frames and 0.606 on 2 x 2 tiles, a CWFID fine-tune trained on tiles
(``tiles:GRID:SPEC`` in ``data.train``) 0.677 on tiles. Train on tiles before detecting on them
(DETECTION.md, "Large images: tiles", where the commands are).
"""

from __future__ import annotations

import dataclasses
from typing import Sequence

import numpy as np

from agrinav.perception.data.tiles import TileGrid, parse_tiles, tile_dataset, tile_windows

#: A tile's box this close to an inner tile edge (px of the network's input) may be a cut piece of a plant.
EDGE_PX = 2.0
#: A cut piece is left out when another part's uncut box of its class covers this share of its area.
COVER = 0.6


def tiles_option(text: str | None, option: str = "--tiles") -> TileGrid | None:
    """A command's tile grid option (None: no tiles); a DetectError naming ``option`` if it does not parse."""
    from agrinav.perception.detect import DetectError

    if text is None:
        return None
    try:
        return parse_tiles(text)
    except ValueError as e:
        raise DetectError(f"{option}: {e}") from None


def inner_edge_boxes(boxes: np.ndarray, window: Sequence[int], width: int, height: int,
                     edge_px: float = EDGE_PX) -> np.ndarray:
    """(N,) bool: the boxes (image pixels) that come within ``edge_px`` of an edge of ``window`` that is
    not an edge of the ``width`` x ``height`` image."""
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    x0, y0, x1, y1 = (float(v) for v in window)
    cut = np.zeros(len(b), bool)
    if x0 > 0:
        cut |= b[:, 0] <= x0 + edge_px
    if y0 > 0:
        cut |= b[:, 1] <= y0 + edge_px
    if x1 < width:
        cut |= b[:, 2] >= x1 - edge_px
    if y1 < height:
        cut |= b[:, 3] >= y1 - edge_px
    return cut


def edge_margin(window: Sequence[int], input_size, edge_px: float = EDGE_PX) -> float:
    """``edge_px`` pixels of the network's input (``input_size``: S or (h, w); None: of the image itself) in
    the pixels of the tile at ``window``, which the data layer resized to the input."""
    if input_size is None:
        return float(edge_px)
    ih, iw = (input_size, input_size) if np.ndim(input_size) == 0 else tuple(input_size)
    return float(edge_px) * max(1.0, (window[2] - window[0]) / iw, (window[3] - window[1]) / ih)


def merge_tile_detections(parts: Sequence[tuple[dict, Sequence[int]]], width: int, height: int,
                          nms_iou: float, max_detections: int, edge_px: float = EDGE_PX, input_size=None) -> dict:
    """One image's detections from its parts: ``(detections, window)`` pairs, each detection dict
    (``boxes`` in the window's own pixels, ``scores``, ``labels``; numpy) from a tile at ``window``
    (x0, y0, x1, y1) or from the whole image at (0, 0, width, height). Steps 1, 2 and 4 of the module
    docstring (step 2 against every other part given; ``edge_px`` in pixels of the network's
    ``input_size``, :func:`edge_margin`). ``num_candidates``: the most any part had (each part is one
    forward pass); ``parts_at_cap``: how many parts returned ``max_detections`` boxes (their cap may have
    cut boxes that the merged output, under the cap, does not show missing)."""
    import torch
    from torchvision.ops import batched_nms

    moved, cuts, candidates, at_cap = [], [], [], 0
    for d, window in parts:  # step 1, and which boxes may be cut pieces
        b = np.asarray(d["boxes"], np.float64).reshape(-1, 4) + np.array([window[0], window[1]] * 2, np.float64)
        at_cap += int(len(b) >= max_detections)
        moved.append((b, np.asarray(d["scores"], np.float64).reshape(-1), np.asarray(d["labels"], np.int64).reshape(-1)))
        cuts.append(inner_edge_boxes(b, window, width, height, edge_margin(window, input_size, edge_px)))
        if "num_candidates" in d:
            candidates.append(int(d["num_candidates"]))
    boxes, scores, labels = [], [], []
    for k, ((b, sc, lab), cut) in enumerate(zip(moved, cuts)):  # step 2
        covered = np.zeros(len(b), bool)
        for j, ((ob, _, olab), ocut) in enumerate(zip(moved, cuts)):
            if j == k or not cut.any() or not (~ocut).any():
                continue
            whole_b, whole_lab = ob[~ocut], olab[~ocut]
            share = _covered_share(b, whole_b) * (lab[:, None] == whole_lab[None, :])
            covered |= (share >= COVER).any(axis=1)
        keep = ~(cut & covered)
        boxes.append(b[keep])
        scores.append(sc[keep])
        labels.append(lab[keep])
    b = np.concatenate(boxes) if boxes else np.zeros((0, 4))
    s = np.concatenate(scores) if scores else np.zeros(0)
    lab = np.concatenate(labels) if labels else np.zeros(0, np.int64)
    kept = batched_nms(torch.from_numpy(b), torch.from_numpy(s), torch.from_numpy(lab), float(nms_iou))
    kept = kept[:max_detections].numpy()  # batched_nms returns the kept boxes by decreasing score
    out = {"boxes": b[kept], "scores": s[kept], "labels": lab[kept], "parts_at_cap": at_cap}
    if candidates:
        out["num_candidates"] = max(candidates)
    return out


def _covered_share(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(len(a), len(b)): the share of each box of ``a`` that each box of ``b`` covers (intersection / area of a)."""
    iw = np.minimum(a[:, None, 2], b[None, :, 2]) - np.maximum(a[:, None, 0], b[None, :, 0])
    ih = np.minimum(a[:, None, 3], b[None, :, 3]) - np.maximum(a[:, None, 1], b[None, :, 1])
    area = np.maximum((a[:, 2] - a[:, 0]) * (a[:, 3] - a[:, 1]), 1e-9)
    return np.clip(iw, 0, None) * np.clip(ih, 0, None) / area[:, None]


@dataclasses.dataclass
class TiledImages:
    """The tiles of a dataset's images for inference: ``tiles`` (a dataset, empty tiles too: their
    detections are part of the image's), and per tile the index of its image in ``dataset`` and its
    window in that image's own pixels."""

    dataset: object
    tiles: object
    image_index: list
    windows: list


def tiled_images(dataset, grid: TileGrid) -> TiledImages:
    """:class:`TiledImages` of every image of ``dataset`` (itself perhaps a tile set: the windows are in
    each of its images' own pixels, whatever those were cut from)."""
    tiles = tile_dataset(dataset, grid, keep_empty=True, name=f"tiles:{grid}:{dataset.name}")  # names a bad image
    index, windows = [], []
    for i, s in enumerate(dataset.samples):
        for w in tile_windows(s.width, s.height, grid):
            index.append(i)
            windows.append(w)
    return TiledImages(dataset, tiles, index, windows)


def merge_predictions(tile_preds: Sequence[dict], tiled: TiledImages, whole_preds: Sequence[dict] | None,
                      prefix: str, nms_iou: float, max_detections: int, edge_px: float = EDGE_PX,
                      input_size=None) -> list[dict]:
    """Prediction entries (``image_id`` ``prefix:<id>``, boxes in the image's pixels), one per image of
    ``tiled.dataset`` in its order, from the predictions on its tiles (in the order of ``tiled.tiles``)
    and, where given, on the whole images (``whole_preds``, in the dataset's order)."""
    by_image: dict[int, list] = {}
    for p, i, w in zip(tile_preds, tiled.image_index, tiled.windows):
        by_image.setdefault(i, []).append((p, w))
    out = []
    for i, s in enumerate(tiled.dataset.samples):
        parts = list(by_image.get(i, []))
        if whole_preds is not None and len(parts) > 1:  # one tile is the whole image already
            parts.append((whole_preds[i], (0, 0, s.width, s.height)))
        m = merge_tile_detections(parts, s.width, s.height, nms_iou, max_detections, edge_px, input_size)
        out.append({"image_id": f"{prefix}:{s.image_id}", **m})
    return out


def predict_tiled(det, image: np.ndarray, grid: TileGrid, score_threshold=None, max_detections: int = 100,
                  whole_frame: bool = True, candidate_limit: int | None = None, nms_iou: float | None = None,
                  edge_px: float = EDGE_PX) -> dict:
    """Detections of one H x W x 3 uint8 image (its own pixels) by ``det`` (a
    :class:`~agrinav.perception.detect.LoadedDetector`) run on the tiles of ``grid`` (and on the whole
    image with ``whole_frame``), merged as the module docstring says; the arguments as in
    :meth:`LoadedDetector.predict`. A grid too fine for the image is a DetectError."""
    from agrinav.perception.detect import DetectError
    from agrinav.perception.thresholds import NMS_IOU

    h, w = image.shape[:2]
    try:
        windows = tile_windows(w, h, grid)
    except ValueError as e:
        raise DetectError(f"--tiles: {e}") from None
    parts = [(det.predict(np.ascontiguousarray(image[y0:y1, x0:x1]), score_threshold, max_detections,
                          candidate_limit=candidate_limit), (x0, y0, x1, y1)) for x0, y0, x1, y1 in windows]
    if whole_frame and len(windows) > 1:
        parts.append((det.predict(image, score_threshold, max_detections, candidate_limit=candidate_limit),
                      (0, 0, w, h)))
    iou = float(det.meta.get("nms_iou", NMS_IOU)) if nms_iou is None else float(nms_iou)
    return merge_tile_detections(parts, w, h, iou, max_detections, edge_px, det.input_size)
