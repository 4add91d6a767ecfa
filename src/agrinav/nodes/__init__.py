"""Thin nodes: each binds one algorithm core to ROS 2-shaped topics (see docs/ARCHITECTURE.md).

A node turns incoming messages into core calls and core results into outgoing messages, and holds
only the little state a node needs (last stamps, staleness). Nodes run unchanged on every transport.
"""
