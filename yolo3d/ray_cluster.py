"""The Ray cluster that a `--ray` command runs on: one started on this machine for the command
alone, or a running cluster at an address.

Ray is optional (the `ray` extra): it is imported here, when a command asks for it, never when
`yolo3d.cli` or this module is imported, and its absence is one line naming the extra.

    --ray            ADDRESS "local": a Ray started here for the command (as many CPUs as this
                     process may run on, listening on loopback only) and stopped after it
    --ray auto       the cluster already running on this machine (`ray start`, $RAY_ADDRESS)
    --ray HOST:PORT  a cluster's head node (its GCS address); ray://HOST:10001 for Ray Client
"""
from __future__ import annotations

import contextlib
import importlib
import importlib.util
import ipaddress
import logging
import os
from dataclasses import dataclass
from types import ModuleType
from typing import Iterator

INSTALL_HINT = "pip install 'yolo3d[ray]'"
LOCAL = "local"
# Ray's own switch for multi-node clusters: with it off, a node takes the loopback address
# instead of the machine's routable one, so a Ray started for one command serves no one else.
_LOOPBACK_ONLY = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}


class RayUnavailable(ValueError):
    """Ray (or the part of it a command needs) is not installed; the message says what to
    install. A ValueError, so that the command line prints it as one line and exits 2."""


def import_ray(*parts: str) -> ModuleType:
    """`import ray` and its parts named in `parts` ("data", "serve") -> the ray module.
    RayUnavailable, naming the `ray` extra, when any of them is not installed."""
    try:
        ray = importlib.import_module("ray")
        for part in parts:
            importlib.import_module(f"ray.{part}")
    except ImportError as e:
        what = f"ray[{','.join(parts)}]" if parts else "Ray"
        raise RayUnavailable(f"{what} is not installed ({e}); install it with "
                             f"{INSTALL_HINT}") from None
    return ray


def require_ray() -> None:
    """RayUnavailable, naming the `ray` extra, unless Ray is installed: the check a command
    makes first, without importing Ray (see connected) -> None."""
    try:
        found = importlib.util.find_spec("ray") is not None
    except ImportError as e:
        raise RayUnavailable(f"Ray is not installed ({e}); install it with "
                             f"{INSTALL_HINT}") from None
    if not found:
        raise RayUnavailable(f"Ray is not installed; install it with {INSTALL_HINT}")


def local_cpus() -> int:
    """The number of CPUs this process may run on (its affinity mask, not the machine's count,
    so a container or `taskset` limit holds) -> at least 1."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # no affinity masks on this OS
        return max(1, os.cpu_count() or 1)


@dataclass(frozen=True)
class Cluster:
    """A connected Ray: the `ray` module, the CPUs the cluster had when connected, and whether
    it was started for this command (and so is stopped with it)."""

    ray: ModuleType
    cpus: int
    local: bool


def _is_loopback(address: str) -> bool:
    """Whether a cluster address (HOST:PORT) names this machine's loopback interface."""
    host = address.rpartition(":")[0].strip("[]")
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:  # a host name, "auto", ray://...
        return False


@contextlib.contextmanager
def connected(address: str = LOCAL, parts: tuple[str, ...] = (), *, num_cpus: int | None = None,
              log_to_driver: bool = True) -> Iterator[Cluster]:
    """Ray for the `with` block -> a Cluster. address "local" starts a Ray here (num_cpus CPUs,
    default local_cpus(); no dashboard; loopback only when ray was not imported before; its
    files under $RAY_TMPDIR, else /tmp/ray) and stops it at the end; any other address connects
    to that running cluster and only disconnects. `parts` are imported first (import_ray).
    log_to_driver: the actors' output on this stderr. RayUnavailable without Ray; ValueError
    when this process is already connected, or when nothing answers at `address`."""
    local = address == LOCAL
    # Read by Ray when it is first imported (so the callers import it here, not before) and
    # by the processes it starts, which inherit it; only where the user has not set it. A
    # driver joining a Ray on the loopback address needs it too: else Ray swaps 127.0.0.1 for
    # the machine's routable address, where that Ray does not listen.
    loopback = local or _is_loopback(address)
    unset = [k for k in _LOOPBACK_ONLY if k not in os.environ] if loopback else []
    os.environ.update({k: _LOOPBACK_ONLY[k] for k in unset})
    try:
        ray = import_ray(*parts)
        if ray.is_initialized():
            raise ValueError("Ray is already initialised in this process: call the function "
                             "that runs on it directly instead")
        options = dict(logging_level=logging.WARNING, log_to_driver=log_to_driver)
        if local:
            ray.init(address=LOCAL, num_cpus=num_cpus or local_cpus(), include_dashboard=False,
                     **options)
    finally:
        for key in unset:
            del os.environ[key]
    if not local:
        try:
            ray.init(address=address, **options)
        except ConnectionError as e:
            raise ValueError(f"--ray {address}: no Ray cluster answers there ({e})") from None
    try:
        yield Cluster(ray, int(ray.cluster_resources().get("CPU", 0)), local)
    finally:
        ray.shutdown()  # a local Ray stops; from a running cluster, only this driver leaves
