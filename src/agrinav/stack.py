"""The AgriNav node graph: which nodes exist and how a scenario's parameters build them.

One place builds the nodes, for every transport: the in-process closed loop (:mod:`agrinav.simjob`)
and live DDS processes (``agrinav dds run``, :mod:`agrinav.runtime.dds`). A node's parameters come
from the scenario's sections (docs/CONFIG.md); a process runs any subset of the graph and the rest of
it runs elsewhere (other processes, ROS 2 drivers on the tractor).

========================  =================================================  ========================
name                      node (topics in -> out)                            scenario sections
========================  =================================================  ========================
``simulator``             field, vehicle, LiDAR, IMU, odometry, GNSS         field, vehicle, lidar,
                          (/cmd_vel -> /scan /imu /odom /fix /ground_truth)  imu, odom, gnss
``camera``                simulated camera (-> /camera/image, camera_info)   camera, camera_sim
``row_detection``         /scan -> /crop_row_state, /odom/lidar              rows, row_tracker
``localization``          /imu /odom /odom/lidar /fix -> /localization/pose, localization,
                          /odometry/local, /gnss/status                      gnss_monitor, map_datum
``centerline``            /crop_row_state /gnss/status -> /row_centerline,   control
                          /cmd_vel
``weed_detection``        /camera/image -> /weeddet/detections (and          detection
                          /weeddet/label_info once)
``spray``                 /weeddet/detections /odometry/local ->             spray, camera
                          /spray/command (rice veto last)
========================  =================================================  ========================

Groups: ``sim`` = simulator (+ camera when ``detection.enabled``), ``navigation`` = row_detection,
localization, centerline, ``spraying`` = weed_detection, spray (when ``detection.enabled``), ``stack``
= navigation + spraying.
"""

from __future__ import annotations

from agrinav.config import ConfigError

NODE_NAMES = ("simulator", "camera", "row_detection", "localization", "centerline", "weed_detection", "spray")
GROUPS = {
    "sim": ("simulator", "camera"),
    "navigation": ("row_detection", "localization", "centerline"),
    "spraying": ("weed_detection", "spray"),
    "stack": ("row_detection", "localization", "centerline", "weed_detection", "spray"),
}
_NEEDS_DETECTION = ("camera", "weed_detection", "spray")
#: the ROS node names the nodes announce (``ros2 node list``) -> the names ``expand`` takes
ROS_NODE_NAMES = {"lidar_row_detection": "row_detection", "ekf_localization": "localization",
                  "row_centerline": "centerline", "spray_boom": "spray"}


def expand(names, detection_enabled: bool = True) -> list[str]:
    """Node and group names -> node names in graph order (groups drop the spraying path when disabled).

    A node may also be named by the ROS node name it announces (``lidar_row_detection``, ...).
    Naming a spraying node on its own while ``detection.enabled`` is false is a :class:`ConfigError`.
    """
    want: set[str] = set()
    for n in names:
        n = ROS_NODE_NAMES.get(n, n)
        if n in GROUPS:
            want.update(m for m in GROUPS[n] if detection_enabled or m not in _NEEDS_DETECTION)
        elif n in NODE_NAMES:
            if n in _NEEDS_DETECTION and not detection_enabled:
                raise ConfigError("detection.enabled", f"node {n!r} is part of the spraying path, which this "
                                                       f"scenario disables")
            want.add(n)
        else:
            raise ConfigError("nodes", f"unknown node or group {n!r} (nodes: {', '.join(NODE_NAMES)}; "
                                       f"groups: {', '.join(GROUPS)})")
    if not want:
        raise ConfigError("nodes", "no node to run")
    return [n for n in NODE_NAMES if n in want]


def build_nodes(sc, names, world=None) -> dict:
    """Build the nodes ``names`` (node or group names) of scenario ``sc`` -> {name: node}, graph order.

    ``world``: the simulated world the ``simulator`` and ``camera`` nodes share (built from ``sc`` when
    needed and not given). ``detection.model: oracle`` needs ``camera`` in the same process (it reads the
    camera's true boxes).
    """
    order = expand(names, sc.detection.enabled)
    if "weed_detection" in order and sc.detection.model == "oracle" and "camera" not in order:
        raise ConfigError("detection.model", "the oracle detector reads the simulated camera's true boxes: "
                                             "run weed_detection in the same process as camera")
    if "localization" in order:
        map_frame = sc.map_frame("simulator" in order)  # refuses a datum the simulator does not share
    if world is None and ("simulator" in order or "camera" in order):
        from agrinav.sim.world import World

        world = World(sc.world_params(), seed=sc.seed)
    out: dict = {}
    for name in order:
        if name == "simulator":
            from agrinav.sim.node import SimulatorNode

            out[name] = SimulatorNode(world)
        elif name == "camera":
            from agrinav.sim.camera import CameraSensor, SimCameraNode

            out[name] = SimCameraNode(world, CameraSensor(world.field, sc.camera, sc.camera_sim, seed=sc.seed))
        elif name == "row_detection":
            from agrinav.nodes.row_detection import RowDetectionNode

            out[name] = RowDetectionNode(sc.rows, sc.row_tracker, lidar_x_m=sc.lidar.mount_x_m)
        elif name == "localization":
            from agrinav.nodes.localization import LocalizationNode

            out[name] = LocalizationNode(sc.localization, sc.gnss_monitor, map_frame)
        elif name == "centerline":
            from agrinav.nodes.centerline import CenterlineNode

            out[name] = CenterlineNode(sc.control)
        elif name == "weed_detection":
            from agrinav.nodes.weed_detection import WeedDetectionNode

            size = (sc.camera.width, sc.camera.height)  # the calibration the boom projects boxes with
            if sc.detection.model == "oracle":  # the camera's true boxes, score 1: isolates geometry
                cam = out["camera"]
                out[name] = WeedDetectionNode(lambda image: cam.last_truth_detections(), image_size=size)
            else:
                out[name] = WeedDetectionNode.from_params(sc.detection, image_size=size)
        elif name == "spray":
            from agrinav.nodes.spray import SprayNode

            out[name] = SprayNode(sc.spray, sc.camera, lidar_x_m=sc.lidar.mount_x_m)
    return out
