"""Connecting to Ray for offline work: a local instance on loopback, or an existing cluster (docs/ray.md).

Ray is an optional extra (``pip install -e ".[ray]"``); :func:`require_ray` names it when the package
is missing. :func:`connect` returns a :class:`RayConnection`:

- ``address`` None or ``"local"``: a new Ray instance on this machine, every server on loopback
  (``127.0.0.1``), no dashboard, its startup messages at WARNING. Ray resolves ``127.0.0.1`` to the
  machine's public address unless its ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER`` switch is off (a
  single-node instance: ``ray._private.services.get_node_ip_address`` then answers loopback), so
  that switch is set to ``0`` in this process before Ray is imported (and Ray's constant with it, if
  it was imported already). An instance that still comes up elsewhere is refused. Probed with Ray 2.61: the GCS,
  the raylet, the workers and the runtime-env agent then listen on 127.0.0.1 only.
- any other ``address`` (``auto``, ``HOST:PORT``, ``ray://HOST:PORT``): that cluster
  (``ray start --head`` / ``ray start --address``), left running when this process ends.
- Ray already initialized in this process (a test, a service restarted in-process): reused, and
  left as it was by :meth:`RayConnection.close`.

``ray.init`` replaces the process's SIGTERM handler (in the main thread); :func:`connect` puts the
previous one back, so ``sofastslam experiment`` still stops on SIGTERM as on Ctrl-C and ``serve``
keeps uvicorn's graceful shutdown. Ray's own processes block SIGINT (so a terminal's Ctrl-C reaches
only the driver) and share the fate of the process that started them (Linux ``PR_SET_PDEATHSIG``).
"""

from __future__ import annotations

import logging
import os
import signal
import sys
import threading
from dataclasses import dataclass
from types import ModuleType
from typing import Any

__all__ = ["RAY_EXTRA", "RayUnavailable", "RayConnection", "require_ray", "connect", "is_local"]

log = logging.getLogger(__name__)

RAY_EXTRA = 'pip install -e ".[ray]"'
_LOOPBACK = "127.0.0.1"
_SINGLE_NODE_SWITCH = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


class RayUnavailable(RuntimeError):
    """Ray is not installed, or the cluster cannot be reached (a user's error: the CLI prints one line)."""

    user_error = True


def is_local(address: str | None) -> bool:
    """True for a new local instance (no address, or ``"local"``)."""
    return address is None or address == "local"


def require_ray(what: str = "--ray", local: bool = False) -> ModuleType:
    """The ``ray`` module; :class:`RayUnavailable` naming the extra when it is not installed.

    ``local``: a local instance will be started, so Ray's single-node switch is turned on first (it is
    read when Ray is imported; where Ray was imported already, its constant is set as well). Never for a
    cluster: the driver would then advertise 127.0.0.1 to the other nodes."""
    if local:
        os.environ[_SINGLE_NODE_SWITCH] = "0"
    try:
        import ray
    except ImportError as exc:
        raise RayUnavailable(f"{what} needs the ray package, an optional extra: {RAY_EXTRA} ({exc})") from None
    if local:
        constants = sys.modules.get("ray._private.ray_constants")
        if constants is not None and getattr(constants, "ENABLE_RAY_CLUSTER", False):
            # imported before the switch was set: services.get_node_ip_address reads this at call time
            constants.ENABLE_RAY_CLUSTER = False
    return ray


@dataclass
class RayConnection:
    """A connection to Ray made by :func:`connect`; :meth:`close` ends only what it started."""

    address: str
    local: bool
    owned: bool  # this process called ray.init (and so calls ray.shutdown)

    def resources(self) -> dict[str, float]:
        """The cluster's total resources (``CPU``, memory, ...)."""
        import ray

        return {str(k): float(v) for k, v in ray.cluster_resources().items()}

    def cpus(self) -> int:
        return max(int(self.resources().get("CPU", 1)), 1)

    def describe(self) -> dict[str, Any]:
        import ray

        return {"address": self.address, "local": self.local, "ray": ray.__version__, "cpus": self.cpus(),
                "nodes": sum(1 for n in ray.nodes() if n.get("Alive"))}  # fmt: skip

    def close(self) -> None:
        """``ray.shutdown()`` if this connection started Ray here (a local instance ends with it)."""
        if not self.owned:
            return
        import ray

        self.owned = False
        ray.shutdown()


def _initialized() -> bool:
    mod = sys.modules.get("ray")
    return bool(mod is not None and getattr(mod, "is_initialized", lambda: False)())


def connect(address: str | None = None, *, num_cpus: int | None = None, what: str = "--ray") -> RayConnection:
    """Ray for this process: a local instance on loopback (``address`` None / ``"local"``) or a cluster.

    ``num_cpus``: the CPUs of a new local instance (default: the machine's cores); ignored for a
    cluster. :class:`RayUnavailable` when Ray is missing or the cluster cannot be reached.
    """
    ray = require_ray(what, local=is_local(address) and not _initialized())
    if ray.is_initialized():
        ctx = ray.get_runtime_context()
        log.info("ray: reusing this process's connection (%s)", ctx.gcs_address)
        return RayConnection(address=str(ctx.gcs_address), local=is_local(address), owned=False)
    kw: dict[str, Any] = {"log_to_driver": False, "logging_level": logging.WARNING, "include_dashboard": False}
    if is_local(address):
        kw.update(address="local", _node_ip_address=_LOOPBACK)
        if num_cpus is not None:
            if num_cpus < 1:
                raise ValueError(f"num_cpus: expected at least 1, got {num_cpus}")
            kw["num_cpus"] = int(num_cpus)
    else:
        kw["address"] = address
        kw.pop("include_dashboard")  # a cluster's dashboard is the cluster's business
    in_main = threading.current_thread() is threading.main_thread()
    old_term = signal.getsignal(signal.SIGTERM) if in_main else None
    try:
        ray.init(**kw)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        raise RayUnavailable(f"{what} {address or 'local'}: cannot start or reach Ray: {exc}") from None
    finally:
        if in_main and old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
    gcs = str(ray.get_runtime_context().gcs_address)
    if is_local(address) and not gcs.startswith(_LOOPBACK + ":"):
        ray.shutdown()
        raise RayUnavailable(f"{what}: the local Ray instance came up at {gcs}, not on loopback; refusing it "
                             f"(is {_SINGLE_NODE_SWITCH} set to something else in the environment?)")
    log.info("ray: %s at %s", "started a local instance" if is_local(address) else "connected to", gcs)
    return RayConnection(address=gcs, local=is_local(address), owned=True)
