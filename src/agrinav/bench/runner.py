"""``agrinav bench``: run the benchmarks and write their results (JSON + Markdown) into docs/.

- ``nav``: every navigation scenario over N seeds (median and worst of each metric, against the
  targets of the navigation issue) plus the EKF consistency (mean NEES over 50 seeds against the
  95 % chi-square band).
- ``rows``: row detection speed against a scikit-learn KMeans + RANSACRegressor pipeline, and
  accuracy on the real TerraSentia scans when ``AGRINAV_DATA_DIR`` is set.
- ``ekf``: our CVTR EKF against filterpy's ExtendedKalmanFilter (same model, same data).
- ``gaps``: gaps of 1-8 m in the crop rows, closed loop over seeds: bridged or stopped, never out of the
  corridor (see agrinav.bench.gaps).
- ``lidar``: LiDAR odometry ground-speed error against the simulator's truth (seeds x slip x curvature).
- ``detection``: the bundled detector (see agrinav.perception.bench).
- ``spray``: detector + discrimination + rice veto on synthetic frames: rice plants sprayed, weeds hit
  (see agrinav.bench.spray).
- ``dds``: the closed loop split over three processes on live DDS against the in-process loop
  (see agrinav.bench.dds).
"""

from __future__ import annotations

import json
import math
import os
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np

from agrinav.config import ConfigError
from agrinav.machine import machine_description
from agrinav.simjob import _json_safe

# scenario -> list of (metric key, "<="/">=", bound, statistic the target applies to: median, worst, min)
NAV_TARGETS: dict[str, list[tuple[str, str, float, str]]] = {
    "spec": [("localization.drift_at_outage_end_m", "<=", 0.20, "median"),
             ("control.cross_track_rms_m", "<=", 0.025, "median"),
             ("rows.confidence_min", ">=", 0.9, "worst"),
             ("timing.real_time_factor", ">=", 50.0, "median")],
    "curved": [("localization.drift_at_outage_end_m", "<=", 0.20, "median"),
               ("control.cross_track_rms_m", "<=", 0.025, "median"),
               ("rows.confidence_min", ">=", 0.9, "worst")],
    "narrow": [("localization.drift_at_outage_end_m", "<=", 0.20, "median"),
               ("control.cross_track_rms_m", "<=", 0.025, "median"),
               ("rows.confidence_min", ">=", 0.9, "worst")],
    "long_outage": [("localization.drift_at_outage_end_m", "<=", 0.5, "median"),
                    ("control.cross_track_rms_m", "<=", 0.025, "median"),
                    ("rows.confidence_min", ">=", 0.9, "worst")],
    "multipath": [("localization.max_error_m", "<=", 0.5, "worst"),
                  ("localization.drift_at_outage_end_m", "<=", 0.20, "median"),
                  ("control.cross_track_rms_m", "<=", 0.025, "median")],
    "slip": [("localization.drift_at_outage_end_m", "<=", 0.30, "median"),
             ("control.cross_track_rms_m", "<=", 0.025, "median")],
    "slip_in_outage": [("localization.drift_at_outage_end_m", "<=", math.inf, "median")],  # reported, bounded in docs
    "gap": [("control.cross_track_rms_m", "<=", 0.025, "median")],
    # a gap longer than the LiDAR's 4.5 m window: nothing of the corridor is in view for a while, so
    # the tractor must stop (rows lost) before it drifts towards a row, never cross into the next corridor
    "gap_5m": [("control.cross_track_max_m", "<=", 0.19, "worst"),
               ("control.stop_episodes", ">=", 1.0, "min")],
}

# benchmark cases that are a shipped scenario with overrides: name -> (scenario, overrides)
NAV_VARIANTS: dict[str, tuple[str, list[str]]] = {
    "gap_5m": ("gap", ["field.gap_length_m=5.0"]),
}

NAV_COLUMNS = ["localization.drift_at_outage_end_m", "localization.rmse_m", "localization.max_error_m",
               "localization.nees_mean", "rows.confidence_min", "rows.detection_rate",
               "control.cross_track_rms_m", "control.cross_track_max_m", "gnss.outage_detected_s",
               "gnss.reacquired_s", "timing.real_time_factor", "timing.row_detect_ms_median",
               "control.stop_episodes", "control.distance_travelled_m", "control.stopped_fraction",
               "rows.lost_fraction"]
HIGHER_IS_BETTER = ("rows.confidence_min", "rows.detection_rate", "timing.real_time_factor",
                    "control.distance_travelled_m")


def _get(m: dict, key: str) -> float:
    g, k = key.split(".", 1)
    v = m.get(g, {}).get(k, math.nan)
    return float(v) if isinstance(v, (int, float)) and v is not None else math.nan


def _run_one(args: tuple[str, int]) -> dict:
    import logging

    from agrinav.scenario import load_scenario
    from agrinav.simjob import run_scenario

    logging.disable(logging.WARNING)  # hundreds of runs: keep stderr to the progress bar
    name, seed = args
    scenario, overrides = NAV_VARIANTS.get(name, (name, []))
    # navigation only: the spraying path (camera rendering + CNN) has its own benchmark (bench spray)
    sc = load_scenario(scenario, [*overrides, f"seed={seed}", "detection.enabled=false"])
    res = run_scenario(sc, out_dir=None, report=False)
    out = {k: _get(res.metrics, k) for k in NAV_COLUMNS}
    out["localization.drift_at_each_outage_end_m"] = res.metrics["localization"]["drift_at_each_outage_end_m"]
    s = res.series
    # NEES statistics need the per-pose values, averaged later over seeds
    from agrinav.report.metrics import WARMUP_S, nees_xy

    m = s["pose.t"] >= WARMUP_S
    out["_nees_t"] = s["pose.t"][m][::10].tolist()
    out["_nees"] = nees_xy(s)[m][::10].tolist()
    return out


def _pool_map(jobs: list, workers: int):
    if workers <= 1:
        return [_run_one(j) for j in jobs]
    with ProcessPoolExecutor(workers) as pool:
        return list(pool.map(_run_one, jobs, chunksize=1))


def bench_nav(out_dir: Path, seeds: int = 20, nees_seeds: int = 50, quick: bool = False,
              scenarios: list[str] | None = None, workers: int | None = None) -> dict:
    from scipy.stats import chi2
    from tqdm import tqdm

    names = scenarios or list(NAV_TARGETS)
    if quick:
        seeds, nees_seeds, names = 2, 3, ["spec"]
    workers = workers or min(2, os.cpu_count() or 1)
    result: dict = {"machine": machine_description(), "seeds": seeds, "nees_seeds": nees_seeds, "scenarios": {}}
    t0 = time.perf_counter()
    for name in tqdm(names, desc="bench nav", unit="scenario"):
        n = max(seeds, nees_seeds) if name == "spec" else seeds
        runs = _pool_map([(name, s) for s in range(n)], workers)
        stats = {}
        for k in NAV_COLUMNS:
            v = np.array([r[k] for r in runs[:seeds]], float)
            lower_is_better = k not in HIGHER_IS_BETTER
            finite = v[np.isfinite(v)]
            stats[k] = {"median": float(np.median(finite)) if len(finite) else math.nan,
                        "worst": float((np.max if lower_is_better else np.min)(finite)) if len(finite) else math.nan,
                        "min": float(np.min(finite)) if len(finite) else math.nan,
                        "values": v.tolist()}
        checks = []
        for key, op, bound, stat in NAV_TARGETS.get(name, []):
            val = stats[key][stat]
            ok = (val <= bound) if op == "<=" else (val >= bound)
            checks.append({"metric": key, "statistic": stat, "target": f"{op} {bound:g}", "value": val,
                           "pass": bool(ok) if math.isfinite(bound) else None})
        entry = {"stats": stats, "targets": checks,
                 # the field's figure: distance between interventions, over all seeds of the scenario
                 "stops": {"seeds": seeds, "stop_episodes": int(np.nansum(stats["control.stop_episodes"]["values"])),
                           "distance_m": float(np.nansum(stats["control.distance_travelled_m"]["values"]))}}
        if name == "spec":
            # EKF consistency: mean NEES over runs and time vs the 95 % band of the average of
            # N independent chi-square(2) variables (the time average is reported beside it).
            nees = np.array([np.mean(r["_nees"]) for r in runs[:nees_seeds]], float)
            N = len(nees)
            lo, hi = chi2.ppf(0.025, 2 * N) / N, chi2.ppf(0.975, 2 * N) / N
            entry["nees"] = {"runs": N, "mean": float(np.mean(nees)), "band_95": [float(lo), float(hi)],
                             "inside": bool(lo <= np.mean(nees) <= hi), "per_run": nees.tolist()}
        result["scenarios"][name] = entry
    # Timing pass: the accuracy runs above share the cores between workers, so the real-time
    # factor is measured separately, one run at a time in this process.
    timing_runs = [_run_one(("spec", s)) for s in range(2 if quick else 5)]
    rtf = [r["timing.real_time_factor"] for r in timing_runs]
    det = [r["timing.row_detect_ms_median"] for r in timing_runs]
    result["timing"] = {"scenario": "spec", "runs": len(rtf), "real_time_factor_median": float(np.median(rtf)),
                        "real_time_factor_min": float(np.min(rtf)), "row_detect_ms_median": float(np.median(det)),
                        "note": "sequential runs in one process, after the accuracy runs"}
    spec = result["scenarios"].get("spec")
    if spec is not None:
        for c in spec["targets"]:
            if c["metric"] == "timing.real_time_factor":
                c["value"] = result["timing"]["real_time_factor_median"]
                c["statistic"] = f"median of {len(rtf)} sequential runs"
                c["pass"] = bool(c["value"] >= 50.0)
    result["wall_s"] = time.perf_counter() - t0
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "bench_navigation.json").write_text(json.dumps(_json_safe(result), indent=1) + "\n")
    (out_dir / "BENCH_NAVIGATION.md").write_text(nav_markdown(result))
    return result


def _f(v: float, unit: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "n/a"
    return f"{v:.3g}{unit}"


def nav_markdown(r: dict) -> str:
    lines = ["# Navigation benchmark", "",
             f"Produced by `agrinav bench nav --seeds {r['seeds']} --nees-seeds {r.get('nees_seeds', 50)}` on: "
             f"{r['machine']} "
             f"(total {r['wall_s']:.0f} s). Each scenario runs closed loop over seeds 0..{r['seeds'] - 1}; "
             "the median and the worst seed are shown. Scenario files: `src/agrinav/configs/scenarios/`.", ""]
    if "timing" in r:
        tm = r["timing"]
        lines += [f"Timing (closed loop, spec scenario, {tm['runs']} sequential runs in one process): real-time "
                  f"factor median {tm['real_time_factor_median']:.1f}x (worst {tm['real_time_factor_min']:.1f}x), "
                  f"row detection {tm['row_detect_ms_median']:.3f} ms per scan (median). The per-scenario "
                  "`timing.*` rows below come from the parallel accuracy runs (two workers on two cores) and "
                  "are slower.", ""]
    for name, e in r["scenarios"].items():
        lines += [f"## {name}", "", "| target | statistic | measured | pass |", "|---|---|---|---|"]
        for c in e["targets"]:
            mark = "n/a (reported)" if c["pass"] is None else ("yes" if c["pass"] else "**NO**")
            lines.append(f"| {c['metric']} {c['target']} | {c['statistic']} | {_f(c['value'])} | {mark} |")
        lines += ["", "| metric | median | worst |", "|---|---|---|"]
        for k, s in e["stats"].items():
            lines.append(f"| {k} | {_f(s['median'])} | {_f(s['worst'])} |")
        if "stops" in e:
            st = e["stops"]
            between = (f"{st['distance_m'] / st['stop_episodes']:.0f} m between stops" if st["stop_episodes"]
                       else "no stop")
            lines += ["", f"Stops after the start (each one a person would look at): {st['stop_episodes']} in "
                      f"{st['distance_m']:.0f} m driven over {st['seeds']} seeds ({between})."]
        if "nees" in e:
            n = e["nees"]
            lines += ["", f"EKF consistency over {n['runs']} seeds: mean position NEES {n['mean']:.3f} "
                      f"(2 dof; 95 % band for the mean [{n['band_95'][0]:.3f}, {n['band_95'][1]:.3f}]): "
                      f"{'inside' if n['inside'] else '**outside**'}."]
        lines.append("")
    return "\n".join(lines)


def bench_rows(out_dir: Path, quick: bool = False) -> dict:
    from agrinav.bench import rows as brows

    res = {"machine": machine_description(), "synthetic": brows.bench_row_detection(n_scans=50 if quick else 300)}
    data = os.environ.get("AGRINAV_DATA_DIR")
    p = Path(data) / "terrasentia_rows" / "field1.jsonl" if data else None
    res["terrasentia"] = brows.eval_terrasentia(p) if p and p.is_file() else "not measured (AGRINAV_DATA_DIR unset)"
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "bench_rows.json").write_text(json.dumps(_json_safe(res), indent=1, default=str) + "\n")
    return res


def bench_ekf(out_dir: Path, quick: bool = False) -> dict:
    from agrinav.bench import ekf as bekf

    res = {"machine": machine_description(), "filterpy": bekf.bench_ekf_vs_filterpy(**({"n_steps": 2000} if quick else {}))}
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "bench_ekf.json").write_text(json.dumps(_json_safe(res), indent=1, default=str) + "\n")
    return res


def bench_lidar(out_dir: Path, quick: bool = False) -> dict:
    from agrinav.bench import lidar_odometry as blo

    rows = blo.lidar_odometry_table(seeds=(0,) if quick else (0, 1, 2, 3, 4),
                                    duration_s=10.0 if quick else 30.0)
    res = {"machine": machine_description(), "runs": rows}
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "bench_lidar_odometry.json").write_text(json.dumps(_json_safe(res), indent=1, default=str) + "\n")
    (out_dir / "BENCH_LIDAR_ODOMETRY.md").write_text(
        "# LiDAR odometry benchmark\n\nProduced by `agrinav bench lidar` on: " + res["machine"]
        + ". Speeds in mm/s; see LIDAR_ODOMETRY.md for the columns.\n\n" + blo.format_lidar_odometry_table(rows))
    return res


def run(what: str, out_dir: str = "docs", seeds: int = 20, nees_seeds: int = 50, quick: bool = False,
        model: str = "bundled") -> int:
    """Run the benchmark ``what`` (or ``"all"``) and write its results into ``out_dir``; ``model`` is the
    detector of the detection and spray benchmarks (a weights file or a bundled model's name; an .onnx
    only for the spray benchmark: the detection benchmark exports the weights itself)."""
    if what in ("detection", "all") and str(model).lower().endswith(".onnx"):  # before hours of other benchmarks
        from agrinav.perception.detect import onnx_refused

        raise ConfigError("--model", str(onnx_refused(model, "the detection benchmark")))
    out = Path(out_dir)
    if what in ("lidar", "all"):
        bench_lidar(out, quick)
    if what in ("rows", "all"):
        r = bench_rows(out, quick)
        print(json.dumps(_json_safe(r["synthetic"]), indent=1, default=str))
    if what in ("ekf", "all"):
        r = bench_ekf(out, quick)
        print(json.dumps(_json_safe(r["filterpy"]), indent=1, default=str))
    if what in ("nav", "all"):
        r = bench_nav(out, seeds, nees_seeds, quick)
        print(nav_markdown(r))
    if what in ("gaps", "all"):
        from agrinav.bench import gaps as bgaps

        print(bgaps.gaps_markdown(bgaps.bench_gaps(out, quick=quick)))
    if what in ("detection", "all"):
        from agrinav.perception import bench as pbench

        pbench.bench_detection(out_dir=out, model=model)
    if what in ("spray", "all"):
        from agrinav.bench import spray as bspray

        r = bspray.bench_spray(model=model, dataset="synthetic:999:20" if quick else "synthetic:999:200")
        bspray.write(r, out)
        print(bspray.spray_markdown(r))
    if what in ("dds", "all"):
        from agrinav.bench import dds as bdds

        r = bdds.bench_dds(quick=quick)
        bdds.write(r, out)
        print(bdds.markdown(r))
    print(f"results written to {out}/")
    return 0
