"""hdrcap against pfstools, Luminance HDR and OpenCV on the real brackets, odd against even frames.

Protocol (ground-truth free, for tripod brackets): calibrate each pipeline's curve on all frames; merge the
even-indexed and the odd-indexed frames (sorted by exposure time) apart with that curve, unaligned; per
channel remove the median log2 ratio of the two maps; report the RMS of the log2 difference per pixel and
after averaging each map over 8×8 blocks (linear), which removes pixel noise and grain and keeps what a
curve gets wrong. Pixels count where both maps are finite and > 0 (and, for memorial, not the pure-blue
registration markers).

Pipelines: hdrcap (``hdrcap calibrate``'s default Debevec curve, the default merge with the curve's measured
range as ``hdrcap merge`` applies it), pfstools 2.2
(``pfsinhdrgen LIST | pfshdrcalibrate -c robertson -s CURVE.m``, then ``-f CURVE.m`` per half),
``luminance-hdr-cli`` (``--hdrModel robertsonauto --outputCameraResponseCurve``, then ``--hdrModel debevec
--hdrResponseCurve from_file --inputCameraResponseCurve``, the map saved with ``-s``; it reads JPEG and TIFF only and stops on
an assertion with JPEG input, so every frame is handed over as a TIFF of its decoded pixels) and OpenCV
(CalibrateDebevec / CalibrateRobertson, MergeDebevec). Debian's ``pfstools`` and ``luminance-hdr`` are
installed with apt-get when missing; a peer that cannot be installed or fails on a bracket prints "fails"
with the reason below the table.

    .venv/bin/python bench/peers.py [--data DIR] [--weighting noise|hat_dt|hat]
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(ROOT)]

from capture.frames import read_frame  # noqa: E402

PEERS = {"pfstools": ("pfsinhdrgen", "pfshdrcalibrate", "pfsout"), "luminance-hdr": ("luminance-hdr-cli",)}
COLUMNS = ("hdrcap", "pfstools", "luminance-hdr", "opencv debevec", "opencv robertson")


def ensure_peers() -> dict[str, str]:
    """Install the Debian packages of the peers that are missing; returns {package: why it is unavailable}."""
    missing = [pkg for pkg, tools in PEERS.items() if not all(shutil.which(t) for t in tools)]
    if missing:
        print(f"installing {' '.join(missing)} with apt-get", file=sys.stderr)
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        r = subprocess.run(["apt-get", "install", "-y", "--no-install-recommends", *missing], env=env,
                           capture_output=True, text=True)
        if r.returncode != 0:
            print(f"apt-get install {' '.join(missing)} failed: {r.stderr.strip().splitlines()[-1:]}",
                  file=sys.stderr)
    return {pkg: f"not installed ({', '.join(t for t in tools if not shutil.which(t))} missing)"
            for pkg, tools in PEERS.items() if not all(shutil.which(t) for t in tools)}


def brackets(data: Path):
    """(name, paths sorted by exposure time, times) of every folder with an exposure_times.csv."""
    for folder in sorted(p for p in data.iterdir() if (p / "exposure_times.csv").is_file()):
        with open(folder / "exposure_times.csv", newline="") as f:
            rows = [(folder / r["filename"], float(r["exposure_time_s"])) for r in csv.DictReader(f)]
        rows.sort(key=lambda r: r[1])
        yield folder.name, [r[0] for r in rows], np.array([r[1] for r in rows])


def compare(a: np.ndarray, b: np.ndarray, valid: np.ndarray) -> tuple[float, float]:
    """(per pixel, 8×8 blocks) RMS of log2(a / b) after removing each channel's median, over ``valid``."""
    ok = valid[..., None] & np.isfinite(a) & np.isfinite(b) & (a > 0) & (b > 0)
    per_pixel = []
    for c in range(3):
        d = np.log2(a[..., c][ok[..., c]]) - np.log2(b[..., c][ok[..., c]])
        per_pixel.append(d - np.median(d))
    h, w = (a.shape[0] // 8) * 8, (a.shape[1] // 8) * 8

    def blocks(x, m):
        xs = np.where(m, x, 0.0)[:h, :w].reshape(h // 8, 8, w // 8, 8, 3).sum(axis=(1, 3))
        n = m[:h, :w].reshape(h // 8, 8, w // 8, 8, 3).sum(axis=(1, 3))
        return xs / np.maximum(n, 1), n == 64

    ba, fa = blocks(a, ok)
    bb, _ = blocks(b, ok)
    per_block = []
    for c in range(3):
        m = fa[..., c]
        d = np.log2(ba[..., c][m]) - np.log2(bb[..., c][m])
        per_block.append(d - np.median(d))
    rms = lambda v: float(np.sqrt(np.mean(np.concatenate(v) ** 2)))  # noqa: E731
    return rms(per_pixel), rms(per_block)


def hdrcap_halves(frames, times, weighting="noise"):
    from capture.commands.calibrate import default_sampling, solve
    from merge_cl.merge import merge_debevec

    from capture.pipeline import cut_off_range

    jpeg = all(f.jpeg for f in frames)
    curve = solve("debevec", [f.pixels for f in frames], times, None, default_sampling(jpeg))
    # the curve's measured range as `hdrcap merge` applies a stored or recovered curve's
    return [merge_debevec([frames[i].pixels for i in h], times[h], curve.inverse, weighting=weighting,
                          measured=cut_off_range(curve.measured)).radiance for h in _halves(len(frames))]


def opencv_halves(frames, times, solver):
    bgr = [cv2.cvtColor(f.pixels, cv2.COLOR_RGB2BGR) for f in frames]
    t = np.asarray(times, np.float32)
    cal = cv2.createCalibrateDebevec() if solver == "debevec" else cv2.createCalibrateRobertson()
    resp = cal.process(bgr, t)
    merge = cv2.createMergeDebevec()
    return [cv2.cvtColor(merge.process([bgr[i] for i in h], t[h], resp), cv2.COLOR_BGR2RGB)
            for h in _halves(len(frames))]


def _halves(n: int) -> list[np.ndarray]:
    return [np.arange(0, n, 2), np.arange(1, n, 2)]


def _run(cmd, **kw) -> None:
    r = subprocess.run(cmd, capture_output=True, text=True, **kw)
    if r.returncode != 0:
        raise RuntimeError(f"{' '.join(map(str, cmd[:2]))}: exit {r.returncode}: "
                           f"{(r.stderr or r.stdout).strip().splitlines()[-1:] or ''}")


def _read_float(path: Path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        from capture.radiance_io import read_radiance

        return read_radiance(path)[0].astype(np.float64)
    return cv2.cvtColor(img.astype(np.float32), cv2.COLOR_BGR2RGB).astype(np.float64)


def pfstools_halves(paths, times, tmp: Path):
    def hdrgen(idx, name):
        p = tmp / name
        p.write_text("".join(f"{paths[i]} {1.0 / float(times[i])!r} 1 100 0\n" for i in idx))
        return p

    curve = tmp / "pfs_curve.m"
    lst = hdrgen(range(len(paths)), "all.hdrgen")
    _run(["bash", "-c", f"pfsinhdrgen {lst} | pfshdrcalibrate -c robertson -s {curve} > /dev/null"])
    out = []
    for k, h in enumerate(_halves(len(paths))):
        pfm = tmp / f"pfs_half{k}.pfm"
        _run(["bash", "-c", f"pfsinhdrgen {hdrgen(h, f'h{k}.hdrgen')} | pfshdrcalibrate -f {curve} | "
              f"pfsout {pfm}"])
        out.append(_read_float(pfm))  # OpenCV turns PFM's bottom-up rows itself
    return out


def luminance_halves(paths, frames, times, tmp: Path):
    # it reads JPEG and TIFF only, and its Robertson fit on JPEG input stops on an assertion in Debian's 2.6
    # build (weights.h: input <= 1.f): every frame is handed over as a TIFF of the pixels hdrcap decoded
    # (lossless; the EVs come from -e)
    files = []
    for p, f in zip(paths, frames):
        q = tmp / (p.stem + ".tif")
        cv2.imwrite(str(q), cv2.cvtColor(f.pixels, cv2.COLOR_RGB2BGR) if f.pixels.ndim == 3 else f.pixels)
        files.append(str(q))
    ev = lambda idx: ",".join(f"{np.log2(times[i] / times[0]):.6f}" for i in idx)  # noqa: E731 (longer: higher EV)
    curve = tmp / "lhdr_curve.csv"
    allidx = list(range(len(paths)))
    _run(["luminance-hdr-cli", "-e", ev(allidx), "--hdrModel", "robertsonauto", "--outputCameraResponseCurve",
          str(curve), "-s", str(tmp / "lhdr_all.exr"), *files])  # -s: the HDR file (-o is the tone-mapped LDR one)
    out = []
    for k, h in enumerate(_halves(len(paths))):
        exr = tmp / f"lhdr_half{k}.exr"
        _run(["luminance-hdr-cli", "-e", ev(list(h)), "--hdrModel", "debevec", "--hdrResponseCurve", "from_file",
              "--inputCameraResponseCurve", str(curve), "-s", str(exr), *[files[i] for i in h]])
        out.append(_read_float(exr))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    default = Path(os.environ.get("HDRCAP_TEST_DATA", ROOT / ".." / "shared" / "data"))
    ap.add_argument("--data", type=Path, default=default)
    ap.add_argument("--weighting", default="noise", help="hdrcap's merge weighting (default noise)")
    args = ap.parse_args(argv)
    if not args.data.is_dir():
        print(f"{args.data}: no real brackets (set HDRCAP_TEST_DATA)", file=sys.stderr)
        return 2
    unavailable = ensure_peers()
    notes: list[str] = []
    print("| bracket | " + " | ".join(COLUMNS) + " |")
    print("|---|" + "---:|" * len(COLUMNS))
    for name, paths, times in brackets(args.data):
        if len(paths) < 4:
            notes.append(f"{name}: {len(paths)} frames; the protocol needs two halves of two frames or more")
            continue
        frames = [read_frame(p) for p in paths]
        valid = np.ones(frames[0].pixels.shape[:2], bool)
        if name == "memorial":
            valid = ~np.all([(f.pixels == (0, 0, 255)).all(axis=-1) for f in frames], axis=0)
        cells = []
        with tempfile.TemporaryDirectory() as td:
            runs = {
                "hdrcap": lambda: hdrcap_halves(frames, times, args.weighting),
                "pfstools": lambda: pfstools_halves(paths, times, Path(td)),
                "luminance-hdr": lambda: luminance_halves(paths, frames, times, Path(td)),
                "opencv debevec": lambda: opencv_halves(frames, times, "debevec"),
                "opencv robertson": lambda: opencv_halves(frames, times, "robertson"),
            }
            for col in COLUMNS:
                if col in unavailable:
                    cells.append("—")
                    notes.append(f"{name}: {col} {unavailable[col]}")
                    continue
                try:
                    a, b = runs[col]()
                    if a.shape != b.shape or a.shape[:2] != valid.shape:
                        raise RuntimeError(f"map sizes {a.shape} and {b.shape}, frames {valid.shape}")
                    px, bl = compare(a, b, valid)
                    cells.append(f"{px:.3f} / {bl:.3f}")
                except (RuntimeError, ValueError, cv2.error) as exc:
                    cells.append("fails")
                    notes.append(f"{name}: {col}: {' '.join(str(exc).split())[:200]}")
        print(f"| {name} ({len(paths)}) | " + " | ".join(cells) + " |", flush=True)
    print("\nper pixel / after 8×8 block means: RMS stops of log2(odd / even), each channel's median removed")
    for n in notes:
        print(f"  {n}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
