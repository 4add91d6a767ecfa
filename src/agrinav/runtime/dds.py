"""Live transport: Cyclone DDS with ROS 2 naming, so AgriNav nodes join a ROS 2 graph.

The same nodes that run in the in-process :class:`~agrinav.runtime.executor.Executor` and under bag
replay run here on a live DDS domain, in as many processes as you like, next to ROS 2 nodes that use
``rmw_cyclonedds_cpp``. The wire conventions are those of ROS 2 (``rmw_cyclonedds_cpp``):

* DDS topic name = ``"rt" + ROS topic`` (``/scan`` -> ``rt/scan``; :func:`dds_topic_name`);
* DDS type name = ``pkg::msg::dds_::Type_`` (``sensor_msgs/msg/LaserScan`` ->
  ``sensor_msgs::msg::dds_::LaserScan_``; :func:`dds_type_name`), with the members, their order and types
  of the ROS 2 Jazzy message definitions (the ``rosbags`` type store, our ``agrinav_msgs`` included);
* payload = XCDR1 little-endian CDR, exactly the bytes ``rosbags`` writes into a ROS 2 bag (the tests check
  the bytes against Cyclone's own serializer of the same IDL type, for every topic of
  :data:`~agrinav.msgs.topics.TOPICS`);
* QoS: writers reliable, keep-last 10, volatile (rclpy's default). Readers of sensor topics best
  effort (they match reliable and best-effort drivers alike, as ``SensorDataQoS`` subscribers do;
  ``/camera/image`` and ``/clock`` keep only the newest sample); readers of state and command topics
  (:data:`RELIABLE_READERS`) reliable, so no command or row state is lost.

Conversion reuses the bag converters (:func:`agrinav.runtime.bag.to_ros` / ``from_ros``): one place
knows how a ROS message maps onto our dataclasses.

**Network.** Every participant this module creates defaults to the loopback interface only: interface
``lo``, multicast off, ``DontRoute``, unicast discovery to peer ``127.0.0.1`` (:func:`loopback_config`).
Nothing is sent off the machine unless you configure a network explicitly. (Cyclone still binds its
receive sockets to all addresses: on a shared network, drop UDP 7400-65535 arriving on other interfaces;
docs/DDS.md.) To use a network: set ``CYCLONEDDS_URI`` (Cyclone's own variable,
then used as it is) or pass ``config=`` (an XML string or ``file://`` URI). On a tractor, where the
nodes must reach other computers, that is the documented switch (docs/DDS.md).

**Clocks** (``clock=``):

* ``"wall"``: ``now()`` is the system clock (a live robot);
* ``"ros"``: ``now()`` is the latest ``/clock`` (``rosgraph_msgs/Clock``) received, as ROS 2's
  ``use_sim_time``; timers run on that time and wait while no clock has arrived;
* ``"sim"``: this transport owns simulated time: it starts at ``t0``, advances ``rate`` x as fast as the
  wall clock and is published on ``/clock`` at least at ``clock_hz`` and before every timer event, so
  that no follower receives a message stamped after its clock (the simulator process of a
  multi-process run; ``rate=0`` steps as fast as callbacks allow, for tests and batch runs).

Callbacks run in the thread that calls :meth:`DdsTransport.spin` (single-threaded, like rclpy's
default executor). Samples that arrive together are delivered in source-timestamp order. A message
published in this process reaches this process's own subscribers at once, inside ``publish`` (depth
first, like the in-process executor and ROS 2 intra-process communication), and other participants
through DDS; readers ignore their own participant's writers, so nothing arrives twice. A sample that
cannot be decoded or converted is counted in ``stats["bad"]`` and logged, never delivered.
"""

from __future__ import annotations

import functools
import logging
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

log = logging.getLogger("agrinav.runtime.dds")

CLOCK_TOPIC = "/clock"
CLOCK_TYPE = "rosgraph_msgs/msg/Clock"
# ROS 2's graph of nodes (what `ros2 node list` reads): one sample per participant, kept for late joiners
DISCOVERY_TOPIC = "ros_discovery_info"  # a DDS topic name: no rt/ prefix
DISCOVERY_TYPE = "rmw_dds_common/msg/ParticipantEntitiesInfo"
CLOCKS = ("wall", "ros", "sim")
READER_DEPTHS = {"/camera/image": 1, CLOCK_TOPIC: 1}  # readers for which only the newest sample matters
# published once and kept for late joiners (vision_msgs LabelInfo): transient local, reliable, depth 1
LATCHED_TOPICS = frozenset({"/weeddet/label_info", "/navigation/status"})
# state and command topics (produced by nodes, at low rates): reliable readers, no sample lost; sensor
# topics keep best-effort readers, which also match drivers that publish with SensorDataQoS
RELIABLE_READERS = frozenset({"/crop_row_state", "/row_centerline", "/localization/pose", "/odometry/local",
                              "/odom/lidar", "/gnss/status", "/cmd_vel", "/weeddet/detections", "/spray/command",
                              "/rows/reset"})

# Cyclone DDS configuration used unless the user configures a network: loopback only.
_LOOPBACK_XML = (
    '<CycloneDDS xmlns="https://cdds.io/config"><Domain Id="any">'
    '<General><Interfaces><NetworkInterface name="lo"/></Interfaces>'
    '<AllowMulticast>false</AllowMulticast><DontRoute>true</DontRoute></General>'
    '<Discovery><ParticipantIndex>auto</ParticipantIndex>'
    '<MaxAutoParticipantIndex>{max_participants}</MaxAutoParticipantIndex>'
    '<Peers><Peer address="127.0.0.1"/></Peers></Discovery>'
    '{tracing}</Domain></CycloneDDS>'
)


# a first /clock this close to 0 (s): the follower saw the clock start (a simulator's starts at 0), so a
# ``spin(duration_s=N)`` on the ROS clock counts from 0 and ends when the clock reads N, with its owner
CLOCK_ORIGIN_WINDOW_S = 1.0
# wall seconds without a /clock after which a ``spin(duration_s=...)`` on the ROS clock gives up: the clock's
# owner has stopped (a simulator run for the same duration never publishes a clock past its end)
CLOCK_QUIET_S = 3.0
MAX_DOMAIN_ID = 232  # the largest DDS domain id Cyclone accepts with its default port mapping


def duration_start(first_clock: float) -> float:
    """Where a duration on the ROS clock is counted from, given the first ``/clock`` received: 0 when that
    is within :data:`CLOCK_ORIGIN_WINDOW_S` of 0 (a clock that started at 0, as the simulator's does: the
    follower then ends when the clock reads the duration, as the simulator does), else that first clock
    (a bag played with ``agrinav dds play``, whose clock starts at the bag's own time)."""
    return 0.0 if 0.0 <= first_clock <= CLOCK_ORIGIN_WINDOW_S else float(first_clock)


class DdsError(RuntimeError):
    """A DDS setup problem (unknown topic type, bad configuration); the message names the culprit."""


def loopback_config(max_participants: int = 32, trace_file: str | None = None) -> str:
    """Cyclone DDS XML: interface ``lo``, no multicast, unicast discovery to 127.0.0.1.

    ``max_participants``: how many participants (processes x transports) one host may run on a
    domain; unicast discovery probes this many port pairs. ``trace_file``: write Cyclone's config and
    discovery trace there (the tests read it to check the selected interface).
    """
    tracing = ""
    if trace_file:
        tracing = f"<Tracing><Category>config,discovery</Category><OutputFile>{trace_file}</OutputFile></Tracing>"
    return _LOOPBACK_XML.format(max_participants=int(max_participants), tracing=tracing)


def effective_config(config: str | None = None) -> tuple[str | None, str]:
    """(configuration to pass to Cyclone or None to let it read ``CYCLONEDDS_URI``, where it came from)."""
    if config:
        return config, "config argument"
    if os.environ.get("CYCLONEDDS_URI"):
        return None, "CYCLONEDDS_URI"
    return loopback_config(), "loopback default"


def dds_topic_name(topic: str) -> str:
    """ROS 2 topic -> DDS topic (``rmw_cyclonedds_cpp``): ``/scan`` -> ``rt/scan``."""
    if not isinstance(topic, str) or not topic.startswith("/") or topic.endswith("/") or "//" in topic:
        raise DdsError(f"topic {topic!r} must be an absolute ROS 2 name such as /scan")
    return "rt" + topic


def dds_type_name(msgtype: str) -> str:
    """ROS 2 type -> DDS type: ``sensor_msgs/msg/LaserScan`` -> ``sensor_msgs::msg::dds_::LaserScan_``."""
    parts = msgtype.split("/")
    if len(parts) != 3 or parts[1] != "msg":
        raise DdsError(f"message type {msgtype!r} must look like pkg/msg/Type")
    return f"{parts[0]}::msg::dds_::{parts[2]}_"


# ------------------------------------------------------------------------------------------------ types


@functools.lru_cache(maxsize=None)
def idl_type(msgtype: str):
    """The Cyclone IDL struct of ROS 2 type ``msgtype`` (built from the rosbags type store, cached).

    It carries the type name and members ROS 2 uses, so discovery (type matching) sees the ROS type.
    Use :func:`wire_type` to write and read: it moves our CDR bytes without per-field Python objects.
    """
    from cyclonedds.idl import make_idl_struct
    from rosbags.typesys.store import Nodetype

    from agrinav.runtime.bag import typestore

    from cyclonedds.idl import types as it

    # a .msg "char" is an IDL uint8 (rosidl_adapter's mapping), e.g. rmw_dds_common/Gid's bytes
    base = {"bool": bool, "byte": it.byte, "octet": it.byte, "char": it.uint8, "int8": it.int8, "uint8": it.uint8,
            "int16": it.int16, "uint16": it.uint16, "int32": it.int32, "uint32": it.uint32, "int64": it.int64,
            "uint64": it.uint64, "float32": it.float32, "float64": it.float64, "string": str}

    def member(node, arg):
        if node == Nodetype.BASE:
            name, bound = arg
            if name == "string" and bound:
                return it.bounded_str[bound]
            if name not in base:
                raise DdsError(f"{msgtype}: unsupported base type {name!r}")
            return base[name]
        if node == Nodetype.NAME:
            return idl_type(arg)
        if node == Nodetype.ARRAY:
            (sub_node, sub_arg), n = arg
            return it.array[member(sub_node, sub_arg), n]
        if node == Nodetype.SEQUENCE:
            (sub_node, sub_arg), bound = arg
            inner = member(sub_node, sub_arg)
            return it.sequence[inner, bound] if bound else it.sequence[inner]
        raise DdsError(f"{msgtype}: unsupported field kind {node!r}")

    ts = typestore()
    if msgtype not in ts.fielddefs:
        raise DdsError(f"message type {msgtype!r} is not in the ROS 2 type store")
    _consts, fields = ts.fielddefs[msgtype]
    members = {name: member(node, arg) for name, (node, arg) in fields}
    if not members:  # ROS IDL gives empty messages one placeholder member
        members = {"structure_needs_at_least_one_member": it.uint8}
    return make_idl_struct(msgtype.split("/")[-1] + "_", dds_type_name(msgtype), members)


@functools.lru_cache(maxsize=None)
def wire_type(msgtype: str):
    """A copy of :func:`idl_type` whose samples hold ready CDR bytes (``sample.cdr``).

    ``serialize`` returns the bytes and ``deserialize`` keeps them, so Cyclone sees the ROS type while
    the (de)serialization is the rosbags one (one C-speed pass instead of one Python object per byte of
    an image).
    """
    from cyclonedds.idl import make_idl_struct

    src = idl_type(msgtype)
    cls = make_idl_struct(src.__name__, dds_type_name(msgtype), dict(src.__annotations__))

    def serialize(self, buffer=None, endianness=None, use_version_2=None) -> bytes:
        return self.cdr

    def deserialize(klass, data: bytes, has_header: bool = True, use_version_2=None):
        obj = object.__new__(klass)
        obj.cdr = bytes(data)
        return obj

    cls.serialize = serialize
    cls.deserialize = classmethod(deserialize)
    cls.from_cdr = classmethod(deserialize)
    return cls


def encode(msg: Any) -> tuple[bytes, str]:
    """Our dataclass -> (ROS 2 CDR bytes, ROS type name)."""
    from agrinav.runtime.bag import to_ros, typestore

    ros, msgtype = to_ros(msg)
    return bytes(typestore().serialize_cdr(ros, msgtype)), msgtype


def decode(cdr: bytes, msgtype: str) -> Any:
    """ROS 2 CDR bytes of ``msgtype`` -> our dataclass (``rosgraph_msgs/Clock`` -> float seconds)."""
    from agrinav.runtime.bag import from_ros, stamp_to_s, typestore

    ros = typestore().deserialize_cdr(cdr, msgtype)
    if msgtype == CLOCK_TYPE:
        return stamp_to_s(ros.clock)
    return from_ros(ros, msgtype)


def msgtype_of(cls: type) -> str:
    """ROS type name of one of our message dataclasses."""
    from agrinav.runtime.bag import to_ros

    try:
        return to_ros(cls())[1]
    except Exception as e:  # noqa: BLE001 - any failure means: not convertible
        raise DdsError(f"{cls.__name__} has no ROS 2 conversion ({e})") from None


# ------------------------------------------------------------------------------------------- transport

_DOMAINS: dict[int, tuple[Any, str | None]] = {}  # Cyclone creates a domain once per process
_DOMAINS_LOCK = threading.Lock()
# Transports in threads of one process (tests, in-process benches) share its Cyclone domain: two that
# create the same topic at once can build two copies of its type (lru_cache is not atomic) and Cyclone
# then refuses the second Topic ("Non specific error"). Topics are created under this lock.
_TOPIC_LOCK = threading.Lock()


def _new_topic(participant, name: str, msgtype: str):
    """A Cyclone Topic ``name`` of our wire type for ``msgtype`` (type build and creation serialised)."""
    from cyclonedds.topic import Topic

    with _TOPIC_LOCK:
        return Topic(participant, name, wire_type(msgtype))


def _domain(Domain, domain_id: int, cfg: str | None):
    """This process's Cyclone domain ``domain_id`` with configuration ``cfg`` (created on first use)."""
    with _DOMAINS_LOCK:
        have = _DOMAINS.get(domain_id)
        if have is not None:
            if have[1] != cfg:
                raise DdsError(f"DDS domain {domain_id} already runs in this process with another configuration")
            return have[0]
        dom = Domain(domain_id, cfg) if cfg is not None else None
        _DOMAINS[domain_id] = (dom, cfg)
        return dom



@dataclass(eq=False)  # identity, not value: one-shots are removed by identity
class _Timer:
    period: float
    callback: Callable[[], None]
    first: float  # NaN: armed by the first /clock
    k: int = 0  # calls so far: the next one is due at first + k * period (no accumulated rounding)
    once: bool = False  # a one-shot callback (:meth:`DdsTransport.schedule`)

    @property
    def next_t(self) -> float:
        return self.first + self.k * self.period


class DdsTransport:
    """The :class:`~agrinav.runtime.node.Transport` protocol on a Cyclone DDS domain (see the module doc).

    ``remap``: our topic -> the graph's topic (``{"/scan": "/lidar/scan"}``), as ROS 2 remapping.
    ``topic_types``: types of topics not in :data:`~agrinav.msgs.topics.TOPICS` that nodes subscribe to.
    ``depth``: keep-last depth of writers and readers; ``reader_depths``: per-topic reader depths
    (default :data:`READER_DEPTHS`: a detector that cannot keep up takes the newest image, not a backlog).
    ``reliable_topics``: topics read with reliable readers (default :data:`RELIABLE_READERS`); the others
    are read best effort. ``ros_graph``: publish ``ros_discovery_info`` (``rmw_dds_common``, Jazzy
    layout) naming the nodes added with :meth:`add_node` and their readers and writers, as
    ``rmw_cyclonedds_cpp`` does, so that ``ros2 node list`` shows them in ``node_namespace``.
    ``clock_quiet_s``: on the ROS clock, a :meth:`spin` with a duration ends when no ``/clock`` has come for
    this many wall seconds (default :data:`CLOCK_QUIET_S`; ``inf``: never, e.g. for a bag player paused
    from its keyboard).
    """

    def __init__(self, domain_id: int = 0, clock: str = "wall", config: str | None = None, rate: float = 1.0,
                 t0: float = 0.0, clock_hz: float = 100.0, remap: dict[str, str] | None = None,
                 topic_types: dict[str, type] | None = None, depth: int = 10,
                 reader_depths: dict[str, int] | None = None, reliable_topics=None, ros_graph: bool = True,
                 node_namespace: str = "/", clock_quiet_s: float = CLOCK_QUIET_S):
        if clock not in CLOCKS:
            raise DdsError(f"clock {clock!r} must be one of {', '.join(CLOCKS)}")
        if not 0 <= int(domain_id) <= MAX_DOMAIN_ID:
            raise DdsError(f"domain_id {domain_id} must be in 0..{MAX_DOMAIN_ID}")
        if not (math.isfinite(rate) and rate >= 0 and math.isfinite(clock_hz) and clock_hz > 0):
            raise DdsError(f"rate must be >= 0 and clock_hz > 0 (got rate={rate}, clock_hz={clock_hz})")
        if not (isinstance(node_namespace, str) and node_namespace.startswith("/")
                and (node_namespace == "/" or not node_namespace.endswith("/"))):
            raise DdsError(f"node_namespace {node_namespace!r} must be absolute, e.g. / or /tractor")
        if not (isinstance(clock_quiet_s, (int, float)) and clock_quiet_s > 0):  # inf: never end on a quiet clock
            raise DdsError(f"clock_quiet_s must be a number of seconds > 0 (inf: never), got {clock_quiet_s!r}")
        from cyclonedds.core import GuardCondition, WaitSet
        from cyclonedds.domain import Domain, DomainParticipant
        from agrinav.msgs.topics import TOPICS

        self.domain_id = int(domain_id)
        self.clock = clock
        self.rate = float(rate)
        self.remap = dict(remap or {})
        self.topic_types = {**TOPICS, **(topic_types or {})}
        cfg, self.config_source = effective_config(config)
        from cyclonedds.core import DDSException
        from cyclonedds.qos import Policy, Qos

        try:
            self._domain = _domain(Domain, self.domain_id, cfg)
            # the user data rmw_cyclonedds_cpp gives its participants (the ROS 2 security enclave)
            self.participant = DomainParticipant(self.domain_id, qos=Qos(Policy.Userdata(b"enclave=/;")))
        except DDSException as e:
            raise DdsError(f"Cyclone DDS refused the network configuration ({self.config_source}) on domain "
                           f"{self.domain_id}: {e}; Cyclone's own message above names the element") from None
        self.ros_graph = bool(ros_graph)
        self.node_namespace = node_namespace
        self._graph_nodes: dict[str, Any] = {}
        self._graph_writer = None
        self.reliable_topics = frozenset(RELIABLE_READERS if reliable_topics is None else reliable_topics)
        self._depth = depth
        self._reader_depths = dict(READER_DEPTHS if reader_depths is None else reader_depths)
        self._topics: dict[str, Any] = {}
        self._names: dict[str, str] = {}  # DDS topic -> our topic (remapping must stay one to one)
        self._writers: dict[str, tuple[Any, str]] = {}  # our topic -> (writer, msgtype)
        self._readers: list[tuple[str, str, Any, Any]] = []  # (our topic, msgtype, reader, condition)
        self._subs: dict[str, list[Callable[[Any], None]]] = {}
        self._timers: list[_Timer] = []
        self._waitset = WaitSet(self.participant)
        self._guard = GuardCondition(self.participant)
        self._waitset.attach(self._guard)
        self._stop = threading.Event()
        self.stats = {"published": 0, "received": 0, "bad": 0, "timer_calls": 0}
        self.message_counts: dict[str, int] = {}
        self._ros_t: float | None = None
        self._clock_wall: float | None = None  # monotonic time of the last /clock received
        self.clock_quiet_s = float(clock_quiet_s)
        self._clock_quiet_warned = False  # a quiet /clock was reported (without a duration the spin waits)
        self._wall0 = time.monotonic()
        self._t0 = float(t0)
        self._sim_t = float(t0)
        self._clock_period = 1.0 / clock_hz
        self._next_clock = float(t0)
        if clock == "ros":
            self._add_reader(CLOCK_TOPIC, CLOCK_TYPE)
            self._subs[CLOCK_TOPIC] = [self._on_clock]
        log.info("DDS transport on domain %d (clock %s, network: %s)", self.domain_id, clock, self.config_source)

    # -- Transport protocol
    def now(self) -> float:
        if self.clock == "wall":
            return time.time()
        if self.clock == "ros":
            return self._ros_t if self._ros_t is not None else 0.0
        return self._sim_t

    def publish(self, topic: str, msg: Any) -> None:
        cdr, msgtype = encode(msg)
        writer = self._writer(topic, msgtype)
        sample = wire_type(msgtype).from_cdr(cdr)
        writer.write(sample)
        self.stats["published"] += 1
        self.message_counts[topic] = self.message_counts.get(topic, 0) + 1
        for cb in self._subs.get(topic, ()):  # intra-process: at once, depth first, as the Executor does
            self._call(cb, topic, msg)

    def subscribe(self, topic: str, callback: Callable[[Any], None], msg_type: type | None = None) -> None:
        tp = msg_type or self.topic_types.get(topic)
        if tp is None:
            raise DdsError(f"no message type known for topic {topic!r}: add it to topic_types "
                           f"(known: {', '.join(sorted(self.topic_types))})")
        if topic not in self._subs:
            self._add_reader(topic, msgtype_of(tp))
        self._subs.setdefault(topic, []).append(callback)

    def add_timer(self, period_s: float, callback: Callable[[], None], start_s: float | None = None) -> None:
        """Call ``callback`` every ``period_s`` of this transport's clock, first at ``start_s`` (default
        now + period; on the ROS clock before the first ``/clock``: one period after it).

        On the wall clock timers run on the monotonic clock, so a step of the system clock (NTP, GNSS
        time) neither stops them nor makes them burst; ``now()`` and the stamps stay system time."""
        if not (math.isfinite(period_s) and period_s > 0):
            raise DdsError(f"timer period must be a positive number of seconds, got {period_s}")
        if start_s is not None and not math.isfinite(start_s):
            raise DdsError(f"timer start must be finite, got {start_s}")
        offset = self._timer_now() - self.now()
        first = (self._timer_now() + period_s) if start_s is None else float(start_s) + offset
        if self.clock == "ros" and self._ros_t is None and start_s is None:
            first = float("nan")  # armed by the first /clock
        self._timers.append(_Timer(float(period_s), callback, first))

    def schedule(self, t: float, callback: Callable[[], None]) -> None:
        """Call ``callback`` once, as soon as this transport's clock reaches ``t`` (what a bag player
        needs: :class:`~agrinav.runtime.bag.BagPlayer` plays into a transport with ``now``, ``schedule``
        and ``publish``). Meant for the simulated clock. On the wall clock ``t`` is converted to the
        monotonic clock when scheduled (a later system-clock step does not move it); one-shots are not
        re-armed when ``/clock`` goes backwards."""
        if not math.isfinite(t):
            raise DdsError(f"schedule time must be finite, got {t}")
        first = float(t) + (self._timer_now() - self.now())
        self._timers.append(_Timer(1.0, callback, first, once=True))

    def _timer_now(self) -> float:
        """The clock timers run on: monotonic for the wall clock, else this transport's time."""
        return time.monotonic() if self.clock == "wall" else self.now()

    def advertise(self, topic: str, msg_type: type) -> None:
        """Create the writer of ``topic`` now (peers can match it before the first message)."""
        self._writer(topic, msgtype_of(msg_type))

    @property
    def t0(self) -> float:
        """Start of this transport's simulated time (``clock="sim"``)."""
        return self._t0

    def reset_clock(self) -> None:
        """``clock="sim"``: pace simulated time from now on (time spent before, e.g. waiting for peers,
        does not count)."""
        self._wall0 = time.monotonic() - (self._sim_t - self._t0) / self.rate if self.rate > 0 else time.monotonic()

    def tap(self, topic: str, callback: Callable[[Any], None], msg_type: type | None = None) -> None:
        """Listen to a topic without being a node (recorders, ``agrinav dds echo``)."""
        self.subscribe(topic, callback, msg_type)

    def add_node(self, node):
        """Attach ``node``, create its writers now, and announce it in the ROS 2 graph (``ros_graph``)."""
        node.attach(self)
        for pub in node.publishers:
            self.advertise(pub.topic, pub.msg_type)
        self._graph_nodes[node.name] = node
        self._publish_graph()
        return node

    def graph_info(self):
        """This participant's ``rmw_dds_common/ParticipantEntitiesInfo`` (a rosbags message): its GID and,
        per node, the GIDs of the readers and writers of the node's topics (a GID is the entity's DDS GUID)."""
        from agrinav.runtime.bag import typestore

        c = typestore().types

        def gid(entity):
            return c["rmw_dds_common/msg/Gid"](data=np.frombuffer(entity.guid.bytes, np.uint8).copy())

        nodes = []
        for name, node in self._graph_nodes.items():
            subs = {t for t, _tp, _cb in node.subscriptions}
            readers = [gid(r) for t, _mt, r, _c in self._readers if t in subs]
            writers = [gid(self._writers[t][0]) for t in dict.fromkeys(p.topic for p in node.publishers)
                       if t in self._writers]
            nodes.append(c["rmw_dds_common/msg/NodeEntitiesInfo"](node_namespace=self.node_namespace, node_name=name,
                                                                 reader_gid_seq=readers, writer_gid_seq=writers))
        return c[DISCOVERY_TYPE](gid=gid(self.participant), node_entities_info_seq=nodes)

    def _publish_graph(self) -> None:
        if not self.ros_graph or self.participant is None:
            return
        from cyclonedds.pub import DataWriter
        from cyclonedds.qos import Policy, Qos

        from agrinav.runtime.bag import typestore

        if self._graph_writer is None:  # rmw's QoS for it: reliable, transient local, keep last 1
            topic = _new_topic(self.participant, DISCOVERY_TOPIC, DISCOVERY_TYPE)
            self._graph_writer = DataWriter(self.participant, topic, qos=Qos(
                Policy.Reliability.Reliable(0), Policy.History.KeepLast(1), Policy.Durability.TransientLocal,
                Policy.DataRepresentation(use_cdrv0_representation=True)))
        cdr = bytes(typestore().serialize_cdr(self.graph_info(), DISCOVERY_TYPE))
        self._graph_writer.write(wire_type(DISCOVERY_TYPE).from_cdr(cdr))

    # -- entities
    def _qos(self, topic: str, reader: bool):
        """QoS of this transport's writer or reader of ``topic`` (see the module doc), XCDR1 always."""
        from cyclonedds.qos import Policy, Qos
        from cyclonedds.util import duration

        latched = topic in LATCHED_TOPICS
        reliable = not reader or latched or topic in self.reliable_topics
        depth = 1 if latched else (self._reader_depths.get(topic, self._depth) if reader else self._depth)
        policies = [Policy.Reliability.Reliable(duration(milliseconds=100)) if reliable else Policy.Reliability.BestEffort,
                    Policy.History.KeepLast(depth),
                    Policy.Durability.TransientLocal if latched else Policy.Durability.Volatile,
                    Policy.DataRepresentation(use_cdrv0_representation=True)]
        if reader:  # this participant's own messages go straight to the local callbacks, not through DDS
            policies.append(Policy.IgnoreLocal.Participant)
        return Qos(*policies)

    def used_topics(self) -> list[str]:
        """Our names of the topics this participant reads or writes so far."""
        return sorted(set(self._names.values()))

    def unused_remaps(self) -> list[str]:
        """The remapped topics (left sides of ``remap``) that nothing on this participant uses so far."""
        used = set(self.used_topics())
        if self.clock in ("sim", "ros"):
            used.add(CLOCK_TOPIC)  # the simulator's /clock writer is created with its first tick
        return sorted(k for k in self.remap if k not in used)

    def _dds_topic(self, topic: str, msgtype: str):
        name = dds_topic_name(self.remap.get(topic, topic))
        other = self._names.setdefault(name, topic)
        if other != topic:
            raise DdsError(f"topics {other!r} and {topic!r} both map to {name!r}: remap one elsewhere")
        if name in self._topics:
            tp, mt = self._topics[name]
            if mt != msgtype:
                raise DdsError(f"topic {topic!r} is already used with type {mt}, not {msgtype}")
            return tp
        tp = _new_topic(self.participant, name, msgtype)
        self._topics[name] = (tp, msgtype)
        return tp

    def _writer(self, topic: str, msgtype: str):
        w = self._writers.get(topic)
        if w is None:
            from cyclonedds.pub import DataWriter

            w = self._writers[topic] = (DataWriter(self.participant, self._dds_topic(topic, msgtype),
                                                   qos=self._qos(topic, reader=False)), msgtype)
        elif w[1] != msgtype:
            raise DdsError(f"topic {topic!r} is published with type {w[1]}, not {msgtype}")
        return w[0]

    def _add_reader(self, topic: str, msgtype: str) -> None:
        from cyclonedds.core import InstanceState, ReadCondition, SampleState, ViewState
        from cyclonedds.sub import DataReader

        reader = DataReader(self.participant, self._dds_topic(topic, msgtype), qos=self._qos(topic, reader=True))
        cond = ReadCondition(reader, SampleState.Any | ViewState.Any | InstanceState.Any)
        self._waitset.attach(cond)
        self._readers.append((topic, msgtype, reader, cond))

    # -- clocks
    def _on_clock(self, t: float) -> None:
        if not math.isfinite(t):
            self.stats["bad"] += 1
            log.warning("dropped a non-finite /clock (%r)", t)
            return
        if self._ros_t is None:
            for tm in self._timers:
                if tm.first != tm.first:  # NaN: armed now
                    tm.first = t + tm.period
        elif t < self._ros_t - 1e-9:
            # a restarted simulator or a looping bag: follow it (as rclpy does) and restart every timer
            # from the new time; the nodes' own checks see time going backwards and clear what they hold
            log.warning("/clock went backwards (%.3f -> %.3f): timers restarted", self._ros_t, t)
            self.stats["clock_jumps_back"] = self.stats.get("clock_jumps_back", 0) + 1
            for tm in self._timers:
                if not tm.once:
                    tm.first, tm.k = t + tm.period, 0
        if self._clock_quiet_warned:
            log.info("/clock resumed at %.3f s", t)
            self._clock_quiet_warned = False
        self._ros_t = t
        self._clock_wall = time.monotonic()

    def _advance_sim(self) -> None:
        """``clock="sim"``: move simulated time to the next event (timer or /clock tick), but not past the
        wall-paced target (``rate`` > 0). Events run at their own times, as in the in-process executor:
        after a stall the simulation catches up event by event, never with two samples at one stamp."""
        nxt = min([tm.next_t for tm in self._timers if tm.next_t == tm.next_t] + [self._next_clock])
        if self.rate > 0:
            nxt = min(nxt, self._t0 + (time.monotonic() - self._wall0) * self.rate)
        self._sim_t = max(self._sim_t, nxt)

    def _publish_clock(self) -> None:
        from agrinav.runtime.bag import s_to_stamp, typestore

        ts = typestore()
        Clock = ts.types[CLOCK_TYPE]
        Time = ts.types["builtin_interfaces/msg/Time"]
        sec, nsec = s_to_stamp(self._sim_t)
        cdr = bytes(ts.serialize_cdr(Clock(clock=Time(sec=sec, nanosec=nsec)), CLOCK_TYPE))
        self._writer(CLOCK_TOPIC, CLOCK_TYPE).write(wire_type(CLOCK_TYPE).from_cdr(cdr))

    def _timeout(self) -> float:
        """Seconds of wall time until the next timer (capped at 0.1 s so that stop requests are seen)."""
        if self.clock == "sim" and self.rate == 0:
            return 0.0
        pending = [tm.next_t for tm in self._timers if tm.next_t == tm.next_t]
        if self.clock == "sim":
            pending.append(self._next_clock)
        if not pending:
            return 0.1
        dt = min(pending) - self._timer_now()
        if self.clock == "ros":  # the ROS clock moves only when /clock arrives: wait for it, unless overdue
            return 0.0 if dt <= 0 else 0.1
        return min(max(dt / (self.rate if self.clock == "sim" else 1.0), 0.0), 0.1)

    # -- spinning
    def spin_once(self, timeout_s: float | None = None) -> int:
        """Wait up to ``timeout_s`` (default: until the next timer) for samples; deliver them and run due
        timers. Returns how many callbacks ran."""
        from cyclonedds.util import duration

        wait = self._timeout() if timeout_s is None else timeout_s
        if wait > 0:
            self._waitset.wait(duration(seconds=wait))
        ran = self._deliver()
        if self.clock == "sim":
            self._advance_sim()
            due = any(tm.next_t <= self._sim_t + 1e-9 for tm in self._timers)
            if due or self._sim_t >= self._next_clock - 1e-12:
                # time t is announced before anything stamped t is published: a follower never receives
                # a message from its future
                self._publish_clock()
                self._next_clock = self._sim_t + self._clock_period
        ran += self._run_timers()
        return ran

    def _deliver(self) -> int:
        batch = []
        # /clock is read last: a sample that arrives while the other readers are read comes with (and
        # after) its clock, which is then in this batch too; read first, a pose published at a new time
        # could be handed to a node still at the old one (refused as "stamped after now")
        readers = sorted(enumerate(self._readers), key=lambda kr: kr[1][0] == CLOCK_TOPIC)
        for k, (topic, msgtype, reader, _cond) in readers:
            for s in reader.take(N=256):
                info = getattr(s, "sample_info", None)
                if info is None or not info.valid_data or not hasattr(s, "cdr"):
                    continue
                batch.append((info.source_timestamp, k, len(batch), topic, msgtype, s.cdr))
        batch.sort()
        if self.clock == "ros":
            # the newest /clock first: everything in this batch was stamped at or before it (the clock owner
            # announces a time before publishing at it), so none of it is taken for a message from the future
            clocks = [b for b in batch if b[3] == CLOCK_TOPIC]
            if clocks:
                batch = clocks[-1:] + [b for b in batch if b[3] != CLOCK_TOPIC]
        ran = 0
        for _ts, _k, _i, topic, msgtype, cdr in batch:
            try:
                msg = decode(cdr, msgtype)
            except Exception as e:  # noqa: BLE001 - a malformed sample must not stop the node
                self.stats["bad"] += 1
                log.warning("dropped a malformed %s sample on %s: %s", msgtype, topic, e)
                continue
            self.stats["received"] += 1
            for cb in self._subs.get(topic, ()):
                self._call(cb, topic, msg)
                ran += 1
        return ran

    def _call(self, cb, what: str, *args) -> None:
        """Run one callback; an exception is logged and counted, and the other nodes go on."""
        try:
            cb(*args)
        except Exception:  # noqa: BLE001 - one node's bug must not silence the others in this process
            self.stats["callback_errors"] = self.stats.get("callback_errors", 0) + 1
            log.exception("callback on %s raised; the process goes on", what)

    def _run_timers(self) -> int:
        ran = 0
        now = self._timer_now()
        for tm in sorted(self._timers, key=lambda x: x.next_t if x.next_t == x.next_t else float("inf")):
            if tm.next_t == tm.next_t and tm.next_t <= now + 1e-9:
                if tm.once:
                    self._timers.remove(tm)
                self._call(tm.callback, "timer")
                ran += 1
                self.stats["timer_calls"] += 1
                tm.k += 1
                if self.clock != "sim" and tm.next_t <= now - 10 * tm.period:
                    # a live process fell far behind (a stall): skip the missed periods, do not burst
                    tm.k = math.ceil((now - tm.first) / tm.period)
        return ran

    def spin(self, duration_s: float | None = None, until: Callable[[], bool] | None = None,
             wall_timeout_s: float | None = None) -> None:
        """Run callbacks until :meth:`stop`, ``until()`` is true, ``duration_s`` of this transport's clock
        passed, or ``wall_timeout_s`` of wall time.

        On the ROS clock the duration is counted from :func:`duration_start` of the clock when the spin
        first has one: the first ``/clock`` it delivers, or the latest an earlier spin delivered (0 for a
        clock that started at 0: the spin ends when the clock reads ``duration_s``; ``/clock`` is read at
        depth 1, so a clock that ran before the spin began counts from its newest sample, and such a run
        may end by the quiet rule below, after its owner stops), and the spin also
        ends, with a log line, when no ``/clock`` has arrived for ``clock_quiet_s`` wall seconds after one
        did (the clock's owner stopped before the duration was over). Without a duration it waits, and
        says so once (a WARNING) until the clock resumes."""
        start = None if self.clock == "ros" else self.now()
        wall_end = None if wall_timeout_s is None else time.monotonic() + float(wall_timeout_s)
        while not self._stop.is_set():
            self.spin_once()
            if until is not None and until():
                break
            quiet = (self.clock == "ros" and self._clock_wall is not None
                     and time.monotonic() - self._clock_wall >= self.clock_quiet_s)
            if duration_s is not None:
                if start is None and self._ros_t is not None:
                    start = duration_start(self._ros_t)
                if start is not None and self.now() - start >= duration_s - 1e-9:
                    break
                if quiet:
                    log.warning("no /clock for %g s (last %.3f s, %.3f s short of the duration): its owner has "
                                "stopped; ending now", self.clock_quiet_s, self.now(),
                                start + duration_s - self.now())
                    self.stats["clock_quiet"] = 1
                    break
            elif quiet and not self._clock_quiet_warned:
                # no duration: the nodes wait (a paused bag player), but their clock stands still
                log.warning("no /clock for %g s (last %.3f s): its owner has stopped or paused; the nodes' "
                            "time stands still until it resumes", self.clock_quiet_s, self.now())
                self._clock_quiet_warned = True
                self.stats["clock_quiet"] = self.stats.get("clock_quiet", 0) + 1
            if wall_end is not None and time.monotonic() >= wall_end:
                break
        self._stop.clear()  # a stop() requested before this spin ends it at once; the next spin starts anew
        self._guard.set(False)

    def stop(self) -> None:
        """Ask :meth:`spin` (in any thread) to return."""
        self._stop.set()
        self._guard.set(True)

    def matched(self, topic: str) -> int:
        """Readers matched by this transport's writer of ``topic``, or writers matched by its reader."""
        w = self._writers.get(topic)
        n = len(w[0].get_matched_subscriptions()) if w else 0
        for t, _mt, reader, _c in self._readers:
            if t == topic:
                n += len(reader.get_matched_publications())
        return n

    def wait_for_acks(self, topic: str, timeout_s: float) -> bool:
        """Block until every reliable reader matched by this transport's writer of ``topic`` has acknowledged
        what it wrote (before :meth:`close` deletes the writer) -> False on timeout."""
        from cyclonedds.util import duration

        w = self._writers.get(topic)
        return True if w is None else bool(w[0].wait_for_acks(duration(seconds=timeout_s)))

    def close(self) -> None:
        """Delete the participant and with it every reader, writer and condition (idempotent)."""
        if self.participant is None:
            return
        self._stop.set()
        self._readers.clear()
        self._writers.clear()
        self._topics.clear()
        self._graph_writer = None
        self._waitset.__del__()
        self.participant.__del__()  # deletes the DDS entity tree now, not at garbage collection
        self.participant = None

    def __enter__(self) -> "DdsTransport":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
