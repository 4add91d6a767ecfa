"""The in-process executor: time order, ties, timers, immediate delivery."""

import pytest

from agrinav.runtime.executor import Executor
from agrinav.runtime.node import Node


def test_events_run_in_time_order_and_ties_in_schedule_order():
    ex = Executor()
    seen = []
    ex.schedule(2.0, lambda: seen.append("b"))
    ex.schedule(1.0, lambda: seen.append("a"))
    ex.schedule(2.0, lambda: seen.append("c"))
    ex.run_until(5.0)
    assert seen == ["a", "b", "c"] and ex.now() == 5.0
    with pytest.raises(ValueError):
        ex.schedule(1.0, lambda: None)


def test_timer_and_publish_subscribe():
    ex = Executor()

    class Talker(Node):
        def __init__(self):
            super().__init__("talker")
            self.pub = self.create_publisher(int, "/n")
            self.k = 0
            self.create_timer(0.25, self.tick)

        def tick(self):
            self.k += 1
            self.pub.publish(self.k)

    class Listener(Node):
        def __init__(self):
            super().__init__("listener")
            self.got = []
            self.create_subscription(int, "/n", lambda m: self.got.append((self.now(), m)))

    ex.add_node(Talker())
    lis = ex.add_node(Listener())
    ex.run_until(1.0)
    assert lis.got == [(0.25, 1), (0.5, 2), (0.75, 3), (1.0, 4)]
    assert ex.message_counts["/n"] == 4
