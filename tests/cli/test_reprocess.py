"""`hdrcap reprocess` on a 2-worker LocalCluster: a daemon archive with saved frames, loose JPEG brackets
and a bracket list re-merged; the maps equal `hdrcap merge`'s, reruns write nothing, a changed option
re-makes all, a corrupt bracket is reported while the rest are written, a killed worker loses and
duplicates nothing."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
from dataclasses import replace
from datetime import datetime, timedelta
from pathlib import Path

import numpy as np
import pytest

from capture.batch.engine import cluster_client, run_batch
from capture.batch.run_catalog import FILE_NAME, RunCatalog
from capture.batch.sources import BracketSpec, read_sources
from capture.batch.task import MergeSettings, output_paths, recorded_hash
from capture.cli import main
from capture.radiance_io import read_radiance
from capture.cameras.sim.response import inverse_response

pytestmark = pytest.mark.slow  # a Dask LocalCluster of worker processes per module

ROOT = Path(__file__).resolve().parents[2]
SIM = "sim://?scene=window&seed=1&curve=filmic&shake=4&width=160&height=120"


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT)}


@pytest.fixture(scope="module")
def archive(tmp_path_factory) -> Path:
    """A daemon output folder with saved frames: 4 brackets of 3 frames, 160×120."""
    base = tmp_path_factory.mktemp("archive")
    (base / "cfg.toml").write_text("[output]\nsave_frames = true\n")
    subprocess.run([sys.executable, "-m", "capture.cli", "daemon", "--config", str(base / "cfg.toml"),
                    "--camera", SIM, "--out", str(base / "out"), "--brackets", "4", "--frames", "3",
                    "--interval", "0", "--listen", ""], check=True, env=_env(), cwd=base, capture_output=True, timeout=300)
    return base / "out"


@pytest.fixture(scope="module")
def curve(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("curve") / "filmic.npy"
    np.save(p, inverse_response("filmic"))
    return p


@pytest.fixture(scope="module")
def client():
    with cluster_client(workers=2) as c:
        yield c


def _loose_jpegs(folder: Path) -> None:
    from capture.bracket import capture_bracket, plan_bracket
    from ptp_sim_device import jpeg_with_exif
    from capture.cameras.sim import SimCamera

    folder.mkdir()
    cam = SimCamera(width=96, height=72, seed=5)
    start = datetime(2024, 5, 1, 12, 0, 0)
    k = 0
    for b in range(2):
        br = capture_bracket(cam, plan_bracket(1 / 60, 2.0, 3, cam.supported_exposures_s()))
        for i, f in enumerate(br.frames):
            p = folder / f"IMG_{k:04d}.JPG"
            p.write_bytes(jpeg_with_exif(f.pixels, f.meta.exposure_s, 100, 8, "hdrcap", "Sim", "1",
                                         start + timedelta(seconds=60 * b + i)))
            k += 1


def _catalog_brackets(archive: Path) -> list[tuple[list[str], list[float]]]:
    with sqlite3.connect(archive / "catalog.sqlite") as db:
        rows = db.execute("SELECT frame_paths, true_s FROM brackets WHERE status = 'written' ORDER BY id").fetchall()
    return [(json.loads(f), json.loads(t)) for f, t in rows]


def test_reprocess_cli_matches_merge_and_reports_a_corrupt_bracket(archive, curve, tmp_path, capsys):
    frames0, times0 = _catalog_brackets(archive)[0]
    bad = tmp_path / "cut.png"
    bad.write_bytes(Path(frames0[1]).read_bytes()[:300])  # a truncated PNG
    listing = tmp_path / "list.csv"
    times = " ".join(repr(t) for t in times0)
    listing.write_text(f"# frames, times\n{frames0[0]},{bad},{frames0[2]},times={times}\n"
                       f"{','.join(frames0)},times={times}\n")
    loose = tmp_path / "loose"
    _loose_jpegs(loose)
    out = tmp_path / "re"
    proc = subprocess.run([sys.executable, "-m", "capture.cli", "reprocess", str(archive), str(loose), str(listing),
                           "--out", str(out), "--workers", "2", "--curve", str(curve), "--json"],
                          env=_env(), capture_output=True, text=True, timeout=600)
    assert proc.returncode == 2, proc.stderr  # a bracket failed: the exit code says so
    doc = json.loads(proc.stdout)
    by_key = {b["key"]: b for b in doc["brackets"]}
    assert doc["counts"] == {"written": 4 + 2 + 1, "skipped": 0, "failed": 1}
    failed = [b for b in doc["brackets"] if b["status"] == "failed"]
    assert failed[0]["key"] == "list/" + Path(frames0[0]).stem and "cut.png" in failed[0]["reason"]
    assert not output_paths(out, BracketSpec(failed[0]["key"], ()), MergeSettings())[0].exists()
    # every archive bracket equals `hdrcap merge` of the same frames, times and curve
    for frames, times in _catalog_brackets(archive):
        key = f"out/{Path(frames[0]).parent.name}/{Path(frames[0]).name.rsplit('_f', 1)[0]}"
        assert by_key[key]["status"] == "written"
        ref = tmp_path / "merge.exr"
        assert main(["merge", *frames, "--times", *map(repr, times), "--curve", str(curve), "-o", str(ref)]) == 0
        a, meta = read_radiance(by_key[key]["output"])
        b, _ = read_radiance(ref)
        np.testing.assert_array_equal(a, b)
        assert meta["input_hash"] == by_key[key]["input_hash"]
    capsys.readouterr()
    # the loose folder's two brackets were grouped by EXIF time, each of its 3 JPEGs
    loose_keys = sorted(k for k in by_key if k.startswith("loose/"))
    assert loose_keys == ["loose/IMG_0000", "loose/IMG_0003"]
    with sqlite3.connect(out / FILE_NAME) as db:
        rows = db.execute("SELECT key, status, reason FROM brackets").fetchall()
    assert len(rows) == 8 and [r[0] for r in rows if r[1] == "failed"] == [failed[0]["key"]]


def _mtimes(out: Path) -> dict[str, int]:
    return {str(p): p.stat().st_mtime_ns for p in out.rglob("*.exr")}


def test_rerun_writes_nothing_and_a_changed_option_remakes_all(archive, curve, tmp_path, client):
    specs = read_sources([str(archive)])
    settings = MergeSettings(inverse_response=np.load(curve), curve_label=str(curve))
    out = tmp_path / "re"
    out.mkdir()
    catalog = RunCatalog(out / FILE_NAME)
    catalog.start("reprocess", [str(archive)], settings.digest_fields())
    first = run_batch(client, specs, settings, out, catalog)
    assert sorted(o.status for o in first) == ["written"] * 4
    before = _mtimes(out)
    assert len(before) == 4
    catalog.start("reprocess", [str(archive)], settings.digest_fields())
    again = run_batch(client, specs, settings, out, catalog)
    assert sorted(o.status for o in again) == ["skipped"] * 4
    assert _mtimes(out) == before  # nothing rewritten
    changed = replace(settings, weighting="hat")
    catalog.start("reprocess", [str(archive)], changed.digest_fields())
    remade = run_batch(client, specs, changed, out, catalog)
    assert sorted(o.status for o in remade) == ["written"] * 4
    for o in remade:
        assert recorded_hash(Path(o.output)) == o.input_hash != next(p.input_hash for p in first if p.key == o.key)
        assert read_radiance(o.output)[1]["weighting"] == "hat"
    catalog.close()


def test_interrupted_run_resumes(archive, curve, tmp_path, client):
    """A run stopped part-way (here: two outputs never made) is finished by the next, which leaves the rest."""
    specs = read_sources([str(archive)])
    settings = MergeSettings(inverse_response=np.load(curve))
    out = tmp_path / "re"
    out.mkdir()
    catalog = RunCatalog(out / FILE_NAME)
    catalog.start("reprocess", [], {})
    run_batch(client, specs[:2], settings, out, catalog)
    kept = _mtimes(out)
    catalog.start("reprocess", [], {})
    outcomes = {o.key: o.status for o in run_batch(client, specs, settings, out, catalog)}
    assert outcomes == {s.key: ("skipped" if s in specs[:2] else "written") for s in specs}
    assert all(_mtimes(out)[p] == t for p, t in kept.items())
    catalog.close()


def test_scheduler_option_joins_an_existing_cluster_with_progress_and_table(archive, curve, tmp_path, client,
                                                                           capsys):
    out = tmp_path / "re"
    argv = ["reprocess", str(archive), "--out", str(out), "--scheduler", client.scheduler.address,
            "--curve", str(curve), "--format", "hdr"]
    assert main(argv) == 0
    cap = capsys.readouterr()
    assert "4 bracket(s) on 2 worker(s)" in cap.err and "4/4 brackets (4 written)" in cap.err
    assert "written            4" in cap.out and "failed             0" in cap.out
    assert len(list(out.rglob("*.hdr"))) == 4
    # .hdr has no header attributes: the run catalog's digests tell the rerun the maps are current
    assert main(argv) == 0
    assert "skipped            4" in capsys.readouterr().out


def test_killed_worker_loses_and_duplicates_nothing(archive, curve, tmp_path, client):
    base = read_sources([str(archive)])
    specs = [BracketSpec(f"copy{i}/{s.key}", s.frames, s.times_s) for i in range(3) for s in base]
    settings = MergeSettings(inverse_response=np.load(curve))
    out = tmp_path / "re"
    out.mkdir()
    catalog = RunCatalog(out / FILE_NAME)
    catalog.start("reprocess", [], {})
    killed: list[int] = []

    def kill_a_busy_worker(outcome) -> None:
        if killed:
            return
        busy = [w for w, keys in client.processing().items() if keys]
        if busy:  # a worker with a bracket in hand; its pid, killed like an out-of-memory kill
            pid = client.run(os.getpid, workers=[busy[0]])[busy[0]]
            os.kill(pid, signal.SIGKILL)
            killed.append(pid)

    outcomes = run_batch(client, specs, settings, out, catalog, kill_a_busy_worker)
    assert killed, "no worker had a bracket in hand to kill"
    assert sorted(o.key for o in outcomes) == sorted(s.key for s in specs)  # each exactly once
    assert {o.status for o in outcomes} <= {"written", "skipped"}
    for s in specs:
        path = output_paths(out, s, settings)[0]
        assert recorded_hash(path) == settings.digest(s)
        assert read_radiance(path)[0].shape == (120, 160, 3)
    assert not list(out.rglob("*.tmp*"))  # no half-written file left
    catalog.close()


@pytest.mark.parametrize("argv, message", [
    (["reprocess", "{tmp}/nowhere", "--out", "{tmp}/o"], "nowhere: no such folder or bracket list"),
    (["reprocess", "{tmp}/list.csv", "--out", "{tmp}/o"], "list.csv: bracket 1: a bracket needs at least 2 frames"),
    (["reprocess", "{tmp}/list.csv", "--out", "{tmp}/o", "--workers", "0"], "--workers 0: must be at least 1"),
    (["reprocess", "{tmp}", "--out", "{tmp}/o"], "no bracket found"),
    (["reprocess", "{tmp}/list.csv", "--out", "{tmp}/o", "--threads-per-worker", "0"],
     "--threads-per-worker 0: must be at least 1"),
    (["reprocess", "{tmp}/list.csv", "--out", "{tmp}/o", "--flat-field"], "--flat-field needs --camera-id"),
    (["reprocess", "{tmp}/list.csv", "--out", "{tmp}/o", "--units", "cd/m2", "--camera-id", "x", "--format", "hdr"],
     "--units cd/m2 needs exr"),
    (["reprocess", "{tmp}/list.csv", "--out", "{tmp}/o", "--lens", "kit"], "--lens only choose the stored"),
    (["reprocess", "{tmp}/list.csv", "--out", "{tmp}/o", "--flat-field", "--camera-id", "x", "--store",
      "{tmp}/none.sqlite"], "--flat-field: calibration store"),
    (["calibrate", "--from-archive", "{tmp}/list.csv"], "--from-archive needs --camera-id"),
    (["calibrate", "--from-archive", "{tmp}/list.csv", "--camera-id", "x", "--method", "mitsunaga-nayar"],
     "--method debevec or robertson"),
])
def test_bad_input_is_one_line_before_any_cluster_starts(tmp_path, capsys, argv, message):
    (tmp_path / "list.csv").write_text("only_one.png\n")
    assert main([a.format(tmp=tmp_path) for a in argv]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "o").exists()  # nothing made


def _store_with_corrections(path: Path, coeffs: tuple[float, float, float]) -> None:
    from calib.absolute import AbsoluteScale
    from calib.store import CalibrationStore, CameraKey
    from calib.vignetting import VignettingModel

    with CalibrationStore(path) as st:
        st.add_vignetting(CameraKey.parse("Sim/Archive/1"),
                          VignettingModel("radial", 160, 120, (78.0, 61.0), coeffs), {"lens": "kit"})
        st.add_absolute_scale(CameraKey.parse("Sim/Archive/1"),
                              AbsoluteScale(factor=123.5, reference_cd_m2=250.0, region=(1, 2, 3, 4),
                                            measured_relative=2.0), {"lens": "kit"})


def test_flat_field_and_units_equal_merge_and_a_new_flat_field_remakes_all(archive, curve, tmp_path, client,
                                                                           capsys):
    store = tmp_path / "store.sqlite"
    _store_with_corrections(store, (-0.3, 0.05, 0.0))
    opts = ["--curve", str(curve), "--camera-id", "Sim/Archive/1", "--store", str(store), "--flat-field",
            "--units", "cd/m2", "--lens", "kit"]
    out = tmp_path / "re"
    argv = ["reprocess", str(archive), "--out", str(out), "--scheduler", client.scheduler.address, "--json", *opts]
    assert main(argv) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["counts"] == {"written": 4, "skipped": 0, "failed": 0}
    by_key = {b["key"]: b for b in doc["brackets"]}
    plain = None
    for frames, times in _catalog_brackets(archive):
        key = f"{Path(frames[0]).parent.name}/{Path(frames[0]).name.rsplit('_f', 1)[0]}"
        ref = tmp_path / "merge.exr"
        assert main(["merge", *frames, "--times", *map(repr, times), *opts, "-o", str(ref)]) == 0
        a, meta = read_radiance(by_key[key]["output"])
        b, ref_meta = read_radiance(ref)
        np.testing.assert_array_equal(a, b)
        assert meta["units"] == ref_meta["units"] and meta["flat_field"] == ref_meta["flat_field"]
        if plain is None:  # the corrections were applied: k / V of the relative map, not the map itself
            plain = tmp_path / "plain.exr"
            assert main(["merge", *frames, "--times", *map(repr, times), "--curve", str(curve), "-o", str(plain)]) == 0
            rel = read_radiance(plain)[0]
            assert float(np.median(a / np.maximum(rel, 1e-12))) > 100.0
    capsys.readouterr()
    assert main(argv) == 0
    assert json.loads(capsys.readouterr().out)["counts"]["skipped"] == 4
    _store_with_corrections(store, (-0.25, 0.04, 0.0))  # the flat field re-calibrated: every map re-made
    assert main(argv) == 0
    assert json.loads(capsys.readouterr().out)["counts"]["written"] == 4


def test_flat_field_of_another_frame_size_fails_each_bracket_with_its_reason(archive, curve, tmp_path, client,
                                                                              capsys):
    from calib.store import CalibrationStore, CameraKey
    from calib.vignetting import VignettingModel

    store = tmp_path / "store.sqlite"
    with CalibrationStore(store) as st:
        st.add_vignetting(CameraKey.parse("Sim/Archive/1"), VignettingModel("radial", 320, 240, (160.0, 120.0),
                                                                            (-0.3, 0.05, 0.0)))
    out = tmp_path / "re"
    assert main(["reprocess", str(archive), "--out", str(out), "--scheduler", client.scheduler.address, "--json",
                 "--curve", str(curve), "--camera-id", "Sim/Archive/1", "--store", str(store), "--flat-field"]) == 2
    doc = json.loads(capsys.readouterr().out)
    assert doc["counts"]["failed"] == 4
    assert all("is for 320x240 frames, this bracket is 160x120" in b["reason"] for b in doc["brackets"])
    assert not list(out.rglob("*.exr"))


def test_one_worker_runs_a_task_thread_per_core_and_makes_the_same_maps(archive, curve, tmp_path, client):
    """One local worker gets every core: as many task threads (brackets decoded and encoded while another
    is in the kernels) and the same maps as two single-thread workers."""
    from capture.batch.engine import usable_cores

    specs = read_sources([str(archive)])
    settings = MergeSettings(inverse_response=np.load(curve))
    made = {}
    for name, c in (("two", client), ("one", None)):
        out = tmp_path / name
        out.mkdir()
        catalog = RunCatalog(out / FILE_NAME)
        catalog.start("reprocess", [], {})
        if c is None:
            with cluster_client(workers=1) as one:
                threads = [w["nthreads"] for w in one.scheduler_info(n_workers=-1)["workers"].values()]
                assert threads == [usable_cores()]
                outcomes = run_batch(one, specs, settings, out, catalog)
        else:
            outcomes = run_batch(c, specs, settings, out, catalog)
        catalog.close()
        assert sorted(o.status for o in outcomes) == ["written"] * len(specs)
        made[name] = {o.key: read_radiance(o.output)[0] for o in outcomes}
    for key, image in made["two"].items():
        np.testing.assert_array_equal(made["one"][key], image)
