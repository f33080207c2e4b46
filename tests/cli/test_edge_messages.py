"""What a user reads at the edges: warnings name frames by file, a change of weighting is said in the normal
output, and a stored curve's measured range reaches the merge (pixels outside it flagged)."""

from __future__ import annotations

import logging
import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from calib.curve import ResponseCurve
from calib.store import CalibrationStore, CameraKey
from capture.cli import EXIT_OK, main
from capture.radiance_io import read_radiance
from merge_cl.align import align_mtb

W, H = 160, 120


@pytest.fixture(autouse=True)
def _scratch_default_store(tmp_path, monkeypatch):
    monkeypatch.setenv("HDRCAP_STORE", str(tmp_path / "default.sqlite"))


def _write(tmp_path: Path, pixels, fmt: str) -> list[Path]:
    paths = []
    for i, px in enumerate(pixels):
        p = tmp_path / f"shot_{i}.{fmt}"
        params = [cv2.IMWRITE_JPEG_QUALITY, 90] if fmt == "jpg" else []
        p.write_bytes(cv2.imencode(f".{fmt}", cv2.cvtColor(px, cv2.COLOR_RGB2BGR), params)[1].tobytes())
        paths.append(p)
    return paths


def run(capfd, argv):
    code = main([str(a) for a in argv])
    out, err = capfd.readouterr()
    return code, out, err


def test_alignment_warnings_name_the_files(sim_bracket, caplog):
    """A frame MTB cannot align (here noise) is named by its file, and so is the reference."""
    _, br = sim_bracket(count=3, ev_step=2.0, width=W, height=H)
    frames = list(br.pixels)
    frames[2] = np.random.default_rng(0).integers(0, 256, frames[2].shape, dtype=np.uint8)
    names = ["a.jpg", "b.jpg", "c.jpg"]
    with caplog.at_level(logging.WARNING, logger="hdrcap.align"):
        res = align_mtb(frames, times=br.times_s, names=names)
    lines = [r.getMessage() for r in caplog.records if r.name == "hdrcap.align"]
    assert lines and all(not re.search(r"\bframes? \d", m) for m in lines), lines
    assert any(m.startswith("c.jpg: ") and f"reference {names[res.reference]}" in m for m in lines), lines
    with pytest.raises(ValueError, match="2 frame names for 3 frames"):
        align_mtb(frames, names=names[:2])


def test_merge_says_when_the_weighting_falls_back(tmp_path, capfd, sim_bracket):
    """JPEG frames do not follow the sensor noise model: the default noise weighting falls back to hat × Δt,
    and the normal output (no -v) says which weighting was used and why; PNG frames get no such line."""
    _, br = sim_bracket(count=5, ev_step=1.5, width=W, height=H, scene="window")
    times = [repr(float(t)) for t in br.times_s]
    jpg = _write(tmp_path, br.pixels, "jpg")
    code, out, _ = run(capfd, ["merge", *jpg, "--times", *times, "--no-align", "-o", tmp_path / "j.exr"])
    assert code == EXIT_OK
    notes = [line for line in out.splitlines() if "note: merged with hat_dt" in line]
    assert len(notes) == 1 and "instead of noise" in notes[0] and "median misfit" in notes[0], out
    _, meta = read_radiance(tmp_path / "j.exr")
    assert meta["weighting"] == "hat_dt" and meta["weighting_requested"] == "noise"
    png = _write(tmp_path, br.pixels, "png")
    code, out, _ = run(capfd, ["merge", *png, "--times", *times, "--no-align", "-o", tmp_path / "p.exr"])
    assert code == EXIT_OK and "note: merged with" not in out, out


def test_stored_curves_measured_range_flags_the_merge(tmp_path, capfd, sim_bracket):
    """A stored curve measured on codes 40..200 only: pixels no frame shows at a non-zero code up to 200 are
    flagged (reported in the count), at least those the frames say; codes above the range are cut off like
    clipped ones, codes below it still merge (capture.pipeline.cut_off_range)."""
    cam, br = sim_bracket(count=3, ev_step=2.0, width=W, height=H, scene="window")
    png = _write(tmp_path, br.pixels, "png")
    times = [repr(float(t)) for t in br.times_s]
    inv = cam.truth.inverse_response / cam.truth.inverse_response[:, 128:129]
    store = tmp_path / "s.sqlite"
    counts = {}
    for label, summary in (("full", {}), ("narrow", {"measured_codes": [[40, 200]] * 3})):
        with CalibrationStore(store) as st:
            st.add_curve(CameraKey.parse(label), ResponseCurve(inverse=inv, method="test", residual=0.0,
                                                               unconstrained=np.zeros((3, 256), bool),
                                                               summary=summary))
        code, out, _ = run(capfd, ["merge", *png, "--times", *times, "--no-align", "--weighting", "hat",
                                   "--store", store, "--camera-id", label, "-o", tmp_path / f"{label}.exr"])
        assert code == EXIT_OK
        counts[label] = int(re.search(r"(\d+) pixel\(s\) clipped in every frame", out).group(1))
    z = np.stack(br.pixels)
    outside = np.any(np.all((z == 0) | (z > 200), axis=0), axis=2)
    assert counts["narrow"] > counts["full"] and counts["narrow"] >= int(outside.sum()) > 0
