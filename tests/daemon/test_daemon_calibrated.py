"""The daemon applies the stored flat field and absolute scale (issue 6): ``calibration.flat_field``, ``output.units``.

Ground truth is the simulated camera: its optics' vignetting (``vignette=``)
and its scene luminance (``CD_M2_PER_UNIT`` cd/m² per unit). The store gets
the camera's true curve, a vignetting model fitted on independent raw flat
frames and an absolute scale measured on an independent bracket (another
seed); the daemon's map must then match the true luminance in every patch,
corners included, within the 1 % that tests/test_absolute.py uses.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import OpenEXR
import pytest

from calib.absolute import REC709_CHROMATICITIES, calibrate_absolute, luminance
from calib.curve import ResponseCurve
from calib.store import CalibrationStore, CameraKey
from calib.vignetting import calibrate_vignetting
from capture.bracket import capture_bracket, plan_bracket
from capture.daemon.config import ConfigError, load_config
from capture.pipeline import process_bracket
from capture.radiance_io import read_radiance
from capture.cameras.sim import SimCamera
from daemon_harness import patience

pytestmark = pytest.mark.daemon

ROOT = Path(__file__).resolve().parents[2]
W, H = 160, 120
COLS, ROWS = 8, 6  # the checker scene's patch grid
OPTICS = "vignette=0.3&vignette_cx=0.45"
URI = f"sim://?scene=checker&curve=filmic&width={W}&height={H}&{OPTICS}"
KEY = CameraKey("hdrcap", "SimCam", "SIM-0000")  # the daemon's camera (seed 0)
SETTINGS = {"lens": "50mm", "aperture": "4"}


def _patches() -> list[tuple[int, int, int, int]]:
    pw, ph = W / COLS, H / ROWS
    return [(int(j * pw + 4), int(i * ph + 4), int(pw - 8), int(ph - 8)) for i in range(ROWS) for j in range(COLS)]


def _mean(img: np.ndarray, r) -> float:
    x, y, w, h = r
    return float(img[y:y + h, x:x + w].mean())


def _bracket(seed: int):
    cam = SimCamera.from_uri(URI + f"&seed={seed}")
    return cam, capture_bracket(cam, plan_bracket(1 / 60, 2.0, 5, cam.supported_exposures_s()))


@pytest.fixture(scope="module")
def store(tmp_path_factory) -> Path:
    """Curve, vignetting model and absolute scale for the sim camera, all from independent captures."""
    path = tmp_path_factory.mktemp("store") / "calibration.sqlite"
    cam, br = _bracket(seed=5)
    inverse = cam.truth.inverse_response
    flat_cam = SimCamera(scene="flat", width=W, height=H, raw_bits=12, seed=3, vignette=0.3, vignette_cx=0.45)
    flat_cam.set_exposure(1 / 60)
    model = calibrate_vignetting([flat_cam.capture().pixels.astype(np.float64) for _ in range(2)], kind="radial")
    res = process_bracket(br.pixels, br.times_s, inverse_response=inverse, align=False, preview=False,
                          flat_field=model)
    truth = cam.truth.luminance(br.frames[0])
    ref = _patches()[COLS * 2 + 3]
    scale = calibrate_absolute(res.radiance, ref, _mean(truth, ref), info={"flat_field": True})
    with CalibrationStore(path) as st:
        st.add_curve(KEY, ResponseCurve(inverse, "test:true-curve", float("nan"), np.zeros((3, 256), bool)))
        st.add_vignetting(KEY, model, SETTINGS)
        st.add_absolute_scale(KEY, scale, SETTINGS)
    return path


def _daemon(tmp: Path, store: Path, extra: str = "", brackets: int = 1, timeout: float = 40.0):
    out = tmp / "out"
    tmp.mkdir(parents=True, exist_ok=True)
    cfg = tmp / "hdrcap.toml"
    cfg.write_text(f'[camera]\nuri = "{URI}"\n[pipeline]\nalign = false\n'
                   f'[calibration]\nstore = "{store}"\n{extra}')
    cmd = [sys.executable, "-m", "capture.cli", "daemon", "--config", str(cfg), "--out", str(out), "--listen", "",
           "--brackets", str(brackets), "--interval", "0", "--frames", "5"]
    env = {**os.environ, "HDRCAP_STORE": str(tmp / "unused.sqlite")}
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=patience(timeout))
    return proc, out


ON = 'flat_field = true\nlens = "50mm"\naperture = 4\n[output]\nunits = "cd/m2"\n'


def test_daemon_writes_flat_field_corrected_cd_m2(tmp_path, store):
    proc, out = _daemon(tmp_path, store, ON, brackets=2)
    assert proc.returncode == 0, proc.stderr[-2000:]
    maps = sorted(out.glob("*/*.exr"))
    assert len(maps) == 2
    truth_cam = SimCamera.from_uri(URI)
    truth = truth_cam.truth.luminance(0)
    vignetting = truth_cam.truth.vignetting()
    patches = [r for r in _patches() if 5.0 < _mean(truth, r) < 5.0e4]  # exposed well by the 5-frame bracket
    assert len(patches) >= 30
    # The optics darken the corner patches by far more than the tolerance: an uncorrected map would fail.
    assert min(_mean(vignetting, r) for r in patches) < 0.85
    for path in maps:
        rad, meta = read_radiance(path)
        assert meta["units"].startswith("cd/m2") and "absolute_scale" in meta
        assert meta["flat_field"].startswith("store#")
        with OpenEXR.File(str(path)) as f:
            header = dict(f.header())
        assert header.get("whiteLuminance") == 1.0, header
        np.testing.assert_allclose(header["chromaticities"], REC709_CHROMATICITIES, atol=1e-6)
        y = luminance(rad)
        ratios = np.array([_mean(y, r) / _mean(truth, r) for r in patches])
        assert np.max(np.abs(ratios - 1.0)) < 0.01, ratios


def _refused(proc, out: Path) -> str:
    assert proc.returncode == 2, proc.stderr[-2000:]
    err = proc.stderr.strip()
    assert "Traceback" not in err and err.count("error:") == 1  # start-up log lines, then one error line
    err = err.splitlines()[-1].removeprefix("hdrcap: error: ")
    assert not list(out.glob("*/*.exr")) and not list(out.glob("*/.*.tmp*"))
    return err


def test_refused_at_start_without_a_stored_scale_or_model(tmp_path, store):
    bare = tmp_path / "bare.sqlite"
    with CalibrationStore(store, readonly=True) as src, CalibrationStore(bare) as dst:
        dst.add_curve(KEY, src.current_curve(KEY).curve)
        dst.add_vignetting(KEY, src.current_vignetting(KEY).value, SETTINGS)
    err = _refused(*_daemon(tmp_path / "a", bare, ON))
    assert err.startswith("output.units:") and "no absolute scale" in err and "SIM-0000" in err
    # Another aperture than the stored records': the flat field is refused by its key.
    err = _refused(*_daemon(tmp_path / "b", store, ON.replace("aperture = 4", "aperture = 8")))
    assert err.startswith("calibration.flat_field:") and "'aperture': '8'" in err


def test_cd_m2_needs_exr_and_keys_are_checked():
    base = {"camera.uri": URI, "output.units": "cd/m2"}
    with pytest.raises(ConfigError, match=r"output.units: .*output.format = \"exr\""):
        load_config(None, {**base, "output.format": "hdr"})
    with pytest.raises(ConfigError, match="output.units: must be one of"):
        load_config(None, {**base, "output.units": "nits"})
    with pytest.raises(ConfigError, match="calibration.aperture: must be > 0"):
        load_config(None, {**base, "calibration.aperture": 0})
    with pytest.raises(ConfigError, match="calibration.lens: must not be empty"):
        load_config(None, {**base, "calibration.lens": "  "})
    cfg = load_config(None, {**base, "calibration.flat_field": True, "calibration.lens": "50mm"})
    assert (cfg.units, cfg.flat_field, cfg.calib_lens, cfg.calib_aperture) == ("cd/m2", True, "50mm", None)
