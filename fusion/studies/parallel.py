"""Independent jobs run here, in local processes or on a Ray cluster: one :class:`Backend` for
the paper's experiment grid, offline smoothing and sweeps. The executor schedules
(``concurrent.futures.ProcessPoolExecutor`` or Ray tasks); callers only handle results as they arrive.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import ipaddress
import multiprocessing
import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any, TypeVar

Item = TypeVar("Item")
LOCAL_RAY = "local"  # ray.init's address for a Ray started in this process
LOOPBACK = "127.0.0.1"


class JobsFailed(RuntimeError):
    """Some jobs raised or their worker died; every other job's result was kept."""

    def __init__(self, failures: Sequence[tuple[Any, BaseException]]) -> None:
        self.failures = list(failures)
        first = self.failures[0][1]
        super().__init__(f"{len(self.failures)} job(s) failed, the first with {type(first).__name__}: {first}")


@dataclasses.dataclass(frozen=True)
class Backend:
    """Where independent jobs run: in this process (``workers`` 1), in ``workers`` local processes,
    or as Ray tasks (one CPU each) on the cluster at ``ray_address`` ("auto", "HOST:PORT",
    "ray://HOST:10001", or "local" to start one here, listening on ``ray_bind``: see
    :func:`ray_session`). Local workers and Ray tasks run torch on one thread: two processes with
    default threads on two cores run about 100× slower."""

    workers: int = 1
    ray_address: str | None = None
    ray_bind: str = LOOPBACK

    def __post_init__(self) -> None:
        if self.workers < 1:
            raise ValueError(f"workers must be at least 1, got {self.workers}")

    def map_unordered(self, fn: Callable[..., Any], items: Iterable[Item], *,
                      shared: dict[str, Any]) -> Iterator[tuple[Item, Any]]:
        """``(item, fn(item, **shared))`` for each item, in the order they finish. ``shared`` is sent
        once per worker (Ray: once to the object store), ``items`` one each. Jobs that raise do not
        stop the others; :class:`JobsFailed` is raised once every other job has been yielded."""
        items = list(items)
        if not items:
            return
        if self.ray_address is not None:
            yield from _map_ray(fn, items, shared=shared, address=self.ray_address, bind=self.ray_bind)
        elif self.workers == 1:
            failures = []
            for item in items:
                try:
                    result = fn(item, **shared)
                except Exception as err:  # noqa: BLE001 - reported with the others at the end
                    failures.append((item, err))
                    continue
                yield item, result
            if failures:
                raise JobsFailed(failures)
        else:
            yield from _map_processes(fn, items, shared=shared, workers=self.workers)


_worker_call: Callable[[Any], Any] | None = None


def _init_worker(fn: Callable[..., Any], shared: dict[str, Any]) -> None:
    global _worker_call
    from fusion.learned.threads import one_thread

    one_thread()
    _worker_call = functools.partial(fn, **shared)


def _call_in_worker(item: Any) -> Any:
    assert _worker_call is not None, "the pool's initializer did not run"
    return _worker_call(item)


def _map_processes(fn, items, *, shared, workers):
    # Not fork: a child forked from this process inherits torch's thread pools and can deadlock in
    # them. The fork server is a fresh process that has only imported fn's module (torch with it)
    # and forks each worker from there: workers start in milliseconds, not the seconds a spawned
    # one spends importing torch, and later pools reuse the same server.
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload([fn.__module__])
    failures = []
    with ProcessPoolExecutor(max_workers=min(workers, len(items)), mp_context=context, initializer=_init_worker,
                             initargs=(fn, shared)) as pool:
        futures = {pool.submit(_call_in_worker, item): item for item in items}
        try:
            for future in as_completed(futures):
                try:
                    result = future.result()
                except Exception as err:  # noqa: BLE001 - a raising job, or BrokenProcessPool when a worker died
                    failures.append((futures[future], err))
                    continue
                yield futures[future], result
        finally:
            pool.shutdown(cancel_futures=True)
    if failures:
        raise JobsFailed(failures)


def _ray_call(fn: Callable[..., Any], shared: dict[str, Any], item: Any) -> Any:
    from fusion.learned.threads import one_thread

    one_thread()
    return fn(item, **shared)


@contextlib.contextmanager
def ray_session(address: str | None, *, num_cpus: int | None = None, bind: str = LOOPBACK) -> Iterator[Any]:
    """The ``ray`` module, connected for the ``with`` block: to the cluster at ``address``, or to a Ray
    started here (``address`` None or "local", ``num_cpus`` CPUs) whose servers listen on ``bind``
    only: loopback unless widened (``--ray-bind``), since Ray runs whatever code reaches its ports.
    A Ray this process already had initialised is used as it is and left running."""
    local = address in (None, LOCAL_RAY)
    if not local and not _is_loopback(bind):
        raise ValueError(f"--ray-bind {bind}: where a Ray started here listens; the Ray at {address} is not")
    if local and _is_loopback(bind):
        # Ray's servers listen on the node's address (older Ray: on every interface unless that is
        # 127.0.0.1). ray.init turns a loopback _node_ip_address into the machine's own address, except
        # in Ray's single-machine mode, which this variable selects when ray is imported: then the
        # node is 127.0.0.1.
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    try:
        import ray
    except ImportError as err:
        raise ValueError("Ray is not installed: pip install 'pivot-fusion[ray]'") from err
    started = not ray.is_initialized()
    if started:
        kwargs = {"address": LOCAL_RAY, "num_cpus": num_cpus} if local else {"address": address}
        if local and not _is_loopback(bind):
            kwargs["_node_ip_address"] = bind
        ray.init(include_dashboard=False, **kwargs)
    try:
        if started and local and _is_loopback(bind) and not _is_loopback(ray.util.get_node_ip_address()):
            raise ValueError(f"the Ray started here listens on {ray.util.get_node_ip_address()}, not on loopback "
                             "(ray was imported before it could be asked for a single-machine Ray); set "
                             "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0, or pass --ray-bind with that address")
        yield ray
    finally:
        if started:
            ray.shutdown()


def _is_loopback(host: str) -> bool:
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return host == "localhost"


def _map_ray(fn, items, *, shared, address, bind):
    with ray_session(address, bind=bind) as ray:
        task = ray.remote(num_cpus=1)(_ray_call)  # Ray retries a task whose worker died, not one that raised
        shared_ref = ray.put(shared)  # one copy in the object store, not one per task
        refs = {task.remote(fn, shared_ref, item): item for item in items}
        pending, failures = list(refs), []
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            try:
                result = ray.get(done[0])
            except Exception as err:  # noqa: BLE001 - RayTaskError (the job raised) or a lost worker
                failures.append((refs[done[0]], err))
                continue
            yield refs[done[0]], result
        if failures:
            raise JobsFailed(failures)
