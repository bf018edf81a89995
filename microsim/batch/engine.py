"""Where simulation batches run: in this process (`local`, the default) or on a Ray cluster (`ray`).

The seam is one small object, so another engine (dask.distributed, say) fits behind it without
touching its callers (`microsim.batch.tasks`, the sweep, the grid, DAgger's rollouts, the study):

    engine.put(obj) -> handle        an object many tasks read, stored once (Ray: the object store)
    engine.map(fn, tasks, done=None) fn(*task) for every task; the results in task order, and
                                     done(i, result) called as each one finishes (completion order)
    engine.threads                   numba threads one task uses (None: all of this process's)
    engine.workers                   tasks that run at once (how finely to split work)
    engine.local                     tasks run in this process, one after the other
    engine.close()                   (an engine is also a context manager)

A handle passed as a top-level argument of a task reaches fn as the object itself. `fn` is a
picklable top-level function, and one task is one whole numba batch, never one scenario. Ray
reruns a task whose worker died (`max_retries`), so a killed worker loses nothing; results do
not depend on where a task ran, on the thread count or on the batch around a scenario
(docs/architecture.md, batching and determinism), so every engine gives the same numbers.

`import microsim` never imports ray: `RayEngine` imports it when it is built.
"""
import logging
import os
import socket

from microsim.errors import ConfigError, DependencyError

ENGINES = ("local", "ray")
TASK_RETRIES = 3        # reruns of a task whose worker process died [-]
CONNECT_TIMEOUT = 3.0   # wait for a cluster's address to answer before giving up [s]


class LocalEngine:
    """Today's behaviour: every task in this process, in order, on `threads` numba threads."""
    local = True
    workers = 1

    def __init__(self, threads=None):
        self.threads = threads

    def put(self, obj):
        return obj

    def map(self, fn, tasks, done=None):
        results = []
        for i, task in enumerate(tasks):
            results.append(fn(*task))
            if done is not None:
                done(i, results[-1])
        return results

    def close(self):
        pass

    def describe(self):
        return f"local engine ({'all' if self.threads is None else self.threads} numba threads)"

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class PoolEngine:
    """Tasks on a `concurrent.futures` process pool of `workers` processes, one numba thread each.
    The pool belongs to its owner (`close` leaves it running): the local study runs its
    evaluations on its training processes, so tasks queue behind the training and no core is
    shared by two of them (imitation/study.py)."""
    local = False
    threads = 1

    def __init__(self, pool, workers):
        self.pool, self.workers = pool, workers

    def put(self, obj):
        return obj

    def map(self, fn, tasks, done=None):
        from concurrent.futures import as_completed
        futures = [self.pool.submit(fn, *task) for task in tasks]
        index = {f: i for i, f in enumerate(futures)}
        for f in as_completed(futures):
            if done is not None:
                done(index[f], f.result())
        return [f.result() for f in futures]

    def close(self):
        pass

    def describe(self):
        return f"process pool ({self.workers} processes of 1 numba thread)"

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class RayEngine:
    """Tasks as Ray tasks of `cpus_per_task` CPUs each (numba runs that many threads in them).

    address: None starts a Ray instance on this machine (or joins the one `RAY_ADDRESS` names);
    "auto" joins the cluster running on this machine or named by `RAY_ADDRESS`; "HOST:PORT" or
    "ray://HOST:PORT" joins that cluster (refused at once when nothing answers there). A process
    where ray is already initialized uses it as it is. Workers must run this code (every result is
    checked): on a cluster of other machines, install the package there."""
    local = False

    def __init__(self, address=None, cpus_per_task=1, retries=TASK_RETRIES):
        try:
            import ray
        except ImportError:
            raise DependencyError("engine='ray' needs Ray installed; install the extra: pip install -e '.[ray]'") from None
        self.ray, self.threads, self.retries = ray, int(cpus_per_task), retries
        self._owned = False
        if address not in (None, "auto"):
            _check_reachable(address)
        if not ray.is_initialized():
            # no accelerator here: keeps Ray's warning about overriding their variables quiet
            os.environ.setdefault("RAY_ACCEL_ENV_VAR_OVERRIDE_ON_ZERO", "0")
            try:
                ray.init(address=address, include_dashboard=False, logging_level=logging.WARNING)
            except (ConnectionError, RuntimeError, ValueError) as e:
                first = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
                raise ConfigError(f"address={address!r}: no Ray cluster to join ({first}); allowed: omit it to start "
                                  "one here, auto, HOST:PORT or ray://HOST:PORT of a running head") from None
            self._owned = True
        self._remote = {}

    @property
    def workers(self):
        return max(1, int(self.ray.cluster_resources().get("CPU", 1)) // self.threads)

    def put(self, obj):
        return self.ray.put(obj)

    def map(self, fn, tasks, done=None):
        ray = self.ray
        remote = self._remote.get(fn)
        if remote is None:
            remote = self._remote[fn] = ray.remote(fn).options(num_cpus=self.threads, max_retries=self.retries)
        refs = [remote.remote(*task) for task in tasks]
        index = {r: i for i, r in enumerate(refs)}
        results = [None] * len(refs)
        pending = list(refs)
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                for r in ready:
                    i = index[r]
                    results[i] = ray.get(r)
                    if done is not None:
                        done(i, results[i])
        except BaseException:
            for r in pending:
                ray.cancel(r)
            raise
        return results

    def close(self):
        if self._owned:
            self.ray.shutdown()
            self._owned = False

    def describe(self):
        cpus = int(self.ray.cluster_resources().get("CPU", 0))
        return f"ray engine ({cpus} CPUs, {self.threads} per task)"

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _check_reachable(address):
    """A ConfigError now, instead of Ray's long retries, when nothing answers at HOST:PORT."""
    hostport = address.split("://", 1)[1] if "://" in address else address
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise ConfigError(f"address={address!r} is not an address; allowed: auto, HOST:PORT or ray://HOST:PORT")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=CONNECT_TIMEOUT).close()
    except OSError as e:
        raise ConfigError(f"address={address!r} is unreachable ({e.strerror or e}); allowed: auto, or HOST:PORT "
                          "or ray://HOST:PORT of a running Ray head") from None


def get_engine(name="local", address=None, threads=None):
    """The engine `name` ("local" or "ray"); `address` applies to ray only; `threads` are the local
    engine's numba threads, or the CPUs (and numba threads) of each ray task (default 1)."""
    if name not in ENGINES:
        raise ConfigError(f"engine={name!r} is not allowed; choose one of {', '.join(ENGINES)}")
    if name == "local":
        if address is not None:
            raise ConfigError(f"address={address!r} applies to engine=ray only; add --engine ray")
        return LocalEngine(threads)
    return RayEngine(address, cpus_per_task=threads or 1)


def add_arguments(parser):
    """--engine and --address, for every command that runs batches."""
    parser.add_argument("--engine", default="local", choices=ENGINES,
                        help="where batches run: local (this process, default) or ray (a Ray cluster)")
    parser.add_argument("--address", help="with --engine ray: a running cluster (auto, HOST:PORT or "
                                          "ray://HOST:PORT); default: start Ray on this machine")
