"""A minimal rclpy-shaped node API that every AgriNav node is written against.

A node declares publishers, subscriptions and timers; a transport (the in-process
:class:`~agrinav.runtime.executor.Executor`, bag replay, DDS) binds them. A node never reads the wall
clock: ``self.now()`` is the transport's clock (simulated or recorded time).

For tests a node can be used without any transport: attach a :class:`Recorder` and call its
subscription callbacks directly.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Any, Callable, Protocol


class Transport(Protocol):
    def now(self) -> float: ...

    def publish(self, topic: str, msg: Any) -> None: ...

    def subscribe(self, topic: str, callback: Callable[[Any], None]) -> None: ...

    def add_timer(self, period_s: float, callback: Callable[[], None]) -> None: ...


@dataclass
class Publisher:
    node: "Node"
    topic: str
    msg_type: type

    def publish(self, msg: Any) -> None:
        if self.node.transport is None:
            raise RuntimeError(f"node {self.node.name!r} is not attached to a transport")
        self.node.transport.publish(self.topic, msg)


class Node:
    """Base class: subclasses create publishers/subscriptions/timers in ``__init__``."""

    def __init__(self, name: str):
        self.name = name
        self.transport: Transport | None = None
        self.subscriptions: list[tuple[str, type, Callable[[Any], None]]] = []
        self.publishers: list[Publisher] = []
        self.timers: list[tuple[float, Callable[[], None]]] = []
        self.logger = logging.getLogger(f"agrinav.{name}")

    def create_publisher(self, msg_type: type, topic: str) -> Publisher:
        pub = Publisher(self, topic, msg_type)
        self.publishers.append(pub)
        return pub

    def create_subscription(self, msg_type: type, topic: str, callback: Callable[[Any], None]) -> None:
        self.subscriptions.append((topic, msg_type, callback))

    def create_timer(self, period_s: float, callback: Callable[[], None]) -> None:
        self.timers.append((period_s, callback))

    def now(self) -> float:
        if self.transport is None:
            raise RuntimeError(f"node {self.name!r} has no clock: it is not attached to a transport")
        return self.transport.now()

    def attach(self, transport: Transport) -> None:
        self.transport = transport
        for topic, _tp, cb in self.subscriptions:
            transport.subscribe(topic, cb)
        for period, cb in self.timers:
            transport.add_timer(period, cb)


class Recorder:
    """A transport for unit tests: records what a node publishes; time is set by hand."""

    def __init__(self, t: float = 0.0):
        self.t = t
        self.published: dict[str, list[Any]] = {}
        self.callbacks: dict[str, list[Callable[[Any], None]]] = {}
        self.timers: list[tuple[float, Callable[[], None]]] = []

    def now(self) -> float:
        return self.t

    def publish(self, topic: str, msg: Any) -> None:
        self.published.setdefault(topic, []).append(msg)

    def subscribe(self, topic: str, callback: Callable[[Any], None]) -> None:
        self.callbacks.setdefault(topic, []).append(callback)

    def add_timer(self, period_s: float, callback: Callable[[], None]) -> None:
        self.timers.append((period_s, callback))

    def feed(self, topic: str, msg: Any) -> None:
        """Deliver ``msg`` to the attached node's subscriptions of ``topic``."""
        for cb in self.callbacks.get(topic, []):
            cb(msg)

    def last(self, topic: str) -> Any:
        msgs = self.published.get(topic)
        return msgs[-1] if msgs else None
