"""``agrinav replay-rows``: a recorded bag's LiDAR scans (and wheel odometry) through the unchanged row
detection node, in recorded time: what the row detector and the row tracker make of your field.

The bag player (:class:`agrinav.runtime.bag.BagPlayer`) plays the mapped ``/scan`` and ``/odom`` into the
in-process executor, where the same :class:`~agrinav.nodes.row_detection.RowDetectionNode` the tractor
runs publishes ``/crop_row_state`` for every scan. Its parameters come from a scenario (``--scenario
my_tractor.yaml``, ``--set rows.expected_row_spacing_m=0.3``): ``rows.*``, ``row_tracker.*`` and
``lidar.mount_x_m``. Measured (``metrics.json``): the row figures of the simulator's report (the
``rows`` block, METRICS.md), the detector's time per scan, every episode in which the corridor was lost
with the tracker's reason, the lines the tracker refused, and the detector's warnings; ``rows.png``
draws the row distances and the confidence over time. Without ``/odom`` the tracker predicts with a
zero increment (a standing vehicle), which a moving recording does not fit: the summary says so.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

from agrinav import config
from agrinav.msgs import topics

log = logging.getLogger("agrinav.replay_rows")

#: the topics the row detection node reads
ROW_TOPICS = (topics.SCAN, topics.ODOM)


def default_rows_map(bag_topics) -> dict[str, str]:
    """Our /scan and /odom under their own names, where the bag holds them."""
    return {t: t for t in ROW_TOPICS if t in bag_topics}


def _laser_scan_topics(bag_topics: dict) -> list[str]:
    from agrinav.runtime.bag import _normalize_type

    return sorted(t for t, (mt, _n) in bag_topics.items() if _normalize_type(mt) == "sensor_msgs/msg/LaserScan")


def replay_rows(bag, sc=None, topic_map: dict[str, str] | None = None, out_dir: str | Path | None = None,
                plot: bool = True, command: str | None = None) -> dict:
    """Play ``bag`` through the row detection node with scenario ``sc``'s parameters (default: the spec's)
    -> the metrics (also written to ``out_dir/metrics.json``, with ``rows.png`` unless not ``plot``).
    ``topic_map``: bag topic -> /scan or /odom (default :func:`default_rows_map`). ConfigError when a mapped
    topic is not in the bag, nothing reaches /scan, no scan reaches the node, or the map cannot play
    (:func:`agrinav.runtime.bag.check_mapping`); ``out_dir`` is checked before anything plays."""
    from agrinav.nodes.row_detection import RowDetectionNode
    from agrinav.report import metrics as M
    from agrinav.runtime.bag import BagPlayer, bag_path, check_mapping
    from agrinav.runtime.executor import Executor
    from agrinav.scenario import load_scenario

    sc = sc if sc is not None else load_scenario("spec")
    bag = bag_path(bag)
    out = config.check_out_folder(out_dir) if out_dir is not None else None
    bag_topics = BagPlayer(bag).topics()
    given = bool(topic_map)
    tm = dict(topic_map) if topic_map else default_rows_map(bag_topics)
    check_mapping(tm, bag_topics, "--topic-map", {t: topics.TOPICS[t] for t in ROW_TOPICS})
    absent = [src for src in tm if src not in bag_topics]
    if absent:
        raise config.ConfigError("--topic-map", f"{', '.join(absent)} not in the bag (its topics: "
                                                f"{', '.join(sorted(bag_topics)) or 'none'})")
    if topics.SCAN not in tm.values():
        scans = _laser_scan_topics(bag_topics)
        hint = (f"map one of its LaserScan topics: --topic-map {scans[0]}=/scan" if scans
                else "it holds no sensor_msgs/LaserScan topic")
        raise config.ConfigError("--topic-map" if given else "bag", f"{bag}: nothing plays onto /scan; {hint} "
                                                                   f"(its topics: {', '.join(sorted(bag_topics)) or 'none'})")
    ex = Executor()
    node = ex.add_node(RowDetectionNode(sc.rows, sc.row_tracker, lidar_x_m=sc.lidar.mount_x_m))
    series: dict[str, list] = {}
    episodes: list[dict] = []
    lidar_speed: list[float] = []
    found = [None]  # stamp of the first row state that was not lost: before it the rows were not yet found

    def on_rows(msg) -> None:
        for k, v in M.row_state_sample(msg).items():
            series.setdefault(k, []).append(v)
        if not msg.lost:
            if found[0] is None:
                found[0] = msg.header.stamp
            if episodes and "end_s" not in episodes[-1]:
                episodes[-1]["end_s"] = msg.header.stamp
        elif found[0] is not None and (not episodes or "end_s" in episodes[-1]):
            episodes.append({"t_s": msg.header.stamp, "reason": node.corridor_lost_text()})

    ex.tap(topics.CROP_ROW_STATE, on_rows)
    ex.tap(topics.LIDAR_ODOM, lambda m: lidar_speed.append(m.twist.twist.linear.x))
    player = BagPlayer(bag, tm)
    wall0 = time.perf_counter()
    stats = player.run(ex)
    wall = time.perf_counter() - wall0
    s = {k: np.asarray(v, float) for k, v in series.items()}
    if not s:
        raise config.ConfigError("bag", f"{bag}: no scan reached the row detection node (/scan messages played: "
                                        f"{ex.message_counts.get(topics.SCAN, 0)})")
    if episodes and "end_s" not in episodes[-1]:
        episodes[-1].update(end_s=None, open=True)  # still lost when the bag ended
    scan_src = next(src for src, dst in tm.items() if dst == topics.SCAN)
    bad_stamps = {k: stats.get(k, {}).get(scan_src, 0) for k in ("zero_stamp", "backwards")}
    duration = float(s["rows.t"][-1] - s["rows.t"][0]) if len(s["rows.t"]) > 1 else 0.0
    n_odom = ex.message_counts.get(topics.ODOM, 0)
    metrics: dict[str, Any] = {
        "bag": {"path": str(bag), "topic_map": tm, "duration_s": duration, "scans_played":
                ex.message_counts.get(topics.SCAN, 0), "odom_messages": n_odom, "odometry": n_odom > 0,
                "scan_stamps": bad_stamps},
        "player": stats,
        # the simulator's row figures (after its 1 s warm-up, counted from the bag's first message)
        "rows": M.row_metrics(s),
        "rows_found_s": found[0],
        "row_detect_ms_median": float(np.median(node.detect_ms)) if node.detect_ms else math.nan,
        "lost_episodes": episodes,
        "refused_lines": dict(node.tracker.refused),
        "detector_warnings": dict(node.detector_warnings),
        "lidar_ground_speed_mps_median": float(np.median(lidar_speed)) if lidar_speed else math.nan,
        "wall_s": wall,
        "parameters": {"scenario": sc.name, "rows": config.to_dict(sc.rows),
                       "row_tracker": config.to_dict(sc.row_tracker), "lidar_mount_x_m": sc.lidar.mount_x_m},
    }
    if command:
        metrics["command"] = command
    if out is not None:
        from agrinav.simjob import _json_safe

        out.mkdir(parents=True, exist_ok=True)
        if plot:
            from agrinav.report.figures import fig_crop_rows, save_png

            save_png(fig_crop_rows(s, {"name": f"replay of {_bag_name(bag)}"}), out / "rows.png")
            metrics["figure"] = str(out / "rows.png")
        (out / "metrics.json").write_text(json.dumps(_json_safe(metrics), indent=2, sort_keys=True) + "\n")
    return metrics


def _bag_name(bag: Path) -> str:
    """A bag's name as a user knows it: a recording's ``.../run1/bag`` is ``run1``."""
    return bag.parent.name if bag.name == "bag" and bag.parent.name else bag.stem


def _fmt(v: float, spec: str, scale: float = 1.0) -> str:
    return format(v * scale, spec) if isinstance(v, (int, float)) and math.isfinite(v) else "n/a"


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``replay-rows`` subcommand to the top-level CLI's ``add_subparsers()`` object."""
    from agrinav.replay import _parse_mapping

    p = subparsers.add_parser(
        "replay-rows", help="replay a recorded bag's LiDAR scans through the row detection node",
        description="Replay a ROS 1 (.bag) or ROS 2 (directory) bag's LaserScan (and wheel odometry) through the "
        "unchanged row detection node (K-means + RANSAC row lines, the per-row EKF) in recorded time. Writes "
        "metrics.json (the row figures, every episode the corridor was lost and why, the refused lines, the "
        "detector's time per scan) and rows.png under --out. Parameters from --scenario / --set: rows.*, "
        "row_tracker.*, lidar.mount_x_m (docs/CONFIG.md). See docs/REPLAY.md.",
        epilog="Examples:\n"
        "  agrinav sim --record --set detection.enabled=false --out out/rec\n"
        "  agrinav replay-rows out/rec/bag\n"
        "  agrinav replay-rows field_day1/ --topic-map /lidar/scan=/scan --topic-map /wheel/odom=/odom \\\n"
        "      --set rows.expected_row_spacing_m=0.3 --set lidar.mount_x_m=0.6",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("bag", help="ROS 1 .bag file or ROS 2 bag directory (sqlite3 or mcap)")
    p.add_argument("--topic-map", type=_parse_mapping, action="append", default=None, metavar="SRC=DST",
                   help="bag topic -> /scan or /odom, SRC=DST or SRC:=DST (repeatable; default: the bag's own "
                   "/scan and /odom)")
    p.add_argument("--scenario", default="spec", help="scenario giving the node's parameters (default: spec)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key (repeatable), e.g. rows.expected_row_spacing_m=0.3")
    p.add_argument("--out", default=None, help="output directory (default: out/replay_rows_<bag name>)")
    p.add_argument("--no-plot", action="store_true", help="write metrics.json only")
    p.set_defaults(func=cmd_replay_rows)
    return p


def cmd_replay_rows(args) -> int:
    import shlex
    import sys

    from agrinav.runtime.bag import bag_path
    from agrinav.scenario import load_scenario

    bag = bag_path(args.bag)
    if not bag.exists():
        print(f"agrinav replay-rows: error: {bag}: no such file or directory", file=sys.stderr)
        return 2
    sc = load_scenario(args.scenario, list(args.overrides))
    out = args.out or f"out/replay_rows_{_bag_name(bag)}"
    m = replay_rows(bag, sc, dict(args.topic_map) if args.topic_map else None, out, plot=not args.no_plot,
                    command="agrinav " + " ".join(shlex.quote(a) for a in sys.argv[1:]))
    r = m["rows"]
    n = r["scans"]
    print(f"replayed {_bag_name(bag)}: {n} scan{'s' if n != 1 else ''} over {m['bag']['duration_s']:.1f} s in "
          f"{m['wall_s']:.2f} s; row detection {_fmt(m['row_detect_ms_median'], '.2f')} ms/scan (median)")
    if not m["bag"]["odometry"]:
        print("  no /odom played: the tracker predicted a standing vehicle between scans")
    bad = {k: v for k, v in m["bag"]["scan_stamps"].items() if v}
    if bad:
        print("  scan stamps: " + ", ".join(f"{v} {k.replace('_', ' ')}" for k, v in bad.items())
              + " (zero stamps play at receive time; backwards ones the node ignores): the figures may not mean much")
    print(f"  rows (after the first second): both rows detected in {_fmt(r['detection_rate'], '.1f', 100)} % of "
          f"scans, confidence mean {_fmt(r['confidence_mean'], '.2f')} (min {_fmt(r['confidence_min'], '.2f')}), "
          f"lost in {_fmt(r['lost_fraction'], '.1f', 100)} % of scans, width {_fmt(r['width_mean_m'], '.2f')} m")
    if m["rows_found_s"] is None:
        print("  the rows were never found")
    eps = m["lost_episodes"]
    if eps:
        e = eps[0]
        print(f"  corridor lost {len(eps)} time{'s' if len(eps) > 1 else ''} after the rows were found; first at "
              f"{e['t_s']:.1f} s" + (" (still lost at the end of the bag)" if e.get("open") else
                                     f", found again at {e['end_s']:.1f} s") + f": {e['reason']}")
    if sum(m["refused_lines"].values()):
        print(f"  lines refused by the corridor checks: left {m['refused_lines']['left']}, "
              f"right {m['refused_lines']['right']}")
    print(f"  outputs: {out}/metrics.json" + ("" if args.no_plot else f", {out}/rows.png"))
    return 0
