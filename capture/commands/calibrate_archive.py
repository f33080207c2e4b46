"""``hdrcap calibrate --from-archive SOURCE… --camera-id ID``: one curve from an archive's brackets,
reduced to histogram counts on the cluster (:mod:`capture.batch.fleet`), solved once with ``hdrcap calibrate``'s
method and sampling options (Debevec or Robertson; pairs, weighted by their pixels, by default),
stored with the archive's summary."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import asdict

from ..batch.fleet import FLEET_METHODS
from ..errors import EXIT_OK, UserError

__all__ = ["run_from_archive"]


def _check(args: argparse.Namespace) -> None:
    from .reprocess import check_engine_options

    check_engine_options(args)
    if args.camera is not None or args.from_files:
        raise UserError("give --from-archive, --from or --camera, only one of them")
    if not args.camera_id:
        raise UserError("--from-archive needs --camera-id NAME (the camera the archive's curve is stored for)")
    if args.method not in FLEET_METHODS:
        raise UserError(f"--method {args.method}: --from-archive solves from the brackets' histogram counts: "
                        f"--method {' or '.join(FLEET_METHODS)}")
    if args.mask or args.mask_colour:
        raise UserError("--mask/--mask-colour mark one bracket's pixels: --from-archive takes none")


def run_from_archive(args: argparse.Namespace) -> int:
    from calib.store import CalibrationStore, CameraKey

    from ..batch.engine import cluster_client, dashboard, map_brackets
    from ..batch.fleet import bracket_histograms, solve_fleet
    from ..batch.progress import Progress
    from ..batch.sources import describe, read_sources

    _check(args)
    key = CameraKey.parse(args.camera_id)
    specs = read_sources(args.from_archive, gap_s=args.gap)
    reduced = []
    with cluster_client(args.workers, args.scheduler, args.cl_device, args.threads_per_worker) as client:
        where = dashboard(client)
        if not args.json:
            print(f"{len(specs)} bracket(s) to reduce; dashboard: {where or 'not served (install bokeh for it)'}",
                  file=sys.stderr)
        progress = Progress(len(specs), enabled=not args.json)
        try:
            for spec, r, error in map_brackets(client, bracket_histograms, specs, args.sampling != "bracket",
                                               prefix="histograms"):
                if r is None:
                    from ..batch.fleet import BracketHistograms

                    r = BracketHistograms(spec.key, "failed", error, worker="")
                reduced.append(r)
                progress.update(r.status)
        finally:
            progress.close()
    try:
        curve, sampling, used, skipped = solve_fleet(reduced, args.method, args.sampling)
    except ValueError as exc:
        failed = [r for r in reduced if r.status == "failed"]
        first = f" (first: {failed[0].key}: {failed[0].reason})" if failed else ""
        raise UserError(f"--from-archive: calibration ({args.method}): {' '.join(str(exc).split())}{first}") from None
    failed = [r for r in reduced if r.status == "failed"]
    curve.summary["archive"] = {"sources": list(args.from_archive), **describe(specs),
                                "brackets_used": len(used), "brackets_skipped": len(skipped),
                                "brackets_failed": len(failed)}
    with CalibrationStore(args.store) as store:
        cid = store.add_curve(key, curve, {})
        where_store = store.path
    if args.json:
        print(json.dumps({"curve_id": cid, "camera": str(key), "store": str(where_store), "method": args.method,
                          "sampling": sampling, "residual": curve.residual, "summary": curve.summary,
                          "brackets": [{k: v for k, v in asdict(r).items() if k not in ("histograms", "pair_counts")}
                                       for r in reduced]}, indent=1, default=str))
    else:
        print(f"stored curve {cid} for {key} in {where_store} (method {args.method}, {sampling} sampling, counts "
              f"of {len(used)} bracket(s) summed, residual {curve.residual:.4g})")
        for r in skipped + failed:
            print(f"  {r.status} {r.key}: {r.reason}")
    return EXIT_OK
