"""``agrinav bench dds``: the closed loop over live DDS against the same loop in one process.

Three processes, as on a tractor (docs/DDS.md): this one runs the simulator and camera (owning
``/clock``, paced at real time), one runs ``navigation`` (row detection, EKF, pure pursuit) and one
runs ``spraying`` (detector, boom), both with ``--use-sim-time``; every message crosses Cyclone DDS on
the loopback interface. The reference is the same scenario in the in-process executor. Both are scored
by the same :class:`~agrinav.ddsjob.TruthProbe` (cross-track error against the world's truth at 20 Hz
after the warm-up, distance, /cmd_vel count, rice plants sprayed, weeds hit), so the difference is
the transport: separate processes, real time, DDS serialization and delivery order.

Writes ``bench_dds.json`` and ``BENCH_DDS.md`` into ``out_dir``.
"""

from __future__ import annotations

import json
import logging
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

log = logging.getLogger("agrinav.bench.dds")

DOMAIN_ID = 201  # away from the default domain 0 of a user's ROS 2 graph


def reference_run(sc) -> dict:
    """The scenario in the in-process executor, scored by the DDS run's probe."""
    from agrinav.ddsjob import TruthProbe
    from agrinav.report.metrics import WARMUP_S
    from agrinav.runtime.executor import Executor
    from agrinav.stack import build_nodes

    nodes = build_nodes(sc, ["sim", "stack"])
    ex = Executor()
    for n in nodes.values():
        ex.add_node(n)
    probe = TruthProbe(ex, nodes["simulator"].world, camera=nodes.get("camera"))
    wall0 = time.perf_counter()
    ex.run_until(sc.duration_s)
    wall = time.perf_counter() - wall0
    return {"truth": probe.summary(WARMUP_S, sc), "wall_s": wall, "real_time_factor": sc.duration_s / wall,
            "stop_reasons": dict(nodes["centerline"].stop_reasons), "messages_published": dict(ex.message_counts)}


def _node_process(group: str, scenario: str, overrides: list[str], duration_s: float, out: Path,
                  log_path: Path) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "agrinav.cli", "dds", "run", group, "--use-sim-time", "--scenario", scenario,
           "--domain-id", str(DOMAIN_ID), "--duration", f"{duration_s:.3f}",
           "--wall-timeout", f"{3 * duration_s + 120:.0f}", "--out", str(out)]
    for o in overrides:
        cmd += ["--set", o]
    log.info("starting %s", " ".join(cmd))
    with open(log_path, "w") as f:  # a file, not a pipe: a chatty child must never block on a full pipe
        return subprocess.Popen(cmd, stdout=f, stderr=subprocess.STDOUT, text=True)


def dds_run(sc, scenario: str, overrides: list[str], workdir: Path) -> dict:
    """Simulator here, navigation and spraying in two other processes, all on DDS domain DOMAIN_ID."""
    from agrinav.ddsjob import run_nodes

    groups = ["navigation"] + (["spraying"] if sc.detection.enabled else [])
    # the node processes stop one control period before the simulator, so that they never wait for a
    # /clock that will not come
    procs = {g: _node_process(g, scenario, overrides, sc.duration_s - 0.1, workdir / f"{g}.json",
                              workdir / f"{g}.log") for g in groups}
    wait_for = ["/scan", "/cmd_vel"] + (["/camera/image", "/spray/command"] if sc.detection.enabled else [])
    try:
        sim = run_nodes(sc, ["sim"], domain_id=DOMAIN_ID, duration_s=sc.duration_s, wait_for=wait_for,
                        wait_timeout_s=120.0, wall_timeout_s=3 * sc.duration_s + 120)
        for p in procs.values():
            try:
                p.wait(timeout=60)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
    finally:
        for p in procs.values():
            if p.poll() is None:
                p.kill()
    out = {"sim": sim, "processes": {}}
    logs = {g: (workdir / f"{g}.log").read_text(errors="replace") for g in procs}
    for g, p in procs.items():
        path = workdir / f"{g}.json"
        out["processes"][g] = json.loads(path.read_text()) if path.is_file() else {"failed": True,
                                                                                     "log_tail": logs[g][-2000:]}
        out["processes"][g]["returncode"] = p.returncode
        out["processes"][g]["warnings"] = warning_kinds(logs[g])
    return out


def warning_kinds(log_text: str) -> dict[str, int]:
    """Count a process's WARNING / ERROR lines by message with the numbers blanked ("stale by # s")."""
    import re

    kinds: dict[str, int] = {}
    for ln in log_text.splitlines():
        level = next((lv for lv in (" WARNING ", " ERROR ", " CRITICAL ") if lv in ln), None)
        if level is not None:
            msg = level.strip() + " " + ln.split(level, 1)[1]
            key = re.sub(r"-?\d+(\.\d+)?(e-?\d+)?", "#", msg)[:160]
            kinds[key] = kinds.get(key, 0) + 1
    return dict(sorted(kinds.items(), key=lambda kv: -kv[1]))


def bench_dds(scenario: str = "spec", overrides: list[str] | None = None, quick: bool = False) -> dict:
    from agrinav.scenario import load_scenario
    from agrinav.machine import machine_description

    overrides = list(overrides or [])
    if quick:
        overrides += ["duration_s=20", "gnss.outages=[[8, 14]]"]
    sc = load_scenario(scenario, overrides)
    t0 = time.perf_counter()
    ref = reference_run(sc)
    with tempfile.TemporaryDirectory(prefix="agrinav-bench-dds-") as tmp:
        live = dds_run(sc, scenario, overrides, Path(tmp))
    return {"machine": machine_description(), "scenario": scenario, "overrides": overrides,
            "duration_s": sc.duration_s, "domain_id": DOMAIN_ID, "in_process": ref, "dds": live,
            "bench_s": time.perf_counter() - t0}


_ROWS = [("cross_track_rms_m", "cross-track RMS (cm)", 100.0), ("cross_track_max_m", "cross-track max (cm)", 100.0),
         ("distance_travelled_m", "distance travelled (m)", 1.0), ("stopped_fraction", "stopped fraction", 1.0),
         ("cmd_vel_received", "/cmd_vel received", 1.0), ("rows_messages_received", "/crop_row_state received", 1.0),
         ("scan_to_rows_delay_ms_median", "scan -> /crop_row_state, median (ms wall)", 1.0),
         ("scan_to_rows_delay_ms_p95", "scan -> /crop_row_state, p95 (ms wall)", 1.0)]
_SPRAY = [("rice_plants_seen", "rice plants seen"), ("rice_plants_sprayed", "rice plants sprayed"),
          ("weeds_under_boom", "weeds under the boom"), ("weeds_sprayed", "weeds sprayed"),
          ("commands", "boom commands"), ("frames", "camera frames")]


def _outcomes(spray: dict) -> str:
    """A run's ``weed_outcomes`` for one table cell, most frequent first ("n/a" without them)."""
    from agrinav.report.spray import outcome_counts

    oc = spray.get("weed_outcomes")
    return outcome_counts(oc) if oc else "n/a"


def _fmt(v, scale: float = 1.0) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    if isinstance(v, int) and scale == 1.0:
        return str(v)
    return f"{v * scale:.3g}" if abs(v * scale) < 100 else f"{v * scale:.1f}"


def markdown(r: dict) -> str:
    ref, live = r["in_process"]["truth"], r["dds"]["sim"].get("truth", {})
    lines = [
        "# Benchmark: the closed loop over live DDS",
        "",
        f"Generated by `agrinav bench dds` on {r['machine']} (scenario `{r['scenario']}`, "
        f"{r['duration_s']:.0f} s simulated{', overrides ' + ', '.join(r['overrides']) if r['overrides'] else ''}; "
        f"bench took {r['bench_s']:.0f} s). Three processes on DDS domain {r['domain_id']}, loopback only: "
        "simulator + camera (owns `/clock`, real time), `navigation`, `spraying` (both `--use-sim-time`). "
        "Reference: the same scenario in the in-process executor. Both scored by the same truth probe "
        "(`agrinav.ddsjob.TruthProbe`; cross-track after the 10 s warm-up). See docs/DDS.md.",
        "",
        "| quantity | in-process | DDS, 3 processes |",
        "|---|---:|---:|",
    ]
    for key, label, scale in _ROWS:
        lines.append(f"| {label} | {_fmt(ref.get(key), scale)} | {_fmt(live.get(key), scale)} |")
    if "spray" in ref or "spray" in live:
        rs, ls = ref.get("spray", {}), live.get("spray", {})
        for key, label in _SPRAY:
            lines.append(f"| {label} | {_fmt(rs.get(key))} | {_fmt(ls.get(key))} |")
        if rs.get("weed_outcomes") or ls.get("weed_outcomes"):  # why each unsprayed weed was not (METRICS.md)
            lines.append(f"| weed outcomes (`spray.weed_outcomes`) | {_outcomes(rs)} | {_outcomes(ls)} |")
    lines.append(f"| wall time (s) | {r['in_process']['wall_s']:.1f} | {r['dds']['sim'].get('wall_s', math.nan):.1f} |")
    from agrinav.report.metrics import stop_reasons_text

    lines += ["", "Processes:", ""]
    for g, p in r["dds"]["processes"].items():
        if p.get("failed"):
            lines.append(f"- `{g}`: FAILED (exit {p['returncode']}); log tail: `{p['log_tail'][-300:]}`")
            continue
        pub = sum(p.get("messages_published", {}).values())
        stops = f"{stop_reasons_text(p['stop_reasons'])}; " if "stop_reasons" in p else ""
        lines.append(f"- `{g}`: exit {p['returncode']}, published {pub} messages, received "
                     f"{p['stats']['received']} ({p['stats']['bad']} malformed, {p['stats'].get('callback_errors', 0)} callback "
                     f"errors); {stops}{sum(p['warnings'].values())} warnings or errors logged")
        for msg, n in list(p["warnings"].items())[:5]:
            lines.append(f"  - {n} x `{msg}`")
    sim = r["dds"]["sim"]
    lines.append(f"- simulator: published {sum(sim['messages_published'].values())} messages, received "
                 f"{sim['stats']['received']}, unmatched at start: {sim['unmatched_at_start'] or 'none'}")
    lines.append("")
    return "\n".join(lines)


def write(r: dict, out_dir: str | Path) -> None:
    from agrinav.simjob import _json_safe

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    (out / "bench_dds.json").write_text(json.dumps(_json_safe(r), indent=1, sort_keys=True, default=str) + "\n")
    (out / "BENCH_DDS.md").write_text(markdown(r))
