"""In-process executor in simulated time: a discrete-event scheduler and a topic bus.

Events (timers, scheduled callbacks) run in time order; ties run in the order they were scheduled.
``publish`` delivers a message to every subscriber immediately (depth-first, in subscription order),
at the current simulated time, so a control cycle triggered by a sensor message completes before
the next event. Listeners (``tap``) see every message on a topic, e.g. to record a run.
"""

from __future__ import annotations

import heapq
import itertools
from typing import Any, Callable

from agrinav.runtime.node import Node


class Executor:
    def __init__(self, t0: float = 0.0):
        self.t = t0
        self._queue: list[tuple[float, int, Callable[[], None]]] = []
        self._seq = itertools.count()
        self._subs: dict[str, list[Callable[[Any], None]]] = {}
        self.nodes: list[Node] = []
        self.message_counts: dict[str, int] = {}

    # -- Transport protocol
    def now(self) -> float:
        return self.t

    def publish(self, topic: str, msg: Any) -> None:
        self.message_counts[topic] = self.message_counts.get(topic, 0) + 1
        for cb in self._subs.get(topic, ()):
            cb(msg)

    def subscribe(self, topic: str, callback: Callable[[Any], None]) -> None:
        self._subs.setdefault(topic, []).append(callback)

    def add_timer(self, period_s: float, callback: Callable[[], None], start_s: float | None = None) -> None:
        """Call ``callback`` every ``period_s`` seconds, first at ``start_s`` (default now + period)."""
        if period_s <= 0:
            raise ValueError(f"timer period must be positive, got {period_s}")
        first = self.t + period_s if start_s is None else start_s

        def fire(k: int) -> None:
            callback()
            self.schedule(first + (k + 1) * period_s, lambda: fire(k + 1))

        self.schedule(first, lambda: fire(0))

    # -- scheduling
    def schedule(self, t: float, callback: Callable[[], None]) -> None:
        if t < self.t - 1e-12:
            raise ValueError(f"cannot schedule in the past: {t} < now {self.t}")
        heapq.heappush(self._queue, (t, next(self._seq), callback))

    def tap(self, topic: str, callback: Callable[[Any], None]) -> None:
        """Listen to a topic without being a node (recorders, metrics)."""
        self.subscribe(topic, callback)

    def add_node(self, node: Node) -> Node:
        node.attach(self)
        self.nodes.append(node)
        return node

    def run_until(self, t_end: float, on_event: Callable[[float], None] | None = None) -> None:
        """Run events with time <= ``t_end``; ``on_event(t)`` is called after each (progress bars)."""
        q = self._queue
        while q and q[0][0] <= t_end + 1e-12:
            t, _, cb = heapq.heappop(q)
            self.t = t
            cb()
            if on_event is not None:
                on_event(t)
        self.t = max(self.t, t_end)
