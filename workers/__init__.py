"""Rollouts on Ray: the worker actor, the elastic fault-tolerant pool, and connecting to a cluster."""

from .cluster import connect
from .pool import NoWorkersLeft, WorkerPool

__all__ = ["connect", "NoWorkersLeft", "WorkerPool"]
