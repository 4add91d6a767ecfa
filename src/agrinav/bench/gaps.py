"""``agrinav bench gaps``: gaps in the crop rows of several lengths, closed loop, over seeds.

Each run is the shipped ``gap`` scenario (rows 0.76 m apart, the gap from ``field.gap_start_m`` 6 m)
with ``field.gap_length_m`` and ``seed`` set, navigation only (``detection.enabled=false``), 50 s. What a
gap must not do is steer the tractor out of its corridor: the row line is 0.38 m from the centreline
(its plants' face 0.34 m), so ``control.cross_track_max_m`` must stay far below that. A gap the LiDAR
still sees across is bridged; a longer one must stop the tractor (rows lost) before it drifts. The
table (docs/ROWS.md, "Gaps in the rows") lists, per run, the cross-track maximum, where the commanded
speed first became 0 and the run's stop reasons in the order they came, the stop episodes, and the
row figures (METRICS.md).
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path

import numpy as np

from agrinav.machine import machine_description
from agrinav.navigation.control import reason_key

GAP_LENGTHS_M = (1.0, 3.0, 5.0, 8.0)
SEEDS = 3
DURATION_S = 50.0
CROSS_TRACK_BOUND_M = 0.19  # half the corridor's half-width: never near the row line (0.38 m)


def first_stop(series: dict) -> tuple[float, float]:
    """(t, true x) of the first zero speed command after the tractor first moved; (nan, nan) if none."""
    t, v = np.asarray(series["cmd.t"], float), np.asarray(series["cmd.v"], float)
    moved = np.flatnonzero(v > 0.0)
    if not len(moved):
        return math.nan, math.nan
    stops = np.flatnonzero((v <= 0.0) & (np.arange(len(v)) > moved[0]))
    if not len(stops):
        return math.nan, math.nan
    ts = float(t[stops[0]])
    return ts, float(np.interp(ts, series["pose.t"], series["truth.x"]))  # truth sampled at the poses


def run_gap(gap_m: float, seed: int, duration_s: float = DURATION_S) -> dict:
    """One closed-loop run of the ``gap`` scenario with a gap of ``gap_m`` -> its row of the table."""
    import logging

    from agrinav.scenario import load_scenario
    from agrinav.simjob import run_scenario

    logging.disable(logging.WARNING)  # the stops' warnings are counted in the metrics
    try:
        sc = load_scenario("gap", [f"field.gap_length_m={gap_m}", f"seed={seed}", "detection.enabled=false",
                                   f"duration_s={duration_s}"])
        res = run_scenario(sc, out_dir=None, report=False)
    finally:
        logging.disable(logging.NOTSET)
    m = res.metrics
    t_stop, x_stop = first_stop(res.series)
    reasons = {k: v for k, v in m["safety"]["stop_reasons"].items() if "waiting" not in k}
    stops = [reason_key(c["reason"]) for c in m["safety"]["status_changes"] if c["state"] == "STOPPED"]
    return {"gap_m": gap_m, "seed": seed, "gap_start_m": sc.field.gap_start_m,
            "cross_track_max_m": m["control"]["cross_track_max_m"],
            "cross_track_rms_m": m["control"]["cross_track_rms_m"],
            "first_stop_t_s": t_stop, "first_stop_x_m": x_stop,
            "stop_reasons": reasons, "stops_in_order": list(dict.fromkeys(stops)),
            "stop_episodes": m["control"]["stop_episodes"],
            "distance_travelled_m": m["control"]["distance_travelled_m"],
            "lost_fraction": m["rows"]["lost_fraction"], "detection_rate": m["rows"]["detection_rate"]}


def bench_gaps(out_dir: Path, seeds: int = SEEDS, gaps: tuple[float, ...] = GAP_LENGTHS_M,
               quick: bool = False) -> dict:
    from tqdm import tqdm

    from agrinav.simjob import _json_safe

    if quick:
        seeds, gaps = 1, (1.0, 5.0)
    t0 = time.perf_counter()
    jobs = [(g, s) for g in gaps for s in range(seeds)]
    runs = [run_gap(g, s) for g, s in tqdm(jobs, desc="bench gaps", unit="run")]
    worst = max(r["cross_track_max_m"] for r in runs)
    result = {"machine": machine_description(), "seeds": seeds, "gaps_m": list(gaps), "duration_s": DURATION_S,
              "runs": runs, "cross_track_max_worst_m": worst, "cross_track_bound_m": CROSS_TRACK_BOUND_M,
              "pass": bool(worst <= CROSS_TRACK_BOUND_M), "wall_s": time.perf_counter() - t0}
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "bench_gaps.json").write_text(json.dumps(_json_safe(result), indent=1) + "\n")
    (out_dir / "BENCH_GAPS.md").write_text(gaps_markdown(result))
    return result


def _stop_text(r: dict) -> str:
    if not math.isfinite(r["first_stop_x_m"]):
        return "no stop"
    why = ", then ".join(k.removeprefix("stop: ") for k in r["stops_in_order"]) or "speed 0, no stop reason"
    return f"x {r['first_stop_x_m']:.2f} m ({why})"


def gaps_markdown(r: dict) -> str:
    lines = ["# Gaps in the rows", "",
             f"Produced by `agrinav bench gaps` on: {r['machine']} (total {r['wall_s']:.0f} s). The shipped "
             f"`gap` scenario (rows 0.76 m apart, the gap from x = {r['runs'][0]['gap_start_m']:g} m) with "
             f"`field.gap_length_m` and `seed` set, `detection.enabled=false`, `duration_s={r['duration_s']:g}`; "
             "closed loop. Cross-track: the true offset from the corridor centreline after the 10 s warm-up "
             "(the row line is 0.38 m away, its plants' face 0.34 m). First stop: where the commanded speed "
             "first became 0 after the tractor moved, and the run's stop reasons in the order they came "
             "(`safety.status_changes`). See docs/ROWS.md, "
             "\"Gaps in the rows\".", "",
             f"Worst cross-track maximum: **{100 * r['cross_track_max_worst_m']:.1f} cm** (bound "
             f"{100 * r['cross_track_bound_m']:.0f} cm: {'met' if r['pass'] else '**NOT MET**'}).", "",
             "| gap | seed | cross-track max | cross-track RMS | first stop | stop episodes | distance travelled "
             "| lost_fraction | detection_rate |",
             "|---|---|---|---|---|---|---|---|---|"]
    for x in r["runs"]:
        lines.append(f"| {x['gap_m']:g} m | {x['seed']} | {100 * x['cross_track_max_m']:.1f} cm | "
                     f"{100 * x['cross_track_rms_m']:.1f} cm | {_stop_text(x)} | {x['stop_episodes']} | "
                     f"{x['distance_travelled_m']:.2f} m | {x['lost_fraction']:.2f} | {x['detection_rate']:.3f} |")
    return "\n".join(lines) + "\n"
