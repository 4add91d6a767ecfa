"""Tiles: overlapping windows of large images, as datasets of their own (``tiles:GRID:SPEC``).

A 1296 x 966 field photo resized to a 512-px network input shrinks every plant 2.5 times; a 4000 x 3000
one, 8 times. Cutting the photo into overlapping tiles and feeding each tile to the network keeps the
plants large (the idea of SAHI, Akyon et al. 2022, "Slicing Aided Hyper Inference and Fine-tuning for
Small Object Detection"). This module makes the tiles of a dataset (for training, statistics, checks);
:mod:`agrinav.perception.tiling` runs a detector tile by tile and merges the boxes back onto the photo.

Grid (:func:`parse_tiles`): ``CxR`` (C columns by R rows of tiles per image, each as large as the
overlap needs) or ``Npx`` (square tiles of N px, as many as cover the image), each optionally
``@OVERLAP`` (the share of a tile its neighbour also covers, default 0.2): ``2x2``, ``3x2@0.25``,
``640px``. Windows are whole pixels and spread evenly, the first at the left / top edge and the last
at the right / bottom edge (:func:`tile_windows`).

A box cut by a tile edge (:func:`tile_sample`) is clipped to the tile. It stays an ordinary box when
at least ``min_visible`` (0.5) of its area lies in the tile; a smaller piece is kept as *difficult*
(neither a positive nor a negative in training, neither a hit nor a miss in evaluation: the network
cannot tell from a sliver which plant it is), and a piece of width or height <= 1 px is dropped.
"""

from __future__ import annotations

import dataclasses
import math
import re

import numpy as np

from .sample import DatasetError, DetectionDataset, Sample, per_box_meta

#: Share of a tile its neighbour also covers, when the grid does not say.
DEFAULT_OVERLAP = 0.2
#: An ordinary box keeps at least this share of its area in the tile; a smaller piece is difficult.
MIN_VISIBLE = 0.5
#: The smallest tile side, px, short of a side the tile spans whole (for ``Npx`` grids and ``CxR`` alike).
MIN_TILE_PX = 32

_GRID = re.compile(r"^\s*(?:(?P<cols>\d+)\s*x\s*(?P<rows>\d+)|(?P<size>\d+)\s*px)\s*(?:@\s*(?P<overlap>[^\s]+))?\s*$",
                   re.IGNORECASE)


@dataclasses.dataclass(frozen=True)
class TileGrid:
    """How an image is cut: ``cols`` x ``rows`` tiles, or square tiles of ``size`` px; ``overlap`` in [0, 0.9]."""

    cols: int | None = None
    rows: int | None = None
    size: int | None = None
    overlap: float = DEFAULT_OVERLAP

    def __str__(self) -> str:
        g = f"{self.size}px" if self.size else f"{self.cols}x{self.rows}"
        return g if self.overlap == DEFAULT_OVERLAP else f"{g}@{self.overlap:g}"


def parse_tiles(text: str) -> TileGrid:
    """``"2x2"``, ``"3x2@0.25"``, ``"640px"``, ``"640px@0.3"`` -> :class:`TileGrid`; ValueError saying
    what is wrong otherwise."""
    m = _GRID.match(str(text))
    if not m:
        raise ValueError(f"tile grid {text!r} must be COLSxROWS or SIZEpx, optionally @OVERLAP "
                         f"(e.g. 2x2, 3x2@0.25, 640px)")
    try:
        overlap = float(m["overlap"]) if m["overlap"] is not None else DEFAULT_OVERLAP
    except ValueError:
        raise ValueError(f"tile grid {text!r}: overlap {m['overlap']!r} is not a number") from None
    if not (math.isfinite(overlap) and 0.0 <= overlap <= 0.9):
        raise ValueError(f"tile grid {text!r}: overlap must lie in [0, 0.9], got {overlap:g}")
    if m["size"] is not None:
        size = int(m["size"])
        if size < MIN_TILE_PX:
            raise ValueError(f"tile grid {text!r}: tiles of {size} px are too small (at least {MIN_TILE_PX})")
        return TileGrid(size=size, overlap=overlap)
    cols, rows = int(m["cols"]), int(m["rows"])
    if not (1 <= cols <= 64 and 1 <= rows <= 64):
        raise ValueError(f"tile grid {text!r}: columns and rows must lie in 1..64")
    return TileGrid(cols=cols, rows=rows, overlap=overlap)


def _spans(length: int, count: int | None, size: int | None, overlap: float) -> list[tuple[int, int]]:
    """Windows [a, b) along one side: ``count`` tiles of the length the overlap needs, or tiles of ``size``
    px (at most the side), as many as cover it with at least ``overlap`` between neighbours."""
    if size is not None:
        t = min(int(size), length)
        step = t * (1.0 - overlap)
        count = 1 if t >= length else int(math.ceil((length - t) / max(step, 1.0))) + 1
    else:
        # count tiles of length t overlapping by overlap * t cover t * (count - (count - 1) * overlap)
        t = min(length, int(math.ceil(length / (count - (count - 1) * overlap))))
    if count <= 1 or t >= length:
        return [(0, length)]
    starts = [int(round(k * (length - t) / (count - 1))) for k in range(count)]
    return [(a, a + t) for a in starts]


def tile_windows(width: int, height: int, grid: TileGrid) -> list[tuple[int, int, int, int]]:
    """The tiles of a ``width`` x ``height`` image as ``(x0, y0, x1, y1)`` pixel windows (x1, y1
    exclusive), row by row from the top-left. Neighbours overlap by at least ``grid.overlap`` of a tile
    (by more where whole pixels round up); the first tile of each row and column starts at the image
    edge and the last ends at the opposite one. A grid whose tiles would be under ``MIN_TILE_PX`` a side
    (short of a side a tile spans whole) is a ValueError; above it no two windows coincide."""
    xs = _spans(int(width), grid.cols, grid.size, grid.overlap)
    ys = _spans(int(height), grid.rows, grid.size, grid.overlap)
    tw, th = xs[0][1] - xs[0][0], ys[0][1] - ys[0][0]
    if (tw < MIN_TILE_PX and tw < width) or (th < MIN_TILE_PX and th < height):
        raise ValueError(f"grid {grid} on {width} x {height} px gives tiles of {tw} x {th} px (at least "
                         f"{MIN_TILE_PX} px a side, unless the tile is the whole side): use fewer tiles")
    return [(x0, y0, x1, y1) for y0, y1 in ys for x0, x1 in xs]


def tile_sample(s: Sample, window: tuple[int, int, int, int], min_visible: float = MIN_VISIBLE) -> Sample:
    """The part of sample ``s`` inside ``window``: boxes clipped and shifted, cut boxes as described in
    the module docstring, the pixels cropped from an in-memory image now and from a file when read.
    ``meta["tile"]``: ``of``, the id of the image it was cut from, ``cut`` and ``photo_size``, where in
    that image it lies (:func:`tile_origin`), and for a file-backed tile ``window`` and ``image_size`` in
    the file's pixels (:attr:`Sample.window`, what is read); an in-memory tile's pixels are its own, so
    it carries no window."""
    x0, y0, x1, y1 = (int(v) for v in window)
    b = np.asarray(s.boxes, np.float64).reshape(-1, 4)
    c = np.stack([b[:, 0].clip(x0, x1), b[:, 1].clip(y0, y1), b[:, 2].clip(x0, x1), b[:, 3].clip(y0, y1)], axis=1)
    cw, ch = c[:, 2] - c[:, 0], c[:, 3] - c[:, 1]
    area = np.maximum((b[:, 2] - b[:, 0]) * (b[:, 3] - b[:, 1]), 1e-9)
    visible = np.where((cw > 0) & (ch > 0), cw * ch / area, 0.0)
    keep = np.flatnonzero((cw > 1.0) & (ch > 1.0))
    difficult = np.asarray(s.difficult, bool)[keep] | (visible[keep] < min_visible)
    meta = per_box_meta(dict(s.meta), len(b), len(keep), kept=[int(k) for k in keep])
    if isinstance(meta.get("box_base_px"), list):
        meta["box_base_px"] = [[float(u) - x0, float(v) - y0] for u, v in meta["box_base_px"]]
    if isinstance(meta.get("rows_px"), list):  # the synthetic crop-row lines, as point lists
        meta["rows_px"] = [[[float(u) - x0, float(v) - y0] for u, v in line] for line in meta["rows_px"]]
    # the share of each plant out of view, compounded (VOC's <truncated> is written from it)
    before = meta["box_truncation"] if isinstance(meta.get("box_truncation"), list) else [0.0] * len(keep)
    meta["box_truncation"] = [round(1.0 - (1.0 - float(t)) * float(visible[k]), 3) for t, k in zip(before, keep)]
    source = s.meta.get("tile") or {}
    meta["tile"] = {"of": tile_source(s) or s.image_id}  # a tile's photo, also for a tile read back (tiled_from)
    origin = tile_origin(s)  # where this tile lies in its photo, in the photo's pixels (a tile of a tile composes)
    if origin is not None:
        (cx0, cy0, cx1, cy1), photo_size = origin[1], list(origin[2])
        sx, sy = (cx1 - cx0) / max(int(s.width), 1), (cy1 - cy0) / max(int(s.height), 1)  # photo px per px
        meta["tile"].update(cut=[round(cx0 + x0 * sx), round(cy0 + y0 * sy), round(cx0 + x1 * sx), round(cy0 + y1 * sy)],
                            photo_size=photo_size)
    elif tile_source(s) is None:  # s is the photo itself
        meta["tile"].update(cut=[x0, y0, x1, y1], photo_size=[int(s.width), int(s.height)])
    # else: a tile that does not say where it lies (written before `cut` was kept): neither does this one
    if s.image is None:  # the pixels are read from the file: the window in its pixels (a tile of a tile composes)
        ox, oy = source.get("window", (0, 0))[:2]
        meta["tile"].update(window=[x0 + ox, y0 + oy, x1 + ox, y1 + oy],
                            image_size=source.get("image_size", [int(s.width), int(s.height)]))
    image = None if s.image is None else np.ascontiguousarray(s.image[y0:y1, x0:x1])
    boxes = (c[keep] - np.array([x0, y0, x0, y0], np.float64)).astype(np.float32)
    return Sample(image_id=f"{s.image_id}_x{x0}_y{y0}", path=s.path, image=image, width=x1 - x0, height=y1 - y0,
                  boxes=boxes, labels=np.asarray(s.labels, np.int64)[keep], meta=meta, difficult=difficult)


def tile_dataset(ds: DetectionDataset, grid: TileGrid, min_visible: float = MIN_VISIBLE,
                 name: str | None = None, keep_empty: bool = True) -> DetectionDataset:
    """Every image of ``ds`` as its tiles (:func:`tile_windows`, :func:`tile_sample`); a tile keeps the
    source's path, so that grouping by folder and the drop report still name the user's file.
    ``keep_empty`` False: a tile left with no box is left out, as the readers leave out an image without
    a valid box (counted in ``ds.report`` as ``no_valid_box``)."""
    if not 0.0 < min_visible <= 1.0:
        raise ValueError(f"min_visible must lie in (0, 1], got {min_visible}")
    out = []
    for s in ds.samples:
        try:
            windows = tile_windows(s.width, s.height, grid)
        except ValueError as e:
            raise DatasetError(s.source or s.image_id, str(e).replace(f"on {s.width} x {s.height} px",
                                                                     f"on its {s.width} x {s.height} px")) from None
        for w in windows:
            t = tile_sample(s, w, min_visible)
            if len(t.boxes) or keep_empty:
                out.append(t)
            else:
                ds.report.add(s.source or s.image_id, "no_valid_box", f"tile {list(w)}: no box in it")
    return DetectionDataset(out, name=name or f"tiles:{grid}:{ds.name}", class_names=ds.class_names,
                            skipped=ds.skipped, report=ds.report)


def tile_source(s: Sample) -> str | None:
    """The id of the image a tile was cut from (None for an image that is no tile), also for a tile
    written out and read back (``meta["tiled_from"]``, :func:`written_meta`)."""
    t = s.meta.get("tile") or s.meta.get("tiled_from")
    return str(t["of"]) if isinstance(t, dict) and "of" in t else None


def tile_origin(s: Sample) -> tuple[str, tuple[int, int, int, int], tuple[int, int]] | None:
    """Where a tile was cut: ``(of, cut, photo_size)``, the id of its photo, its ``(x0, y0, x1, y1)``
    in that photo's pixels and the photo's ``(width, height)``; None for an image that is no tile, or a
    tile that does not say where it lies. It survives rescaling (a cached tile), writing and reading
    back (``meta["tiled_from"]``); tiles written before ``cut`` was kept give their file ``window``."""
    t = s.meta.get("tile") or s.meta.get("tiled_from")
    if not isinstance(t, dict) or "of" not in t:
        return None
    cut, size = t.get("cut", t.get("window")), t.get("photo_size", t.get("image_size"))
    try:
        x0, y0, x1, y1 = (int(v) for v in cut)
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        return None
    return (str(t["of"]), (x0, y0, x1, y1), (w, h)) if x1 > x0 and y1 > y0 and w > 0 and h > 0 else None


def written_meta(meta: dict) -> dict:
    """``meta`` as a writer stores it with a tile's own pixels: ``tile`` becomes ``tiled_from``, so that the
    file read back is an image of its own (not a window of the photo) that still names its photo."""
    if "tile" not in meta:
        return meta
    out = {k: v for k, v in meta.items() if k != "tile"}
    out["tiled_from"] = meta["tile"]
    return out


def split_tiles_spec(spec: str) -> tuple[TileGrid, str]:
    """``"tiles:2x2@0.2:cwfid::train"`` -> (grid, ``"cwfid::train"``); DatasetError naming the spec."""
    _, _, rest = spec.partition(":")
    grid_text, sep, inner = rest.partition(":")
    if not sep or not inner.strip():
        raise DatasetError(None, f"tiles spec {spec!r} must be tiles:GRID:SPEC (e.g. tiles:2x2:cwfid::train)")
    try:
        return parse_tiles(grid_text), inner
    except ValueError as e:
        raise DatasetError(None, f"{spec}: {e}") from None
