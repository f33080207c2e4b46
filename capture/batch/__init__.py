"""Batch re-processing of bracket archives on a Dask distributed cluster (``hdrcap reprocess``,
``hdrcap calibrate --from-archive``).

One task per bracket (:mod:`.task`), run by worker processes that each build their OpenCL context once
(:mod:`.plugin`) and read the frames themselves; the driver (:mod:`.engine`) only sends bracket
descriptions (:mod:`.sources`) and records what became of each in the run's catalog (:mod:`.run_catalog`).
"""
