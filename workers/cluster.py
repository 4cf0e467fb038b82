"""Connecting the driver to Ray: an embedded local cluster, or an existing one.

``connect(None, n)`` starts a private single-node cluster in this process with
n CPUs (no dashboard, no usage stats, a short temp dir so that Ray's unix
socket paths stay under the 107-character limit).  ``connect("auto")`` or
``connect("HOST:PORT")`` joins a running cluster.  Authentication is left as
Ray configures it: ``RAY_AUTH_MODE`` and the token (``RAY_AUTH_TOKEN``,
``RAY_AUTH_TOKEN_PATH``, ``~/.ray/auth_token``) pass through untouched, so a
cluster with token authentication stays protected.

Either way :func:`connect` returns a function that shuts down only what it
started: nothing when Ray was already connected.  An embedded cluster's
shutdown kills Ray's autoscaler monitor before ``ray.shutdown``, which would
otherwise wait a second for it (:func:`_stop_monitor`).
"""

from __future__ import annotations

import logging
import os
import shutil
import signal
import socket
from collections.abc import Callable

import ray

from roilqr_dist.errors import RoilqrError, first_line
from roilqr_dist.validation import is_int

logger = logging.getLogger(__name__)


def _init(where: str, **kwargs) -> None:
    """ray.init, with a failure to start or reach the cluster as one RoilqrError line."""
    from ray.exceptions import AuthenticationError

    try:
        ray.init(**kwargs)
    except AuthenticationError as exc:
        raise RoilqrError(f"Ray at {where} refused the authentication token: {first_line(exc)}") from None
    except (ConnectionError, TimeoutError, RuntimeError, ValueError) as exc:
        raise RoilqrError(
            f"cannot {'start' if where == 'embedded' else 'connect to'} Ray ({where}): {first_line(exc)}"
        ) from None


# Ray waits a fixed 30 s for a new node's raylet to register with its GCS and then raises a bare
# Exception with this text, leaving the processes it started running.  On a machine loaded far past its
# cores (a CI runner, a sweep beside other jobs) a raylet can miss that wait once and make it the next time.
_STARTUP_TIMEOUT = "timed out during startup"
START_ATTEMPTS = 2


def _children() -> dict[int, list[int]]:
    """Parent pid -> child pids of every process this user can see (Linux /proc; empty elsewhere)."""
    tree: dict[int, list[int]] = {}
    try:
        names = os.listdir("/proc")
    except OSError:
        return tree
    for name in names:
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat", "rb") as f:
                stat = f.read()
        except OSError:
            continue
        ppid = int(stat[stat.rindex(b")") + 2 :].split()[1])  # the name in (...) may hold spaces
        tree.setdefault(ppid, []).append(int(name))
    return tree


def _descendants(pid: int) -> set[int]:
    tree, found, todo = _children(), set(), [pid]
    while todo:
        for child in tree.get(todo.pop(), ()):
            if child not in found:
                found.add(child)
                todo.append(child)
    return found


def _kill(pids: set[int]) -> None:
    for pid in pids:
        try:
            os.kill(pid, signal.SIGKILL)
        except OSError:
            pass


def _start_embedded(num_cpus: int, temp_dir: str, quiet: dict) -> None:
    """Start the embedded cluster; after Ray's raylet start-up timeout, kill what it left and try again."""
    for attempt in range(1, START_ATTEMPTS + 1):
        before = _descendants(os.getpid())
        try:
            _init("embedded", num_cpus=num_cpus, _temp_dir=temp_dir, **quiet)
            return
        except Exception as exc:
            if _STARTUP_TIMEOUT not in str(exc):
                raise
            _kill(_descendants(os.getpid()) - before)  # the failed node's GCS, raylet, reaper and agents
            if attempt == START_ATTEMPTS:
                raise RoilqrError(
                    f"cannot start Ray (embedded): its raylet did not register within Ray's 30 s, "
                    f"{START_ATTEMPTS} times; is the machine overloaded? ({first_line(exc)})"
                ) from None
            logger.warning("Ray's raylet did not register within 30 s (machine overloaded?); starting again")


# Seconds to wait for a cluster's GCS port before calling it unreachable
# (ray.init itself retries an unreachable address for minutes).
CONNECT_TIMEOUT = 10.0


def _reachable(address: str) -> None:
    """Fail fast, in one line, when HOST:PORT does not accept connections."""
    if address == "auto" or "://" in address:
        return
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise RoilqrError(f"--address must be auto or HOST:PORT, got {address!r}")
    try:
        socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT).close()
    except OSError as exc:
        raise RoilqrError(
            f"cannot reach the Ray cluster at {address} ({exc.strerror or exc}); is it up and the port right?"
        ) from None


def _noop() -> None:
    pass


def _stop_monitor() -> None:
    """Kill the embedded head's autoscaler monitor outright, before ``ray.shutdown``.

    Why: ``ray.shutdown`` stops the raylet, then the GCS, then sends the monitor
    SIGTERM; the monitor's handler reports its own termination to the GCS that is
    already gone, so it never exits in time and Ray waits out its fixed 1 s grace
    period before SIGKILL -- 1.0 s of the 1.2-1.5 s that an embedded run's
    shutdown took here.  An embedded cluster is one node that never scales and is discarded
    whole, so its monitor holds nothing to save.  Ray's own kill then finds the
    process gone and skips it.  Private attributes of Ray: anything unexpected
    leaves the monitor to ``ray.shutdown`` as before.
    """
    try:
        from ray._private import ray_constants, worker

        node = worker._global_node
        infos = list(node.all_processes.get(ray_constants.PROCESS_TYPE_MONITOR, ())) if node is not None else []
    except Exception:  # noqa: BLE001 - another Ray version's internals: its own shutdown handles it
        return
    for info in infos:
        try:
            process = info.process
            if process.poll() is None:
                process.kill()
                process.wait(timeout=1.0)  # reaped, not left a zombie
        except Exception:  # noqa: BLE001 - left to ray.shutdown's own kill
            pass


def connect(
    address: str | None = None, num_cpus: int | None = None, *, log_to_driver: bool = False
) -> Callable[[], None]:
    """Connect this process to Ray and return the matching shutdown function.

    Args:
        address: None for an embedded local cluster; ``"auto"`` or ``"HOST:PORT"``
            to join an existing one.
        num_cpus: CPUs of the embedded cluster (default ``os.cpu_count()``); an
            existing cluster's size is its own, so it is ignored there.
        log_to_driver: forward the workers' stdout/stderr to this process.
    """
    if ray.is_initialized():
        return _noop
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    quiet = dict(
        include_dashboard=False, log_to_driver=log_to_driver, logging_level=logging.WARNING, configure_logging=True
    )
    if address is None:
        if num_cpus is not None and not is_int(num_cpus, 1):
            raise ValueError(f"num_cpus must be an integer >= 1, got {num_cpus!r}")
        previous = os.environ.get("RAY_TMPDIR")
        temp_dir = previous or f"/tmp/roilqr-ray-{os.getpid()}"
        created = not os.path.exists(temp_dir)
        os.makedirs(temp_dir, exist_ok=True)
        os.environ["RAY_TMPDIR"] = temp_dir  # the workers and raylet see the same short path
        try:
            _start_embedded(num_cpus or os.cpu_count() or 1, temp_dir, quiet)
        except RoilqrError:
            if created:
                shutil.rmtree(temp_dir, ignore_errors=True)
            raise

        def shutdown() -> None:
            _stop_monitor()
            ray.shutdown()
            if previous is None:
                os.environ.pop("RAY_TMPDIR", None)
            if created:
                shutil.rmtree(temp_dir, ignore_errors=True)

        return shutdown
    if num_cpus is not None:
        logger.warning("num_cpus = %s is ignored when joining an existing cluster (%s)", num_cpus, address)
    quiet.pop("include_dashboard")  # the cluster's own setting
    _reachable(address)
    _init(address, address=address, **quiet)
    return ray.shutdown


__all__ = ["connect"]
