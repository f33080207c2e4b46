"""docs/reading-output.md's snippets run as written on files hdrcap wrote (a doc that cannot rot)."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture.cli import EXIT_OK, main
from capture.radiance_io import read_radiance

DOC = Path(__file__).resolve().parents[2] / "docs" / "reading-output.md"


def _snippets() -> list[str]:
    return re.findall(r"```python\n(.*?)```", DOC.read_text(), flags=re.S)


@pytest.fixture()
def written(tmp_path, sim_bracket, monkeypatch, capsys):
    monkeypatch.setenv("HDRCAP_STORE", str(tmp_path / "store.sqlite"))
    _, br = sim_bracket(count=3, ev_step=2.0, width=96, height=72)
    frames = []
    for i, px in enumerate(br.pixels):
        p = tmp_path / f"f{i}.png"
        cv2.imwrite(str(p), cv2.cvtColor(px, cv2.COLOR_RGB2BGR))
        frames.append(p)
    times = [repr(float(t)) for t in br.times_s]
    for ext in ("exr", "hdr"):
        assert main(["merge", *map(str, frames), "--times", *times, "--no-align",
                     "-o", str(tmp_path / f"scene.{ext}")]) == EXIT_OK
    capsys.readouterr()
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_openexr_snippet_reads_the_map_and_its_attributes(written, capsys):
    exr = next(s for s in _snippets() if "import OpenEXR" in s)
    scope: dict = {}
    exec(exr, scope)  # noqa: S102 - the documentation's own code
    ref, _ = read_radiance(written / "scene.exr")
    assert scope["rgb"].shape == ref.shape and scope["rgb"].dtype == np.float32
    np.testing.assert_array_equal(scope["rgb"], ref)
    assert scope["meta"]["hdrcap:frames"] == "f0.png,f1.png,f2.png"
    assert "f0.png" in capsys.readouterr().out


def test_opencv_snippet_reads_the_hdr_in_rgb(written):
    hdr = next(s for s in _snippets() if "scene.hdr" in s)
    scope: dict = {}
    exec(hdr, scope)  # noqa: S102
    exr, _ = read_radiance(written / "scene.exr")
    # RGBE's 8-bit mantissas against half float: within 1 % where the map is not tiny
    ok = exr > 1e-3 * exr.max()
    np.testing.assert_allclose(scope["rgb"][ok], exr[ok], rtol=0.02)


def test_hdrcap_reader_snippet(written):
    snippet = next(s for s in _snippets() if "read_radiance" in s)
    scope: dict = {}
    exec(snippet, scope)  # noqa: S102
    assert scope["rgb"].shape[2] == 3 and scope["meta"]["frames"] == "f0.png,f1.png,f2.png"
