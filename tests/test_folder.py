"""The watched-folder source: bracketed JPEGs with EXIF (sim + Pillow) → grouped brackets → radiance maps."""

from __future__ import annotations

import os
import time
from datetime import datetime, timedelta

import numpy as np

from capture.bracket import capture_bracket, plan_bracket, true_time_for_nominal
from capture.folder import FolderSource
from capture.pipeline import process_bracket
from capture.ptp.sim_device import jpeg_with_exif
from capture.radiance_io import read_radiance, write_radiance
from capture.sim import SimCamera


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
    (src / "IMG_9999.JPG").write_bytes(b"\xff\xd8 still being written")  # fresh, unstable: ignored
    fs = FolderSource(src, move=True, settle_s=2.0, gap_s=5.0)
    assert fs.brackets() == []  # first scan: sizes not yet known stable
    groups = fs.brackets()
    assert [len(g.paths) for g in groups] == [3, 3]
    assert [p.name for p in groups[1].paths] == ["IMG_0003.JPG", "IMG_0004.JPG", "IMG_0005.JPG"]
    np.testing.assert_allclose(sorted(groups[0].times_s), [true_time_for_nominal(t) for t in (1 / 250, 1 / 60, 1 / 15)],
                               rtol=1e-5)
    from capture.frames import read_bracket_files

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
