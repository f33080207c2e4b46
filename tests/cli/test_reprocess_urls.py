"""`hdrcap reprocess` reading frames through fsspec URLs: ``file://`` URLs and a ``simplecache::`` chain
read by the workers of a 2-worker LocalCluster, and (in this process, where fsspec's ``memory://``
filesystem lives) a bracket held only in memory; the maps equal `hdrcap merge` of the same files."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import fsspec
import numpy as np
import pytest

from capture.batch.engine import cluster_client
from capture.batch.sources import BracketSpec, read_sources
from capture.batch.task import MergeSettings, run_bracket
from capture.bracket import capture_bracket, plan_bracket
from capture.cameras.sim import SimCamera
from capture.cameras.sim.response import inverse_response
from capture.cli import main
from capture.commands.options import read_curve_option
from capture.radiance_io import read_radiance

pytestmark = pytest.mark.slow  # a Dask LocalCluster of worker processes


@pytest.fixture(scope="module")
def brackets(tmp_path_factory) -> tuple[Path, list[tuple[list[Path], list[float]]], Path]:
    """Two simulated 3-frame PNG brackets, 160×120, and the simulator's curve."""
    base = tmp_path_factory.mktemp("frames")
    out = []
    for b, scene in enumerate(("window", "lamp")):
        cam = SimCamera(scene=scene, width=160, height=120, curve="filmic", seed=7 + b)
        br = capture_bracket(cam, plan_bracket(1 / 60, 2.0, 3, cam.supported_exposures_s()))
        paths = []
        for j, f in enumerate(br.frames):
            p = base / f"b{b}_f{j}.png"
            cv2.imwrite(str(p), cv2.cvtColor(f.pixels, cv2.COLOR_RGB2BGR))
            paths.append(p)
        out.append((paths, [float(t) for t in br.times_s]))
    curve = base / "filmic.npy"
    np.save(curve, inverse_response("filmic"))
    return base, out, curve


def _merged(tmp: Path, paths: list[Path], times: list[float], curve: Path) -> np.ndarray:
    ref = tmp / "merge.exr"
    assert main(["merge", *map(str, paths), "--times", *map(repr, times), "--curve", str(curve), "-o", str(ref)]) == 0
    return read_radiance(ref)[0]


def test_workers_read_file_urls_and_a_simplecache_chain(brackets, tmp_path, capsys):
    base, items, curve = brackets
    listing = tmp_path / "urls.csv"
    (p0, t0), (p1, t1) = items
    listing.write_text(",".join(p.as_uri() for p in p0) + ",times=" + " ".join(map(repr, t0)) + "\n"
                       + ",".join("simplecache::" + p.as_uri() for p in p1) + ",times=" + " ".join(map(repr, t1)) + "\n")
    local = tmp_path / "paths.csv"
    local.write_text("".join(",".join(map(str, p)) + ",times=" + " ".join(map(repr, t)) + "\n" for p, t in items))
    out = tmp_path / "re"
    with cluster_client(workers=2) as client:
        argv = ["reprocess", str(listing), "--out", str(out), "--scheduler", client.scheduler.address,
                "--curve", str(curve), "--json"]
        assert main(argv) == 0
        doc = json.loads(capsys.readouterr().out)
        assert doc["counts"] == {"written": 2, "skipped": 0, "failed": 0}
        assert main(argv) == 0  # the digest is read through the URL too: nothing to re-make
        assert json.loads(capsys.readouterr().out)["counts"]["skipped"] == 2
    by_key = {b["key"]: b for b in doc["brackets"]}
    given = read_curve_option(str(curve))  # the settings the command made of --curve
    settings = MergeSettings(inverse_response=given.inverse, measured=given.measured, curve_label=str(curve.resolve()))
    for spec, (paths, times) in zip(read_sources([str(local)]), items):
        got, meta = read_radiance(by_key[spec.key]["output"])
        np.testing.assert_array_equal(got, _merged(tmp_path, paths, times, curve))
        # the same bytes as the local files: the same input digest
        assert meta["input_hash"] == settings.digest(spec)
        assert meta["frames"] == ",".join(p.name for p in paths)
    capsys.readouterr()


def test_a_bracket_in_fsspec_memory_is_merged_like_the_files(brackets, tmp_path):
    base, items, curve = brackets
    paths, times = items[0]
    fs = fsspec.filesystem("memory")
    urls = []
    for p in paths:
        url = f"memory://hdrcap-test/{p.name}"
        fs.pipe(url, p.read_bytes())
        urls.append(url)
    try:
        given = read_curve_option(str(curve))
        settings = MergeSettings(inverse_response=given.inverse, measured=given.measured)
        done = run_bracket(BracketSpec("mem", tuple(urls), tuple(times)), settings, str(tmp_path / "re"))
        assert done.status == "written", done.reason
        np.testing.assert_array_equal(read_radiance(done.output)[0], _merged(tmp_path, paths, times, curve))
        gone = run_bracket(BracketSpec("gone", (urls[0], "memory://hdrcap-test/none.png"), tuple(times[:2])),
                           settings, str(tmp_path / "re"))
        assert gone.status == "failed" and gone.reason == "memory://hdrcap-test/none.png: no such file"
    finally:
        fs.rm("memory://hdrcap-test", recursive=True)


def test_an_unknown_protocol_is_one_line_before_any_cluster_starts(tmp_path, capsys):
    (tmp_path / "list.csv").write_text("nosuchfs://a/x.png,nosuchfs://a/y.png\n")
    assert main(["reprocess", str(tmp_path / "list.csv"), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err
    assert "list.csv: nosuchfs:// is not a filesystem fsspec knows" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "o").exists()
