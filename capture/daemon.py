"""The capture loop behind ``hdrcap daemon``: capture → align → merge → write, bracket after bracket.

This is the foundation's sequential loop; its command line and output layout
(:mod:`capture.outputs`) are the ones the pipelined daemon keeps.

Calibration: without a stored curve the response is recovered once, from the
first bracket (Debevec & Malik 1997), and reused for the following brackets of
the same run, so that every radiance map of a run is on one radiometric scale.
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from merge_cl.merge import radiance_stats

from .bracket import capture_bracket, plan_bracket
from .camera import open_camera
from .outputs import bracket_paths, write_preview
from .pipeline import process_bracket
from .radiance_io import write_radiance

log = logging.getLogger("hdrcap.daemon")


@dataclass(frozen=True)
class DaemonOptions:
    camera_uri: str
    out_dir: Path
    brackets: int | None = None  # None: until stopped
    center_s: float = 1 / 60
    ev_step: float = 2.0
    frames: int = 5
    interval_s: float = 0.0
    fmt: str = ".exr"
    align: bool = True


def run_daemon(opts: DaemonOptions) -> int:
    """Run the loop; returns the process exit code (0 on a clean stop)."""
    stop = threading.Event()

    def _on_signal(signum, _frame):  # finish the bracket in flight, then stop
        log.warning("signal %d: stopping after the current bracket", signum)
        stop.set()

    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGTERM, signal.SIGINT):
            previous[sig] = signal.signal(sig, _on_signal)
    opts.out_dir.mkdir(parents=True, exist_ok=True)
    try:
        with open_camera(opts.camera_uri) as cam:
            plan = plan_bracket(opts.center_s, opts.ev_step, opts.frames, cam.supported_exposures_s())
            if len(plan) < 2:
                raise ValueError(
                    f"the bracket plan collapsed to {len(plan)} exposure(s) within the camera's limits"
                )
            print(f"camera {cam.identity.make} {cam.identity.model} {cam.identity.serial}: "
                  f"bracket {', '.join(_fmt_time(t) for t in plan)}", flush=True)
            inverse = None
            done = 0
            while not stop.is_set() and (opts.brackets is None or done < opts.brackets):
                started = time.monotonic()
                bracket = capture_bracket(cam, plan)
                res = process_bracket(bracket.pixels, bracket.times_s, inverse_response=inverse, align=opts.align)
                if inverse is None:
                    inverse = res.inverse_response
                ref_meta = bracket.frames[res.alignment.reference if res.alignment else len(plan) // 2].meta
                paths = bracket_paths(opts.out_dir, cam.identity.slug(), ref_meta.captured_at, opts.fmt)
                meta = {
                    "camera": f"{cam.identity.make} {cam.identity.model} {cam.identity.serial}",
                    "captured_at": ref_meta.captured_at.isoformat(),
                    "exposure_times_s": ",".join(repr(float(t)) for t in bracket.times_s),
                    "nominal_exposure_times_s": ",".join(
                        repr(float(f.meta.nominal_exposure_s)) for f in bracket.frames
                    ),
                    "curve": res.curve_source,
                    "units": "relative radiance (inverse response / exposure time)",
                }
                if res.alignment is not None:
                    meta["offsets"] = str(res.alignment.offsets)
                write_radiance(paths.radiance, res.radiance, meta)
                if res.preview is not None:
                    write_preview(paths.preview, res.preview)
                stats = radiance_stats(res.radiance)
                done += 1
                offs = res.alignment.offsets if res.alignment else []
                print(f"bracket {done}: wrote {paths.radiance} and {paths.preview} "
                      f"(luminance {stats['min']:.3g}..{stats['max']:.3g}, clipped "
                      f"{np.count_nonzero(res.clipped) / res.clipped.size:.2%}, offsets {offs})", flush=True)
                wait = opts.interval_s - (time.monotonic() - started)
                if wait > 0:
                    stop.wait(wait)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0


def _fmt_time(t: float) -> str:
    return f"1/{round(1 / t):d}" if t < 1 else f"{t:g}"
