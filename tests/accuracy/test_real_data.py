"""Real photographed brackets from ``$HDRCAP_TEST_DATA`` (default ``../shared/data``).

Ground truth is not available for real frames, so the checks are:
* memorial (Debevec & Malik 1997): our calibrate + merge against Debevec's own
  radiance map ``memorial.hdr``, after one scale per channel;
* the split test from the data's README: calibrate on all frames, merge the odd
  and the even frames separately with that curve, compare the two maps;
* piccante_handheld: alignment must make the split maps agree far better.
"""

from __future__ import annotations

import csv
import json
import os
import re
from pathlib import Path

import numpy as np
import pytest

from calib.debevec import calibrate_debevec
from capture.cli import main
from capture.frames import read_frame
from capture.radiance_io import read_radiance
from merge_cl.align import align_mtb
from merge_cl.merge import merge_debevec

pytestmark = pytest.mark.real_data

DATA = Path(os.environ.get("HDRCAP_TEST_DATA", Path(__file__).resolve().parents[2] / ".." / "shared" / "data"))


def _load(name: str):
    folder = DATA / name
    listing = folder / "exposure_times.csv"
    if not listing.is_file():
        pytest.skip(f"real data '{name}' not found under {DATA} (set HDRCAP_TEST_DATA)")
    rows = list(csv.DictReader(listing.open()))
    frames = [read_frame(folder / r["filename"]) for r in rows]
    times = np.array([float(r["exposure_time_s"]) for r in rows])
    return folder, frames, times


def _split_disagreement(px, times, g, offsets):
    odd = list(range(0, len(px), 2))
    even = list(range(1, len(px), 2))
    sel = lambda idx, seq: [seq[i] for i in idx]  # noqa: E731
    a = merge_debevec(sel(odd, px), times[odd], g, sel(odd, offsets)).radiance
    b = merge_debevec(sel(even, px), times[even], g, sel(even, offsets)).radiance
    return np.abs(np.log2(a / b))


def test_memorial_matches_debevecs_radiance_map():
    folder, frames, times = _load("memorial")
    px = [f.pixels for f in frames]
    marker = np.zeros(px[0].shape[:2], bool)  # pure blue marks registration borders (data README)
    for p in px:
        marker |= np.all(p == (0, 0, 255), axis=2)
    curve = calibrate_debevec(px, times, mask=~marker)
    # merged as hdrcap merge does, codes outside the curve's measured range unweighted
    ours = merge_debevec(px, times, curve.inverse, measured=curve.measured).radiance
    theirs, _ = read_radiance(folder / "memorial.hdr")
    valid = np.all(theirs > 0, axis=2) & ~marker
    medians = []
    for c in range(3):
        d = np.log2(ours[..., c][valid] / theirs[..., c][valid])
        d -= np.median(d)
        medians.append(np.median(np.abs(d)))
        # measured: median 0.031 / 0.033 / 0.065, RMS 0.070 / 0.102 / 0.140 (hat × Δt: the film scans'
        # noise does not follow the sensor model, merge_cl.merge; Debevec's map keeps his curve's steep
        # toe below the film's fog, which calib.curve.bound_extrapolation no longer extrapolates: with it
        # RMS 0.070 / 0.088 / 0.126); a wrong curve is off by >= 0.3
        assert medians[-1] < 0.07, f"channel {c}"
        assert np.sqrt(np.mean(d**2)) < 0.15, f"channel {c}"
    assert np.mean(medians) < 0.05


def test_memorial_markers_would_corrupt_the_curve():
    """The mask matters: without it, blue marker pixels bias the blue histogram matching."""
    folder, frames, times = _load("memorial")
    px = [f.pixels for f in frames]
    marker = np.zeros(px[0].shape[:2], bool)
    for p in px:
        marker |= np.all(p == (0, 0, 255), axis=2)
    clean = np.log2(calibrate_debevec(px, times, mask=~marker).inverse[2, 20:240])
    dirty = np.log2(calibrate_debevec(px, times).inverse[2, 20:240])
    assert np.max(np.abs(clean - dirty)) > 0.3


def test_piccante_room_cli_uses_exif_and_split_halves_agree(tmp_path):
    folder, frames, times = _load("piccante_room")
    assert [f.exif_exposure_s for f in frames] == pytest.approx(list(times))
    out = tmp_path / "room.exr"
    assert main(["merge", *(str(f.path) for f in frames), "-o", str(out)]) == 0
    rad, meta = read_radiance(out)
    assert rad.shape == frames[0].pixels.shape and np.all(np.isfinite(rad)) and np.all(rad > 0)
    assert meta["exposure_times_s"].split(",")[0] == "2.0"
    px = [f.pixels for f in frames]
    g = calibrate_debevec(px, times).inverse
    d = _split_disagreement(px, times, g, align_mtb(px, times=times).offsets)
    assert np.median(d) < 0.15


def test_piccante_handheld_alignment_makes_the_split_agree():
    _, frames, times = _load("piccante_handheld")
    px = [f.pixels for f in frames]
    res = align_mtb(px, times=times)
    assert min(res.confidence) > 0.9
    assert max(abs(dx) + abs(dy) for dx, dy in res.offsets) > 10  # it really is hand-held
    g = calibrate_debevec(px, times).inverse
    aligned = _split_disagreement(px, times, g, res.offsets)
    unaligned = _split_disagreement(px, times, g, [(0, 0)] * len(px))
    assert np.median(aligned) < 0.5 * np.median(unaligned)


def test_memorial_cli_mask_colour_leaves_the_markers_out(tmp_path, capsys):
    from calib.store import CalibrationStore, CameraKey

    folder, frames, times = _load("memorial")
    px = [f.pixels for f in frames]
    store = tmp_path / "s.sqlite"
    rc = main(["calibrate", "--from", *(str(f.path) for f in frames), "--times", *(f"{t:.17g}" for t in times),
               "--camera-id", "debevec-memorial", "--store", str(store), "--mask-colour", "0,0,255"])
    assert rc == 0, capsys.readouterr().err
    marker = np.zeros(px[0].shape[:2], bool)
    for p in px:
        marker |= np.all(p == (0, 0, 255), axis=2)
    with CalibrationStore(store, readonly=True) as st:
        stored = st.current_curve(CameraKey.parse("debevec-memorial")).curve.inverse
    from calib.sampling import default_sampling  # the CLI's default for PNG files, on the registered scans

    np.testing.assert_allclose(stored, calibrate_debevec(px, times, mask=~marker, sampling=default_sampling(False)).inverse,
                               rtol=1e-9)


def test_jpeg_brackets_merge_with_hat_dt_and_say_so(tmp_path, capsys):
    """piccante_room's JPEG noise does not follow the sensor model: the merge falls back to hat × Δt
    (recorded in the file), `hdrcap calibrate` stores no noise model for it, and the split halves agree
    better than with the fitted model's weights."""
    from calib.store import CalibrationStore, CameraKey

    folder, frames, times = _load("piccante_room")
    px = [f.pixels for f in frames]
    out = tmp_path / "room.exr"
    assert main(["merge", *(str(f.path) for f in frames), "-o", str(out), "--no-align"]) == 0
    _, meta = read_radiance(out)
    assert meta["weighting"] == "hat_dt" and meta["weighting_requested"] == "noise"
    assert float(meta["noise_model_misfit"]) > 0.5
    store = tmp_path / "s.sqlite"
    assert main(["calibrate", "--from", *(str(f.path) for f in frames), "--camera-id", "room",
                 "--store", str(store)]) == 0
    assert "no noise model stored" in capsys.readouterr().out
    with CalibrationStore(store, readonly=True) as st:
        assert st.current_noise_model(CameraKey.parse("room")) is None
    g = calibrate_debevec(px, times).inverse
    default = merge_debevec(px, times, g)
    assert default.weighting == "hat_dt"
    odd, even = list(range(0, len(px), 2)), list(range(1, len(px), 2))

    def split(**kw):
        a = merge_debevec([px[i] for i in odd], times[odd], g, **kw)
        b = merge_debevec([px[i] for i in even], times[even], g, **kw)
        m = (a.clipped == 0) & (b.clipped == 0)
        return float(np.sqrt(np.mean(np.log2(a.radiance[m] / b.radiance[m]) ** 2)))

    from merge_cl.noise import DEFAULT_NOISE, detect_white_levels, fit_noise, white_cutoff
    white = detect_white_levels(px)
    fitted = fit_noise(px, times, g, white, white_cutoff(white, DEFAULT_NOISE, g)).model
    assert split() < split(noise=fitted)


def test_piccante_handheld_registration_refinement(tmp_path):
    """Rotation and sub-pixel shifts of the hand-held frames: a Euclidean refinement of the MTB offsets
    (merge_cl.registration) makes the split halves agree far better, and `hdrcap merge --registration`
    records the warps."""
    from capture.pipeline import align_frames
    from merge_cl.registration import refine_registration, warp_frames

    _, frames, times = _load("piccante_handheld")
    order = np.argsort(times)
    px, times = [frames[i].pixels for i in order], times[order]
    g = calibrate_debevec(px, times).inverse
    _, offsets, ref = align_frames(px, times)
    reg = refine_registration(px, times, g, offsets, ref, "euclidean")
    assert all(reg.refined)
    warped = warp_frames(px, reg)
    halves = ([0, 2], [1])

    def split(fr, offs):
        a, b = (merge_debevec([fr[i] for i in h], times[h], g, None if offs is None else [offs[i] for i in h])
                for h in halves)
        m = np.repeat(((a.clipped == 0) & (b.clipped == 0))[..., None], 3, axis=2)
        for h in halves:
            m &= np.any([(px[i] >= 10) & (px[i] <= 245) for i in h], axis=0)
        m[:20], m[-20:], m[:, :20], m[:, -20:] = False, False, False, False
        return float(np.sqrt(np.mean(np.log2(a.radiance[m] / b.radiance[m]) ** 2)))

    mtb, refined = split(px, offsets), split(warped, None)
    print(f"\n[handheld split halves] MTB {mtb:.3f}, euclidean refinement {refined:.3f} stops RMS", end="")
    assert refined < 0.33 and refined < 0.75 * mtb
    out = tmp_path / "hh.exr"
    assert main(["merge", *(str(frames[i].path) for i in order), "-o", str(out), "--registration", "homography"]) == 0
    rad, meta = read_radiance(out)
    assert meta["registration"] == "homography" and len(json.loads(meta["registration_warps"])) == 3
    assert np.all(np.isfinite(rad)) and np.all(rad > 0)


def test_deghost_leaves_static_real_brackets_mostly_alone():
    """Real frames disagree more than any fitted sensor model allows (JPEG, film grain, curve error):
    the ghost statistic of their static pixels has a median of 6–15, not ~1. Ghost detection scales its
    threshold by that, so --deghost fills a few per cent of pixels (2.8 %, 2.2 %), not 13 % and 54 %."""
    for name in ("memorial", "piccante_room"):
        folder, frames, times = _load(name)
        px = [f.pixels for f in frames]
        keep = np.ones(px[0].shape[:2], bool)
        if name == "memorial":
            for p in px:
                keep &= ~np.all(p == (0, 0, 255), axis=2)
        g = calibrate_debevec(px, times, mask=keep).inverse
        r = merge_debevec(px, times, g, deghost=True)
        share = float(np.mean(r.ghost[keep]))
        print(f"\n[deghost {name}] {share:.2%} of the pixels filled from single frames")
        assert share < 0.05, (name, share)


def test_drift_figure_of_real_brackets_with_their_own_curve_is_below_the_threshold():
    """The daemon's drift check watches the systematic disagreement: noise, film grain and JPEG edges
    average out of it, so a fresh curve stays below the default 0.15 (memorial 0.08, room 0.13), where
    the RMS (0.21, 0.25) would report drift on every bracket; a wrong curve is still caught. Codes in
    the toe are left out by default: from code 10 memorial's film fog gave 1.66 stops RMS."""
    from calib.consistency import bracket_consistency
    from capture.daemon.config import DaemonConfig
    from capture.cameras.sim.response import inverse_response

    threshold = DaemonConfig.drift_threshold_stops  # the default
    for name in ("memorial", "piccante_room"):
        folder, frames, times = _load(name)
        px = [f.pixels for f in frames]
        keep = np.ones(px[0].shape[:2], bool)
        if name == "memorial":
            for p in px:
                keep &= ~np.all(p == (0, 0, 255), axis=2)
        g = calibrate_debevec(px, times, mask=keep).inverse
        own = bracket_consistency(px, times, g)
        if name == "memorial":
            own_memorial = own
        print(f"\n[drift {name}] own curve: systematic {own.systematic_stops:.3f} RMS {own.rms_stops:.3f} "
              f"(lo {own.lo})")
        assert own.systematic_stops < threshold < own.rms_stops
        assert own.rms_stops < 0.3
        if name == "piccante_room":
            wrong = bracket_consistency(px, times, inverse_response("gamma"))
            assert wrong.systematic_stops > 3 * threshold
    toe = bracket_consistency(*_memorial_pixels(), lo=10)
    assert toe.rms_stops > 3 * own_memorial.rms_stops  # the fog's codes agree with no curve


def _memorial_pixels():
    folder, frames, times = _load("memorial")
    px = [f.pixels for f in frames]
    keep = np.ones(px[0].shape[:2], bool)
    for p in px:
        keep &= ~np.all(p == (0, 0, 255), axis=2)
    return px, times, calibrate_debevec(px, times, mask=keep).inverse


def test_memorial_exposure_check_verifies_what_it_can_and_says_so_once(tmp_path, capsys):
    """Its two darkest frames share too few well-exposed pixels to measure their ratio: the other 14 are
    verified (1/256 s comes out 0.15–0.22 stop short), the two are named as unverified — once each, by file
    name, on stdout (the check used to be skipped for all 16, with one line on stderr)."""
    folder, frames, times = _load("memorial")
    out = tmp_path / "m.exr"
    args = ["merge", *(str(f.path) for f in frames), "--times", *(repr(float(t)) for t in times), "--no-align",
            "-o", str(out)]
    assert main(args) == 0
    cap = capsys.readouterr()
    assert "not verified" not in cap.err and "differs from the metadata" not in cap.err
    lines = [line.strip() for line in cap.out.splitlines()]
    warned = [line for line in lines if line.startswith("warning:")]
    notes = [line for line in lines if line.startswith("note:") and "not verified" in line]
    assert len(warned) == 1 and warned[0].startswith("warning: memorial0074.png")
    stops = float(re.search(r"by ([-+]\d\.\d\d) stop", warned[0]).group(1))
    assert -0.22 <= stops <= -0.15, warned[0]  # the film's 1/256 s frame is short, whatever the curve's toe
    assert [n.split(":")[1].strip() for n in notes] == ["memorial0075.png", "memorial0076.png"]


def _split_rms(px, times, g):
    """The split-halves figure of bench/split_halves.py: stops RMS over the pixel-channels both halves
    measured between codes 10 and 245 and neither half left clipped (frames in exposure order, unaligned)."""
    halves = (list(range(0, len(px), 2)), list(range(1, len(px), 2)))
    res = [merge_debevec([px[i] for i in h], times[h], g) for h in halves]
    valid = np.repeat(((res[0].clipped == 0) & (res[1].clipped == 0))[..., None], 3, axis=2)
    for h in halves:
        valid &= np.any([(px[i] >= 10) & (px[i] <= 245) for i in h], axis=0)
    d = np.log2(res[0].radiance[valid] / res[1].radiance[valid])
    return float(np.sqrt(np.mean(d**2)))


def test_piccante_room_calibrated_with_pairs_sampling_agrees_better(tmp_path, capsys):
    """`hdrcap calibrate --sampling pairs` on the room's camera JPEGs: the top of the curve no longer
    follows the JPEG's blur around clipped areas (bench/NOTES.md item 43), and the split halves merged
    with the stored curve agree clearly better than with the whole-bracket histograms' curve."""
    from calib.store import CalibrationStore, CameraKey

    _, frames, times = _load("piccante_room")
    order = np.argsort(times)
    frames, times = [frames[i] for i in order], times[order]
    store = tmp_path / "s.sqlite"
    rms = {}
    for sampling in ("bracket", "pairs", None):  # None: the default, pairs for JPEG files
        args = ["calibrate", "--from", *(str(f.path) for f in frames), "--camera-id", f"room-{sampling}",
                "--store", str(store)] + ([] if sampling is None else ["--sampling", sampling])
        assert main(args) == 0
        assert f"debevec, {sampling or 'pairs'} sampling" in capsys.readouterr().out
        with CalibrationStore(store, readonly=True) as st:
            stored = st.current_curve(CameraKey.parse(f"room-{sampling}")).curve
        assert stored.params["sampling"].startswith("grossberg-nayar-2003-histogram")
        assert ("pairs" in stored.params["sampling"]) == (sampling != "bracket")
        rms[sampling] = _split_rms([f.pixels for f in frames], times, stored.inverse)
    assert rms[None] == rms["pairs"]
    with capsys.disabled():
        print(f"\n[piccante_room split halves] bracket sampling {rms['bracket']:.3f}, "
              f"pairs {rms['pairs']:.3f} stops RMS", end="")
    assert rms["pairs"] < rms["bracket"] - 0.03 and rms["pairs"] < 0.25


def test_piccante_room_merge_without_a_curve_recovers_it_from_pairs(tmp_path):
    """`hdrcap merge` of JPEG files with no stored curve recovers the response per exposure pair (on the
    MTB offsets): the same curve as calibrate_debevec(..., sampling="pairs", offsets=MTB) gives."""
    from capture.pipeline import recover_response

    _, frames, times = _load("piccante_room")
    px = [f.pixels for f in frames]
    assert all(f.jpeg for f in frames)
    offsets = align_mtb(px, times=times).offsets
    pairs = calibrate_debevec(px, times, sampling="pairs", offsets=offsets).inverse
    np.testing.assert_array_equal(recover_response(px, times, jpeg=True, offsets=offsets), pairs)
    np.testing.assert_array_equal(recover_response(px, times), calibrate_debevec(px, times).inverse)
    out = tmp_path / "room.exr"
    store = tmp_path / "empty.sqlite"
    assert main(["merge", *(str(f.path) for f in frames), "--store", str(store), "-o", str(out)]) == 0
    rad, meta = read_radiance(out)
    assert meta["curve"] == "recovered"
    from capture.pipeline import process_bracket

    ref = process_bracket(px, times, preview=False, verify=True, jpeg=True).radiance
    np.testing.assert_allclose(rad, ref, rtol=1e-3)
    whole = process_bracket(px, times, inverse_response=calibrate_debevec(px, times).inverse, preview=False,
                            verify=True).radiance  # the whole bracket's histograms' curve
    assert np.quantile(np.abs(np.log2(rad / whole)), 0.99) > 0.05  # a different curve: the check can fail
