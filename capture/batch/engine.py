"""The driver of a batch run: a Dask cluster (an embedded ``LocalCluster`` or an existing scheduler),
one task per bracket, results recorded as they arrive.

Only bracket descriptions (paths, times) and the settings (scattered once) go through the scheduler;
each worker reads its frames from a path all workers see and writes its output itself. A worker that
dies mid-task has its tasks re-run on the others by the scheduler (Dask's own recovery: a task whose
workers died ``distributed.scheduler.allowed-failures`` times is reported failed instead), and the
outputs' digests (:mod:`.task`) make a re-run task skip what its first attempt finished writing.
"""

from __future__ import annotations

import contextlib
import logging
import os
import uuid
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

from ..cores import usable_cores
from ..errors import UserError
from .plugin import OpenCLWorker, core_environment
from .run_catalog import RunCatalog
from .sources import BracketSpec

__all__ = ["cluster_client", "map_brackets", "run_batch"]

log = logging.getLogger("hdrcap.batch")


def _dashboard_available() -> bool:
    import importlib.util

    return importlib.util.find_spec("bokeh") is not None


@contextlib.contextmanager
def cluster_client(workers: int | None = None, scheduler: str | None = None, cl_device: str | None = None,
                   threads: int | None = None) -> Iterator:
    """A ``distributed.Client`` on ``scheduler`` (or ``$DASK_SCHEDULER_ADDRESS``), else on a LocalCluster of
    ``workers`` processes (default one per core), each with an equal share of the cores for its task
    threads (``threads`` per worker instead, where given: fewer brackets in memory at once), its OpenCL
    device and its decoding and encoding pools; every worker set up by :class:`~.plugin.OpenCLWorker`."""
    from distributed import Client, LocalCluster

    address = scheduler or os.environ.get("DASK_SCHEDULER_ADDRESS")
    cluster = None
    if not log.isEnabledFor(logging.DEBUG):  # Dask's own INFO lines (start, stop, each worker) only with debug
        logging.getLogger("distributed").setLevel(logging.WARNING)
    if address:
        try:
            client = Client(address, timeout="30s")
        except (OSError, TimeoutError) as exc:
            raise UserError(f"--scheduler {address}: cannot reach the Dask scheduler ({exc})") from None
        cores = None
    else:
        n = workers if workers is not None else usable_cores()
        cores = max(1, usable_cores() // n)
        # a thread per core of the worker's share: while one task's bracket is in the OpenCL kernels
        # (one at a time per process, task.OPENCL_LOCK), another's frames are read and decoded and a
        # third's map encoded, so a worker with two cores keeps both busy through the serial phases
        cluster = LocalCluster(n_workers=n, threads_per_worker=threads or cores, processes=True,
                               dashboard_address=":0" if _dashboard_available() else None,
                               env=core_environment(cores), silence_logs=logging.ERROR)
        client = Client(cluster)
    try:
        client.register_plugin(OpenCLWorker(cl_device, cores))
        yield client
    finally:
        client.close()
        if cluster is not None:
            # a worker slow to exit (a loaded machine) is killed by its nanny: nothing is lost by then
            logging.getLogger("distributed.nanny").setLevel(logging.ERROR)
            cluster.close()


def dashboard(client) -> str | None:
    """The Dask dashboard's address, or None where it is not served (no ``bokeh`` installed)."""
    if client.cluster is not None and not _dashboard_available():
        return None
    try:
        return client.dashboard_link
    except Exception:
        return None


def _task_key(prefix: str, spec: BracketSpec) -> str:
    return f"{prefix}-{spec.key.replace('/', ':')}-{uuid.uuid4().hex[:8]}"


def map_brackets(client, func: Callable, specs: Sequence[BracketSpec], *args,
                 extra: Callable[[BracketSpec], tuple] = lambda s: (), prefix: str = "bracket") -> Iterator:
    """Submit ``func(spec, *args, *extra(spec))`` for every bracket (``args`` scattered once to every
    worker) and yield ``(spec, result, error)`` as tasks finish, in completion order."""
    from distributed import as_completed

    shared = [a if isinstance(a, (str, int, float, type(None))) else client.scatter(a, broadcast=True, hash=False)
              for a in args]
    futures = {client.submit(func, spec, *shared, *extra(spec), key=_task_key(prefix, spec), pure=False): spec
               for spec in specs}
    try:
        for fut in as_completed(futures):
            spec = futures[fut]
            try:
                yield spec, fut.result(), None
            except Exception as exc:  # an unexpected failure in the task, or a task whose workers kept dying
                yield spec, None, " ".join(f"{type(exc).__name__}: {exc}".split())
            fut.release()
    finally:
        client.cancel(list(futures))


def run_batch(client, specs: Sequence[BracketSpec], settings, out_dir: Path, catalog: RunCatalog,
              on_outcome: Callable[[object], None] = lambda o: None) -> list:
    """Re-merge every bracket into ``out_dir`` (:func:`.task.run_bracket`), each outcome recorded in
    ``catalog`` and passed to ``on_outcome`` as it arrives; returns the outcomes in completion order."""
    from .task import Outcome, output_paths, run_bracket

    previous = catalog.latest_hashes()
    outcomes = []

    def prev(spec: BracketSpec) -> tuple:
        return (previous.get(str(output_paths(out_dir, spec, settings)[0])),)

    for spec, outcome, error in map_brackets(client, run_bracket, specs, settings, str(out_dir), extra=prev,
                                             prefix="reprocess"):
        if outcome is None:
            outcome = Outcome(spec.key, "failed", error, output=str(output_paths(out_dir, spec, settings)[0]),
                              worker="")
        catalog.record(outcome, spec.frames)
        outcomes.append(outcome)
        on_outcome(outcome)
    return outcomes
