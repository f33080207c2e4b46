"""End to end as a user runs it: ``hdrcap merge`` of 12 MP JPEG files with a stored curve, against OpenCV.

    .venv/bin/python bench/e2e.py [--repeats 3] [--base /work/wt/base] [--size 4000x3000] [--frames 5]

The frames come from the simulated camera (window scene, filmic curve, hand shake up to ±8 px, shot and
read noise of a phone-sized sensor, so the files are as large and decode as slowly as a phone's) and are written once as JPEG at quality 94 with an EXIF segment (exposure time, make, model,
serial), as a camera writes them; the camera's true inverse response is put in a calibration store under
that identity, so ``hdrcap merge`` finds the stored curve the way it does for a calibrated camera. The
frames are cached under ``--cache`` (rendering five 12 MP frames takes tens of seconds).

Each variant runs as a whole process (interpreter start, imports, OpenCL start-up, decoding, work,
writing a ``.hdr``), in turn (a, b, c, a, b, c, …) so that load from other tenants of the machine hits
all alike; reported are the median wall time, peak RSS and CPU time (user + system) of the child
(``os.wait4``). The ``hdrcap`` children load their modules byte-compiled, as an installed package does
(:func:`env_for`):

* ``hdrcap``: ``hdrcap merge FRAMES --store STORE -o out.hdr`` from this checkout;
* ``base`` (with ``--base DIR``): the same command from another checkout, for before/after;
* ``opencv``: what an OpenCV user writes: ``cv2.imread`` of each file, ``AlignMTB.process``,
  ``MergeDebevec.process`` with the same stored curve, ``cv2.imwrite`` of the ``.hdr``.

After the timed runs one more ``hdrcap -v merge`` prints its phase breakdown
(:mod:`capture.phases`). Both outputs are compared: the two ``.hdr`` files are not expected to agree
pixel for pixel (different weights and alignment), so the median ratio of their luminance is printed as a
sanity check. Not part of the test suite.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

QUALITY = 94
IDENTITY = ("hdrcap", "SimCam", "E2E-0011")

#: The OpenCV user's script: argv = out.hdr, response.npy, then (time, file) pairs.
OPENCV_SCRIPT = r"""
import sys
import cv2
import numpy as np

out, resp_path, rest = sys.argv[1], sys.argv[2], sys.argv[3:]
times = np.array([float(t) for t in rest[0::2]], np.float32)
imgs = [cv2.imread(p) for p in rest[1::2]]
cv2.createAlignMTB().process(imgs, imgs)
resp = np.load(resp_path)
hdr = cv2.createMergeDebevec().process(imgs, times, resp)
cv2.imwrite(out, hdr)
"""


def make_frames(cache: Path, width: int, height: int, count: int) -> tuple[list[Path], list[float], Path, Path]:
    """JPEG frames with EXIF, the stored curve and OpenCV's response file, made once under ``cache``."""
    cache.mkdir(parents=True, exist_ok=True)
    store, resp = cache / "store.sqlite", cache / "opencv_response.npy"
    paths = [cache / f"IMG_{i:04d}.JPG" for i in range(count)]
    times_file = cache / "times.txt"
    if all(p.is_file() for p in paths) and store.is_file() and resp.is_file() and times_file.is_file():
        return paths, [float(t) for t in times_file.read_text().split()], store, resp
    import numpy as np

    from calib.curve import ResponseCurve
    from calib.store import CalibrationStore, CameraKey
    from capture.bracket import capture_bracket, plan_bracket
    from capture.cameras.sim.camera import SimCamera

    sys.path.insert(0, str(ROOT / "tests"))  # the simulated PTP camera's JPEG writer (EXIF by Pillow)
    from ptp_sim_device import jpeg_with_exif

    # a phone's small pixels: 4000 e- full well at ISO 800, so the JPEGs carry a phone's noise and size
    # (about 0.27 MB per megapixel at quality 94, where the default sensor's smooth frames take 0.1)
    cam = SimCamera(scene="window", seed=11, curve="filmic", width=width, height=height, shake=8,
                    full_well=4000.0, iso=800.0)
    t0 = time.perf_counter()
    br = capture_bracket(cam, plan_bracket(1 / 240, 2.0, count, cam.supported_exposures_s()))
    print(f"rendered {count} frames of {width}x{height} in {time.perf_counter() - t0:.1f} s", flush=True)
    times = [float(t) for t in br.times_s]
    for p, f, t in zip(paths, br.frames, times):
        p.write_bytes(jpeg_with_exif(f.pixels, t, 100, 4, *IDENTITY, quality=QUALITY))
    inv = np.asarray(cam.truth.inverse_response, np.float64)
    inv = inv / inv[:, 128:129]
    if store.exists():
        store.unlink()
    with CalibrationStore(store) as s:
        s.add_curve(CameraKey(*IDENTITY), ResponseCurve(inv, "simulated-truth", float("nan"),
                                                         np.zeros((3, 256), bool)))
    # OpenCV's curve: 256×1×3, BGR
    np.save(resp, np.ascontiguousarray(inv.T[:, ::-1].reshape(256, 1, 3), dtype=np.float32))
    times_file.write_text(" ".join(repr(t) for t in times))
    return paths, times, store, resp


def run_child(cmd: list[str], cwd: Path, env: dict[str, str]) -> tuple[float, float, str, float]:
    """(wall seconds, peak RSS in MB, stderr, CPU seconds: user + system, all threads) of one child
    process; a failure stops the bench."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    err = proc.stderr.read().decode(errors="replace")  # type: ignore[union-attr]
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode != 0:
        sys.exit(f"{' '.join(cmd)} exited {proc.returncode}:\n{err[-3000:]}")
    return wall, usage.ru_maxrss / 1024, err, usage.ru_utime + usage.ru_stime


def hdrcap_cmd(checkout: Path, frames: list[Path], store: Path, out: Path, verbose: bool = False) -> list[str]:
    python = str(checkout / ".venv" / "bin" / "python")
    if not Path(python).exists():
        python = sys.executable
    return [python, "-m", "capture.cli", *(["-v"] if verbose else []), "merge", *map(str, frames),
            "--store", str(store), "-o", str(out)]


def env_for(checkout: Path, pycache: Path) -> dict[str, str]:
    """The environment of an ``hdrcap`` child: ``checkout`` on the path, its modules byte-compiled once into
    ``pycache`` and loaded from there after, as an installed package's are (pip compiles them at install;
    a checkout run under ``PYTHONDONTWRITEBYTECODE`` would compile every module on every run, while the
    OpenCV script's modules, all installed, load compiled)."""
    env = {**os.environ, "PYTHONPATH": str(checkout), "PYTHONPYCACHEPREFIX": str(pycache)}
    env.pop("PYTHONDONTWRITEBYTECODE", None)
    return env


def luminance(path: Path):
    import cv2
    import numpy as np

    img = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH | cv2.IMREAD_COLOR).astype(np.float64)
    return 0.0722 * img[..., 0] + 0.7152 * img[..., 1] + 0.2126 * img[..., 2]


def compare_outputs(t: Path, middle: Path, with_base: bool) -> None:
    """The outputs side by side: this checkout's against the base's (the same merge: bit for bit) and
    against OpenCV's on the pixels the middle exposure holds well (codes 30..220; both maps are in its
    coordinates), where different weights should still agree to a few per cent."""
    import cv2
    import numpy as np  # only now: a child's peak RSS would count this process's arrays at the fork

    if with_base:
        same = (t / "hdrcap.hdr").read_bytes() == (t / "base.hdr").read_bytes()
        print(f"  output identical to base's: {same}")
    ref = cv2.imread(str(middle))
    ok = np.all((ref >= 30) & (ref <= 220), axis=2)
    ratio = luminance(t / "hdrcap.hdr")[ok] / np.maximum(luminance(t / "opencv.hdr")[ok], 1e-12)
    print(f"  hdrcap / OpenCV luminance on the middle frame's well-exposed pixels ({ok.mean():.0%}): "
          f"median {np.median(ratio):.3f}, 5-95 % {np.percentile(ratio, 5):.3f}..{np.percentile(ratio, 95):.3f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", default="4000x3000")
    ap.add_argument("--frames", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--base", type=Path, help="another checkout to time the same command from (before/after)")
    ap.add_argument("--cache", type=Path, help="folder for the frames (default: a folder in the temp dir)")
    ap.add_argument("--make-frames", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    w, h = (int(v) for v in args.size.split("x"))
    cache = args.cache or Path(tempfile.gettempdir()) / f"hdrcap-e2e-{w}x{h}x{args.frames}-q{QUALITY}"
    if args.make_frames:
        make_frames(cache, w, h, args.frames)
        return 0
    # made in a child: a child's peak RSS counts its parent's at the fork, so this process stays small
    subprocess.run([sys.executable, __file__, "--make-frames", "--size", args.size, "--frames", str(args.frames),
                    "--cache", str(cache)], check=True, env={**os.environ, "HDRCAP_BENCH_NO_DOC": "1"})
    frames, times, store, resp = make_frames(cache, w, h, args.frames)
    mb_in = sum(p.stat().st_size for p in frames) / 1e6
    print(f"e2e: {len(frames)} JPEG frames {w}x{h} ({w * h / 1e6:.1f} MP, quality {QUALITY}, {mb_in:.1f} MB on disk), "
          f"stored curve, .hdr output; median of {args.repeats}, variants run in turn")
    print(f"  load before: {os.getloadavg()[0]:.2f} (1-min average), {os.cpu_count()} CPUs")
    with tempfile.TemporaryDirectory(prefix="hdrcap-e2e-") as tmp:
        t = Path(tmp)
        script = t / "opencv_user.py"
        script.write_text(OPENCV_SCRIPT)
        pairs = [a for tp in zip(times, frames) for a in (repr(tp[0]), str(tp[1]))]
        variants: dict[str, tuple[list[str], Path, dict[str, str]]] = {
            "hdrcap": (hdrcap_cmd(ROOT, frames, store, t / "hdrcap.hdr"), ROOT, env_for(ROOT, t / "pycache")),
            "opencv": ([sys.executable, str(script), str(t / "opencv.hdr"), str(resp), *pairs], ROOT, dict(os.environ)),
        }
        if args.base is not None:
            base = args.base.resolve()
            variants["base"] = (hdrcap_cmd(base, frames, store, t / "base.hdr"), base, env_for(base, t / "pycache"))
        # one untimed run each: page cache, PoCL's kernel cache, Python's bytecode (env_for)
        for cmd, cwd, env in variants.values():
            run_child(cmd, cwd, env)
        results: dict[str, list[tuple[float, float, float]]] = {k: [] for k in variants}
        for _ in range(args.repeats):
            for name, (cmd, cwd, env) in variants.items():
                wall, rss, _, cpu = run_child(cmd, cwd, env)
                results[name].append((wall, rss, cpu))
        med = {k: (statistics.median(r[0] for r in v), statistics.median(r[1] for r in v)) for k, v in results.items()}
        cpu_med = {k: statistics.median(r[2] for r in v) for k, v in results.items()}
        for name, (wall, rss) in med.items():
            runs = " ".join(f"{r[0]:.2f}" for r in results[name])
            print(f"  {name:7s} {wall:6.2f} s  peak RSS {rss:6.0f} MB  CPU {cpu_med[name]:5.2f} s   (runs: {runs} s)")
        cv_wall, cv_rss = med["opencv"]
        for name in ("hdrcap", "base"):
            if name in med:
                print(f"  {name}: OpenCV / {name} time = {cv_wall / med[name][0]:.2f}x, "
                      f"peak RSS {100 * med[name][1] / cv_rss:.0f} % of OpenCV's, "
                      f"CPU {cpu_med['opencv'] / cpu_med[name]:.2f}x less")
        if "base" in med:
            print(f"  this checkout vs base: {med['base'][0] / med['hdrcap'][0]:.2f}x faster, "
                  f"peak RSS {med['hdrcap'][1]:.0f} vs {med['base'][1]:.0f} MB")
        cmd = hdrcap_cmd(ROOT, frames, store, t / "phases.hdr", verbose=True)
        wall, rss, err, _ = run_child(cmd, ROOT, env_for(ROOT, t / "pycache"))
        print(f"  phases of one more `hdrcap -v merge` ({wall:.2f} s, peak RSS {rss:.0f} MB):")
        for line in err.splitlines():
            if "phase " in line:
                print("    " + line.split("phase ", 1)[1])
        compare_outputs(t, frames[len(frames) // 2], "base" in variants)
    print(f"  load after: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    from report import exit_published  # writes this run's figures into docs/benchmarks.md

    exit_published("e2e", main)
