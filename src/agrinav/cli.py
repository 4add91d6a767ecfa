"""The ``agrinav`` command line.

    agrinav sim [--scenario NAME|FILE] [--set key=value ...] [--out DIR]   closed-loop simulation + report
    agrinav scenarios                                                     list shipped scenarios
    agrinav config [--scenario NAME] [--set ...]                          print the resolved scenario
    agrinav replay BAG [--mask-fix A:B] [--out DIR]                        replay a recorded bag through the EKF
    agrinav replay-rows BAG [--topic-map SRC=/scan]                        replay a bag's scans through row detection
    agrinav bench nav|gaps|rows|ekf|lidar|detection|spray|dds|all [--out docs]            benchmarks -> docs/
    agrinav train | eval | detect | export                                detection (see each --help)
"""

from __future__ import annotations

import argparse
import logging
import shlex
import sys

from agrinav import __version__
from agrinav.config import ConfigError, int_at_least

EPILOG = "Docs: README.md and docs/ in the repository. Every run writes its outputs under --out."


def _setup_logging(level: str, log_file: str | None = None) -> None:
    handlers: list[logging.Handler] = [logging.StreamHandler(sys.stderr)]
    if log_file:
        handlers.append(logging.FileHandler(log_file))
    logging.basicConfig(level=getattr(logging, level.upper()), handlers=handlers, force=True,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def _add_sim(sub) -> None:
    p = sub.add_parser(
        "sim", help="run a closed-loop scenario and write metrics, figures and report.html",
        description="Run a scenario closed loop in simulated time: simulated field, LiDAR, IMU, wheel "
        "odometry and GNSS -> row detection, row EKF, CVTR EKF + GNSS outage bridge, pure pursuit -> "
        "/cmd_vel -> vehicle; simulated camera -> rice/weed detector (bundled model) -> spray boom with the "
        "rice veto last (--set detection.enabled=false: navigation only; detection.model=oracle: true boxes). "
        "Writes metrics.json, series.npz, scenario.yaml, PNG figures and report.html under --out.",
        epilog="Examples:\n  agrinav sim\n  agrinav sim --scenario curved --out out/curved\n"
        "  agrinav sim --set seed=3 --set 'gnss.outages=[[10, 40]]' --set vehicle.wheel_slip=0.2",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="spec", help="shipped scenario name or a YAML file (default: spec; "
                   "see `agrinav scenarios`)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key, e.g. field.row_spacing_m=0.3 (repeatable; values are YAML)")
    p.add_argument("--out", default=None, help="output directory (default: out/<scenario name>)")
    p.add_argument("--no-report", action="store_true", help="write metrics.json and series only (no figures/HTML)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("--record", action="store_true", help="also record the run as a ROS 2 bag (MCAP) in <out>/bag, "
                   "replacing one already there: every topic except the camera, detection and spray ones "
                   "(/camera/*, /weeddet/*, /spray/*), about 9.6 MB per simulated minute; replay it with "
                   "`agrinav replay`")
    p.set_defaults(func=cmd_sim)


def cmd_sim(args) -> int:
    from agrinav.scenario import load_scenario

    sc = load_scenario(args.scenario, args.overrides)  # ConfigError is reported by main()
    from agrinav.simjob import run_scenario

    out = args.out or f"out/{sc.name}"
    logging.getLogger("agrinav").info("running scenario %s (seed %d, %.0f s) -> %s", sc.name, sc.seed,
                                      sc.duration_s, out)
    res = run_scenario(sc, out, progress=not args.quiet, report=not args.no_report,
                       command="agrinav " + " ".join(shlex.quote(a) for a in sys.argv[1:]), record_bag=args.record)
    m = res.metrics
    L, R, C, G, T = m["localization"], m["rows"], m["control"], m["gnss"], m["timing"]
    print(f"scenario {sc.name} (seed {sc.seed}, {sc.duration_s:.0f} s simulated in {T['wall_s']:.2f} s, "
          f"{T['real_time_factor']:.0f}x real time)")
    print(f"  localization: drift at outage end {L['drift_at_outage_end_m']:.3f} m, RMSE {L['rmse_m']:.3f} m, "
          f"max {L['max_error_m']:.3f} m, mean NEES {L['nees_mean']:.2f}")
    print(f"  rows: confidence min {R['confidence_min']:.3f}, both rows detected in {100 * R['detection_rate']:.1f} % "
          f"of scans, detection {T['row_detect_ms_median']:.3f} ms/scan (median)")
    print(f"  control: cross-track RMS {100 * C['cross_track_rms_m']:.2f} cm, max {100 * C['cross_track_max_m']:.2f} cm,"
          f" mean speed {C['speed_mean_mps']:.3f} m/s")
    print(f"  gnss: outage detected at {G['outage_detected_s']:.2f} s, re-acquired at {G['reacquired_s']:.2f} s")
    sp = m.get("spray", {})
    if sp.get("enabled"):
        from agrinav.report.spray import outcome_text, sprayed_text

        print(f"  spray: {sp['rice_plants_sprayed']} of {sp['rice_plants_seen']} rice plants sprayed, "
              f"{sprayed_text(sp)}, "
              f"{100 * sp['sprayed_fraction']:.1f} % of the swath; detector {sp['detector_ms_median']:.0f} ms/frame")
        outcomes = outcome_text(sp)
        if outcomes:
            print(f"  spray: {outcomes}")
    if m["safety"]["stop_reasons"]:
        from agrinav.report.metrics import stop_reasons_text

        print(f"  {stop_reasons_text(m['safety']['stop_reasons'])}")
    print(f"  outputs: {out}/metrics.json" + ("" if args.no_report else f", {out}/report.html")
          + (f", {out}/bag" if args.record else ""))
    return 0


def _add_scenarios(sub) -> None:
    p = sub.add_parser("scenarios", help="list the shipped scenarios",
                       description="List the scenarios shipped with AgriNav (name and description); run one with "
                                   "`agrinav sim --scenario NAME`, print it in full with `agrinav config --scenario "
                                   "NAME`.")
    p.set_defaults(func=cmd_scenarios)
    p = sub.add_parser(
        "config", help="print a scenario with every default resolved (YAML)",
        description="Print a scenario as `agrinav sim` would run it: every parameter, with the scenario's values "
                    "and --set overrides applied and every other key at its default (YAML). Save it, edit it and "
                    "pass it back with `agrinav sim --scenario FILE`. Bad keys or values are refused naming the "
                    "key, as `sim` would.",
        epilog="Examples:\n  agrinav config > my_field.yaml\n  agrinav config --scenario curved --set seed=3\n"
               "  agrinav config --doc > docs/CONFIG.md",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="spec", help="shipped scenario name or a YAML file (default: spec; "
                                                      "see `agrinav scenarios`)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key, e.g. field.row_spacing_m=0.3 (repeatable; values are YAML)")
    p.add_argument("--doc", action="store_true", help="print the Markdown reference of every parameter "
                   "(docs/CONFIG.md) instead")
    p.set_defaults(func=cmd_config)


def cmd_scenarios(args) -> int:
    from agrinav.scenario import available_scenarios, load_scenario

    for name in available_scenarios():
        print(f"{name:16s} {load_scenario(name).description}")
    return 0


def cmd_config(args) -> int:
    import yaml

    from agrinav import config
    from agrinav.scenario import load_scenario

    if args.doc:
        from agrinav.configdoc import config_markdown

        print(config_markdown(), end="")
        return 0
    sc = load_scenario(args.scenario, args.overrides)
    sc.map_frame(simulator_in_process=True)  # what `agrinav sim` refuses beyond the keys' own checks
    print(yaml.safe_dump(config.to_dict(sc), sort_keys=False), end="")
    return 0


def _add_bench(sub) -> None:
    p = sub.add_parser("bench", help="run benchmarks and write their results into docs/",
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       description="Benchmarks (speed and accuracy targets). Results go to --out (default: docs/ "
                       "of the current directory) as JSON and Markdown, with the machine noted; every number "
                       "in the repository's docs/ comes from one of these.",
                       epilog="What each runs (wall time on the 2-core dev machine, with nothing else running):\n"
                       "  nav        every scenario x --seeds, and the NEES run (--nees-seeds): BENCH_NAVIGATION.md, "
                       "2-3.5 min at the defaults\n"
                       "  gaps       gaps of 1-8 m in the rows x 3 seeds, closed loop: BENCH_GAPS.md (ROWS.md), ~15 s\n"
                       "  rows       row detection on the real TerraSentia scans ($AGRINAV_DATA_DIR) and "
                       "simulated ones: bench_rows.json (ROWS.md), ~12 s\n"
                       "  ekf        the EKF's predict / update cost: bench_ekf.json (LOCALIZATION.md), ~7 s\n"
                       "  lidar      LiDAR odometry on simulated drives: BENCH_LIDAR_ODOMETRY.md, 12-20 s\n"
                       "  detection  the bundled detector's accuracy and speed (--model): BENCH_DETECTION.md, "
                       "~5 min\n"
                       "  spray      detector + rice veto on 200 synthetic frames (--model): BENCH_SPRAY.md, ~25 s\n"
                       "  dds        the spec run over live DDS in three processes (loopback): BENCH_DDS.md, "
                       "~1.5 min\n"
                       "  all        each of the above\n"
                       "Run it from the repository root to update its docs/, or give --out.")
    p.add_argument("what", choices=["nav", "gaps", "rows", "ekf", "lidar", "detection", "spray", "dds", "all"], help="which benchmark")
    p.add_argument("--out", default="docs", help="directory for the results (default: docs, relative to the current "
                                                 "directory)")
    p.add_argument("--seeds", type=int_at_least(1, "--seeds"), default=20,
                   help="nav only: seeds per navigation scenario (default 20)")
    p.add_argument("--nees-seeds", type=int_at_least(1, "--nees-seeds"), default=50,
                   help="nav only: seeds for the NEES consistency run (default 50)")
    p.add_argument("--quick", action="store_true", help="a small, fast version (for smoke tests)")
    p.add_argument("--model", default="bundled",
                   help="detector of the detection and spray benchmarks: 'bundled' (default), 'bundled-accurate', "
                        "a weights file (an .onnx only for the spray benchmark: the detection benchmark exports the weights "
                        "itself); write a model other than the default to its own --out")
    p.set_defaults(func=cmd_bench)


def cmd_bench(args) -> int:
    from agrinav.bench import runner

    return runner.run(args.what, out_dir=args.out, seeds=args.seeds, nees_seeds=args.nees_seeds, quick=args.quick,
                      model=args.model)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="agrinav", description="AgriNav: an autonomous paddy-field tractor - LiDAR row "
                                "following through GNSS outages, rice-vs-weed detection. Start with `agrinav sim` "
                                "(the closed-loop simulation and its report).", epilog=EPILOG)
    p.add_argument("--version", action="version", version=f"agrinav {__version__}")
    p.add_argument("--log-level", default=None, choices=["debug", "info", "warning", "error"],
                   help="log level on stderr (default: warning; for train, eval, detect, export and calibrate: "
                        "info, which shows their epoch summaries, drops and skips)")
    p.add_argument("--log-file", default=None, help="also write the log to this file")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    _add_sim(sub)
    _add_scenarios(sub)
    _add_bench(sub)
    from agrinav import replay, replay_rows

    replay.register(sub)
    replay_rows.register(sub)
    from agrinav import ddsjob

    ddsjob.register(sub)
    try:
        from agrinav.perception import cli as perception_cli
    except ImportError as e:  # perception extras missing: the navigation commands still work
        logging.getLogger("agrinav").debug("detection commands unavailable: %s", e)
    else:
        perception_cli.register(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _setup_logging(args.log_level or "warning", args.log_file)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except ConfigError as e:
        print(f"agrinav: error: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:
        from agrinav.runtime.dds import DdsError

        if not isinstance(e, DdsError):
            raise
        print(f"agrinav: error: {e}", file=sys.stderr)  # a DDS setup problem (a refused network configuration)
        return 2
    except KeyboardInterrupt:
        print("agrinav: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
