"""Calibration store (calib.store): schema and migrations, versions and pins, checksums,
concurrent processes, and curve files (JSON / CSV / OpenCV .npy)."""

from __future__ import annotations

import json
import os
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from calib.curve import ResponseCurve
from calib.store import (
    MIGRATIONS,
    SCHEMA_VERSION,
    CalibrationStore,
    CameraKey,
    StoreError,
    default_store_path,
)
from calib.curve_file import export_curve, read_curve_file

ROOT = Path(__file__).resolve().parents[2]
CAM = CameraKey("Canon", "EOS 550D", "0123")


def make_curve(gamma: float, residual: float = 0.01) -> ResponseCurve:
    z = np.arange(256, dtype=np.float64)
    inv = np.tile(((z + 1) / 129.0) ** gamma, (3, 1)) * np.array([[1.0], [1.1], [0.9]])
    inv /= inv[:, 128:129]
    unc = np.zeros((3, 256), bool)
    unc[:, [0, 255]] = True
    return ResponseCurve(inverse=inv, method="test", residual=residual, unconstrained=unc,
                         summary={"gamma": gamma, "times_s": [0.5, 1.0]}, params={"smoothness": 4.0})


def test_new_store_has_current_schema_and_wal(tmp_path):
    with CalibrationStore(tmp_path / "s.sqlite") as st:
        assert st.schema_version == SCHEMA_VERSION
        assert st._db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"


def test_v1_database_is_migrated_keeping_its_curves(tmp_path):
    path = tmp_path / "v1.sqlite"
    with CalibrationStore(path) as st:
        cid = st.add_curve(CAM, make_curve(2.2))
    db = sqlite3.connect(path)
    # What a version-1 file looks like: only the tables of migration 0.
    v1 = {"cameras", "curves", "sqlite_sequence"}
    for (name,) in db.execute("SELECT name FROM sqlite_master WHERE type='table'").fetchall():
        if name not in v1:
            db.execute(f"DROP TABLE {name}")
    db.execute("PRAGMA user_version=1")
    db.commit()
    db.close()
    with pytest.raises(StoreError, match="needs migrating"):
        CalibrationStore(path, readonly=True)
    with CalibrationStore(path) as st:
        assert st.schema_version == SCHEMA_VERSION
        assert st.get_curve(cid).curve.summary["gamma"] == 2.2
        st.pin(cid)  # the migrated pins table works
        assert st.current_curve(CAM).pinned


def test_fresh_v1_schema_from_migration_zero(tmp_path):
    path = tmp_path / "raw.sqlite"
    db = sqlite3.connect(path)
    db.executescript(MIGRATIONS[0])
    db.execute("PRAGMA user_version=1")
    db.commit()
    db.close()
    with CalibrationStore(path) as st:
        assert st.schema_version == SCHEMA_VERSION
        assert st.current_curve(CAM) is None


def test_newer_schema_is_refused_and_left_alone(tmp_path):
    path = tmp_path / "new.sqlite"
    CalibrationStore(path).close()
    db = sqlite3.connect(path)
    db.execute(f"PRAGMA user_version={SCHEMA_VERSION + 1}")
    db.commit()
    db.close()
    with pytest.raises(StoreError, match=rf"{path.name}: schema version {SCHEMA_VERSION + 1} is newer"):
        CalibrationStore(path)
    db = sqlite3.connect(path)
    assert db.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION + 1
    db.close()


def test_not_a_database_is_one_line_error(tmp_path):
    p = tmp_path / "junk.sqlite"
    p.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(StoreError) as exc:
        CalibrationStore(p)
    assert str(p) in str(exc.value) and "\n" not in str(exc.value)


def test_versions_are_kept_current_is_newest_unless_pinned(tmp_path):
    with CalibrationStore(tmp_path / "s.sqlite") as st:
        ids = [st.add_curve(CAM, make_curve(g)) for g in (1.8, 2.0, 2.2)]
        other = st.add_curve(CameraKey("Nikon", "D90", "9"), make_curve(1.0))
        assert [s.id for s in st.list_curves(CAM)] == ids  # nothing destroyed, oldest first
        assert st.current_curve(CAM).id == ids[-1]
        st.pin(ids[0])
        assert st.current_curve(CAM).id == ids[0]
        newer = st.add_curve(CAM, make_curve(2.4))
        assert st.current_curve(CAM).id == ids[0]  # a pin survives newer calibrations
        st.pin(newer)
        assert st.current_curve(CAM).id == newer
        assert len(st.list_curves(CAM)) == 4 and len(st.list_curves()) == 5
        assert st.current_curve(CameraKey("Nikon", "D90", "9")).id == other
        assert st.current_curve(CameraKey("Nikon", "D90", "10")) is None
        np.testing.assert_array_equal(st.get_curve(ids[1]).curve.inverse, make_curve(2.0).inverse)
        with pytest.raises(StoreError, match="no curve with id 999"):
            st.pin(999)


def test_settings_match_exactly(tmp_path):
    with CalibrationStore(tmp_path / "s.sqlite") as st:
        a = st.add_curve(CAM, make_curve(2.0), {"iso": "100"})
        b = st.add_curve(CAM, make_curve(2.2), {"iso": "400"})
        c = st.add_curve(CAM, make_curve(2.4), {"iso": "100", "style": "neutral"})
        assert st.current_curve(CAM, {"iso": "100"}).id == a
        assert st.current_curve(CAM, {"iso": "400"}).id == b
        assert st.current_curve(CAM, {"style": "neutral", "iso": "100"}).id == c  # key order irrelevant
        assert st.current_curve(CAM, {"iso": "200"}) is None
        assert st.current_curve(CAM).id == c  # any settings: newest
        st.pin(a)
        assert st.current_curve(CAM).id == a  # any settings: a pinned one wins
        assert st.current_curve(CAM, {"iso": "400"}).id == b  # the pin is per settings
        with pytest.raises(ValueError, match="settings must map str to str"):
            st.add_curve(CAM, make_curve(2.0), {"iso": 100})


def test_corrupt_record_is_reported_and_not_used(tmp_path, caplog):
    path = tmp_path / "s.sqlite"
    with CalibrationStore(path) as st:
        good = st.add_curve(CAM, make_curve(2.0))
        bad = st.add_curve(CAM, make_curve(2.2))
    db = sqlite3.connect(path)
    blob = bytearray(db.execute("SELECT inverse FROM curves WHERE id=?", (bad,)).fetchone()[0])
    blob[100] ^= 0x01  # one flipped bit in the curve
    db.execute("UPDATE curves SET inverse=? WHERE id=?", (bytes(blob), bad))
    db.commit()
    db.close()
    with CalibrationStore(path, readonly=True) as st:
        with caplog.at_level("WARNING", logger="hdrcap.calib.store"):
            assert st.current_curve(CAM).id == good  # the newest is corrupt: skipped
            assert [s.id for s in st.list_curves()] == [good]
        assert any(f"curve record {bad}" in r.getMessage() and "checksum" in r.getMessage() for r in caplog.records)
        with pytest.raises(StoreError, match=rf"curve record {bad} .*fails its checksum; not used"):
            st.get_curve(bad)
    with CalibrationStore(path) as st:
        with pytest.raises(StoreError, match="checksum"):
            st.pin(bad)
        # A metadata edit (not only the blob) is caught too.
    db = sqlite3.connect(path)
    db.execute("UPDATE curves SET residual=0.5 WHERE id=?", (good,))
    db.commit()
    db.close()
    with CalibrationStore(path, readonly=True) as st:
        assert st.current_curve(CAM) is None


def test_readonly_store_refuses_writes_and_missing_file(tmp_path):
    path = tmp_path / "s.sqlite"
    with pytest.raises(StoreError, match="does not exist"):
        CalibrationStore(path, readonly=True)
    CalibrationStore(path).close()
    with CalibrationStore(path, readonly=True) as st:
        with pytest.raises(StoreError, match="read-only"):
            st.add_curve(CAM, make_curve(2.0))


def test_default_path_from_environment(monkeypatch, tmp_path):
    monkeypatch.setenv("HDRCAP_STORE", str(tmp_path / "x.sqlite"))
    assert default_store_path() == tmp_path / "x.sqlite"
    monkeypatch.delenv("HDRCAP_STORE")
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "data"))
    assert default_store_path() == tmp_path / "data" / "hdrcap" / "calibration.sqlite"


_WRITER = r"""
import sys, numpy as np
sys.path.insert(0, sys.argv[2])
from calib.curve import ResponseCurve
from calib.store import CalibrationStore, CameraKey
z = np.arange(256.0)
with CalibrationStore(sys.argv[1]) as st:
    for k in range(int(sys.argv[3])):
        g = 1.0 + 0.01 * k
        inv = np.tile(((z + 1) / 129.0) ** g, (3, 1))
        big = {"pad": "x" * 20000, "k": k}  # a record larger than one page: a torn read would show
        st.add_curve(CameraKey("Canon", "EOS 550D", "0123"),
                     ResponseCurve(inverse=inv, method="w", residual=0.0, unconstrained=np.zeros((3, 256), bool),
                                   summary=big, params={"g": g}))
print("writer done")
"""

_READER = r"""
import sys, time, numpy as np
sys.path.insert(0, sys.argv[2])
from calib.store import CalibrationStore, CameraKey
z = np.arange(256.0)
seen, n_reads = set(), 0
deadline = time.monotonic() + 60
with CalibrationStore(sys.argv[1], readonly=True) as st:
    while time.monotonic() < deadline:
        cur = st.current_curve(CameraKey("Canon", "EOS 550D", "0123"))
        n_reads += 1
        if cur is None:
            continue
        k = cur.curve.summary["k"]
        want = np.tile(((z + 1) / 129.0) ** (1.0 + 0.01 * k), (3, 1))
        want /= want[:, 128:129]
        assert np.allclose(cur.curve.inverse, want, rtol=1e-12), k
        assert cur.curve.params["g"] == 1.0 + 0.01 * k and len(cur.curve.summary["pad"]) == 20000
        seen.add(k)
        if k == int(sys.argv[3]) - 1:
            break
print("reader", len(seen), n_reads)
"""


def test_concurrent_readers_and_one_writer_in_other_processes(tmp_path):
    path = tmp_path / "s.sqlite"
    CalibrationStore(path).close()
    n = 40
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    readers = [subprocess.Popen([sys.executable, "-c", _READER, str(path), str(ROOT), str(n)],
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
               for _ in range(2)]
    writer = subprocess.Popen([sys.executable, "-c", _WRITER, str(path), str(ROOT), str(n)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    outs = [p.communicate(timeout=120) for p in [writer, *readers]]
    for p, (out, err) in zip([writer, *readers], outs):
        assert p.returncode == 0, err
        assert "locked" not in err
    assert outs[0][0].strip() == "writer done"
    for out, _ in outs[1:]:
        assert out.startswith("reader")  # reached the last record, every read complete and valid
    with CalibrationStore(path, readonly=True) as st:
        assert len(st.list_curves(CAM)) == n


# -- files ------------------------------------------------------------------


def test_json_export_import_round_trip(tmp_path):
    with CalibrationStore(tmp_path / "s.sqlite") as st:
        cid = st.add_curve(CAM, make_curve(2.2), {"iso": "200"})
        out = export_curve(st.get_curve(cid), tmp_path / "c.json")
    curve, cam, settings = read_curve_file(out)
    assert cam == CAM and settings == {"iso": "200"}
    np.testing.assert_array_equal(curve.inverse, make_curve(2.2).inverse)  # bit-exact
    np.testing.assert_array_equal(curve.unconstrained, make_curve(2.2).unconstrained)
    assert curve.method == "test" and curve.residual == 0.01 and curve.summary["gamma"] == 2.2
    with CalibrationStore(tmp_path / "s2.sqlite") as st2:
        new = st2.add_curve(cam, curve, settings)
        np.testing.assert_array_equal(st2.current_curve(CAM, {"iso": "200"}).curve.inverse, curve.inverse)
        assert st2.get_curve(new).curve.params == {"smoothness": 4.0}


def test_csv_export_import_round_trip(tmp_path):
    with CalibrationStore(tmp_path / "s.sqlite") as st:
        cid = st.add_curve(CAM, make_curve(1.7))
        out = export_curve(st.get_curve(cid), tmp_path / "c.csv")
    lines = out.read_text().splitlines()
    assert lines[0] == "code,r,g,b" and len(lines) == 257 and lines[1].startswith("0,")
    curve, cam, settings = read_curve_file(out)
    assert cam is None and settings is None
    np.testing.assert_array_equal(curve.inverse, make_curve(1.7).inverse)
    # --format overrides the extension
    out2 = export_curve(st_get(tmp_path / "s.sqlite", cid), tmp_path / "c.txt", "csv")
    assert out2.read_text() == out.read_text()


def st_get(path, cid):
    with CalibrationStore(path, readonly=True) as st:
        return st.get_curve(cid)


def test_opencv_256x1x3_import(tmp_path):
    want = np.stack([make_curve(g).inverse[0] for g in (1.8, 2.2, 2.6)])  # a different curve per channel
    raw = want * np.array([[2.0], [3.0], [5.0]])  # un-normalised, as OpenCV writes it
    np.save(tmp_path / "cv.npy", raw.T[:, None, ::-1].astype(np.float32))  # 256×1×3, BGR
    curve, cam, _ = read_curve_file(tmp_path / "cv.npy")
    assert cam is None
    np.testing.assert_allclose(curve.inverse, want, rtol=1e-6)  # RGB order restored, normalised at 128


@pytest.mark.parametrize(
    "name, content, message",
    [
        ("a.json", "{not json", "cannot read curve JSON"),
        ("b.json", json.dumps({"format": "other"}), "not an hdrcap curve file"),
        ("c.json", json.dumps({"format": "hdrcap-response-curve", "version": 99}), "field 'version'"),
        ("d.json", json.dumps({"format": "hdrcap-response-curve", "version": 1}), "missing or malformed field"),
        ("e.csv", "code,r,g,b\n0,1,1,1\n", "expected 256 data rows"),
        ("f.csv", "x,y\n", "header must be 'code,r,g,b'"),
        ("g.npy", None, "must have shape"),
        ("h.txt", "1,2,3", "unsupported curve file type"),
    ],
)
def test_bad_curve_files_give_one_line_naming_the_file(tmp_path, name, content, message):
    p = tmp_path / name
    if content is None:
        np.save(p, np.ones((2, 256)))
    else:
        p.write_text(content)
    with pytest.raises(ValueError) as exc:
        read_curve_file(p)
    text = str(exc.value)
    assert text.startswith(str(p)) and message in text and "\n" not in text


def test_json_with_a_decreasing_curve_is_refused(tmp_path):
    with CalibrationStore(tmp_path / "s.sqlite") as st:
        out = export_curve(st.get_curve(st.add_curve(CAM, make_curve(2.0))), tmp_path / "c.json")
    doc = json.loads(out.read_text())
    doc["inverse"]["g"][200] = 0.001
    out.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match=rf"{out.name}: field 'inverse': .*non-decreasing"):
        read_curve_file(out)


def test_exported_files_get_the_umask_permissions_not_owner_only(tmp_path):
    """An exported curve is written through a temp file (mkstemp: 0600); the result must carry what a
    plain open() gives (0666 less the umask), so curves can be shared or served."""
    import os
    import stat

    mask = os.umask(0o022)
    os.umask(mask)
    with CalibrationStore(tmp_path / "s.sqlite") as st:
        s = st.get_curve(st.add_curve(CAM, make_curve(2.0)))
    for name in ("c.json", "c.csv", "c.npy"):
        export_curve(s, tmp_path / name)
        assert stat.S_IMODE((tmp_path / name).stat().st_mode) == 0o666 & ~mask, name


def test_export_is_atomic(tmp_path, monkeypatch):
    with CalibrationStore(tmp_path / "s.sqlite") as st:
        s = st.get_curve(st.add_curve(CAM, make_curve(2.0)))
    target = tmp_path / "c.json"
    target.write_text("previous")
    import calib.store as store_mod

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(store_mod.os, "replace", boom)
    with pytest.raises(StoreError, match=rf"{target}: cannot write the curve file \(disk full\)"):
        export_curve(s, target)  # the CLI prints StoreError as one line; a bare OSError was a traceback
    assert target.read_text() == "previous"  # untouched
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.json", "s.sqlite", "s.sqlite-shm", "s.sqlite-wal"] or \
        sorted(p.name for p in tmp_path.iterdir()) == ["c.json", "s.sqlite"]  # no temp file left
    with pytest.raises(StoreError, match="does not exist"):
        export_curve(s, tmp_path / "nowhere" / "c.json")
