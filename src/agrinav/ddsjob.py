"""``agrinav dds run``: run part of the node graph on a live DDS domain (ROS 2 naming).

A process runs the nodes it is given (:mod:`agrinav.stack`), bound to a
:class:`~agrinav.runtime.dds.DdsTransport`; the rest of the graph is other processes, or ROS 2 nodes.
Typical split (docs/DDS.md)::

    agrinav dds run sim   --duration 60     # simulator (+ camera): owns /clock, paced at real time
    agrinav dds run stack --use-sim-time    # row detection, EKF, pure pursuit, detector, boom

On a tractor the simulator is replaced by the sensor drivers, and ``stack`` runs on the wall clock.

The simulator process also scores the run against its world's truth (:func:`truth_summary`): cross-track
error of the vehicle (sampled at 10 Hz of simulated time, after the metrics' warm-up), distance, speed,
and the wall-clock delay from a LiDAR scan (as this process's own reader sees it) to the arrival of the
``/crop_row_state`` computed from it (DDS both ways plus row detection).
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np

log = logging.getLogger("agrinav.dds")


class TruthProbe:
    """Samples the simulated world's truth and the graph's replies in the simulator's process.

    Works on any transport with ``now``, ``add_timer`` and ``tap`` (the in-process executor too, so a
    DDS run and an in-process run are scored by the same code). ``camera``: the simulated camera node,
    to score the boom's commands against the plants it saw (:func:`agrinav.report.spray.spray_metrics`).
    """

    def __init__(self, transport, world, rate_hz: float = 20.0, camera=None):
        from agrinav.msgs import topics

        self.world = world
        self.tr = transport
        self.camera = camera
        self.s: dict[str, list] = {k: [] for k in ("t", "x", "y", "yaw", "xte", "v", "spray.t", "spray.open",
                                                      "spray.reason")}
        self.rows_delay: list[float] = []
        self.cmd_count = 0
        self.rows_count = 0
        self._scan_wall: dict[float, float] = {}  # scan stamp -> wall time this process saw the scan
        transport.add_timer(1.0 / rate_hz, self._sample)
        transport.tap(topics.SCAN, self._on_scan)
        transport.tap(topics.CROP_ROW_STATE, self._on_rows)
        transport.tap(topics.CMD_VEL, self._on_cmd)
        if camera is not None:
            transport.tap(topics.SPRAY_COMMAND, self._on_spray)

    def _sample(self) -> None:
        t = self.tr.now()
        veh = self.world.vehicle
        veh.advance(t)
        off, _ = self.world.corridor_error(t)
        for k, v in (("t", t), ("x", veh.x), ("y", veh.y), ("yaw", veh.yaw), ("xte", off), ("v", veh.ground_speed)):
            self.s[k].append(v)

    def _on_scan(self, msg) -> None:
        self._scan_wall[round(msg.header.stamp, 6)] = time.perf_counter()
        if len(self._scan_wall) > 200:
            self._scan_wall.pop(next(iter(self._scan_wall)))

    def _on_rows(self, msg) -> None:
        self.rows_count += 1
        t_scan = self._scan_wall.pop(round(msg.header.stamp, 6), None)
        if t_scan is not None:  # wall time from the scan to the row state computed from it
            self.rows_delay.append(time.perf_counter() - t_scan)

    def _on_cmd(self, msg) -> None:
        self.cmd_count += 1

    def _on_spray(self, msg) -> None:
        from agrinav.nodes.spray import reason_codes

        self.s["spray.t"].append(msg.header.stamp)
        self.s["spray.open"].append([float(o) for o in msg.nozzle_open])
        self.s["spray.reason"].append(reason_codes(msg))

    def summary(self, warmup_s: float, sc=None) -> dict:
        t, x, y, xte, v = (np.asarray(self.s[k], float) for k in ("t", "x", "y", "xte", "v"))
        m = t >= warmup_s
        d = np.asarray(self.rows_delay, float)
        out = {
            "cross_track_rms_m": float(np.sqrt(np.mean(xte[m] ** 2))) if m.any() else math.nan,
            "cross_track_max_m": float(np.max(np.abs(xte[m]))) if m.any() else math.nan,
            "speed_mean_mps": float(np.mean(v[m])) if m.any() else math.nan,
            "stopped_fraction": float(np.mean(np.abs(v[m]) < 1e-6)) if m.any() else math.nan,
            "distance_travelled_m": float(np.sum(np.hypot(np.diff(x), np.diff(y)))) if len(t) > 1 else 0.0,
            "cmd_vel_received": int(self.cmd_count),
            "rows_messages_received": int(self.rows_count),
            "scan_to_rows_delay_ms_median": float(np.median(d) * 1e3) if len(d) else math.nan,
            "scan_to_rows_delay_ms_p95": float(np.percentile(d, 95) * 1e3) if len(d) else math.nan,
        }
        if self.camera is not None and sc is not None and len(t) > 1:
            out["spray"] = self.spray_summary(sc)
        return out

    def spray_summary(self, sc) -> dict:
        """Rice plants sprayed, weeds hit: the boom's commands against the truth the camera saw."""
        from agrinav.report.spray import plant_footprints, spray_metrics

        t, x, y = (np.asarray(self.s[k], float) for k in ("t", "x", "y"))
        yaw = np.angle(np.exp(1j * np.asarray(self.s["yaw"], float)))
        fps = plant_footprints(self.camera.truth, sc.camera, t, x, y, yaw)
        series = {"pose.t": t, "truth.x": x, "truth.y": y, "truth.yaw": yaw,
                  "spray.t": np.asarray(self.s["spray.t"], float),
                  "spray.open": np.asarray(self.s["spray.open"], float),
                  "spray.reason": np.asarray(self.s["spray.reason"], float)}
        m = spray_metrics(series, fps, sc.spray.boom)
        m["frames"] = int(self.camera.frame)
        return m


def wait_for_peers(transport, topics: list[str], timeout_s: float, cancelled=None) -> list[str]:
    """Wait (wall time) until every topic has a matched peer, or ``cancelled()`` is true (a SIGTERM);
    -> the topics still unmatched."""
    end = time.monotonic() + timeout_s
    missing = list(topics)
    while missing and time.monotonic() < end and not (cancelled is not None and cancelled()):
        missing = [t for t in topics if transport.matched(t) == 0]
        if missing:
            time.sleep(0.05)
    return missing


@contextlib.contextmanager
def sigterm_stops(transport, what: str):
    """While inside: SIGTERM (``timeout``, systemd, ``docker stop``) stops ``transport``'s spin as Ctrl-C does,
    so the run still writes its summary and outputs. Yields a list that holds the signal once one came.
    Only in the main thread (where Python handles signals); elsewhere nothing is installed."""
    import signal
    import threading

    got: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield got
        return

    def handler(signum, _frame) -> None:
        got.append(signum)
        log.warning("SIGTERM: stopping %s (its summary and outputs are still written)", what)
        transport.stop()

    previous = signal.signal(signal.SIGTERM, handler)
    try:
        yield got
    finally:
        signal.signal(signal.SIGTERM, previous)


def run_nodes(sc, names, domain_id: int = 0, clock: str | None = None, rate: float = 1.0,
              duration_s: float | None = None, wall_timeout_s: float | None = None,
              remap: dict | None = None, wait_for: list[str] | None = None, wait_timeout_s: float = 30.0,
              out: str | Path | None = None, config: str | None = None, node_namespace: str = "/",
              clock_quiet_s: float | None = None) -> dict:
    """Run nodes ``names`` of scenario ``sc`` on DDS domain ``domain_id`` -> a summary dict.

    ``clock``: "sim" when the simulator runs here (default then), "ros" (``--use-sim-time``) or "wall"
    (default otherwise). ``wait_for``: topics that must have a matched peer before the clock starts
    (the simulator waits for its consumers so that a run does not begin before the stack listens).
    ``out``: write the summary as JSON there. ``node_namespace``: the ROS namespace the nodes announce
    (``ros2 node list``); our topic names are absolute, so it does not change them (remap those).
    ``clock_quiet_s``: see :class:`~agrinav.runtime.dds.DdsTransport` (default: its default).
    """
    from agrinav.runtime.dds import CLOCK_QUIET_S, DdsTransport
    from agrinav.stack import build_nodes

    nodes = build_nodes(sc, names)
    has_sim = "simulator" in nodes
    clock = clock or ("sim" if has_sim else "wall")
    tr = DdsTransport(domain_id=domain_id, clock=clock, rate=rate, remap=remap, config=config,
                      node_namespace=node_namespace,
                      clock_quiet_s=CLOCK_QUIET_S if clock_quiet_s is None else clock_quiet_s)
    summary: dict = {"nodes": list(nodes), "domain_id": domain_id, "clock": clock, "rate": rate,
                     "network": tr.config_source}
    with contextlib.ExitStack() as stack:
        stack.callback(tr.close)
        term = stack.enter_context(sigterm_stops(tr, "the run"))
        _run(tr, sc, nodes, summary, term, duration_s, wall_timeout_s, wait_for, wait_timeout_s)
    if out is not None:
        p = Path(out)
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(summary, indent=2, sort_keys=True, default=float) + "\n")
    return summary


def _run(tr, sc, nodes, summary, term, duration_s, wall_timeout_s, wait_for, wait_timeout_s) -> None:
    """run_nodes' body: attach the nodes, wait for peers, spin, and fill ``summary``."""
    has_sim = "simulator" in nodes
    for n in nodes.values():
        tr.add_node(n)  # attach, create its writers now (peers match before the first message), announce it
    probe = TruthProbe(tr, nodes["simulator"].world, camera=nodes.get("camera")) if has_sim else None
    unused = tr.unused_remaps()
    if unused:
        from agrinav.config import ConfigError

        raise ConfigError("--remap", f"{unused[0]!r} is not a topic of {', '.join(nodes)} (they use: "
                                     f"{', '.join(tr.used_topics())}); the left side is our topic name")
    missing = []
    if wait_for:
        log.info("waiting up to %.0f s for peers on %s", wait_timeout_s, ", ".join(wait_for))
        missing = wait_for_peers(tr, wait_for, wait_timeout_s, cancelled=lambda: bool(term))
        if missing and not term:
            hint = (" (the spraying process reads it: `agrinav dds run spraying`; for navigation only, run the "
                    "simulator with --set detection.enabled=false)" if "/camera/image" in missing else "")
            log.warning("no peer on %s after %.0f s: starting anyway%s", ", ".join(missing), wait_timeout_s, hint)
    summary["unmatched_at_start"] = missing
    tr.reset_clock()  # simulated time starts now, not when the process started
    wall0 = time.perf_counter()
    log.info("running %s%s; Ctrl-C or SIGTERM stops it", ", ".join(nodes),
             f" for {duration_s:g} s of the {tr.clock} clock" if duration_s is not None else "")
    try:
        tr.spin(duration_s=duration_s, wall_timeout_s=wall_timeout_s)
    except KeyboardInterrupt:
        log.info("interrupted")
    if term:
        summary["stopped_by"] = "SIGTERM"
    wall = time.perf_counter() - wall0
    summary["wall_s"] = wall
    summary["messages_published"] = dict(tr.message_counts)
    summary["stats"] = dict(tr.stats)
    if probe is not None:
        from agrinav.report.metrics import WARMUP_S

        summary["sim_time_s"] = tr.now() - tr.t0
        summary["real_time_factor"] = summary["sim_time_s"] / wall if wall > 0 else math.nan
        summary["truth"] = probe.summary(WARMUP_S, sc)
    if "row_detection" in nodes:
        rd = nodes["row_detection"]
        summary["rows_resets"] = rd.resets
        summary["rows_lost_reason"] = rd.corridor_lost_text()  # why the corridor is lost at the end ("" if not)
    if "centerline" in nodes:
        cl = nodes["centerline"]
        summary["stop_reasons"] = dict(cl.stop_reasons)
        summary["status_changes"] = [{"t_s": t, "state": s, "reason": r} for t, s, r in cl.status_log]
        st = cl.status
        if st is not None:
            from agrinav.msgs import NavigationStatus

            summary["navigation_status"] = {"state": NavigationStatus.NAMES[st.state], "reason": st.reason,
                                            "since_s": st.since, "for_s": max(0.0, tr.now() - st.since),
                                            "stop_episodes": st.stop_episodes}
    if "spray" in nodes:
        summary["spray_commands"] = tr.message_counts.get("/spray/command", 0)


# ------------------------------------------------------------------------------------------------ CLI


def _remaps(items: list[str], option: str = "--remap") -> dict[str, str]:
    from agrinav.config import ConfigError

    out = {}
    for it in items:
        a, sep, b = it.partition(":=")
        if not sep or not a.startswith("/") or not b.startswith("/"):
            example = "/scan:=/lidar/scan" if option == "--remap" else "/imu/data:=/imu"
            form = "/ours:=/theirs" if option == "--remap" else "/bag:=/ours"
            raise ConfigError(option, f"{it!r} must look like {form} (e.g. {example})")
        out[a] = b
    return out


def echo(topic: str, domain_id: int = 0, count: int = 0, timeout_s: float | None = None, msg_type=None,
         printer=print, config: str | None = None) -> int:
    """Print messages of ``topic`` (one line each) -> how many were printed."""
    from agrinav.runtime.dds import DdsTransport

    seen = [0]

    def show(msg) -> None:
        seen[0] += 1
        printer(_one_line(topic, msg))

    with DdsTransport(domain_id=domain_id, config=config) as tr:
        tr.subscribe(topic, show, msg_type)
        tr.spin(until=(lambda: count > 0 and seen[0] >= count), wall_timeout_s=timeout_s)
    return seen[0]


def reset_rows(domain_id: int = 0, timeout_s: float = 10.0, config: str | None = None,
               status_wait_s: float = 1.5) -> tuple[int, bool, Any]:
    """Publish one ``/rows/reset`` (std_msgs/Empty) once a reader of it has matched, and wait (up to
    ``timeout_s`` in all) until the readers acknowledge it -> (the readers it went to, whether all of them
    acknowledged it, the row follower's latest ``/navigation/status`` ``status_wait_s`` after it, or None
    when none came); (0, False, None): none matched, nothing was sent. Every row detection node that reads
    it forgets its corridor (docs/ROWS.md); any other reader of the topic (``dds echo``, a recorder)
    counts as a reader too, which is why the follower's status is reported."""
    from agrinav.config import ConfigError
    from agrinav.msgs import Empty
    from agrinav.msgs.topics import NAVIGATION_STATUS, ROWS_RESET
    from agrinav.runtime.dds import DdsTransport

    if not (math.isfinite(timeout_s) and timeout_s > 0):
        raise ConfigError("--timeout", f"{timeout_s!r} must be a finite number of seconds > 0")
    end = time.monotonic() + timeout_s
    status: list = []
    with DdsTransport(domain_id=domain_id, config=config) as tr:
        tr.advertise(ROWS_RESET, Empty)
        tr.subscribe(NAVIGATION_STATUS, status.append)
        if wait_for_peers(tr, [ROWS_RESET], timeout_s):
            return 0, False, None
        time.sleep(min(0.2, max(0.0, end - time.monotonic())))  # let every reader of the graph match
        readers = tr.matched(ROWS_RESET)
        tr.publish(ROWS_RESET, Empty())
        acked = tr.wait_for_acks(ROWS_RESET, max(0.1, end - time.monotonic()))
        tr.spin(wall_timeout_s=status_wait_s)  # what the row follower says after it
    return readers, acked, (status[-1] if status else None)


def record(topics_: list[str], out: str | Path, domain_id: int = 0, duration_s: float | None = None,
           wall_timeout_s: float | None = None, use_sim_time: bool = False, storage: str = "mcap",
           config: str | None = None, clock_quiet_s: float | None = None) -> dict:
    """Record ``topics_`` from a live DDS domain into a ROS 2 bag at ``out`` -> message counts per topic.

    Receive times are this process's clock (``use_sim_time``: the graph's ``/clock``); header stamps are
    kept as sent. Replay the bag with ``agrinav replay`` (``ros2 bag play``: not tried).
    """
    from agrinav.config import ConfigError
    from agrinav.msgs.topics import TOPICS
    from agrinav.runtime.bag import BagRecorder
    from agrinav.runtime.dds import CLOCK_QUIET_S, DdsTransport

    unknown = [t for t in topics_ if t not in TOPICS]
    if unknown:
        raise ConfigError("topics", f"unknown topic {unknown[0]!r} (known: {', '.join(sorted(TOPICS))})")
    if Path(out).exists():
        raise ConfigError("--out", f"{out} already exists: the bag directory must be new")
    with DdsTransport(domain_id=domain_id, clock="ros" if use_sim_time else "wall", config=config,
                      clock_quiet_s=CLOCK_QUIET_S if clock_quiet_s is None else clock_quiet_s) as tr, \
            sigterm_stops(tr, "the recording"):
        rec = BagRecorder(tr, out, topics_, storage=storage)
        try:
            tr.spin(duration_s=duration_s, wall_timeout_s=wall_timeout_s)
        except KeyboardInterrupt:
            log.info("interrupted")
        finally:
            rec.close()
    return dict(rec.counts)


def play(bag, topic_map: dict[str, str] | None = None, domain_id: int = 0, rate: float = 1.0,
         start_s: float | None = None, end_s: float | None = None, wait_for: list[str] | None = None,
         wait_timeout_s: float = 30.0, config: str | None = None) -> dict:
    """Play a ROS 1 / ROS 2 bag onto a live DDS domain in recorded time, with ``/clock``.

    Like ``agrinav replay`` (and unlike ``ros2 bag play``, which paces by receive time), messages are
    delivered at their header stamps, which are kept; ``/clock`` follows them at ``rate`` x real time.
    ``start_s`` / ``end_s`` select by receive time after the bag's first message.

    ``topic_map``: bag topic -> our topic (default: every topic of a known type under its own name);
    messages go through the same converters as ``agrinav replay``. ``wait_for``: our topics that need
    a matched reader before playing starts. -> the player's ``stats`` plus ``wall_s``.
    """
    from agrinav.config import ConfigError
    from agrinav.msgs.topics import TOPICS
    from agrinav.runtime.bag import CONVERTS_TO, BagPlayer, _normalize_type, check_mapping
    from agrinav.runtime.dds import DdsTransport
    from agrinav.runtime.executor import Executor

    bag_topics = BagPlayer(bag).topics()
    if topic_map:
        for src in topic_map:
            if src not in bag_topics:
                raise ConfigError("--map", f"{src}:={topic_map[src]}: {src} is not in the bag (its topics: "
                                           f"{', '.join(sorted(bag_topics)) or 'none'}); the left side is the bag's")
        check_mapping(topic_map, bag_topics, "--map", sep=":=")
    else:  # every topic of a known type under its own name: one named like ours must carry our type
        check_mapping({t: t for t, (mt, _n) in bag_topics.items() if t in TOPICS and _normalize_type(mt) in CONVERTS_TO},
                      bag_topics, "--map", sep=":=")
    # time base: the player's own (its first delivery time, from header stamps as in `agrinav replay`);
    # a dry start on a throwaway executor finds it, so the live player runs with offset 0 (stamps kept)
    probe = BagPlayer(bag, topic_map, start_s=start_s, end_s=end_s)
    probe.play(Executor())
    t0 = probe.t0 if probe.t0 is not None else 0.0
    probe.close()
    player = BagPlayer(bag, topic_map, start_s=start_s, end_s=end_s, t0=t0)
    with DdsTransport(domain_id=domain_id, clock="sim", rate=rate, t0=t0, config=config) as tr, \
            sigterm_stops(tr, "the playback") as term:
        mapped = set(topic_map.values()) if topic_map else set(bag_topics)
        for t in (mapped | set(wait_for or [])) & set(TOPICS):  # writers first, so readers match before data
            tr.advertise(t, TOPICS[t])
        if wait_for:
            missing = wait_for_peers(tr, list(wait_for), wait_timeout_s, cancelled=lambda: bool(term))
            if missing and not term:
                log.warning("no reader on %s after %.0f s: playing anyway", ", ".join(missing), wait_timeout_s)
        out = _GuardedPublisher(tr)
        player.play(out)
        tr.reset_clock()  # after opening the bag: that time is not played off as a burst
        wall0 = time.perf_counter()
        try:
            tr.spin(until=lambda: player.done or out.error is not None or tr.stats.get("callback_errors", 0) > 0)
        except KeyboardInterrupt:
            log.info("interrupted")
        finally:
            player.close()
        if player.error is not None:
            raise player.error
        if out.error is not None:
            raise ConfigError("--map", f"playback stopped: {out.error}")
        if tr.stats.get("callback_errors", 0):
            raise ConfigError("--map", "playback stopped: a message could not be published (see the log above)")
        return {**player.stats, "wall_s": time.perf_counter() - wall0, "published": dict(tr.message_counts)}


class _GuardedPublisher:
    """The transport as :func:`play`'s player sees it (``now``, ``schedule``, ``publish``): a message that
    cannot be published stops the playback, its cause kept in ``error`` for the one-line error."""

    def __init__(self, transport):
        self.tr = transport
        self.error: str | None = None

    def now(self) -> float:
        return self.tr.now()

    def schedule(self, t: float, callback) -> None:
        self.tr.schedule(t, callback)

    def publish(self, topic: str, msg) -> None:
        if self.error is not None:
            return
        try:
            self.tr.publish(topic, msg)
        except Exception as e:  # noqa: BLE001 - reported as one line by play()
            self.error = f"{type(msg).__name__} onto {topic}: {e}"
            self.tr.stop()


def _one_line(topic: str, msg) -> str:
    import dataclasses

    def field(v, name, depth):
        x = getattr(v, name)
        names = getattr(type(v), "NAMES", None)  # an enumerated state (NavigationStatus.state, GnssStatus.status)
        if names and name in ("state", "status") and isinstance(x, int) and 0 <= x < len(names):
            return f"{names[x]} ({x})"
        return short(x, depth + 1)

    def short(v, depth=0):
        if dataclasses.is_dataclass(v):
            if depth >= 2:
                return type(v).__name__
            return "{" + ", ".join(f"{f.name}: {field(v, f.name, depth)}" for f in dataclasses.fields(v)) + "}"
        if isinstance(v, np.ndarray):
            return f"array{list(v.shape)}"
        if isinstance(v, (list, tuple)):
            return f"[{len(v)} items]"
        if isinstance(v, float):
            return f"{v:.6g}"
        return repr(v)

    return f"{topic} {type(msg).__name__} {short(msg)}"


def _default_domain() -> str:
    """$ROS_DOMAIN_ID, else "0": a string, so that argparse checks it with --domain-id's type as it would a
    value given on the command line (an out-of-range or non-numeric variable is refused, not taken as 0)."""
    import os

    return os.environ.get("ROS_DOMAIN_ID", "").strip() or "0"


CLOCK_QUIET_HELP = ("with --use-sim-time: when no /clock has come for S wall seconds (default 3), end a run with "
                    "--duration (the clock's owner stopped), or without one say so once and wait; inf: never "
                    "(e.g. for a bag player you pause)")


def register(sub) -> None:
    import argparse

    from agrinav.config import int_at_least, seconds_above_zero

    # argparse types: each refuses a value that cannot work, naming the option
    _SECONDS, _SECONDS_OR_INF = seconds_above_zero(), seconds_above_zero(allow_inf=True)
    from agrinav.runtime.dds import MAX_DOMAIN_ID

    _DOMAIN_ID = int_at_least(0, "a DDS domain id (--domain-id, default $ROS_DOMAIN_ID)", hi=MAX_DOMAIN_ID)
    _COUNT = int_at_least(0)

    p = sub.add_parser("dds", help="live DDS with ROS 2 naming: run nodes, echo, record or play a bag",
                       description="Live Cyclone DDS transport with ROS 2 naming (rt/<topic>, "
                       "pkg::msg::dds_::Type_, CDR): AgriNav nodes join a ROS 2 graph (rmw_cyclonedds_cpp). "
                       "Loopback only unless CYCLONEDDS_URI configures a network (docs/DDS.md).")
    dsub = p.add_subparsers(dest="dds_command", metavar="SUBCOMMAND")
    r = dsub.add_parser("run", help="run nodes of the graph in this process",
                        description="Run nodes (or groups) of the AgriNav graph on DDS, parameters from a "
                        "scenario. Nodes: simulator, camera, row_detection, localization, centerline, "
                        "weed_detection, spray (or the ROS node names they announce: lidar_row_detection, "
                        "ekf_localization, row_centerline, spray_boom). Groups: sim, navigation, spraying, stack. A process that runs "
                        "the simulator owns simulated time (/clock); run the others with --use-sim-time.",
                        epilog="Examples (two terminals):\n  agrinav dds run sim --duration 60 --out out/dds/sim.json\n"
                        "  agrinav dds run stack --use-sim-time --duration 60\n"
                        "On the tractor (ROS 2 drivers; your network in a Cyclone XML file, docs/DDS.md):\n"
                        "  CYCLONEDDS_URI=file://$PWD/tractor_dds.xml agrinav dds run navigation \\\n"
                        "      --remap /imu:=/imu/data --remap /odom:=/diff_drive_controller/odom\n"
                        "(--remap /OURS:=/THEIRS; the tractor's parameters: docs/DDS.md, 'On the tractor')",
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    r.add_argument("nodes", nargs="+", help="node or group names")
    r.add_argument("--scenario", default="spec", help="scenario giving every node's parameters (default: spec)")
    r.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scenario key (repeatable), e.g. detection.enabled=false")
    r.add_argument("--domain-id", type=_DOMAIN_ID, default=_default_domain(), help="DDS domain (default: "
                   "$ROS_DOMAIN_ID, else 0)")
    r.add_argument("--use-sim-time", action="store_true", help="take time from /clock (as ROS 2 use_sim_time)")
    r.add_argument("--clock-quiet", type=_SECONDS_OR_INF, default=None, metavar="S",
                   help=CLOCK_QUIET_HELP)
    r.add_argument("--namespace", default="/", metavar="/NS", help="ROS namespace of the nodes in `ros2 node list` "
                   "(default /); topic names are absolute and stay as they are (use --remap)")
    r.add_argument("--rate", type=float, default=1.0, help="simulator only: simulated seconds per wall second "
                   "(default 1.0; 0 = as fast as possible, only sensible with everything in one process)")
    r.add_argument("--duration", type=_SECONDS, default=None, help="stop after this many seconds of the node "
                   "clock (default: the scenario's duration_s when the simulator runs here, else until Ctrl-C)")
    r.add_argument("--wall-timeout", type=_SECONDS, default=None, help="stop after this many wall seconds")
    r.add_argument("--remap", action="append", default=[], metavar="/OURS:=/THEIRS",
                   help="use another graph topic for one of ours (repeatable)")
    r.add_argument("--wait-for", default=None, metavar="TOPIC,...",
                   help="topics that need a matched peer before the clock starts (default with the simulator: "
                   "/scan,/cmd_vel, and /camera/image when the camera runs here; none otherwise)")
    r.add_argument("--wait-timeout", type=float, default=30.0, help="seconds to wait for those peers (default 30)")
    r.add_argument("--out", default=None, help="write the run summary (JSON) here")
    r.set_defaults(func=cmd_run)
    e = dsub.add_parser("echo", help="print the messages of one topic",
                        description="Print each message of TOPIC on one line (AgriNav topics: see "
                        "agrinav/msgs/topics.py).")
    e.add_argument("topic")
    e.add_argument("--domain-id", type=_DOMAIN_ID, default=_default_domain(), help="DDS domain (default: "
                   "$ROS_DOMAIN_ID, else 0)")
    e.add_argument("--count", type=_COUNT, default=0, help="stop after this many messages (default: never)")
    e.add_argument("--timeout", type=_SECONDS, default=None, help="stop after this many wall seconds")
    e.add_argument("--type", default=None, metavar="ROS_TYPE",
                   help="the message type of a topic that is not ours, e.g. sensor_msgs/msg/Imu for a "
                        "driver's /imu/data (default: the type of our topic TOPIC)")
    e.set_defaults(func=cmd_echo)
    b = dsub.add_parser("record", help="record topics of a live graph into a ROS 2 bag (MCAP)",
                        description="Record AgriNav topics from the DDS domain into a ROS 2 bag (MCAP, written "
                        "with rosbags). `agrinav replay` runs the localization on its /imu, /odom and /fix; `agrinav "
                        "dds play` puts any of its topics back on a graph; in Python, rosbags' AnyReader with "
                        "agrinav.runtime.bag.typestore() and from_ros reads every message (`ros2 bag play` of "
                        "these bags: not tried, no ROS 2 here). A driver's own topics: record them with "
                        "`ros2 bag record`.",
                        epilog="Example: agrinav dds record /scan /imu /odom /fix /cmd_vel --out runs/field1 "
                        "--duration 120", formatter_class=argparse.RawDescriptionHelpFormatter)
    b.add_argument("topics", nargs="+", help="topics to record (see agrinav/msgs/topics.py)")
    b.add_argument("--out", required=True, help="bag directory to create (must not exist)")
    b.add_argument("--domain-id", type=_DOMAIN_ID, default=_default_domain(), help="DDS domain (default: "
                   "$ROS_DOMAIN_ID, else 0)")
    b.add_argument("--use-sim-time", action="store_true", help="receive times from /clock")
    b.add_argument("--clock-quiet", type=_SECONDS_OR_INF, default=None, metavar="S",
                   help=CLOCK_QUIET_HELP)
    b.add_argument("--duration", type=_SECONDS, default=None, help="seconds of the clock to record (default: until "
                   "Ctrl-C)")
    b.add_argument("--wall-timeout", type=_SECONDS, default=None, help="stop after this many wall seconds")
    b.add_argument("--storage", choices=["mcap", "sqlite3"], default="mcap",
                   help="ROS 2 bag storage: mcap (default) or sqlite3 (.db3, rosbag2's older default)")
    b.set_defaults(func=cmd_record)
    rr = dsub.add_parser("reset-rows", help="make the row detection nodes forget their corridor (after a "
                         "'rows lost' stop)",
                         description="Publish one /rows/reset (std_msgs/Empty): every row detection node that reads "
                         "it forgets the tracked corridor and initialises the rows again from its next scans, as at "
                         "the start of a run. The way out of a 'rows lost' stop the tracker does not leave by "
                         "itself (the corridor it dead-reckoned no longer matches the rows it sees, e.g. after the "
                         "wheels slid in a gap): put the tractor in the corridor it should follow, then reset. "
                         "Exit status 1 when no reader matched in --timeout seconds (nothing sent).",
                         epilog="Example: agrinav dds reset-rows\n"
                         "The same from ROS 2: ros2 topic pub --once /rows/reset std_msgs/msg/Empty {}",
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    rr.add_argument("--domain-id", type=_DOMAIN_ID, default=_default_domain(), help="DDS domain (default: "
                    "$ROS_DOMAIN_ID, else 0)")
    rr.add_argument("--timeout", type=_SECONDS, default=10.0, help="wall seconds to wait for a reader (default 10)")
    rr.set_defaults(func=cmd_reset_rows)
    pl = dsub.add_parser("play", help="play a ROS 1 / ROS 2 bag onto the graph, with /clock",
                         description="Play a bag onto the DDS domain in recorded time with /clock, through "
                         "AgriNav's message converters; run the nodes with --use-sim-time. Unlike `ros2 bag play "
                         "--clock` (paced by receive time), messages go out at their header stamps.",
                         epilog="Example (a simulator recording, open loop into the navigation stack):\n"
                         "  agrinav sim --record --set detection.enabled=false --out out/rec\n"
                         "  agrinav dds run navigation --use-sim-time --set detection.enabled=false &\n"
                         "  agrinav dds play out/rec/bag --map /scan:=/scan --map /imu:=/imu --map /odom:=/odom "
                         "--map /fix:=/fix --wait-for /scan,/imu,/odom,/fix\n"
                         "(the recording holds the stack's outputs too: map only the sensor topics)\n"
                         "A robot's own bag (IMU mounting, AHRS yaw): prefer `agrinav replay`.",
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    pl.add_argument("bag", nargs="+", help="a ROS 2 bag directory, or ROS 1 .bag file(s)")
    pl.add_argument("--map", action="append", default=[], metavar="/BAG:=/OURS",
                    help="play a bag topic as one of ours (repeatable; default: every known topic as it is)")
    pl.add_argument("--rate", type=float, default=1.0, help="playback speed (default 1.0 = recorded time)")
    pl.add_argument("--start", type=float, default=None, help="skip this many seconds of the bag")
    pl.add_argument("--end", type=float, default=None, help="stop this many seconds after the bag's start")
    pl.add_argument("--wait-for", default=None, metavar="TOPIC,...", help="our topics that need a reader first")
    pl.add_argument("--wait-timeout", type=float, default=30.0,
                    help="seconds to wait for the --wait-for readers; then play anyway (default 30)")
    pl.add_argument("--domain-id", type=_DOMAIN_ID, default=_default_domain(), help="DDS domain (default: "
                    "$ROS_DOMAIN_ID, else 0)")
    pl.set_defaults(func=cmd_play)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])


def default_wait_for(names) -> list[str]:
    """The topics a simulator process waits for a peer on before its clock starts: /scan and /cmd_vel (the
    navigation process), and /camera/image when its camera runs (the spraying process)."""
    if "simulator" not in names:
        return []
    return ["/scan", "/cmd_vel"] + (["/camera/image"] if "camera" in names else [])


def cmd_run(args) -> int:
    from agrinav.scenario import load_scenario

    sc = load_scenario(args.scenario, args.overrides)
    from agrinav.stack import expand

    names = expand(args.nodes, sc.detection.enabled)
    has_sim = "simulator" in names
    if has_sim and args.use_sim_time:
        from agrinav.config import ConfigError

        raise ConfigError("--use-sim-time", "the simulator process owns /clock; run the other nodes with it")
    if not has_sim and args.rate != 1.0:
        from agrinav.config import ConfigError

        raise ConfigError("--rate", "sets the simulator's pace; without the simulator the nodes follow the wall "
                                    "clock or /clock (--use-sim-time)")
    clock = "sim" if has_sim else ("ros" if args.use_sim_time else "wall")
    duration = args.duration if args.duration is not None else (sc.duration_s if has_sim else None)
    wait_for = ([t for t in args.wait_for.split(",") if t] if args.wait_for is not None
                else default_wait_for(names))
    summary = run_nodes(sc, names, domain_id=args.domain_id, clock=clock, rate=args.rate, duration_s=duration,
                        wall_timeout_s=args.wall_timeout, remap=_remaps(args.remap), wait_for=wait_for,
                        wait_timeout_s=args.wait_timeout, out=args.out, node_namespace=args.namespace,
                        clock_quiet_s=args.clock_quiet)
    print(f"dds: ran {', '.join(summary['nodes'])} on domain {summary['domain_id']} ({summary['clock']} clock, "
          f"network: {summary['network']}) for {summary['wall_s']:.1f} s wall; published "
          f"{sum(summary['messages_published'].values())} messages, received {summary['stats']['received']}"
          f" ({summary['stats']['bad']} malformed)")
    if "truth" in summary:
        tr = summary["truth"]
        if math.isfinite(tr["cross_track_rms_m"]):
            xte = (f"cross-track RMS {tr['cross_track_rms_m'] * 100:.2f} cm (max "
                   f"{tr['cross_track_max_m'] * 100:.2f} cm)")
        else:
            from agrinav.report.metrics import WARMUP_S

            xte = (f"cross-track RMS n/a (the run, {summary['sim_time_s']:.1f} s simulated, is shorter than "
                   f"the metrics' {WARMUP_S:g} s warm-up)")
        delay = tr["scan_to_rows_delay_ms_median"]
        stopped = tr.get("stopped_fraction", math.nan)
        print(f"  truth: {xte}, {tr['distance_travelled_m']:.1f} m travelled"
              + (f" (stopped {100 * stopped:.0f} % of the time)" if math.isfinite(stopped) else "") + ", "
              f"{tr['cmd_vel_received']} /cmd_vel received, scan -> rows delay "
              + (f"{delay:.1f} ms median" if math.isfinite(delay) else "n/a (no row state received)")
              + "; real-time factor "
              f"{summary['real_time_factor']:.2f}")
        if "spray" in tr:
            from agrinav.report.spray import outcome_text, sprayed_text

            sp = tr["spray"]
            print(f"  spray: {sp['rice_plants_sprayed']} of {sp['rice_plants_seen']} rice plants sprayed, "
                  f"{sprayed_text(sp)}, "
                  f"{sp['commands']} boom commands")
            outcomes = outcome_text(sp)
            if outcomes:
                print(f"  spray: {outcomes}")
    if summary.get("stop_reasons"):
        from agrinav.report.metrics import stop_reasons_text

        print(f"  {stop_reasons_text(summary['stop_reasons'])}")
    if summary.get("navigation_status"):
        ns = summary["navigation_status"]
        print(f"  navigation at the end: {ns['state']} for {ns['for_s']:.1f} s ({ns['reason']}); "
              f"{ns['stop_episodes']} stop{'s' if ns['stop_episodes'] != 1 else ''} after following")
    if summary.get("rows_lost_reason"):
        print(f"  row tracker: {summary['rows_lost_reason']}")
    if summary.get("rows_resets"):
        print(f"  row tracker: reset {summary['rows_resets']} time{'s' if summary['rows_resets'] > 1 else ''} "
              "on /rows/reset")
    if args.out:
        print(f"  summary: {args.out}")
    return 0


def cmd_record(args) -> int:
    if args.clock_quiet is not None and not args.use_sim_time:
        log.warning("--clock-quiet applies with --use-sim-time only (the wall clock never goes quiet): ignored")
    counts = record(args.topics, args.out, domain_id=args.domain_id, duration_s=args.duration,
                    wall_timeout_s=args.wall_timeout, use_sim_time=args.use_sim_time, storage=args.storage,
                    clock_quiet_s=args.clock_quiet)
    total = sum(counts.values())
    print(f"dds: recorded {total} messages into {args.out}: " + (", ".join(f"{t} {n}" for t, n in sorted(counts.items()))
                                                               or "nothing arrived"))
    return 0


def cmd_play(args) -> int:
    from agrinav.config import ConfigError

    if not (args.rate > 0 and math.isfinite(args.rate)):
        raise ConfigError("--rate", f"must be > 0, got {args.rate}")
    topic_map = _remaps(args.map, "--map") if args.map else None
    wait_for = [t for t in (args.wait_for or "").split(",") if t]
    st = play(args.bag if len(args.bag) > 1 else args.bag[0], topic_map, domain_id=args.domain_id, rate=args.rate,
              start_s=args.start, end_s=args.end, wait_for=wait_for, wait_timeout_s=args.wait_timeout)
    print(f"dds: played {st['delivered']} messages in {st['wall_s']:.1f} s: "
          + ", ".join(f"{t} {n}" for t, n in sorted(st["published"].items())))
    return 0


def cmd_reset_rows(args) -> int:
    import sys

    from agrinav.msgs import NavigationStatus

    n, acked, status = reset_rows(domain_id=args.domain_id, timeout_s=args.timeout)
    if not n:
        print(f"dds: no reader of /rows/reset matched in {args.timeout:g} s (domain {args.domain_id}): nothing "
              "sent; is the row detection node running (agrinav dds run navigation)?", file=sys.stderr)
        return 1
    readers = f"{n} reader{'s' if n > 1 else ''} of /rows/reset"
    if not acked:
        print(f"dds: /rows/reset sent to {readers}, not acknowledged by all within {args.timeout:g} s",
              file=sys.stderr)
        return 1
    print(f"dds: /rows/reset sent to {readers} (acknowledged)")
    if status is None:
        print("  no /navigation/status on the graph: is the row follower (row_centerline) running?")
    else:
        print(f"  navigation now: {NavigationStatus.NAMES[status.state]} for "
              f"{max(0.0, status.header.stamp - status.since):.1f} s ({status.reason}); "
              "the rows start again from the next scans that pass the restart checks")
    return 0


def message_class(ros_type: str) -> type:
    """Our message dataclass for a ROS type name (one of the types our topics carry)."""
    from agrinav.config import ConfigError
    from agrinav.msgs.topics import TOPICS
    from agrinav.runtime.dds import msgtype_of

    known = {msgtype_of(c): c for c in set(TOPICS.values())}
    if ros_type not in known:
        raise ConfigError("--type", f"{ros_type!r} is not a type AgriNav converts (known: "
                                    f"{', '.join(sorted(known))})")
    return known[ros_type]


def cmd_echo(args) -> int:
    from agrinav.config import ConfigError
    from agrinav.msgs.topics import TOPICS

    if args.type is None and args.topic not in TOPICS:
        raise ConfigError("topic", f"{args.topic!r} is not one of our topics: give its type with --type "
                                   f"(e.g. --type sensor_msgs/msg/Imu), or echo one of {', '.join(sorted(TOPICS))}")
    msg_type = message_class(args.type) if args.type else None
    n = echo(args.topic, domain_id=args.domain_id, count=args.count, timeout_s=args.timeout, msg_type=msg_type)
    if not n and args.timeout:
        import sys

        print(f"dds: nothing arrived on {args.topic} in {args.timeout:g} s (domain {args.domain_id})", file=sys.stderr)
        return 1
    return 0
