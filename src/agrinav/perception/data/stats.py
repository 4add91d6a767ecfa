"""Dataset statistics and the spec's "Dataset Split Statistics" table (Table tab:dataset).

``python -m agrinav.perception.data stats SPEC [SPEC ...] [--split 0.8,0.1,0.1] [--seed 0] [--out DIR]``
prints the table and, with ``--out``, writes ``DIR/stats.json`` and ``DIR/stats.md``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from .sample import CLASS_NAMES, RICE, WEED, DetectionDataset

#: px; edges of the box-side bins (side = sqrt(box area) in the image's pixels) that the detection
#: benchmark's errors by side and the anchor-assignment table use
SIDE_BINS_PX = (8.0, 12.0, 16.0, 24.0, 32.0, 48.0, 64.0)


def side_bins(boxes, edges=SIDE_BINS_PX) -> np.ndarray:
    """Bin index of each xyxy box by its side, sqrt(width * height) (0 below ``edges[0]``, len(edges)
    from the last edge up)."""
    b = np.asarray(boxes, np.float64).reshape(-1, 4)
    side = np.sqrt(np.clip(b[:, 2] - b[:, 0], 0.0, None) * np.clip(b[:, 3] - b[:, 1], 0.0, None))
    return np.searchsorted(np.asarray(edges, np.float64), side, side="right")


def side_bin_range(k: int, edges=SIDE_BINS_PX) -> list:
    """[lo, hi] px of bin ``k`` of :func:`side_bins` (hi None for the last, open bin)."""
    return [([0.0] + [float(e) for e in edges])[k], ([float(e) for e in edges] + [None])[k]]


def ratio_text(weed: int, rice: int) -> str:
    """The spec's "Ratio W:R" column: ``1:6.7`` = 6.7 rice boxes per weed box."""
    if weed == 0:
        return "n/a (no weed)"
    return f"1:{rice / weed:.1f}"


def dataset_stats(dataset: DetectionDataset) -> dict:
    """Counts for one dataset (all integers/floats, JSON-ready)."""
    labels = [s.labels for s in dataset.samples]
    all_labels = np.concatenate(labels) if labels else np.zeros(0, np.int64)
    boxes = np.concatenate([s.boxes for s in dataset.samples]) if dataset.samples else np.zeros((0, 4))
    wh = boxes[:, 2:4] - boxes[:, 0:2] if len(boxes) else np.zeros((0, 2))
    n_rice = int(np.sum(all_labels == RICE))
    n_weed = int(np.sum(all_labels == WEED))
    out = {
        "name": dataset.name,
        "images": len(dataset),
        "boxes": {CLASS_NAMES[RICE]: n_rice, CLASS_NAMES[WEED]: n_weed},
        "images_with": {CLASS_NAMES[RICE]: int(sum(s.has_rice for s in dataset.samples)),
                        CLASS_NAMES[WEED]: int(sum(s.has_weed for s in dataset.samples))},
        "ratio_weed_to_rice": ratio_text(n_weed, n_rice),
        "rice_per_weed": (n_rice / n_weed) if n_weed else None,
        "boxes_per_image": float(len(all_labels) / max(len(dataset), 1)),
        "box_size_px_median": [float(v) for v in np.median(wh, axis=0)] if len(wh) else None,
        "skipped_files": len(dataset.skipped),
        "dropped": dict(dataset.report.counts),
    }
    return out


def stats_table(datasets: dict[str, DetectionDataset]) -> str:
    """Markdown table like the spec's: Split | Images | Rice boxes | Weed boxes | Ratio W:R, plus Total.

    The Total row sums the rows; pass disjoint splits for it to mean anything.
    """
    rows = ["| Split | Images | Rice boxes | Weed boxes | Ratio W:R |", "|---|---:|---:|---:|---:|"]
    ti = tr = tw = 0
    for name, d in datasets.items():
        st = dataset_stats(d)
        r, w = st["boxes"]["rice"], st["boxes"]["weed"]
        rows.append(f"| {name} | {st['images']:,} | {r:,} | {w:,} | {ratio_text(w, r)} |")
        ti, tr, tw = ti + st["images"], tr + r, tw + w
    if len(datasets) > 1:
        rows.append(f"| **Total** | **{ti:,}** | **{tr:,}** | **{tw:,}** | **{ratio_text(tw, tr)}** |")
    return "\n".join(rows)


def save_stats(datasets: dict[str, DetectionDataset], out_dir: str | Path, title: str = "") -> str:
    """Write ``stats.json`` (per-split :func:`dataset_stats`) and ``stats.md`` (the table); return the table."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    table = stats_table(datasets)
    (out / "stats.json").write_text(json.dumps({k: dataset_stats(d) for k, d in datasets.items()}, indent=1))
    (out / "stats.md").write_text((f"## {title}\n\n" if title else "") + table + "\n")
    return table


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    from . import open_dataset
    from .splits import split_dataset

    prog = prog or "python -m agrinav.perception.data stats"
    ap = argparse.ArgumentParser(
        prog=prog,
        description="Print the spec's dataset statistics table (images, rice and weed boxes, weed:rice ratio, "
                    "per split) of one or more datasets, and what their readers dropped and why.",
        epilog=f"Example: {prog} voc:/data/rice --split 0.8,0.1,0.1 --out runs/rice_stats")
    ap.add_argument("specs", nargs="+", help="dataset specs (voc:PATH, coco:PATH, cwfid:PATH[:train|test], "
                                             "synthetic:SEED:COUNT[:SIZE], tiles:GRID:SPEC)")
    ap.add_argument("--split", default=None,
                    help="also split each dataset by these fractions, e.g. 0.8,0.1,0.1 (stratified by class "
                         "presence, as the split command does) and give one row per part")
    ap.add_argument("--seed", type=int, default=0, help="seed of --split (default 0, the split command's)")
    ap.add_argument("--skip-bad", action="store_true",
                    help="skip bad files (counted and listed) instead of stopping at the first")
    ap.add_argument("--class-map", action="append", metavar="NAME=LABEL", default=[],
                    help="map an unknown class name to rice, weed or ignore (repeatable)")
    ap.add_argument("--out", default=None, help="also write the table to OUT/stats.md and the figures to "
                                                "OUT/stats.json")
    ap.add_argument("--decode", action="store_true",
                    help="decode every image, not only its header, so that a truncated file or one whose pixels "
                         "do not match its annotation is named now (as training's preflight does; slower)")
    a = ap.parse_args(argv)
    from .sample import parse_class_map
    from .splits import parse_fractions

    fractions = None
    if a.split:
        try:
            fractions = parse_fractions(a.split)
        except ValueError as e:
            ap.error(f"--split {a.split!r}: {e}")

    class_map = parse_class_map(a.class_map, "--class-map") or None
    datasets: dict[str, DetectionDataset] = {}
    opened: dict[str, DetectionDataset] = {}
    for spec in a.specs:
        d = open_dataset(spec, skip_bad=a.skip_bad, class_map=class_map)
        d = opened[spec] = d.decoded(skip_bad=a.skip_bad, progress=True) if a.decode else d
        if fractions:
            for part in split_dataset(d, fractions, seed=a.seed):
                datasets[part.name] = part
        else:
            datasets[d.name] = d
    table = save_stats(datasets, a.out) if a.out else stats_table(datasets)
    print(table)
    for spec, d in opened.items():  # what the readers dropped, and why (the first few files of each reason)
        rep = d.report
        if not rep.counts:
            continue
        print(f"{spec}: dropped {rep.summary()}")
        shown: dict = {}
        for f, reason, detail in rep.entries:
            if shown.get(reason, 0) < 3:
                shown[reason] = shown.get(reason, 0) + 1
                print(f"  {reason}: {f}" + (f" ({detail})" if detail else ""))
    return 0
