"""The per-worker setup of a batch run: a Dask ``WorkerPlugin`` that limits the worker's OpenCL device
to its share of the cores and builds the process's OpenCL context and kernels once, before any task.

PoCL's CPU device runs one thread per core of the machine by default; two workers on two cores would
then run four kernel threads fighting for two cores. The share is set through PoCL's environment
(``POCL_MAX_PTHREAD_COUNT``, the pthread device of PoCL 1.x–3.x; ``POCL_CPU_MAX_CU_NUM``, its name
in PoCL 4 and later), read when the platform is first opened, so it is set before the context is built
(:mod:`merge_cl.context` builds one context per process), and OpenCV's thread pool and hdrcap's own
(decoding, EXR encoding: :mod:`capture.cores`) likewise. A worker
that was given these variables by its deployer (a SLURM job script, a Kubernetes pod spec) keeps them.
"""

from __future__ import annotations

import logging
import os

import numpy as np
from distributed.diagnostics.plugin import WorkerPlugin

from ..cores import THREADS_VARIABLE

log = logging.getLogger("hdrcap.batch")

__all__ = ["OpenCLWorker", "POCL_CORE_VARIABLES"]

POCL_CORE_VARIABLES = ("POCL_MAX_PTHREAD_COUNT", "POCL_CPU_MAX_CU_NUM")


def core_environment(cores: int) -> dict[str, str]:
    """The environment that limits one worker process's OpenCL (PoCL) and OpenCV threads to ``cores``."""
    n = str(max(1, int(cores)))
    return {**{v: n for v in POCL_CORE_VARIABLES}, "OPENCV_FOR_THREADS_NUM": n, THREADS_VARIABLE: n}


class OpenCLWorker(WorkerPlugin):
    """Build the worker's OpenCL context and kernels once (``cl_device`` as ``--cl-device``), with the
    device limited to ``cores`` threads (None: the worker's own thread count)."""

    name = "hdrcap-opencl"

    def __init__(self, cl_device: str | None = None, cores: int | None = None) -> None:
        self.cl_device = cl_device
        self.cores = cores

    def setup(self, worker) -> None:
        cores = self.cores if self.cores is not None else worker.state.nthreads
        for k, v in core_environment(cores).items():
            os.environ.setdefault(k, v)
        import cv2

        from merge_cl.context import runtime, select_device

        cv2.setNumThreads(int(os.environ["OPENCV_FOR_THREADS_NUM"]))
        select_device(self.cl_device)
        rt = runtime()
        warm_up()
        log.info("worker %s: OpenCL %s, %s thread(s)", worker.address, rt.description, cores)


def warm_up() -> None:
    """Compile the kernels of the bracket path by merging a tiny synthetic bracket (PoCL builds a program
    on its first launch; each worker pays it here once, not in its first bracket's time)."""
    from ..pipeline import linear_inverse_response, process_bracket

    y, x = np.mgrid[0:48, 0:64]
    scene = (x + 1.0) * (y + 1.0) / (64 * 48)
    frames = [np.repeat((np.clip(scene * t, 0, 1) * 255).astype(np.uint8)[..., None], 3, axis=2)
              for t in (0.5, 2.0, 8.0)]
    try:
        process_bracket(frames, [0.5, 2.0, 8.0], inverse_response=linear_inverse_response(), warn=lambda _: None)
    except ValueError as exc:  # the synthetic bracket is only a warm-up: the real ones say what fails
        log.info("kernel warm-up: %s", exc)
