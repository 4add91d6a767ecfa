"""Reproduce the numbers in docs/DATASETS.md.

    python -m agrinav.perception.data measure --out OUT [--count 1000] [--cwfid $AGRINAV_DATA_DIR/cwfid]
        [--mosaic docs/img/synthetic_mosaic.png]

Writes ``OUT/datasets.json`` (everything below) and ``OUT/synthetic_stats.md`` / ``OUT/cwfid_stats.md``
and prints a Markdown summary:

* synthetic generation cost (CPU seconds per image, one process; wall time with 1 and 2 workers),
* statistics tables (spec layout) of ``synthetic:0:COUNT:256`` split 0.8/0.1/0.1 (seed 0) and of CWFID
  train/test,
* ExGR baseline AP50 per class (pycocotools) on the synthetic test split (all views, top, oblique;
  modes all_weed and row) and on the CWFID test split (all_weed: CWFID has no row lines),
* colour separability (5-fold logistic-regression ROC AUC on per-box vegetation colour).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

from .exgr import coco_evaluate, colour_separability, exgr_baseline
from .splits import split_dataset
from .stats import dataset_stats, save_stats
from .synthetic import generate, save_mosaic


def benchmark_generate(count: int = 200, size: int = 256, seed: int = 12345) -> dict:
    """CPU and wall seconds to draw ``count`` images in this process."""
    c0, w0 = time.process_time(), time.perf_counter()
    generate(seed, count, size)
    cpu, wall = time.process_time() - c0, time.perf_counter() - w0
    return {"count": count, "size": size, "cpu_s_per_image": cpu / count, "wall_s_per_image": wall / count}


def _ap(ds, mode):
    r = coco_evaluate(ds, exgr_baseline(ds, mode))
    return {"AP50": r["AP50"], "mAP50": r["mAP50"], "AP": r["AP"], "images": r["images"], "gt_boxes": r["gt_boxes"],
            "detections": r["detections"]}


def main(argv: list[str] | None = None, prog: str | None = None) -> int:
    from agrinav.config import int_at_least

    ap = argparse.ArgumentParser(
        prog=prog or "python -m agrinav.perception.data measure",
        description="Reproduce the numbers of docs/DATASETS.md: the synthetic generator's cost, the spec's "
                    "statistics tables of the synthetic set and of CWFID, the ExGR colour-threshold baseline's "
                    "AP50 and the colour separability of rice and weed boxes. Writes OUT/datasets.json, "
                    "OUT/synthetic_stats.md and OUT/cwfid_stats.md, and prints the JSON. About 10 minutes "
                    "at the default count on a 2-core CPU.")
    ap.add_argument("--out", required=True, help="destination folder (created; files in it are overwritten)")
    ap.add_argument("--count", type=int_at_least(10, "--count"), default=1000,
                    help="synthetic images of seed 0 to render and measure, >= 10 (default 1000)")
    ap.add_argument("--cwfid", default=os.path.join(os.environ.get("AGRINAV_DATA_DIR", ""), "cwfid"),
                    help="the CWFID folder (default $AGRINAV_DATA_DIR/cwfid); without it its rows say "
                         "'not measured'")
    ap.add_argument("--mosaic", default=None, help="also write a mosaic PNG of the first synthetic images here "
                                                   "(docs/img/synthetic_mosaic.png in the docs)")
    a = ap.parse_args(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    res: dict = {"machine": f"{platform.machine()}, {os.cpu_count()} CPUs, load average "
                            f"{os.getloadavg()[0]:.1f} at start"}

    res["generate_benchmark"] = benchmark_generate()
    w0 = time.perf_counter()
    syn = generate(0, a.count, 256, workers=1)
    res["generate_wall_s"] = {"workers_1": time.perf_counter() - w0}
    w0 = time.perf_counter()
    generate(0, a.count, 256, workers=2)
    res["generate_wall_s"]["workers_2"] = time.perf_counter() - w0
    tr, va, te = split_dataset(syn, (0.8, 0.1, 0.1), seed=0)
    parts = {"Train": tr, "Validation": va, "Test": te}
    res["synthetic_stats"] = {k: dataset_stats(d) for k, d in parts.items()}
    res["synthetic_table"] = save_stats(parts, out / "synthetic", title=f"synthetic:0:{a.count}:256")
    views = {"all": te,
             "top": te.subset([i for i, s in enumerate(te) if s.meta["view"] == "top"], name="test:top"),
             "oblique": te.subset([i for i, s in enumerate(te) if s.meta["view"] == "oblique"], name="test:oblique")}
    res["exgr_synthetic_test"] = {v: {m: _ap(d, m) for m in ("all_weed", "row")} for v, d in views.items()}
    res["colour_separability_synthetic"] = colour_separability(syn.subset(range(min(300, len(syn)))))
    if a.mosaic:
        save_mosaic(syn, a.mosaic, n=12, cols=4)
        res["mosaic"] = a.mosaic

    cw = Path(a.cwfid)
    if (cw / "annotations").is_dir():
        from . import open_dataset

        ctr, cte = open_dataset(f"cwfid:{cw}:train"), open_dataset(f"cwfid:{cw}:test")
        res["cwfid_stats"] = {"Train": dataset_stats(ctr), "Test": dataset_stats(cte)}
        res["cwfid_table"] = save_stats({"Train": ctr, "Test": cte}, out / "cwfid", title="CWFID")
        res["cwfid_dropped"] = ctr.report.to_dict()["entries"] + cte.report.to_dict()["entries"]
        res["exgr_cwfid_test"] = _ap(cte, "all_weed")
        res["colour_separability_cwfid"] = colour_separability(open_dataset(f"cwfid:{cw}"))
    else:
        res["cwfid"] = f"not measured: no CWFID at {cw}"

    (out / "datasets.json").write_text(json.dumps(res, indent=1, default=str))
    print(json.dumps(res, indent=1, default=str))
    return 0
