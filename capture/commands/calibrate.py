"""`hdrcap calibrate`: capture (or read) a bracket, recover the response, store it.

Choices: the camera identity of a captured bracket is the camera's own
(make/model/serial); settings stored are ``iso`` (when known).  With
``--from`` the identity is ``--camera-id`` ("MAKE/MODEL/SERIAL" or a free
name, :meth:`calib.store.CameraKey.parse`).  Mitsunaga–Nayar prints the
estimated exposure ratios next to the nominal ones.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

from ..errors import EXIT_OK, UserError
from .options import files_camera_key, frame_times, parse_times, store_path

if TYPE_CHECKING:
    import numpy as np

    from calib.curve import ResponseCurve
    from calib.store import CameraKey
    from merge_cl.noise import NoiseFit

METHODS = ("debevec", "robertson", "mitsunaga-nayar")


SAMPLINGS = ("bracket", "pairs", "both")


def default_sampling(jpeg: bool) -> str:
    """The samples Debevec's and Robertson's solvers take when ``--sampling`` is not given
    (:func:`calib.sampling.default_sampling`)."""
    from calib.sampling import default_sampling as rule

    return rule(jpeg)


def solve(method: str, pixels, times, mask=None, sampling: str = "bracket", names=None):
    """The curve of ``method``. Its samples (Mitsunaga-Nayar's too, but not ``"both"``): ``"bracket"`` (the whole bracket's
    histograms, correspondence-free) or ``"pairs"`` (per pair of neighbouring exposures, the longer frame's
    clipped surroundings left out, frames registered by MTB first and the offsets checked through the
    curve, :func:`capture.pipeline.check_offsets`; the surroundings narrowed where they leave too few samples,
    :func:`calib.sampling.narrowing_clip_radius`); see :func:`calib.sampling.sample_pairs`. ``names`` name the frames in the alignment's warnings."""
    from calib.debevec import calibrate_debevec
    from calib.mitsunaga_nayar import calibrate_mitsunaga_nayar
    from calib.robertson import calibrate_robertson

    fn = {"debevec": calibrate_debevec, "robertson": calibrate_robertson,
          "mitsunaga-nayar": calibrate_mitsunaga_nayar}[method]
    if method == "mitsunaga-nayar" and sampling == "both":
        raise ValueError("sampling 'both' is Debevec's and Robertson's; Mitsunaga-Nayar takes 'pairs' or 'bracket'")
    if sampling == "bracket":
        return fn(pixels, times, mask=mask)
    # "pairs" and "both": a mask marks pixels in the frames' own coordinates, which only means something for registered
    # frames (memorial's scans); without one the frames are registered by MTB first
    from calib.sampling import narrowing_clip_radius

    if mask is not None:
        return narrowing_clip_radius(lambda r: fn(pixels, times, mask=mask, sampling=sampling, clip_radius=r))
    import numpy as np

    from merge_cl.align import align_mtb

    from ..pipeline import check_offsets

    def on(offsets):  # the pairs on these offsets, their clipped surroundings narrowed where they leave too few
        return narrowing_clip_radius(lambda r: fn(pixels, times, sampling=sampling, offsets=offsets, clip_radius=r))

    alignment = align_mtb(pixels, times=times, names=names)
    curve = on(alignment.offsets)
    # the offsets checked through that curve (merge_cl.translation), the curve re-solved where frames moved
    _, again = check_offsets(pixels, np.asarray(times, np.float64), curve.inverse, alignment.offsets,
                             alignment.reference, on)
    return again if again is not None else curve


def parse_colour(text: str) -> tuple[int, int, int]:
    """``R,G,B`` 8-bit codes (``--mask-colour``)."""
    parts = text.split(",")
    try:
        rgb = tuple(int(p) for p in parts)
    except ValueError:
        rgb = ()
    if len(rgb) != 3 or not all(0 <= v <= 255 for v in rgb):
        raise UserError(f"--mask-colour {text}: expected R,G,B codes 0..255, e.g. 0,0,255")
    return rgb  # type: ignore[return-value]


def build_mask(pixels, mask_file: str | None, colours: list[str] | None):
    """Pixels the solver may use: ``--mask FILE`` (non-zero = use) and not ``--mask-colour`` in any frame.

    A marker colour is matched exactly in every frame (Debevec's memorial scans mark the registration
    borders pure blue, 0,0,255): a pixel that shows it in any frame carries no weight in any frame.
    Returns ``None`` when neither option is given.
    """
    import numpy as np

    if mask_file is None and not colours:
        return None
    h, w = pixels[0].shape[:2]
    keep = np.ones((h, w), dtype=bool)
    if mask_file is not None:
        import cv2

        path = Path(mask_file)
        if not path.is_file():
            raise UserError(f"--mask {path}: no such file")
        from ..limits import pixels_refused

        data = path.read_bytes()
        refused = pixels_refused(data)
        if refused is not None:
            raise UserError(f"--mask {path}: {refused}")
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise UserError(f"--mask {path}: not an image OpenCV can read")
        if img.shape[:2] != (h, w):
            raise UserError(f"--mask {path}: {img.shape[1]}×{img.shape[0]} but the frames are {w}×{h}")
        keep &= (img.reshape(h, w, -1) != 0).any(axis=2)
    for text in colours or []:
        rgb = np.array(parse_colour(text), dtype=np.uint8)
        for p in pixels:
            keep &= ~np.all(p == rgb, axis=2)
    if not keep.any():
        raise UserError("the mask leaves no pixel to calibrate from (check --mask / --mask-colour)")
    return keep


def stage_plot(curve, path: Path) -> str:
    """Render the curve plot (:func:`plot_curve`) into a temporary PNG beside ``path``; returns its name.

    Rename it into place with :func:`capture.radiance_io.commit_staged`; on an error (UserError naming
    ``--plot`` and the path) nothing is left behind.
    """
    import os

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from capture.radiance_io import atomic_temp, os_reason, unlink_quietly

    path = Path(path)
    if not path.parent.is_dir():
        raise UserError(f"--plot {path}: folder {path.parent} does not exist")
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    tmp: str | None = None
    try:
        z = np.arange(256)
        for c, col in enumerate(("red", "green", "blue")):
            g = np.log2(curve.inverse[c])
            lo, hi = (int(v) for v in curve.measured[c])
            inside = (z >= lo) & (z <= hi)
            ax.plot(z[inside], g[inside], color=col, lw=1.2, label=f"{col} (measured {lo}..{hi})")
            # codes outside the measured range: extrapolated, not measured (the merge gives them no weight)
            for part in (z <= lo, z >= hi):
                if part.sum() > 1:
                    ax.plot(z[part], g[part], color=col, lw=1.0, ls=":", alpha=0.6)
            hit = ~curve.unconstrained[c]
            ax.plot(z[hit], g[hit], ".", color=col, ms=2)
        ax.plot([], [], color="grey", ls=":", label="extrapolated (not measured)")
        ax.set_xlabel("pixel code z")
        ax.set_ylabel("log2 relative exposure")
        ax.set_title(curve.method, fontsize=8)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
        fd, tmp = atomic_temp(path)
        os.close(fd)
        fig.savefig(tmp, format="png")
        done, tmp = tmp, None
        return done
    except OSError as exc:
        raise UserError(f"--plot {path}: cannot write ({os_reason(exc)})") from exc
    finally:
        plt.close(fig)
        if tmp is not None:
            unlink_quietly(tmp)


def plot_curve(curve, path: Path, pixels=None) -> None:
    """Log2 relative exposure against code per channel (matplotlib, Agg), atomically: the measured range solid,
    the extrapolated codes outside it dotted, constrained codes as dots."""
    from capture.radiance_io import commit_staged

    commit_staged([(stage_plot(curve, Path(path)), Path(path))])


def _sensor_noise(pixels, times, inverse):
    """Photon-transfer fit of the bracket's sensor noise (``merge_cl.noise.fit_noise``), stored with the curve
    so that later merges of this camera use a calibrated noise model instead of fitting each bracket --
    unless the model does not describe the frames (JPEG, film scans), which the returned fit says."""
    from merge_cl.noise import DEFAULT_NOISE, detect_white_levels, fit_noise, white_cutoff

    white = detect_white_levels(pixels)
    cutoff = white_cutoff(white, DEFAULT_NOISE, inverse)
    return fit_noise(pixels, [float(t) for t in times], inverse, white, cutoff)


def _files_bracket(
    args: argparse.Namespace,
) -> tuple[list[np.ndarray], np.ndarray, list[str], CameraKey, dict[str, str], bool]:
    """``--from``: the frames' pixels, times (``--times``, else EXIF), names, camera key, settings and
    whether every frame is a JPEG; a ``UserError`` naming the file for 16-bit frames."""
    import numpy as np

    from ..frames import check_times, read_bracket_files

    settings: dict[str, str] = {}
    key = files_camera_key(args)
    parsed_times = parse_times(args.times)
    frames = read_bracket_files(args.from_files)
    if frames[0].pixels.dtype != np.uint8:
        raise UserError(f"{frames[0].path}: 16-bit frames are linear; calibration needs 8-bit frames")
    times = check_times(frame_times(frames, parsed_times), [f.path.name for f in frames],
                        source="--times" if parsed_times is not None else "EXIF")
    pixels = [f.pixels for f in frames]
    names = [f.path.name for f in frames]
    if frames[0].iso:
        settings["iso"] = f"{frames[0].iso:g}"
    return pixels, times, names, key, settings, all(f.jpeg for f in frames)


def _camera_bracket(
    args: argparse.Namespace,
) -> tuple[list[np.ndarray], np.ndarray, list[str], CameraKey, dict[str, str]]:
    """``--camera``: a captured bracket's pixels, times, names, camera key and settings; ``UserError`` for a
    bad ``--center``, ``--ev-step`` or ``--frames`` (before the camera is opened) or a raw camera."""
    import numpy as np

    from calib.store import CameraKey

    from ..bracket import capture_bracket, parse_exposure_time, plan_bracket
    from ..cameras import open_camera

    settings: dict[str, str] = {}
    files_camera_key(args)
    try:
        center = parse_exposure_time(args.center)
    except ValueError as exc:
        raise UserError(f"--center: {exc}") from None
    if args.ev_step <= 0:
        raise UserError(f"--ev-step {args.ev_step}: must be positive")
    if args.frames < 2:
        raise UserError(f"--frames {args.frames}: a bracket needs at least 2 frames")
    with open_camera(args.camera) as cam:
        plan = plan_bracket(center, args.ev_step, args.frames, cam.supported_exposures_s())
        bracket = capture_bracket(cam, plan)
        ident = cam.identity
    if bracket.frames[0].meta.bit_depth != 8:
        raise UserError(f"{args.camera}: the camera delivers linear raw frames; nothing to calibrate")
    pixels = bracket.pixels
    names = [f"{args.camera} frame {f.meta.sequence}" for f in bracket.frames]
    # Mitsunaga-Nayar is for nominal times; the others use what the camera reports (true when known).
    if args.method == "mitsunaga-nayar":
        times = np.array([f.meta.nominal_exposure_s for f in bracket.frames])
    else:
        times = bracket.times_s
    key = CameraKey(ident.make, ident.model, ident.serial)
    if bracket.frames[0].meta.iso:
        settings["iso"] = f"{bracket.frames[0].meta.iso:g}"
    return pixels, times, names, key, settings


def _recover(args: argparse.Namespace, pixels: list[np.ndarray], times: np.ndarray, mask: np.ndarray | None,
             jpeg: bool, names: list[str]) -> tuple[ResponseCurve, str]:
    """The curve by ``--method`` and the sampling it used: ``--sampling``, else the default for the frames
    (:func:`default_sampling`), else the whole bracket's histograms when the default's pairs leave too few
    samples. A solver's refusal becomes a ``UserError``."""
    if args.sampling == "both" and args.method == "mitsunaga-nayar":
        raise UserError("--sampling both fits Debevec's and Robertson's two sample sets together; "
                        "--method mitsunaga-nayar takes --sampling pairs or bracket")
    # pairs on MTB-registered frames (the whole bracket's histograms are wrong at the top of the curve for
    # JPEG frames, and wherever a shift moves a large dark or bright area: docs/accuracy.md)
    sampling = args.sampling or default_sampling(jpeg)
    try:
        try:
            return solve(args.method, pixels, times, mask, sampling, names), sampling
        except ValueError:
            if args.sampling is not None or sampling == "bracket":
                raise
            # the default, but the pairs leave too few samples (small frames mostly clipped around): the
            # whole bracket's histograms, and the output line says so
            sampling = "bracket"
            return solve(args.method, pixels, times, mask, sampling, names), sampling
    except ValueError as exc:
        raise UserError(f"calibration ({args.method}): {exc}") from None


def _processing_note(pixels, times, inv: np.ndarray, names, registered: bool) -> str | None:
    """The ``note:`` line when the bracket does not follow one global response and fixed exposure ratios
    (:func:`merge_cl.processing.check_processing`), else None. Unless ``registered``, the frames are
    registered as ``hdrcap merge`` registers them with this curve: MTB, the offsets checked through it
    (:func:`capture.pipeline.check_offsets`) — raw MTB offsets would report a misregistered frame as processed."""
    import numpy as np

    from merge_cl.exposure import verify_exposures
    from merge_cl.processing import check_processing

    from ..pipeline import align_frames, check_offsets

    offsets = None
    if not registered:
        _, mtb, ref = align_frames(pixels, times, names=names)
        offsets, _ = check_offsets(pixels, np.asarray(times, np.float64), inv, mtb, ref)
    try:
        check = check_processing(pixels, times, inv, offsets, verify_exposures(pixels, times, inv, offsets))
    except ValueError:  # too flat or too short a bracket to measure its exposures: nothing to say
        return None
    if not check.detected:
        return None
    return (f"note: the frames do not follow one global response and fixed exposure ratios (a phone's "
            f"per-frame processing, or frames the alignment did not register): {check.describe(names)}; "
            "this curve describes them only on average")


def _report(args: argparse.Namespace, curve: ResponseCurve, sampling: str, key: CameraKey, where: Path, cid: int,
            nid: int | None, fit: NoiseFit, wrote_plot: bool) -> None:
    """What ``hdrcap calibrate`` stored: the curve, the noise model or why none, the estimated ratios."""
    from merge_cl.noise import MAX_NOISE_MISFIT

    noise = fit.model
    how = f"{args.method}, {sampling} sampling"
    print(f"stored curve {cid} for {key} in {where} (method {how}, residual {curve.residual:.4g})")
    if nid is not None:
        print(f"stored noise model {nid}: gain {noise.gain:.4g} (≈ {1 / noise.gain:.0f} e⁻ at white), "
              f"read noise {noise.read:.3g} of white")
    else:
        print(f"no noise model stored: the frames' noise does not follow the sensor model (median misfit "
              f"{fit.misfit:.2f} > {MAX_NOISE_MISFIT:.2f}); merges of this camera use hat × Δt weights")
    if "ratios_estimated" in curve.summary:
        for q, (n, e) in enumerate(zip(curve.summary["ratios_nominal"], curve.summary["ratios_estimated"])):
            print(f"  exposure ratio {q}->{q + 1}: nominal {n:.4f} estimated {e:.4f}")
    if wrote_plot:
        print(f"wrote {args.plot}")


def run(args: argparse.Namespace) -> int:
    if args.from_archive:
        from .calibrate_archive import run_from_archive

        return run_from_archive(args)
    from calib.store import CalibrationStore

    from ..outputs import check_outputs
    from ..radiance_io import commit_staged, discard_staged

    inputs = [("frame", f) for f in args.from_files or []] + [("--mask", args.mask)]
    check_outputs([("--plot", args.plot, (".png",))], inputs, store_path(args), store_written=True)
    if args.from_files:
        pixels, times, names, key, settings, jpeg = _files_bracket(args)
    else:
        (pixels, times, names, key, settings), jpeg = _camera_bracket(args), False
    mask = build_mask(pixels, args.mask, args.mask_colour)
    curve, sampling = _recover(args, pixels, times, mask, jpeg, names)
    fit = _sensor_noise(pixels, curve.summary.get("times_s_estimated", times), curve.inverse)
    # the plot is rendered before the store is written and renamed into place after it: a plot that
    # cannot be written stores nothing (a retry does not add a second curve), a failed store write leaves
    # no plot
    staged = [(stage_plot(curve, Path(args.plot)), Path(args.plot))] if args.plot is not None else []
    try:
        with CalibrationStore(args.store) as store:
            cid = store.add_curve(key, curve, settings)
            nid = store.add_noise_model(key, fit.model, settings) if fit.describes_data else None
            where = store.path
    except BaseException:
        discard_staged(staged)
        raise
    commit_staged(staged)
    _report(args, curve, sampling, key, where, cid, nid, fit, bool(staged))
    note = _processing_note(pixels, times, curve.inverse, names, mask is not None)
    if note is not None:
        print(note)
    return EXIT_OK


def register(sub: argparse._SubParsersAction) -> None:
    c = sub.add_parser("calibrate", help="recover a camera's response curve and store it")
    c.add_argument("--camera", metavar="URI", help="camera to capture a calibration bracket from")
    c.add_argument("--from", dest="from_files", nargs="+", metavar="FRAME", help="calibrate from these frames")
    c.add_argument("--from-archive", nargs="+", metavar="SOURCE",
                   help="one curve from every bracket of these archives (as hdrcap reprocess reads them), "
                        "reduced on a Dask cluster")
    c.add_argument("--times", nargs="+", metavar="T", help="exposure times for --from (default: EXIF)")
    c.add_argument("--camera-id", metavar="NAME", help="identity for --from: MAKE/MODEL/SERIAL or a free name")
    c.add_argument("--method", choices=METHODS, default="debevec", help="solver (default debevec)")
    c.add_argument("--sampling", choices=SAMPLINGS, default=None,
                   help="the solver's samples: pairs (per pair of neighbouring exposures without the clipped areas' "
                        "surroundings, frames registered by MTB, each tuple weighted by its pixels; the default), "
                        "both (the pairs' and the whole bracket's samples in one fit; not mitsunaga-nayar) or bracket "
                        "(the whole bracket's histograms, correspondence-free: hand-held frames MTB cannot register)")
    c.add_argument("--ev-step", type=float, default=2.0, metavar="S", help="stops between frames (default 2)")
    c.add_argument("--frames", type=int, default=7, metavar="N", help="frames in the bracket (default 7)")
    c.add_argument("--center", default="1/60", metavar="T", help="centre exposure (default 1/60)")
    c.add_argument("--store", metavar="PATH", help="calibration store (default $HDRCAP_STORE, else the user data dir)")
    c.add_argument("--plot", metavar="FILE.png", help="draw the curve per channel")
    c.add_argument("--mask", metavar="FILE", help="image of the frames' size: only its non-zero pixels are used")
    c.add_argument("--mask-colour", action="append", metavar="R,G,B",
                   help="leave out pixels of exactly this colour in any frame (repeatable; memorial: 0,0,255)")
    from .reprocess import add_engine_options

    add_engine_options(c)  # --workers, --scheduler, --gap, --json: for --from-archive
    c.set_defaults(func=run)
