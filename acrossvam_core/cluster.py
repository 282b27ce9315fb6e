"""Sharding work across a Ray cluster: the optional ``ray`` extra (``pip install -e .[ray]``).

``--ray`` on ``data generate``, the importers, ``eval`` and ``log`` is ``off`` (the default: this
process and its own workers), ``auto`` (the cluster this machine already belongs to, through
``RAY_ADDRESS`` or ``ray start``, else a local one started here) or an ADDRESS (``HOST:6379``,
``ray://HOST:10001``). Each caller cuts its work into shards (SimVRS units, episodes, clips) and
runs one Ray task per shard with :func:`map_ordered`; the results come back in shard order, and the
caller writes them exactly as the single-process path would, so the outputs are identical (the
tests check bytes and metrics).

Ray is imported only inside these functions: the CLI starts without it, and a machine without the
extra gets one clear line (:class:`~acrossvam_core.errors.UsageError`) only when it asks for Ray.
Every node needs the same install (the package and its data files at the same version); workers
get this process's ``MUJOCO_GL``, ``HF_HUB_OFFLINE`` and ``ACROSSVAM_*`` settings.
"""

from __future__ import annotations

import contextlib
import itertools
import os
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from typing import Any, TypeVar

from acrossvam_core.errors import UsageError

RAY_OFF = "off"
_NONE = object()  # no shared object
RAY_AUTO = "auto"
PASSED_ENV = ("MUJOCO_GL", "PYOPENGL_PLATFORM", "HF_HUB_OFFLINE", "TRANSFORMERS_OFFLINE", "PYTHONPATH")
T = TypeVar("T")
R = TypeVar("R")


def check_ray(target: str) -> str:
    """``off``, ``auto`` or a cluster address (anything else that is not empty); UsageError otherwise."""
    if not target or not target.strip():
        raise UsageError("--ray takes off, auto or a cluster address (HOST:PORT, ray://HOST:PORT)")
    return target.strip()


def uses_ray(target: str | None) -> bool:
    """Whether ``--ray`` asks for a cluster (anything but ``off``)."""
    return target is not None and check_ray(target) != RAY_OFF


def _ray() -> Any:
    try:
        import ray
    except ImportError:
        raise UsageError(
            "--ray needs the optional Ray extra: pip install -e '.[ray]' (or scripts/setup.sh --dev)"
        ) from None
    return ray


def worker_env() -> dict[str, str]:
    """The environment variables Ray workers get from this process (:data:`PASSED_ENV`, ``ACROSSVAM_*``)."""
    keep = {k: v for k, v in os.environ.items() if k in PASSED_ENV or k.startswith("ACROSSVAM_")}
    return dict(sorted(keep.items()))


@contextlib.contextmanager
def connected(target: str) -> Iterator[Any]:
    """Ray connected to ``target`` for the block (``auto``: the machine's cluster, else a new local
    one; else that address), and disconnected after it; a Ray already initialised by the caller (a
    test, a notebook) is used as it is and left running."""
    ray = _ray()
    if ray.is_initialized():
        yield ray
        return
    address = None if check_ray(target) == RAY_AUTO else target
    try:
        ray.init(
            address=address,
            include_dashboard=False,
            log_to_driver=True,
            runtime_env={"env_vars": worker_env()},
            configure_logging=False,
        )
    except ConnectionError as err:
        raise UsageError(f"--ray {target}: cannot reach the Ray cluster ({err})") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def cluster_cpus(ray: Any) -> int:
    """The CPUs the connected cluster has (at least 1)."""
    return max(1, int(ray.cluster_resources().get("CPU", 1)))


def shard_size(n: int, cpus: int, most: int = 16) -> int:
    """Items per task for ``n`` items on ``cpus`` CPUs: about two tasks per CPU (a slow task then
    rarely runs alone at the end), at most ``most`` items (what one task holds in memory)."""
    return max(1, min(most, -(-n // (2 * max(1, cpus)))))


def chunks(items: Iterable[T], size: int) -> Iterator[list[T]]:
    """``items`` in consecutive lists of ``size`` (the last may be shorter), read lazily."""
    it = iter(items)
    while chunk := list(itertools.islice(it, size)):
        yield chunk


def map_ordered(
    fn: Callable[..., R],
    items: Iterable[Any],
    *,
    target: str,
    shared: Any = _NONE,
    in_flight: int | None = None,
    pool: str | None = None,
) -> Iterator[R]:
    """``fn(item)`` (``fn(shared, item)`` when ``shared`` is given: an object every task reads, a
    model, sent to the cluster once) for every item as Ray tasks, one CPU each, on the cluster
    ``target``; yielded in item order as each becomes available. ``items`` is read as tasks are
    submitted, at most ``in_flight`` (default: twice the cluster's CPUs) ahead of the caller, so
    neither the inputs nor the results pile up. A task's exception is raised here (its own type
    where it pickles). ``pool`` names a worker pool of its own (Ray keeps workers apart by runtime
    environment): SimVRS tasks hold an EGL context, after which importing ``torch._dynamo`` (LPIPS,
    the text tower) crashes a process, so no other task may run in their workers."""
    with connected(target) as ray:
        options: dict[str, Any] = {"num_cpus": 1, "max_retries": 0}
        if pool is not None:
            options["runtime_env"] = {"env_vars": {**worker_env(), "ACROSSVAM_RAY_POOL": pool}}
        remote = ray.remote(**options)(_call)
        head = () if shared is _NONE else (ray.put(shared),)
        limit = in_flight or 2 * cluster_cpus(ray)
        pending: deque[Any] = deque()
        todo = iter(items)
        for item in _take(todo, limit):
            pending.append(remote.remote(fn, *head, item))
        while pending:
            result = _get(ray, pending.popleft())
            for item in _take(todo, 1):
                pending.append(remote.remote(fn, *head, item))
            yield result


_END = object()


def ordered_map(fn: Callable[[T], R], items: Iterable[T], *, ray: str = RAY_OFF) -> Iterator[R]:
    """``fn`` over ``items`` in order: in this process (``ray`` off), else one Ray task per item on
    the cluster ``ray`` (:func:`map_ordered`)."""
    if not uses_ray(ray):
        return map(fn, items)
    return map_ordered(fn, items, target=ray)


def _take(items: Iterator[T], n: int) -> Iterable[T]:
    """Up to ``n`` more items of ``items``."""
    for _ in range(n):
        item = next(items, _END)
        if item is _END:
            return
        yield item  # type: ignore[misc]


def _call(fn: Callable[..., R], *args: Any) -> R:
    """What one Ray task runs (a module-level function, so workers import it by name)."""
    return fn(*args)


def _get(ray: Any, ref: Any) -> Any:
    """``ray.get`` that re-raises a task's own exception (an AcrossVAMError stays one clear line)."""
    try:
        return ray.get(ref)
    except ray.exceptions.RayTaskError as err:
        cause = err.as_instanceof_cause()
        original = getattr(err, "cause", None)
        raise (original if isinstance(original, BaseException) else cause) from None


def contiguous_shards(n: int, shards: int) -> list[range]:
    """``range(n)`` cut into at most ``shards`` contiguous, near-equal, non-empty pieces, in order."""
    shards = max(1, min(shards, n))
    edges = [round(i * n / shards) for i in range(shards + 1)]
    return [range(a, b) for a, b in itertools.pairwise(edges) if b > a]
