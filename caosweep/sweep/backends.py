"""Where a sweep's jobs run: in the parent (``sequential``), in joblib's loky worker processes
on this machine (``loky``), or on dask.distributed (``dask``: a LocalCluster started here, or a
running scheduler given by its address).

:func:`job_pool` opens one :class:`JobPool` for a whole sweep (all its phases share one dask
cluster); :meth:`JobPool.imap_unordered` runs a function over argument tuples and yields each
result as soon as it finishes, in completion order, so the parent (the only writer of the
results file) records every job the moment it is done.

Caches on a dask cluster.  Every job loads its calibration from the calibration cache
(``cache_dir``, default ``$CAOSWEEP_CACHE`` or ``~/.cache/caosweep``), which the parent has
filled before the jobs start.  A LocalCluster shares the parent's cache folder.  With
``--scheduler`` the workers may run on other hosts without that folder, so the parent ships
the calibrations a phase needs as dask worker plugins (one per calibration, registered once
per scheduler): each worker, including one that joins later, writes the missing
``calib-<key>.npz`` into its own cache folder before it runs a job.  Phase screens are not
shipped (~185 MB each for the default system): a worker regenerates them from the job's seed
(deterministic, bit for bit) and keeps them in its own ``<cache>/screens``.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path

from caosweep.keys import cache_root
from caosweep.sweep.spec import SpecError

BACKENDS = ("loky", "sequential", "dask")
DASK_MISSING = "--backend dask needs the optional extra: pip install 'caosweep[dask]'"
#: How long connecting to a ``--scheduler`` address may take [s].
CONNECT_TIMEOUT_S = 10
#: How long a phase waits for the first worker to join the scheduler [s].
WORKER_WAIT_S = 300
#: One thread per worker for BLAS and numba (set in every worker process).
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
               "NUMBA_NUM_THREADS")


def dask_available() -> bool:
    try:
        import dask.distributed  # noqa: F401
    except ImportError:
        return False
    return True


def check_backend(backend: str, scheduler: str | None = None) -> None:
    """Raise SpecError (one line) for an unknown backend, a scheduler without dask, or
    dask asked for but not installed."""
    if backend not in BACKENDS:
        raise SpecError(f"--backend: must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if scheduler and backend != "dask":
        raise SpecError(f"--scheduler: only valid with --backend dask (got --backend "
                        f"{backend})")
    if backend == "dask" and not dask_available():
        raise SpecError(DASK_MISSING)


def numba_cache_dir() -> str | None:
    """The numba cache folder LocalCluster workers share: the parent's ``NUMBA_CACHE_DIR``;
    None (numba's default, the ``__pycache__`` beside the package's modules or the user-wide
    cache, which loky and sequential runs fill too) when it has none."""
    return os.environ.get("NUMBA_CACHE_DIR") or None


def _calibration_files(args: list[tuple], cache_dir) -> dict[str, Path]:
    """{calibration key: file in the parent's cache} of the jobs ``args`` (run_batch's
    argument tuples: the batch's configuration JSONs first); only files that exist (a
    geometry that failed to calibrate fails in its jobs, with the message)."""
    from caosweep.config import config_from_dict
    from caosweep.engine.calibration import cache_files

    root = cache_root(cache_dir)
    out = {}
    for a in args:
        for cfg_json in a[0]:
            for key, name in cache_files(config_from_dict(json.loads(cfg_json))).items():
                path = root / name
                if key not in out and path.exists():
                    out[key] = path
    return out


def _worker_plugin_class():
    from distributed.diagnostics.plugin import WorkerPlugin

    class ShipCalibration(WorkerPlugin):
        """Writes one calibration file into the worker's own cache folder (unless it is
        there already, e.g. on a shared filesystem)."""

        idempotent = True

        def __init__(self, file_name: str, data: bytes, cache_dir):
            self.file_name = file_name            # engine.calibration.cache_files
            self.data = data
            self.cache_dir = cache_dir

        def setup(self, worker):
            from caosweep.atomic import atomic_write

            path = cache_root(self.cache_dir) / self.file_name
            data, self.data = self.data, b""      # the worker's copy is not needed after
            try:
                if not (path.exists() and path.stat().st_size == len(data)):
                    atomic_write(path, lambda fh: fh.write(data))
            except OSError:
                pass          # the jobs report it (they cannot write their cache either)

    return ShipCalibration


def probe_scheduler(address: str, timeout_s: float = CONNECT_TIMEOUT_S) -> str | None:
    """None if a dask scheduler answers at ``address``, else why not (one line).

    A plain TCP connection first (a refused port fails at once, an unroutable host after
    ``timeout_s``), then dask's "identity" request, so that a failure never leaves a
    half-started dask Client behind (its clean-up would print tracebacks at exit)."""
    import asyncio
    import socket

    from distributed.comm import connect
    from distributed.comm.addressing import parse_address, parse_host_port
    from distributed.core import send_recv

    try:
        scheme, loc = parse_address(address)
        if scheme in ("tcp", "tls"):
            host, port = parse_host_port(loc, 8786)
    except Exception:
        return "not a dask scheduler address (e.g. tcp://host:8786)"
    if scheme in ("tcp", "tls"):
        try:
            socket.create_connection((host, port), timeout=timeout_s).close()
        except TimeoutError:
            return f"cannot connect: no answer within {timeout_s:g} s"
        except OSError as exc:
            return f"cannot connect: {exc.strerror or exc}"

    async def identity():
        comm = await connect(address, timeout=timeout_s)
        try:
            return await asyncio.wait_for(send_recv(comm, op="identity"), timeout_s)
        finally:
            comm.abort()

    try:
        ident = asyncio.run(identity())
    except Exception as exc:
        return f"no dask scheduler answers there ({type(exc).__name__})"
    if not isinstance(ident, dict) or ident.get("type") != "Scheduler":
        return "no dask scheduler answers there (a dask worker's or another server's address?)"
    return None


class JobPool:
    """Runs jobs on one backend (see module docstring); close() ends what it started."""

    def __init__(self, backend: str = "loky", n_jobs: int = 2, scheduler: str | None = None,
                 cache_dir=None):
        check_backend(backend, scheduler)
        self.backend = backend
        self.n_jobs = max(1, int(n_jobs))
        self.scheduler = scheduler
        self.cache_dir = cache_dir
        self.client = None
        self.cluster = None
        self._shipped: set[str] = set()
        if scheduler:
            self._connect()               # an unreachable address fails before any work

    # ---- dask -----------------------------------------------------------------------
    def _connect(self):
        from dask.distributed import Client

        why = probe_scheduler(self.scheduler, CONNECT_TIMEOUT_S)
        if why:
            raise SpecError(f"--scheduler {self.scheduler}: {why}")
        try:
            self.client = Client(self.scheduler, timeout=CONNECT_TIMEOUT_S,
                                 set_as_default=False)
        except Exception as exc:
            raise SpecError(f"--scheduler {self.scheduler}: cannot connect a dask client "
                            f"({type(exc).__name__}: {exc})".replace("\n", " ")) from None

    def _start_local(self):
        import logging

        from dask.distributed import Client, LocalCluster

        env = {v: "1" for v in THREAD_VARS}
        if numba_cache_dir():
            env["NUMBA_CACHE_DIR"] = numba_cache_dir()
        if self.cache_dir is not None:
            env["CAOSWEEP_CACHE"] = str(self.cache_dir)
        self.cluster = LocalCluster(n_workers=self.n_jobs, threads_per_worker=1,
                                    processes=True, host="127.0.0.1",
                                    dashboard_address=None, memory_limit=0, env=env,
                                    silence_logs=logging.ERROR)
        self.client = Client(self.cluster, set_as_default=False)

    def _ship(self, args: list[tuple]) -> None:
        """Remote workers: register each calibration of ``args`` as a worker plugin."""
        plugin = _worker_plugin_class()
        for key, path in _calibration_files(args, self.cache_dir).items():
            if key in self._shipped:
                continue
            self.client.register_plugin(plugin(path.name, path.read_bytes(), self.cache_dir),
                                        name=f"caosweep-calibration-{key}")
            self._shipped.add(key)

    def _dask_map(self, fn: Callable, args: list[tuple]) -> Iterator:
        from joblib import Parallel, delayed, parallel_config

        if self.client is None:
            self._start_local()
        if self.scheduler:
            self._ship(args)
            try:
                self.client.wait_for_workers(1, timeout=WORKER_WAIT_S)
            except TimeoutError:
                raise SpecError(f"--scheduler {self.scheduler}: no dask worker joined "
                                f"within {WORKER_WAIT_S} s") from None
        with parallel_config(backend="dask", client=self.client):
            par = Parallel(n_jobs=-1, return_as="generator_unordered")
            results = par(delayed(fn)(*a) for a in args)
        yield from results

    # ---- all backends ------------------------------------------------------------------
    def imap_unordered(self, fn: Callable, args: Iterable[tuple]) -> Iterator:
        """``fn(*a)`` for each ``a`` of ``args``, yielded in the order they finish."""
        args = list(args)
        if not args:
            return iter(())
        if self.backend == "dask":
            return self._dask_map(fn, args)
        if self.backend == "sequential" or self.n_jobs == 1 or len(args) == 1:
            return (fn(*a) for a in args)
        from joblib import Parallel, delayed

        par = Parallel(n_jobs=self.n_jobs, backend=self.backend,
                       return_as="generator_unordered")
        return par(delayed(fn)(*a) for a in args)

    def close(self) -> None:
        client, cluster = self.client, self.cluster
        self.client = self.cluster = None
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()


@contextlib.contextmanager
def job_pool(backend: str = "loky", n_jobs: int = 2, scheduler: str | None = None,
             cache_dir=None) -> Iterator[JobPool]:
    """A :class:`JobPool`, closed (its LocalCluster stopped, its client disconnected) on
    exit."""
    pool = JobPool(backend, n_jobs, scheduler, cache_dir)
    try:
        yield pool
    finally:
        pool.close()
