"""`hdrcap reprocess`: re-merge an archive of brackets on a Dask cluster (:mod:`capture.batch`)."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from ..errors import EXIT_OK, EXIT_USAGE, UserError
from .merge import read_curve_option, store_path
from .options import add_merge_options

PREVIEW_SUFFIXES = {"jpg": ".jpg", "png": ".png", "none": None}


def _check_calibration_options(args: argparse.Namespace) -> None:
    """The option combinations refused before anything is read (as ``hdrcap merge`` refuses them)."""
    if args.registration != "mtb" and args.no_align:
        raise UserError(f"--registration {args.registration} refines the alignment: drop --no-align")
    flat, absolute = bool(args.flat_field), args.units == "cd/m2"
    unused = [f"--{name}" for name in ("lens", "aperture", "iso") if getattr(args, name, None) is not None]
    if unused and not flat and not absolute:
        raise UserError(f"{' '.join(unused)} only choose the stored flat field or absolute scale: add --flat-field "
                        "or --units cd/m2, or drop them")
    if absolute and args.format != "exr":
        raise UserError(f"--format {args.format}: --units cd/m2 needs exr (only OpenEXR carries the units attributes)")
    if (flat or absolute) and not args.camera_id:
        raise UserError(f"{'--flat-field' if flat else '--units cd/m2'} needs --camera-id NAME (the camera whose "
                        "stored records every bracket of the run is corrected with)")


def settings_from_args(args: argparse.Namespace):
    """The run's :class:`~capture.batch.task.MergeSettings`: ``hdrcap merge``'s options, the camera's records
    read once here (:func:`calib.camera_calibration.load_calibration`: ``--curve``, else the ``--camera-id``'s
    current curve; its noise model for noise weighting; the flat field and absolute scale when asked for)."""
    from dataclasses import replace

    from ..batch.task import MergeSettings
    from .merge import require_records
    from .options import settings_from

    _check_calibration_options(args)
    inv = measured = label = corrections = noise = noise_label = None
    if args.curve:
        given = read_curve_option(args.curve)
        inv, measured, label = given.inverse, given.measured, str(Path(args.curve).resolve())
    if args.camera_id:
        from calib.camera_calibration import load_calibration
        from calib.store import CameraKey

        path, key = store_path(args), CameraKey.parse(args.camera_id)
        cal = load_calibration(path, key, settings_from(args), iso=settings_from(args, iso=True).get("iso"),
                               curve=inv is None, noise=args.weighting == "noise", flat_field=bool(args.flat_field),
                               absolute=args.units == "cd/m2")
        require_records(args, cal, key, path, inv is not None)
        if inv is None:
            inv, measured, label = cal.inverse_response, cal.curve.curve.measured, cal.curve_label
        if cal.noise is not None:
            noise, noise_label = dict(cal.noise.value), cal.noise_label
        if cal.has_corrections:  # the corrections alone: curve and noise model travel as the fields above
            corrections = replace(cal, curve=None, noise=None)
    return MergeSettings(
        inverse_response=inv, measured=measured, curve_label=label, noise=noise, noise_label=noise_label,
        corrections=corrections, weighting=args.weighting, deghost=args.deghost, registration=args.registration,
        align=not args.no_align, reference=args.reference, trust_pixels=args.trust_pixels, float32=args.float32,
        fmt="." + args.format, preview=PREVIEW_SUFFIXES[args.preview], camera_id=args.camera_id)


def prepare_out(out: str) -> Path:
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise UserError(f"--out {path}: exists and is not a folder")
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"--out {path}: cannot create the folder ({exc.strerror or exc})") from None
    return path.resolve()


def run(args: argparse.Namespace) -> int:
    from ..batch.engine import cluster_client, dashboard, run_batch
    from ..batch.progress import Progress, closing_table
    from ..batch.run_catalog import FILE_NAME, RunCatalog
    from ..batch.sources import read_sources

    check_engine_options(args)
    settings = settings_from_args(args)
    specs = read_sources(args.sources, gap_s=args.gap)
    out = prepare_out(args.out)
    catalog = RunCatalog(out / FILE_NAME)
    try:
        run_id = catalog.start("reprocess", args.sources, settings.digest_fields())
        with cluster_client(args.workers, args.scheduler, args.cl_device, args.threads_per_worker) as client:
            where = dashboard(client)
            if not args.json:
                n = len(client.scheduler_info(n_workers=-1)["workers"])
                print(f"{len(specs)} bracket(s) on {n} worker(s); dashboard: "
                      f"{where or 'not served (install bokeh for it)'}", file=sys.stderr)
            progress = Progress(len(specs), enabled=not args.json)
            try:
                outcomes = run_batch(client, specs, settings, out, catalog, lambda o: progress.update(o.status))
            finally:
                progress.close()
        counts = {s: sum(o.status == s for o in outcomes) for s in ("written", "skipped", "failed")}
        catalog.finish(counts)
    finally:
        catalog.close()
    if args.json:
        print(json.dumps({"run_id": run_id, "out": str(out), "catalog": str(out / FILE_NAME), "dashboard": where,
                          "counts": counts, "elapsed_s": round(progress.elapsed_s, 3),
                          "brackets": [o.__dict__ for o in outcomes]}, indent=1))
    else:
        print(closing_table(outcomes, progress.elapsed_s))
        print(f"run {run_id} recorded in {out / FILE_NAME}")
    return EXIT_USAGE if counts["failed"] else EXIT_OK


def check_engine_options(args: argparse.Namespace) -> None:
    if args.workers is not None and args.workers < 1:
        raise UserError(f"--workers {args.workers}: must be at least 1")
    if args.gap <= 0:
        raise UserError(f"--gap {args.gap:g}: must be positive")
    if args.threads_per_worker is not None:
        if args.threads_per_worker < 1:
            raise UserError(f"--threads-per-worker {args.threads_per_worker}: must be at least 1")
        if args.scheduler:
            raise UserError("--threads-per-worker sets up local workers: with --scheduler the workers' own "
                            "--nthreads apply")


def add_engine_options(p: argparse.ArgumentParser) -> None:
    """``--workers``/``--scheduler``/``--json`` and ``--gap``, shared with ``calibrate --from-archive``."""
    g = p.add_mutually_exclusive_group()
    g.add_argument("--workers", type=int, metavar="N",
                   help="local worker processes (default: one per core), each with its share of the cores")
    g.add_argument("--scheduler", metavar="ADDRESS",
                   help="join this Dask scheduler (tcp://HOST:8786; default $DASK_SCHEDULER_ADDRESS)")
    p.add_argument("--threads-per-worker", type=int, metavar="N",
                   help="task threads per local worker (default: one per core of its share; 1 halves the "
                        "brackets each worker holds in memory)")
    p.add_argument("--gap", type=float, default=2.0, metavar="S",
                   help="loose-folder sources: shots further apart than this start a new bracket (default 2 s)")
    p.add_argument("--json", action="store_true", help="print the run's result as JSON (no progress line)")


def register(sub: argparse._SubParsersAction) -> None:
    m = sub.add_parser("reprocess", help="re-merge an archive of brackets on a Dask cluster")
    m.add_argument("sources", nargs="+", metavar="SOURCE",
                   help="daemon output folder (saved frames + catalog), folder of loose brackets, or a "
                        ".txt/.csv list (one bracket per row)")
    m.add_argument("--out", required=True, metavar="DIR", help="output folder (the run catalog is kept there)")
    add_engine_options(m)
    m.add_argument("--curve", metavar="FILE", help="inverse response for every bracket (JSON, CSV or .npy)")
    m.add_argument("--camera-id", metavar="NAME", help="use this camera's current stored curve and noise model")
    m.add_argument("--store", metavar="PATH", help="calibration store (default $HDRCAP_STORE, else the user data dir)")
    add_merge_options(m, "the --camera-id's")
    m.add_argument("--format", choices=("exr", "hdr", "pfm"), default="exr", help="output format (default exr)")
    m.add_argument("--preview", choices=tuple(PREVIEW_SUFFIXES), default="none",
                   help="also write a tone-mapped preview beside each map (default none)")
    m.set_defaults(func=run)
