"""The Ray executor: a build's work units as Ray tasks and actors (optional: `pip install -e ".[ray]"`).

    rubik build ... --executor ray                     # a local Ray instance on this machine
    ray start --head && rubik build ... --executor ray --ray-address auto     # an existing cluster

- `map(fn, items, cpus=)`: one Ray task per item (lift: a scene with its COLMAP threads as
  its CPU request; pairs: a scene; dense: a (scene, chunk) of candidate pairs). Ray retries a
  task whose worker process dies (`max_retries`); an exception raised by the task is not
  retried and reaches the driver as the original (RubikError) exception.
- `map_stateful(Worker, args, items, gpu=)`: an actor pool, one `Worker(*args)` per actor
  (depth: the model is loaded once per actor), with a GPU per actor when the provider runs
  on CUDA; items are streamed to the actors in batches as they free up.

Every unit reads and writes the shared work folder (a path every node must see, e.g. NFS);
results travel back to the driver only as small summaries. Retries are counted by a small
actor that each unit reports its start to, so the per-stage summary can say how many units
ran more than once. The Ray dashboard (with `ray[default]`) shows the rest.
"""
from __future__ import annotations

import os
import time
from collections import defaultdict

import ray
from ray.util import ActorPool

from rubik_dataset.builder.executors import StageStats, timed_call
from rubik_dataset.errors import ConfigError, RubikError


@ray.remote(num_cpus=0)
class _Attempts:
    """Counts the starts of every unit: a unit started more than once was retried. Also knows
    which worker process runs which unit (fault-injection tests kill one of those)."""

    def __init__(self):
        self.starts: dict[str, int] = defaultdict(int)
        self.running: dict[int, str] = {}

    def start(self, key: str, pid: int) -> None:
        self.starts[key] += 1
        self.running[pid] = key

    def finish(self, pid: int) -> None:
        self.running.pop(pid, None)

    def running_pids(self, stage: str) -> list[int]:
        return [pid for pid, key in self.running.items() if key.startswith(f"{stage}#")]

    def retries(self, prefix: str) -> int:
        return sum(n - 1 for k, n in self.starts.items() if k.startswith(prefix) and n > 1)


def _recorded(attempts, key: str, get_fn, item):
    """Run `get_fn()(item)` (timed) as unit `key`: its start is recorded, and waited for, before
    the function is fetched (unpickling it imports the package, seconds in a fresh worker, and
    a worker killed then is counted as retried too); its end is recorded however it ends."""
    ray.get(attempts.start.remote(key, os.getpid()))
    try:
        return timed_call(get_fn(), item)
    finally:
        attempts.finish.remote(os.getpid())


def _run_unit(fn_box, item, key: str, attempts):
    return _recorded(attempts, key, lambda: ray.get(fn_box[0]), item)


class _Actor:
    """An actor holding one stateful worker (e.g. a depth model)."""

    def __init__(self, worker_cls, args):
        self.worker = worker_cls(*args)

    def run(self, item, key: str, attempts):
        return _recorded(attempts, key, lambda: self.worker, item)


def _unwrap(err: Exception) -> Exception:
    """The task's own exception for a RayTaskError (a RubikError keeps its one-line message)."""
    cause = getattr(err, "cause", None)
    if isinstance(cause, RubikError):
        return cause
    return RubikError(f"a Ray task failed: {err}") if not isinstance(err, RubikError) else err


class RayExecutor:
    name = "ray"

    def __init__(self, address: str | None = None, num_cpus: int | None = None, max_retries: int = 3,
                 **init_kwargs):
        if int(max_retries) < 0:
            raise ConfigError(f"max_retries must be >= 0, got {max_retries}")
        self.max_retries = int(max_retries)
        self._owns = False
        if not ray.is_initialized():
            kwargs = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False, **init_kwargs}
            try:
                if address is None:  # a local instance: this machine's CPUs unless told otherwise
                    ray.init(num_cpus=num_cpus, **kwargs)
                else:
                    ray.init(address=address, **kwargs)
            except (ConnectionError, RuntimeError, ValueError) as e:
                raise RubikError(f"cannot start or join Ray at {address or 'a local instance'}: {e}. For a cluster, "
                                 "run `ray start --head` on the head node and pass --ray-address auto "
                                 "(or host:port)") from None
            self._owns = True
        self.address = address
        self.stats: dict[str, StageStats] = defaultdict(StageStats)
        self._attempts = _Attempts.remote()
        self._seq = 0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        if self._owns and ray.is_initialized():
            ray.shutdown()
            self._owns = False

    def describe(self) -> str:
        cpus = ray.cluster_resources().get("CPU", 0) if ray.is_initialized() else 0
        return f"ray ({'local instance' if self.address is None else self.address}, {int(cpus)} CPUs)"

    def running_unit_pids(self, stage: str) -> list[int]:
        """PIDs of the worker processes inside a unit of `stage` now (its start recorded)."""
        return ray.get(self._attempts.running_pids.remote(stage))

    def _prefix(self, stage: str) -> str:
        self._seq += 1
        return f"{stage}#{self._seq}/"

    def map(self, fn, items, *, cpus: int = 1, stage: str = "", retries: int | None = None):
        items = list(items)
        st = self.stats[stage]
        t0 = time.perf_counter()
        prefix = self._prefix(stage)
        task = ray.remote(_run_unit).options(num_cpus=max(1, int(cpus)), name=f"rubik.{stage or 'unit'}",
                                             max_retries=self.max_retries if retries is None else retries)
        fn_ref = ray.put(fn)
        # fn_ref inside a list: Ray does not resolve it before the task body runs (see _run_unit)
        pending = {task.remote([fn_ref], it, f"{prefix}{k}", self._attempts): k for k, it in enumerate(items)}
        st.workers = max(st.workers, int(ray.cluster_resources().get("CPU", 1) // max(1, int(cpus))))

        def finished():
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                pending.pop(done[0])
                yield lambda ref=done[0]: ray.get(ref)

        def cancel_rest():  # a failure (or the caller stopping early) cancels what is left
            for ref in pending:
                ray.cancel(ref, force=True)

        yield from self._collect(st, prefix, t0, finished(), cancel_rest)

    def map_stateful(self, worker_cls, args: tuple, items, *, gpu=False, stage: str = "", pool_size: int | None = None):
        items = list(items)
        st = self.stats[stage]
        if not items:
            return
        t0 = time.perf_counter()
        prefix = self._prefix(stage)
        res = ray.cluster_resources()
        num_gpus = 1 if gpu is True or (gpu == "auto" and res.get("GPU", 0) >= 1) else 0
        if num_gpus and res.get("GPU", 0) < 1:
            raise RubikError(f"stage {stage}: the provider runs on CUDA but the Ray cluster has no GPU "
                             "(set its device to cpu, or add GPU nodes)")
        slots = int(res.get("GPU", 0)) if num_gpus else int(res.get("CPU", 1))
        n = max(1, min(len(items), pool_size or slots))
        actor_cls = ray.remote(_Actor).options(num_cpus=1, num_gpus=num_gpus, max_restarts=self.max_retries,
                                               max_task_retries=self.max_retries)
        actors = [actor_cls.remote(worker_cls, args) for _ in range(n)]
        st.workers = max(st.workers, n)
        pool = ActorPool(actors)
        for k, it in enumerate(items):
            pool.submit(lambda a, v: a.run.remote(v[1], f"{prefix}{v[0]}", self._attempts), (k, it))

        def finished():
            while pool.has_next():
                yield pool.get_next_unordered

        def kill_actors():
            for a in actors:
                ray.kill(a)

        yield from self._collect(st, prefix, t0, finished(), kill_actors)

    def _collect(self, st: StageStats, prefix: str, t0: float, finished, cleanup):
        """Yield each unit's output as it finishes (`finished` yields a getter per unit) and add
        its CPU-seconds to the stage's stats; however the caller stops (a failure, an early
        break), `cleanup` runs and the stage's retries and wall time are recorded."""
        try:
            for get in finished:
                try:
                    out, cpu = get()
                except ray.exceptions.RayTaskError as e:
                    raise _unwrap(e) from None
                st.cpu_s += cpu
                st.units += 1
                yield out
        finally:
            cleanup()
            st.retries += ray.get(self._attempts.retries.remote(prefix))
            st.wall_s += time.perf_counter() - t0

    def summary(self) -> dict:
        return {k: v.to_json() for k, v in self.stats.items() if k}
