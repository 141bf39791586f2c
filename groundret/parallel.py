"""Fan-out on Ray, opt-in: ``--ray`` starts a local Ray cluster for the run, ``--ray-address
ADDR`` joins an existing one (``ray start --head`` on a machine, ``auto`` for the cluster this
machine belongs to). Without either, nothing changes and Ray is never imported.

``cluster(conf)`` yields a ``Pool`` (or None without Ray); ``Pool.map(fn, items)`` runs
``fn(item)`` as one Ray task an item (``fn`` a module-level function, so that workers import
it) and returns the results in the items' order, so a stage's output is written exactly as
the single process writes it. Workers on other machines need the same dataset path and the
package installed; a local cluster shares this machine's.
"""
from __future__ import annotations

import argparse
import contextlib
import os
from dataclasses import dataclass
from typing import Any, Callable, Iterator, Sequence

from groundret.errors import InputError


@dataclass(frozen=True)
class RayConf:
    start: bool = False          # --ray: a local cluster for this run
    address: str | None = None   # --ray-address: join this cluster
    workers: int | None = None   # a local cluster's worker CPUs (None: all of this machine's)

    @property
    def active(self) -> bool:
        return self.start or self.address is not None


def add_arguments(parser: argparse.ArgumentParser) -> None:
    group = parser.add_argument_group("fan-out on Ray (opt-in)")
    group.add_argument("--ray", action="store_true", help="fan the work out on a local Ray cluster started for this run (default: one process)")
    group.add_argument("--ray-address", default=None, metavar="ADDR",
                       help="fan the work out on the Ray cluster at ADDR (e.g. HOST:6379, or auto) (default: none)")
    group.add_argument("--ray-workers", type=int, default=None, metavar="N",
                       help="--ray: worker CPUs of the local cluster (default: all cores)")


def from_args(args: argparse.Namespace) -> RayConf:
    conf = RayConf(bool(args.ray), args.ray_address, args.ray_workers)
    if conf.start and conf.address is not None:
        raise InputError(None, "--ray starts a local cluster and --ray-address joins one: give one of them")
    if conf.workers is not None and conf.workers < 1:
        raise InputError(None, f"--ray-workers must be a positive integer, got {conf.workers}")
    return conf


class Pool:
    """Tasks on a running Ray cluster."""

    def __init__(self, workers: int) -> None:
        self.workers = max(1, int(workers))

    def map(self, fn: Callable[[Any], Any], items: Sequence[Any]) -> list[Any]:
        """``[fn(item) for item in items]``, one Ray task an item, in the items' order."""
        import ray

        task = ray.remote(num_cpus=1)(fn)
        return ray.get([task.remote(item) for item in items])


def split(items: Sequence[Any], parts: int) -> list[Sequence[Any]]:
    """``items`` cut into at most ``parts`` consecutive, nearly equal, non-empty slices."""
    parts = max(1, min(int(parts), len(items)))
    bounds = [round(i * len(items) / parts) for i in range(parts + 1)]
    return [items[a:b] for a, b in zip(bounds, bounds[1:]) if b > a]


def _probe(address: str, timeout_s: float = 5.0) -> None:
    """InputError unless something listens at ``address`` (HOST:PORT, or ray://HOST:PORT):
    Ray itself retries an unreachable head for minutes."""
    import socket

    where = address.split("://", 1)[-1]
    host, _, port = where.rpartition(":")
    if not host or not port.isdigit():
        raise InputError(None, f"--ray-address {address!r}: expected HOST:PORT (or auto)")
    try:
        socket.create_connection((host, int(port)), timeout=timeout_s).close()
    except OSError as exc:
        raise InputError(None, f"cannot start or join Ray (nothing answers at {address}: {exc.strerror or exc})") from None


@contextlib.contextmanager
def cluster(conf: RayConf) -> Iterator[Pool | None]:
    """A ``Pool`` on the cluster ``conf`` names (a local one is started and stopped here), or
    None where ``conf`` asks for no Ray. An address that cannot be joined is one InputError."""
    if not conf.active:
        yield None
        return
    import logging

    import ray

    kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": True,
                              "logging_level": logging.ERROR}
    if conf.address is not None and conf.address != "auto":
        _probe(conf.address)
    try:
        if conf.address is not None:
            ray.init(address=conf.address, **kwargs)
        else:
            ray.init(num_cpus=conf.workers or os.cpu_count() or 1, **kwargs)
    except Exception as exc:  # ConnectionError, RuntimeError, ValueError from ray.init
        reason = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise InputError(None, f"cannot start or join Ray ({reason[:200]})") from None
    try:
        yield Pool(int(ray.cluster_resources().get("CPU", 1)))
    finally:
        ray.shutdown()
