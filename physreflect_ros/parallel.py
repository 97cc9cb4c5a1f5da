"""Embarrassingly parallel jobs (eval episodes, oracle rollouts): here, in local worker processes, or on Ray.

Every worker runs torch and BLAS on one thread, so W workers use W cores and each computes exactly
what a single process computes: the records are the same whichever runs them. With `ray` set, the
jobs are Ray tasks of one CPU each on the cluster at that address ('auto': the cluster started on
this machine with `ray start`; 'local': a private instance on this machine's cores, bound to
127.0.0.1). Ray's usage statistics are switched off: nothing here contacts an outside address.
This module imports nothing of the package (the floor every other folder may use).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import socket
import tempfile
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
RAY_VERSION = "2.61.0"  # requirements.txt pins the same


class ParallelError(RuntimeError):
    """The parallel backend could not start (Ray missing or unreachable)."""


def _worker_init() -> None:
    # the BLAS pools were sized from the environment the worker was started with; torch's too
    import torch

    torch.set_num_threads(1)


def single_thread_pool(workers: int) -> Any:
    """A spawn-context pool of workers that each run torch and BLAS on one thread."""
    ctx = mp.get_context("spawn")
    # children read these when numpy/torch start: set before spawning, restored afterwards
    saved = {k: os.environ.get(k) for k in THREAD_VARS}
    os.environ.update(dict.fromkeys(THREAD_VARS, "1"))
    try:
        return ctx.Pool(workers, initializer=_worker_init)
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


_RAY_WORKER: dict[str, bool] = {}


def _ray_call(fn: Callable[[Any], Any], item: Any) -> Any:
    if not _RAY_WORKER.get("ready"):  # once per Ray worker process
        _worker_init()
        _RAY_WORKER["ready"] = True
    return fn(item)


def _ray_address(address: str) -> str:
    """host:port of the cluster address names ('auto': the one `ray start` recorded on this machine)."""
    if address == "auto":
        rec = Path(tempfile.gettempdir()) / "ray" / "ray_current_cluster"
        if not rec.is_file():
            msg = ("--ray auto: no Ray cluster was started on this machine (start one with `ray start --head "
                   "--node-ip-address 127.0.0.1 --num-cpus N`, or give an address or 'local')")
            raise ParallelError(msg)
        address = rec.read_text(encoding="utf-8").strip()
    return address.removeprefix("ray://")


def _check_reachable(address: str, timeout_s: float = 5.0) -> None:
    # Ray itself retries a dead address for minutes; a plain TCP connect says at once whether anyone listens
    host, _, port = address.rpartition(":")
    if not host or not port.isdigit():
        msg = f"--ray {address!r}: expected HOST:PORT, 'auto' or 'local'"
        raise ParallelError(msg)
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s):
            pass
    except OSError as exc:
        msg = (f"cannot reach the Ray cluster at {address} ({exc.strerror or exc}); start its head there with "
               f"`ray start --head --port {port}` or check the address")
        raise ParallelError(msg) from None


def ray_init(address: str) -> Any:
    """Connect to (or, for 'local', start) a Ray cluster with one-thread workers; returns the ray module."""
    os.environ["RAY_USAGE_STATS_ENABLED"] = "0"
    try:
        import ray
    except ImportError:
        msg = f"--ray needs the ray package ({RAY_VERSION}, installed by `make setup`)"
        raise ParallelError(msg) from None
    if ray.is_initialized():
        return ray
    env = {"env_vars": {**dict.fromkeys(THREAD_VARS, "1"), "RAY_USAGE_STATS_ENABLED": "0"}}
    if address == "local":
        # address "local": a new instance even where `ray start` left a cluster file behind
        kw: dict[str, Any] = {"address": "local", "num_cpus": os.cpu_count() or 1, "include_dashboard": False,
                              "_node_ip_address": "127.0.0.1"}
    else:
        target = _ray_address(address)
        _check_reachable(target)
        kw = {"address": target}
        if target.rpartition(":")[0] in ("127.0.0.1", "localhost"):
            kw["_node_ip_address"] = "127.0.0.1"  # a cluster on loopback: join it on loopback (Ray picks the LAN IP)
    try:
        ray.init(runtime_env=env, configure_logging=False, log_to_driver=True, **kw)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        msg = f"cannot start or join the Ray cluster {address!r}: {exc}"
        raise ParallelError(msg) from None
    return ray


def ray_cpus(address: str) -> int:
    """The CPUs the Ray cluster at address offers (connecting first)."""
    ray = ray_init(address)
    return int(ray.cluster_resources().get("CPU", 0))


def map_unordered(fn: Callable[[Any], Any], items: Iterable[Any], *, workers: int = 1,
                  ray: str | None = None) -> Iterator[Any]:
    """fn(item) for every item, yielded as each finishes (fn must be a module-level function).

    ray None and workers 1: in this process, in order; workers > 1: a local spawn pool; ray set: one
    Ray task per item on that cluster (workers is then ignored: the cluster's CPUs decide).
    """
    todo = list(items)
    if not todo:
        return
    if ray:
        mod = ray_init(ray)
        remote = mod.remote(num_cpus=1, max_retries=0)(_ray_call)
        pending = [remote.remote(fn, item) for item in todo]
        try:
            while pending:
                done, pending = mod.wait(pending, num_returns=1)
                try:
                    yield mod.get(done[0])
                except mod.exceptions.RayTaskError as exc:
                    # the job's own error (it names the job), not Ray's wrapper around it
                    cause = exc.as_instanceof_cause() if hasattr(exc, "as_instanceof_cause") else exc
                    raise cause from None
        finally:
            for ref in pending:  # interrupted or failed: leave no task running on the cluster
                mod.cancel(ref, force=True)
        return
    if workers <= 1 or len(todo) == 1:
        for item in todo:
            yield fn(item)
        return
    with single_thread_pool(min(workers, len(todo))) as pool:
        yield from pool.imap_unordered(fn, todo, chunksize=1)
