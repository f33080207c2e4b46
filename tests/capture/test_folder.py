"""The watched-folder source: bracketed JPEGs with EXIF (sim + Pillow) → grouped brackets → radiance maps."""

from __future__ import annotations

import hashlib
import logging
import os
import time
from datetime import datetime, timedelta

import numpy as np
import pytest

from capture.bracket import capture_bracket, plan_bracket, true_time_for_nominal
from capture.cameras.folder import FolderSource
from capture.frames import read_bracket_files
from capture.pipeline import process_bracket
from ptp_sim_device import jpeg_with_exif
from capture.radiance_io import read_radiance, write_radiance
from capture.cameras.sim import SimCamera


def _drop_brackets(folder, n_brackets=2, count=3):
    cam = SimCamera(width=96, height=72)
    start = datetime(2024, 5, 1, 12, 0, 0)
    k = 0
    for b in range(n_brackets):
        br = capture_bracket(cam, plan_bracket(1 / 60, 2.0, count, cam.supported_exposures_s()))
        for i, f in enumerate(br.frames):
            when = start + timedelta(seconds=60 * b + i)  # 1 s apart inside a bracket, a minute between
            data = jpeg_with_exif(f.pixels, f.meta.exposure_s, 100, 8, "hdrcap", "Sim", "1", when)
            p = folder / f"IMG_{k:04d}.JPG"
            p.write_bytes(data)
            old = time.time() - 30
            os.utime(p, (old, old))
            k += 1
    return cam


def test_folder_of_bracketed_jpegs_becomes_radiance_maps(tmp_path):
    src = tmp_path / "in"
    src.mkdir()
    _drop_brackets(src)
    (src / "IMG_9999.JPG").write_bytes(b"\xff\xd8 still being written")  # fresh, unstable: not ready
    fs = FolderSource(src, move=True, settle_s=2.0, gap_s=5.0)
    assert fs.brackets() == []  # first scan: sizes not yet known stable
    # the newest bracket is held back while a later file is still being written (it may belong to it)
    assert [[p.name for p in g.paths] for g in fs.brackets()] == [["IMG_0000.JPG", "IMG_0001.JPG", "IMG_0002.JPG"]]
    (src / "IMG_9999.JPG").unlink()  # the upload was abandoned
    groups = fs.brackets()
    assert [len(g.paths) for g in groups] == [3, 3]
    assert [p.name for p in groups[1].paths] == ["IMG_0003.JPG", "IMG_0004.JPG", "IMG_0005.JPG"]
    np.testing.assert_allclose(sorted(groups[0].times_s), [true_time_for_nominal(t) for t in (1 / 250, 1 / 60, 1 / 15)],
                               rtol=1e-5)
    for i, g in enumerate(groups):
        frames = read_bracket_files(g.paths)
        res = process_bracket([f.pixels for f in frames], g.times_s, align=False, preview=False)
        out = tmp_path / f"b{i}.exr"
        write_radiance(out, res.radiance, {"camera": "folder"})
        rad, _ = read_radiance(out)
        assert rad.shape == (72, 96, 3) and np.isfinite(rad).all() and (rad > 0).all()
        fs.processed(g)
    assert sorted(p.name for p in (src / "processed").iterdir()) == [f"IMG_{k:04d}.JPG" for k in range(6)]
    assert fs.brackets() == []


def test_keep_mode_leaves_files_and_does_not_repeat(tmp_path):
    _drop_brackets(tmp_path, n_brackets=1)
    fs = FolderSource.from_uri(f"folder://{tmp_path}?move=0&settle=1&gap=5")
    fs.brackets()
    (g,) = fs.brackets()
    fs.processed(g)
    assert len(list(tmp_path.glob("*.JPG"))) == 3 and fs.brackets() == []


# -- RAW+JPEG shots, reused names, slow arrivals, truncated files ---------------------------------------------

START = datetime(2024, 5, 1, 12, 0, 0)


def _sim_frames(count=3, ev_step=2.0, **opts):
    cam = SimCamera(width=64, height=48, **opts)
    return capture_bracket(cam, plan_bracket(1 / 60, ev_step, count, cam.supported_exposures_s())).frames


def _jpeg(folder, name, frame, when, mtime, quality=95, exposure_s=None, cut=None):
    data = jpeg_with_exif(frame.pixels, exposure_s or frame.meta.exposure_s, 100, 4, "hdrcap", "Sim", "1", when,
                          quality=quality)
    p = folder / name
    p.write_bytes(data if cut is None else data[: int(len(data) * cut)])
    os.utime(p, (mtime, mtime))
    return data


def _names(groups):
    return [[p.name for p in g.paths] for g in groups]


def _raw_plus_jpeg(folder, mtime):
    """Three shots in RAW+JPEG mode: IMG_n.DNG and IMG_n.JPG with the same exposure and DateTimeOriginal."""
    from dng_writer import write_frame_dng

    raw, jpg = _sim_frames(raw_bits=12), _sim_frames()
    for i, (fr, fj) in enumerate(zip(raw, jpg)):
        when = START + timedelta(seconds=i)
        write_frame_dng(folder / f"IMG_{i:04d}.DNG", fr, black_level=256, captured_at=when)
        os.utime(folder / f"IMG_{i:04d}.DNG", (mtime, mtime))
        _jpeg(folder, f"IMG_{i:04d}.JPG", fj, when, mtime, exposure_s=fr.meta.exposure_s)
    return [f.meta.exposure_s for f in raw]


def test_raw_plus_jpeg_shots_make_one_raw_bracket_and_move_together(tmp_path):
    times = _raw_plus_jpeg(tmp_path, time.time() - 60)
    fs = FolderSource(tmp_path, move=True, settle_s=1.0, gap_s=5.0)
    fs.brackets()
    (g,) = fs.brackets()
    assert _names([g]) == [["IMG_0000.DNG", "IMG_0001.DNG", "IMG_0002.DNG"]]  # RAW preferred: the linear path
    assert sorted(p.name for p in g.companions) == ["IMG_0000.JPG", "IMG_0001.JPG", "IMG_0002.JPG"]
    np.testing.assert_allclose(g.times_s, times, rtol=1e-9)
    assert {f.pixels.dtype for f in read_bracket_files(g.paths)} == {np.dtype(np.uint16)}
    fs.claim(g)
    assert fs.brackets() == []  # the JPEGs are claimed with their shots: not a second bracket
    fs.processed(g)
    assert sorted(p.name for p in (tmp_path / "processed").iterdir()) == sorted(
        f"IMG_{i:04d}.{e}" for i in range(3) for e in ("DNG", "JPG"))
    assert not [p for p in tmp_path.iterdir() if p.is_file()] and fs.brackets() == []


def test_raw_plus_jpeg_prefer_jpeg_from_the_uri(tmp_path):
    _raw_plus_jpeg(tmp_path, time.time() - 60)
    fs = FolderSource.from_uri(f"folder://{tmp_path}?move=0&settle=1&gap=5&prefer=jpg")
    assert fs.prefer == ("jpeg", "raw", "tiff", "png")
    fs.brackets()
    (g,) = fs.brackets()
    assert _names([g]) == [["IMG_0000.JPG", "IMG_0001.JPG", "IMG_0002.JPG"]]
    assert sorted(p.name for p in g.companions) == ["IMG_0000.DNG", "IMG_0001.DNG", "IMG_0002.DNG"]
    fs.processed(g)
    assert fs.brackets() == [] and len(list(tmp_path.iterdir())) == 6  # kept, and not offered again
    from capture.camera import CameraError

    with pytest.raises(CameraError, match="prefer"):
        FolderSource.from_uri(f"folder://{tmp_path}?prefer=gif")


def test_shots_without_a_common_kind_use_the_kind_most_have(tmp_path):
    """Two shots RAW+JPEG, the third JPEG only: the JPEGs make the bracket (one bit depth), the DNGs go with it."""
    _raw_plus_jpeg(tmp_path, time.time() - 60)
    (tmp_path / "IMG_0002.DNG").unlink()
    fs = FolderSource(tmp_path, move=True, settle_s=1.0, gap_s=5.0)
    fs.brackets()
    (g,) = fs.brackets()
    assert _names([g]) == [["IMG_0000.JPG", "IMG_0001.JPG", "IMG_0002.JPG"]]
    assert sorted(p.name for p in g.companions) == ["IMG_0000.DNG", "IMG_0001.DNG"]


def _drop_jpeg_bracket(folder, b, mtime, quality=95):
    digests = []
    for i, f in enumerate(_sim_frames()):
        data = _jpeg(folder, f"IMG_{i:04d}.JPG", f, START + timedelta(minutes=b, seconds=i), mtime, quality)
        digests.append(hashlib.sha1(data).hexdigest())
    return digests


def _digests(folder):
    return sorted(hashlib.sha1(p.read_bytes()).hexdigest() for p in folder.iterdir())


def test_reused_names_are_new_files_and_never_overwrite_processed_ones(tmp_path):
    (tmp_path / "processed").mkdir()
    (tmp_path / "processed" / "IMG_0001-1.JPG").write_bytes(b"someone else's")
    old = time.time() - 60
    fs = FolderSource(tmp_path, move=True, settle_s=1.0, gap_s=5.0)
    digests = []
    for b in range(2):  # the camera's counter wrapped: the same names again, other shots
        digests += _drop_jpeg_bracket(tmp_path, b, old, quality=90 - b)
        fs.brackets()
        (g,) = fs.brackets()
        fs.processed(g)
    fs = FolderSource(tmp_path, move=True, settle_s=1.0, gap_s=5.0)  # the daemon restarted
    digests += _drop_jpeg_bracket(tmp_path, 2, old, quality=80)
    fs.brackets()
    (g,) = fs.brackets()
    fs.processed(g)
    proc = tmp_path / "processed"
    assert sorted(p.name for p in proc.iterdir()) == sorted(
        ["IMG_0000.JPG", "IMG_0000-1.JPG", "IMG_0000-2.JPG", "IMG_0001.JPG", "IMG_0001-1.JPG", "IMG_0001-2.JPG",
         "IMG_0001-3.JPG", "IMG_0002.JPG", "IMG_0002-1.JPG", "IMG_0002-2.JPG"])
    assert _digests(proc) == sorted(digests + [hashlib.sha1(b"someone else's").hexdigest()])  # every original kept
    assert not fs._done and not fs._seen  # moved away: nothing remembered


def test_unique_names_without_hard_links(tmp_path, monkeypatch):
    """Where os.link is refused (FAT, SMB), a placeholder created exclusively reserves the free name."""
    def no_link(*a, **k):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "link", no_link)
    old = time.time() - 60
    fs = FolderSource(tmp_path, move=True, settle_s=1.0, gap_s=5.0)
    digests = []
    for b in range(2):
        digests += _drop_jpeg_bracket(tmp_path, b, old, quality=90 - b)
        fs.brackets()
        (g,) = fs.brackets()
        fs.processed(g)
    assert _digests(tmp_path / "processed") == sorted(digests)
    assert len(list((tmp_path / "processed").glob("*-1.JPG"))) == 3


def test_keep_mode_remembers_versions_not_names_and_forgets_removed_files(tmp_path):
    old = time.time() - 60
    fs = FolderSource(tmp_path, move=False, settle_s=1.0, gap_s=5.0)
    _drop_jpeg_bracket(tmp_path, 0, old)
    fs.brackets()
    (g,) = fs.brackets()
    fs.processed(g)
    assert fs.brackets() == [] and len(fs._done) == 3
    _drop_jpeg_bracket(tmp_path, 1, old - 5, quality=80)  # replaced in place, same names
    fs.brackets()
    (g2,) = fs.brackets()
    assert _names([g2]) == _names([g])
    fs.processed(g2)
    assert fs.brackets() == [] and len(fs._done) == 3  # the replaced versions are forgotten
    for p in tmp_path.glob("*.JPG"):
        p.unlink()
    fs.brackets()
    assert not fs._done and not fs._seen and not fs._meta and not fs._complete  # bounded by what is there


def _slow_bracket(folder, now):
    """A 5-frame bracket arriving slowly: frames 0-2 finished at now-9, -6, -3, frame 3 being written."""
    frames = _sim_frames(count=5, ev_step=1.0)
    blobs = [jpeg_with_exif(f.pixels, f.meta.exposure_s, 100, 4, "hdrcap", "Sim", "1", START + timedelta(seconds=i))
             for i, f in enumerate(frames)]
    for i in range(3):
        p = folder / f"IMG_{i:04d}.JPG"
        p.write_bytes(blobs[i])
        os.utime(p, (now - 9 + 3 * i,) * 2)
    return blobs


def test_bracket_is_held_while_a_later_file_is_still_arriving(tmp_path):
    now = time.time()
    blobs = _slow_bracket(tmp_path, now)
    p3 = tmp_path / "IMG_0003.JPG"
    p3.write_bytes(blobs[3][:300])
    os.utime(p3, (now - 0.5,) * 2)
    fs = FolderSource(tmp_path, move=True, settle_s=2.0, gap_s=2.0)
    assert fs.brackets(now=now) == []
    p3.write_bytes(blobs[3][:900])
    os.utime(p3, (now + 0.5,) * 2)
    assert fs.brackets(now=now + 1.0) == []  # frames 0-2 are ready, but frame 3 is not
    p3.write_bytes(blobs[3])
    os.utime(p3, (now + 2,) * 2)
    assert fs.brackets(now=now + 4) == []  # frame 3 stable, frame 4 starts
    p4 = tmp_path / "IMG_0004.JPG"
    p4.write_bytes(blobs[4][:500])
    os.utime(p4, (now + 4.5,) * 2)
    assert fs.brackets(now=now + 5) == []
    p4.write_bytes(blobs[4])
    os.utime(p4, (now + 6,) * 2)
    fs.brackets(now=now + 8.5)
    assert _names(fs.brackets(now=now + 9)) == [[f"IMG_{i:04d}.JPG" for i in range(5)]]


def test_a_stalled_file_holds_its_bracket_not_an_unrelated_one(tmp_path):
    now = time.time()
    blobs = _slow_bracket(tmp_path, now)  # bracket A: frames 0-2 at now-9 … now-3
    p3 = tmp_path / "IMG_0003.JPG"
    p3.write_bytes(blobs[3][:900])  # A's frame 3: the upload stalled at now-1
    os.utime(p3, (now - 1,) * 2)
    for i, f in enumerate(_sim_frames()):  # bracket B, shot and copied an hour earlier
        _jpeg(tmp_path, f"IMG_{20 + i:04d}.JPG", f, START - timedelta(hours=1, seconds=-i), now - 3600 + i)
    fs = FolderSource(tmp_path, move=True, settle_s=2.0, gap_s=2.0, stuck_s=30)
    fs.brackets(now=now + 5)
    assert _names(fs.brackets(now=now + 6)) == [["IMG_0020.JPG", "IMG_0021.JPG", "IMG_0022.JPG"]]
    for i, f in enumerate(_sim_frames()):  # bracket C, later: A is no longer the newest, still held
        _jpeg(tmp_path, f"IMG_{10 + i:04d}.JPG", f, START + timedelta(minutes=5, seconds=i), now + 10 + i)
    fs.brackets(now=now + 20)
    assert _names(fs.brackets(now=now + 21)) == [["IMG_0020.JPG", "IMG_0021.JPG", "IMG_0022.JPG"],
                                                 ["IMG_0010.JPG", "IMG_0011.JPG", "IMG_0012.JPG"]]


def test_truncated_jpeg_is_not_ready_and_is_given_up_on_once(tmp_path, caplog):
    now = time.time()
    for i, f in enumerate(_sim_frames()):
        _jpeg(tmp_path, f"IMG_{i:04d}.JPG", f, START + timedelta(seconds=i), now, cut=0.6 if i == 2 else None)
    fs = FolderSource(tmp_path, move=True, settle_s=2.0, gap_s=5.0)
    assert fs.brackets(now=now + 3) == []
    assert fs.brackets(now=now + 6) == []  # stable, settled, but cut off: not ready, and the bracket waits
    assert fs.stuck_s == 60.0 and FolderSource(tmp_path, settle_s=10).stuck_s == 100.0
    assert fs.brackets(now=now + 30) == []
    with caplog.at_level(logging.WARNING, logger="hdrcap.folder"):
        bad, *rest = fs.brackets(now=now + 64)
        assert fs.brackets(now=now + 65)[0].paths == bad.paths  # offered (first) until handled, logged once
    assert bad.paths == [tmp_path / "IMG_0002.JPG"] and bad.times_s == [] and "incomplete" in bad.error
    assert [r.event for r in caplog.records] == ["folder_bad_file"]  # type: ignore[attr-defined]
    assert _names(rest) == [["IMG_0000.JPG", "IMG_0001.JPG"]]  # no longer held by the file given up on
    fs.claim(bad)
    assert _names(fs.brackets(now=now + 66)) == [["IMG_0000.JPG", "IMG_0001.JPG"]]
    fs.processed(bad)
    assert [p.name for p in (tmp_path / "processed").iterdir()] == ["IMG_0002.JPG"]
    (g,) = fs.brackets(now=now + 67)
    assert _names([g]) == [["IMG_0000.JPG", "IMG_0001.JPG"]] and g.error is None


def test_truncated_jpeg_completed_before_the_limit_joins_its_bracket(tmp_path):
    now = time.time()
    blobs = {}
    for i, f in enumerate(_sim_frames()):
        blobs[i] = _jpeg(tmp_path, f"IMG_{i:04d}.JPG", f, START + timedelta(seconds=i), now,
                         cut=0.6 if i == 2 else None)
    fs = FolderSource(tmp_path, move=True, settle_s=2.0, gap_s=5.0, stuck_s=20)
    fs.brackets(now=now + 3)
    assert fs.brackets(now=now + 6) == []
    (tmp_path / "IMG_0002.JPG").write_bytes(blobs[2])  # the writer resumed and finished
    os.utime(tmp_path / "IMG_0002.JPG", (now + 15,) * 2)
    assert fs.brackets(now=now + 22) == []  # changed: must look the same twice (and be gap_s old)
    (g,) = fs.brackets(now=now + 23)
    assert _names([g]) == [["IMG_0000.JPG", "IMG_0001.JPG", "IMG_0002.JPG"]] and g.error is None


def test_files_with_mtimes_in_the_future_settle_from_when_they_were_seen(tmp_path):
    now = time.time()
    _drop_jpeg_bracket(tmp_path, 0, now + 3600)  # copied keeping a camera clock an hour ahead
    fs = FolderSource(tmp_path, move=True, settle_s=2.0, gap_s=5.0)
    fs.brackets(now=now)
    assert fs.brackets(now=now + 1) == []
    assert _names(fs.brackets(now=now + 6)) == [["IMG_0000.JPG", "IMG_0001.JPG", "IMG_0002.JPG"]]


def test_shots_further_apart_than_gap_are_reported_once_and_left_in_place(tmp_path, caplog):
    """A manual bracket 15 s a shot (piccante_room: 13-22 s) under the default gap of 2 s is three lone
    shots, not a bracket: the settled older ones are logged once, with the distance to the nearest shot,
    and stay in the folder (nothing moved); the same files with gap=30 are one bracket."""
    old = time.time() - 100
    for i, f in enumerate(_sim_frames()):
        _jpeg(tmp_path, f"IMG_{i:04d}.JPG", f, START + timedelta(seconds=15 * i), old)
    fs = FolderSource(tmp_path, move=True, settle_s=2.0, gap_s=2.0)
    assert fs.brackets() == []  # first scan: not yet known stable
    with caplog.at_level(logging.WARNING, logger="hdrcap.folder"):
        assert fs.brackets() == [] and fs.brackets() == []
    lone = [r for r in caplog.records if getattr(r, "event", None) == "folder_lone_shot"]
    assert [r.getMessage().split(":")[0] for r in lone] == ["IMG_0000.JPG", "IMG_0001.JPG"]  # the newest may get company
    assert all("gap=2 s" in r.getMessage() and "nearest other shot 15 s away" in r.getMessage() for r in lone)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["IMG_0000.JPG", "IMG_0001.JPG", "IMG_0002.JPG"]
    wide = FolderSource(tmp_path, move=True, settle_s=2.0, gap_s=30.0)
    wide.brackets()
    assert _names(wide.brackets()) == [["IMG_0000.JPG", "IMG_0001.JPG", "IMG_0002.JPG"]]


def test_a_retake_and_mixed_kinds_are_reported_for_what_they_are(tmp_path, caplog):
    """Not every group without a bracket is a lone shot far from the others: a retake (the same exposure 1 s
    later starts the next bracket) and two shots without a file kind in common say so, not 'raise gap='."""
    from dng_writer import write_frame_dng

    old = time.time() - 100
    jpg, raw = _sim_frames(), _sim_frames(raw_bits=12)
    retake, mixed = tmp_path / "retake", tmp_path / "mixed"
    retake.mkdir()
    mixed.mkdir()
    _jpeg(retake, "IMG_0000.JPG", jpg[0], START, old)
    for i in range(3):
        _jpeg(retake, f"IMG_{i + 1:04d}.JPG", jpg[i], START + timedelta(seconds=1 + i), old)
    write_frame_dng(mixed / "IMG_0000.DNG", raw[0], black_level=256, captured_at=START)
    os.utime(mixed / "IMG_0000.DNG", (old, old))
    _jpeg(mixed, "IMG_0001.JPG", jpg[1], START + timedelta(seconds=1), old)
    for i in range(3):
        _jpeg(mixed, f"IMG_{i + 2:04d}.JPG", jpg[i], START + timedelta(seconds=60 + i), old)
    with caplog.at_level(logging.WARNING, logger="hdrcap.folder"):
        for folder, want in ((retake, [["IMG_0001.JPG", "IMG_0002.JPG", "IMG_0003.JPG"]]),
                             (mixed, [["IMG_0002.JPG", "IMG_0003.JPG", "IMG_0004.JPG"]])):
            fs = FolderSource(folder, move=False, settle_s=1.0, gap_s=2.0)
            fs.brackets()
            assert _names(fs.brackets()) == want
    lone = [r.getMessage() for r in caplog.records if getattr(r, "event", None) == "folder_lone_shot"]
    assert len(lone) == 2
    assert lone[0].startswith("IMG_0000.JPG: a single exposure") and "exposure time repeats" in lone[0]
    assert lone[1].startswith("IMG_0000.DNG, IMG_0001.JPG: 2 exposures") and "(jpeg, raw)" in lone[1]
    assert not any("raise gap=" in m for m in lone)
