"""The one bracket path (capture.pipeline.process_bracket) and the one file schema, for `hdrcap merge` and the daemon."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from capture.cli import main
from capture.file_schema import SCHEMA_VERSION
from capture.pipeline import RunState, process_bracket
from capture.radiance_io import read_radiance
from daemon_harness import CAM, Daemon, catalog_rows

#: Attributes every file of this schema carries, whoever wrote it (docs/file-schema.md).
REQUIRED = {"schema", "camera", "exposure_times_s", "exposure_times_metadata_s", "exposure_source", "curve",
            "weighting", "units"}


def _write_pngs(tmp_path, bracket) -> list[str]:
    paths = []
    for k, f in enumerate(bracket.frames):
        p = tmp_path / f"f{k}.png"
        assert cv2.imwrite(str(p), cv2.cvtColor(f.pixels, cv2.COLOR_RGB2BGR))
        paths.append(str(p))
    return paths


def test_linear_frames_asked_for_registration_fall_back_to_mtb(sim_bracket, tmp_path, capsys):
    """16-bit frames cannot be refined: process_bracket merges them with the MTB offsets and says why;
    `hdrcap merge` prints that as a warning and writes no registration attributes (the daemon logs one
    ``registration`` event per run: tests/test_daemon.py)."""
    cam, br = sim_bracket(raw_bits=12, count=3, shake=2, scene="checker", width=160, height=120)
    assert br.pixels[0].dtype == np.uint16
    res = process_bracket(br.pixels, br.times_s, registration="homography", preview=False)
    mtb = process_bracket(br.pixels, br.times_s, preview=False)
    assert res.registration is None and "needs 8-bit frames" in res.registration_fallback
    np.testing.assert_array_equal(res.radiance, mtb.radiance)
    out = tmp_path / "m.exr"
    paths = _write_pngs(tmp_path, br)
    times = [repr(float(t)) for t in br.times_s]
    assert main(["merge", *paths, "--times", *times, "--registration", "homography", "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "warning: registration 'homography' needs 8-bit frames" in printed
    meta = read_radiance(out)[1]
    assert "registration" not in meta and meta["curve"] == "linear"


def test_run_state_keeps_the_first_brackets_curve_and_noise_model(sim_bracket):
    """A run recovers its curve and fits its noise model on the first bracket only: the second bracket
    of another exposure is merged with exactly them (one radiometric scale for the run)."""
    _, first = sim_bracket(count=3, seed=11)
    _, second = sim_bracket(count=3, seed=11, center_s=1 / 30)
    state = RunState()
    a = process_bracket(first.pixels, first.times_s, align=False, preview=False, state=state)
    inv, noise = state.inverse_response, state.noise
    assert a.curve_source == "recovered" and inv is not None and noise is not None
    b = process_bracket(second.pixels, second.times_s, align=False, preview=False, state=state)
    assert b.curve_source == "recovered" and state.inverse_response is inv and state.noise is noise
    np.testing.assert_array_equal(b.inverse_response, inv)
    alone = process_bracket(second.pixels, second.times_s, align=False, preview=False)
    assert not np.array_equal(alone.inverse_response, inv)  # its own curve would differ


@pytest.mark.daemon
def test_merge_and_daemon_write_one_schema(sim_bracket, tmp_path):
    """`hdrcap merge` and the daemon write the same versioned attribute set: the required names, the
    same exposure-time names, offsets as JSON relative to the reference frame."""
    _, br = sim_bracket(count=3, scene="checker", width=160, height=120, shake=2)
    out = tmp_path / "m.exr"
    paths = _write_pngs(tmp_path, br)
    assert main(["merge", *paths, "--times", *[repr(float(t)) for t in br.times_s], "-o", str(out)]) == 0
    merged = read_radiance(out)[1]
    d = Daemon(tmp_path, "--camera", CAM, "--brackets", "1", "--frames", "3")
    assert d.proc.wait(40) == 0, d.events[-5:]
    (row,) = [r for r in catalog_rows(d.out) if r["status"] == "written"]
    daemon = read_radiance(row["radiance_path"])[1]
    for meta in (merged, daemon):
        assert REQUIRED <= set(meta), REQUIRED - set(meta)
        assert meta["schema"] == str(SCHEMA_VERSION)
        assert meta["units"].startswith("relative radiance")
        ref = int(meta["reference_frame"])
        offsets = json.loads(meta["offsets"])
        assert offsets[ref] == [0, 0] and len(offsets) == 3
        assert len(meta["exposure_times_s"].split(",")) == 3
    assert [float(t) for t in merged["exposure_times_metadata_s"].split(",")] == pytest.approx(br.times_s, rel=1e-12)
    assert merged["frames"] == "f0.png,f1.png,f2.png" and "captured_at" in daemon
    assert len(daemon["exposure_times_nominal_s"].split(",")) == 3
    assert daemon["exposure_times_metadata_source"] == "exif,exif,exif"  # the sim's frames report their time
    assert not {"nominal_exposure_times_s"} & (set(merged) | set(daemon))


def test_codes_below_a_curves_measured_range_still_merge_and_codes_above_are_cut_off():
    """``process_bracket`` applies a curve's measured range as its upper cut-off only
    (capture.pipeline.cut_off_range).

    Pixel (0, 0) has codes 0, 12, 14, 0 (shortest to longest: film dust, noise in the toe), all below the
    floor 20: it merges from its two non-zero samples through the curve, between their own estimates. With
    no weight below the floor it had none left and took the clipped-pixel rule: the longest frame's code 0,
    below both samples. Pixel (0, 1) reads 250 in every frame, above the range's top 240: cut off like a
    clipped code and flagged."""
    g = np.tile(np.exp(np.linspace(-7.0, 1.0, 256)), (3, 1))
    g /= g[:, 128:129]
    times = np.array([1 / 64, 1 / 16, 1 / 4, 1.0])
    frames = [np.full((4, 4, 3), 128, np.uint8) for _ in times]
    for f, z in zip(frames, (0, 12, 14, 0)):
        f[0, 0] = z
    for f in frames:
        f[0, 1] = 250
    measured = np.array([[20, 240]] * 3)
    res = process_bracket(frames, times, inverse_response=g, align=False, preview=False, weighting="hat_dt",
                          measured=measured)
    samples = [g[0, 12] / times[1], g[0, 14] / times[2]]
    assert min(samples) <= res.radiance[0, 0, 0] <= max(samples)
    assert res.clipped[0, 0] == 0 and res.clipped[0, 1] != 0
