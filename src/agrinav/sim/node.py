"""SimulatorNode: publishes the World's sensor streams and obeys /cmd_vel.

Subscribes ``/cmd_vel`` (Twist: linear.x wheel speed m/s, angular.z yaw rate rad/s); publishes
``/scan``, ``/imu``, ``/odom``, ``/fix`` and ``/ground_truth/pose``, each from its own timer at the
sensor's rate. Stream k's messages are at t0 + phase_k + n / rate_k (t0: the transport's time at
attach), stamped with that measurement time. The phases (a few ms, from each sensor's ``phase_s``)
make the streams interleave instead of all firing at the same instant.

The phase needs a transport whose ``add_timer`` accepts ``start_s`` (the in-process Executor does);
on one that does not, timers start after one period (the Node API default).
"""

from __future__ import annotations

import inspect

from agrinav.msgs import topics
from agrinav.msgs.types import Imu, LaserScan, NavSatFix, Odometry, PoseWithCovarianceStamped, Twist
from agrinav.runtime.node import Node
from agrinav.sim.world import World


def attach_phased(node: Node, transport, phases) -> None:
    """Bind ``node`` to ``transport``; timer k first fires at now + phases[k] where ``add_timer`` takes
    ``start_s`` (the in-process Executor), else after one period (the Node API default)."""
    node.transport = transport
    for topic, _tp, cb in node.subscriptions:
        transport.subscribe(topic, cb)
    try:
        phased = "start_s" in inspect.signature(transport.add_timer).parameters
    except (TypeError, ValueError):
        phased = False
    t0 = transport.now()
    for (period, cb), phase in zip(node.timers, phases):
        if phased:
            transport.add_timer(period, cb, start_s=t0 + phase)
        else:
            transport.add_timer(period, cb)


class SimulatorNode(Node):
    def __init__(self, world: World, name: str = "simulator"):
        super().__init__(name)
        self.world = world
        p = world.params
        self.pub_scan = self.create_publisher(LaserScan, topics.SCAN)
        self.pub_imu = self.create_publisher(Imu, topics.IMU)
        self.pub_odom = self.create_publisher(Odometry, topics.ODOM)
        self.pub_fix = self.create_publisher(NavSatFix, topics.FIX)
        self.pub_truth = self.create_publisher(PoseWithCovarianceStamped, topics.GROUND_TRUTH)
        self.create_subscription(Twist, topics.CMD_VEL, self._on_cmd_vel)
        self._phases: list[float] = []
        for rate, phase, cb in (
            (p.lidar.rate_hz, p.lidar.phase_s, self._on_scan_timer),
            (p.imu.rate_hz, p.imu.phase_s, self._on_imu_timer),
            (p.odom.rate_hz, p.odom.phase_s, self._on_odom_timer),
            (p.gnss.rate_hz, p.gnss.phase_s, self._on_fix_timer),
            (p.truth_rate_hz, p.truth_phase_s, self._on_truth_timer),
        ):
            self.create_timer(1.0 / rate, cb)
            self._phases.append(phase)
        self.cmd_count = 0

    def attach(self, transport) -> None:
        """Bind to a transport, starting each timer at its sensor's phase where the transport allows."""
        attach_phased(self, transport, self._phases)

    # -- callbacks
    def _on_cmd_vel(self, msg: Twist) -> None:
        self.cmd_count += 1
        self.world.set_cmd(msg.linear.x, msg.angular.z, t=self.now())

    def _on_scan_timer(self) -> None:
        self.pub_scan.publish(self.world.scan(self.now()))

    def _on_imu_timer(self) -> None:
        self.pub_imu.publish(self.world.imu(self.now()))

    def _on_odom_timer(self) -> None:
        self.pub_odom.publish(self.world.odom(self.now()))

    def _on_fix_timer(self) -> None:
        msg = self.world.fix(self.now())
        if msg is not None:
            self.pub_fix.publish(msg)

    def _on_truth_timer(self) -> None:
        self.pub_truth.publish(self.world.ground_truth(self.now()))


def benchmark(duration_s: float = 60.0, seed: int = 0, repeats: int = 3, scans: int = 2000) -> dict:
    """Measure the simulator's cost (the numbers in docs/SIMULATION.md).

    Returns ``lidar_scan_ms`` (mean wall time of one default 1080-beam scan, ``LidarSensor.measure``,
    vehicle driving down the corridor, median of ``repeats``), ``run_cpu_s`` (process CPU time of a
    ``duration_s`` open-loop run of SimulatorNode on the in-process Executor, no other nodes, best of
    ``repeats``), the message counts of that run and ``realtime_factor`` = duration_s / run_cpu_s.
    Run: ``python -m agrinav.sim.node``.
    """
    import time

    import numpy as np

    from agrinav.runtime.executor import Executor
    from agrinav.sim.world import WorldParams

    per_scan = []
    for _ in range(repeats):
        world = World(WorldParams(), seed=seed)
        rng = np.random.default_rng(seed)
        t0 = time.perf_counter()
        for i in range(scans):
            world.lidar.measure(0.0, 0.3 * 0.1 * i % 30.0, 0.0, 0.0, rng)
        per_scan.append((time.perf_counter() - t0) / scans * 1e3)
    cpu = []
    counts: dict = {}
    for _ in range(repeats):
        ex = Executor()
        ex.add_node(SimulatorNode(World(WorldParams(), seed=seed)))
        t0 = time.process_time()
        ex.run_until(duration_s)
        cpu.append(time.process_time() - t0)
        counts = dict(ex.message_counts)
    run_cpu = min(cpu)
    return {
        "lidar_scan_ms": sorted(per_scan)[len(per_scan) // 2],
        "run_duration_s": duration_s,
        "run_cpu_s": run_cpu,
        "realtime_factor": duration_s / run_cpu if run_cpu > 0 else float("inf"),
        "message_counts": counts,
    }


if __name__ == "__main__":  # pragma: no cover
    import json

    print(json.dumps(benchmark(), indent=2))
