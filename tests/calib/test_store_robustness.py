"""Calibration store robustness: corrupt records, transactions under failure (busy, full disk,
interrupts), atomic creation, read-only folders, and malformed / unwritable curve files."""

from __future__ import annotations

import json
import logging
import os
import select
import shutil
import signal
import sqlite3
import tempfile
from pathlib import Path

import numpy as np
import pytest

import calib.curve as curve_mod
import calib.store as store_mod
from calib.curve import load_curve
from calib.curve_file import export_curve, read_curve_file
from calib.store import CalibrationStore, CameraKey, StoreError
from test_store import CAM, make_curve

OTHER = CameraKey("Nikon", "D90", "9")


class _Conn:
    """A sqlite3 connection stand-in (the C type cannot be patched): ``hook(sql)`` runs before each
    statement and may raise; everything else is the real connection."""

    def __init__(self, db: sqlite3.Connection, hook) -> None:
        self.db, self.hook = db, hook

    def execute(self, sql: str, *args):
        self.hook(self.db, sql)
        return self.db.execute(sql, *args)

    def __getattr__(self, name: str):
        return getattr(self.db, name)


def _flip_text(path: Path, table: str, column: str, rid: int, byte: int) -> None:
    """Flip the high bit of one byte of a TEXT value in place: invalid UTF-8 (a bit error on disk)."""
    db = sqlite3.connect(path)
    raw = bytearray(db.execute(f"SELECT CAST({column} AS BLOB) FROM {table} WHERE id=?", (rid,)).fetchone()[0])
    raw[byte] ^= 0x80
    db.execute(f"UPDATE {table} SET {column}=CAST(? AS TEXT) WHERE id=?", (bytes(raw), rid))
    db.commit()
    db.close()


def _sql(path: Path, sql: str) -> None:
    db = sqlite3.connect(path)
    db.execute(sql)
    db.commit()
    db.close()


@pytest.fixture
def two_of_each(tmp_path: Path) -> tuple[Path, list[int], list[int]]:
    path = tmp_path / "s.sqlite"
    with CalibrationStore(path) as st:
        curves = [st.add_curve(CAM, make_curve(2.0)), st.add_curve(CAM, make_curve(2.2)),
                  st.add_curve(OTHER, make_curve(1.8))]
        models = [st.add_noise_model(CAM, {"gain": 1.0, "read": 2.0}),
                  st.add_noise_model(CAM, {"gain": 1.5, "read": 2.5})]
    return path, curves, models


# -- C: one corrupt record never breaks reads of the others -------------------------------------------


def test_invalid_utf8_in_one_record_skips_only_that_record(two_of_each, caplog):
    """Before: SQLite's UTF-8 decoding inside fetchall failed the whole query, so every camera's
    current_curve / list_curves and the noise model raised 'cannot list curves'."""
    path, (good, bad, other), (m_good, m_bad) = two_of_each
    _flip_text(path, "curves", "method", bad, 0)
    _flip_text(path, "models", "params", m_bad, 2)
    with CalibrationStore(path, readonly=True) as st, caplog.at_level(logging.WARNING, "hdrcap.calib.store"):
        assert st.current_curve(CAM).id == good
        assert st.current_curve(OTHER).id == other
        assert [s.id for s in st.list_curves()] == [good, other]
        assert st.current_noise_model(CAM).id == m_good
        with pytest.raises(StoreError, match=rf"curve record {bad} is unreadable \(field 'method' is not valid UTF-8"):
            st.get_curve(bad)
        with pytest.raises(StoreError, match=rf"model record {m_bad} is unreadable \(field 'params'"):
            st.get_model(m_bad)
    assert f"curve record {bad} is unreadable" in caplog.text and f"model record {m_bad}" in caplog.text
    with CalibrationStore(path) as st, pytest.raises(StoreError, match="unreadable"):
        st.pin(bad)


@pytest.mark.parametrize(
    "sql, table",
    [
        ("UPDATE curves SET residual='abc' WHERE id=2", "curves"),  # was a raw ValueError
        ("UPDATE curves SET residual=x'00ff' WHERE id=2", "curves"),
        ("UPDATE curves SET created_at=12345 WHERE id=2", "curves"),
        ("UPDATE curves SET settings='[1, 2]' WHERE id=2", "curves"),
        ("UPDATE curves SET inverse=x'0102' WHERE id=2", "curves"),
        ("UPDATE models SET data='x' WHERE id=2", "models"),  # was a raw TypeError
        ("UPDATE models SET params=7 WHERE id=2", "models"),
        ("UPDATE cameras SET make=CAST(x'ff' AS TEXT) WHERE id=2", "curves"),  # OTHER's camera row
    ],
)
def test_a_value_of_the_wrong_type_is_that_records_error(two_of_each, sql, table):
    path, (good, bad, other), (m_good, m_bad) = two_of_each
    _sql(path, sql)
    with CalibrationStore(path, readonly=True) as st:
        if "cameras" in sql:
            assert [s.id for s in st.list_curves()] == [good, bad]
            assert st.current_curve(CAM).id == bad
            with pytest.raises(StoreError, match=rf"curve record {other} is unreadable"):
                st.get_curve(other)
        elif table == "curves":
            assert st.current_curve(CAM).id == good and st.current_curve(OTHER).id == other
            with pytest.raises(StoreError, match=rf"curve record {bad} "):
                st.get_curve(bad)
        else:
            assert st.current_noise_model(CAM).id == m_good
            with pytest.raises(StoreError, match=rf"record {m_bad} "):
                st.get_model(m_bad)
        assert st.current_noise_model(CAM) is not None and st.current_curve(CAM) is not None


# -- D: transactions under failure ---------------------------------------------------------------------


def test_locked_store_reports_database_is_locked(tmp_path):
    """Before: pin() hid 'database is locked' behind 'cannot rollback - no transaction is active'."""
    path = tmp_path / "s.sqlite"
    with CalibrationStore(path) as st:
        cid = st.add_curve(CAM, make_curve(2.0))
        other = sqlite3.connect(path, isolation_level=None)
        other.execute("BEGIN IMMEDIATE")  # another writer holds the write lock
        st._db.execute("PRAGMA busy_timeout=50")
        with pytest.raises(StoreError, match=rf"cannot pin curve {cid} \(database is locked\)"):
            st.pin(cid)
        with pytest.raises(StoreError, match=r"cannot add a curve for .* \(database is locked\)"):
            st.add_curve(CAM, make_curve(2.1))
        assert not st._db.in_transaction
        other.execute("ROLLBACK")
        other.close()
        st.pin(cid)
        assert st.current_curve(CAM).pinned


def test_interrupt_inside_a_write_rolls_back(tmp_path):
    """Before: a non-DatabaseError between BEGIN and COMMIT left the transaction open for good
    ('cannot start a transaction within a transaction' on every later write)."""
    path = tmp_path / "s.sqlite"
    with CalibrationStore(path) as st:
        cid = st.add_curve(CAM, make_curve(2.0))
        real = st._db

        def interrupt(db, sql):
            if sql.startswith(("INSERT OR REPLACE INTO pins", "INSERT INTO curves")):
                raise KeyboardInterrupt

        st._db = _Conn(real, interrupt)
        with pytest.raises(KeyboardInterrupt):
            st.pin(cid)
        with pytest.raises(KeyboardInterrupt):
            st.add_curve(OTHER, make_curve(2.0))
        st._db = real
        assert not real.in_transaction
        assert st.add_curve(CAM, make_curve(2.3)) > cid
        assert [s.camera for s in st.list_curves()] == [CAM, CAM]  # the interrupted insert left nothing
        assert not st.current_curve(CAM).pinned


def _disk_full_after(prefixes: tuple[str, ...]):
    """A hook that behaves like SQLite on a full disk: the statement fails and SQLite itself has
    already rolled the transaction back."""

    def hook(db, sql):
        if sql.lstrip().startswith(prefixes):
            if db.in_transaction:
                db.execute("ROLLBACK")
            raise sqlite3.OperationalError("database or disk is full")

    return hook


def test_full_disk_reports_sqlites_message(tmp_path):
    """Before: 'cannot add a curve … (cannot rollback - no transaction is active)'."""
    path = tmp_path / "s.sqlite"
    with CalibrationStore(path) as st:
        cid = st.add_curve(CAM, make_curve(2.0))
        real = st._db
        st._db = _Conn(real, _disk_full_after(("INSERT",)))
        with pytest.raises(StoreError, match=r"cannot add a curve for Canon/EOS 550D/0123 \(database or disk is full\)"):
            st.add_curve(CAM, make_curve(2.1))
        with pytest.raises(StoreError, match=r"cannot add a noise record .*\(database or disk is full\)"):
            st.add_noise_model(CAM, {"gain": 1.0, "read": 1.0})
        with pytest.raises(StoreError, match=rf"cannot pin curve {cid} \(database or disk is full\)"):
            st.pin(cid)
        st._db = real
        assert not real.in_transaction and [s.id for s in st.list_curves()] == [cid]


def test_failed_creation_leaves_nothing_behind(tmp_path, monkeypatch):
    """Before: a full disk left a 4 KB file at schema version 0 that later read as 'needs migrating'.
    Now the store is built in a temporary file and linked into place only when complete."""
    path = tmp_path / "new.sqlite"
    real_connect = sqlite3.connect
    monkeypatch.setattr(store_mod.sqlite3, "connect",
                        lambda *a, **k: _Conn(real_connect(*a, **k), _disk_full_after(("CREATE",))))
    with pytest.raises(StoreError, match=r"new\.sqlite: cannot migrate the schema to version 3 \(database or disk is full\)"):
        CalibrationStore(path)
    assert sorted(os.listdir(tmp_path)) == []  # no store, no temporary file
    with pytest.raises(StoreError, match="does not exist"):
        CalibrationStore(path, readonly=True)
    monkeypatch.undo()
    with CalibrationStore(path) as st:  # a later try creates it normally
        assert st.schema_version == store_mod.SCHEMA_VERSION
        assert st._db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        st.add_curve(CAM, make_curve(2.0))
    assert sorted(os.listdir(tmp_path)) == ["new.sqlite"]  # WAL files gone on close, nothing else
    assert oct(path.stat().st_mode & 0o777) == oct(0o644 & ~_umask())


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def test_store_created_meanwhile_by_another_process_is_kept(tmp_path, monkeypatch):
    theirs = tmp_path / "theirs.sqlite"
    with CalibrationStore(theirs) as st:
        st.add_curve(OTHER, make_curve(1.5))
    path = tmp_path / "s.sqlite"

    def link_loses_the_race(src, dst):
        shutil.copy(theirs, dst)  # the other process linked its store first
        raise FileExistsError(17, "File exists", str(dst))

    monkeypatch.setattr(store_mod.os, "link", link_loses_the_race)
    with CalibrationStore(path) as st:
        assert [s.camera for s in st.list_curves()] == [OTHER]
    assert sorted(os.listdir(tmp_path)) == ["s.sqlite", "theirs.sqlite"]


def test_empty_version_0_file_reads_as_not_initialised(tmp_path):
    """A file left by an older hdrcap's failed creation: a read-only open says what it is."""
    path = tmp_path / "old.sqlite"
    db = sqlite3.connect(path)
    db.execute("PRAGMA journal_mode=WAL")
    db.close()
    with pytest.raises(StoreError, match=r"old\.sqlite: calibration store is not initialised .*open it writable once"):
        CalibrationStore(path, readonly=True)
    with CalibrationStore(path) as st:  # a writable open initialises it
        assert st.schema_version == store_mod.SCHEMA_VERSION
    CalibrationStore(path, readonly=True).close()


# -- F: read-only store in a read-only folder -----------------------------------------------------------


def test_readonly_folder_falls_back_to_immutable(tmp_path, monkeypatch):
    """Simulated (the real case, as a non-root user, is the next test): the first read-only
    connection cannot create the WAL index; the retry opens the file as immutable."""
    path = tmp_path / "s.sqlite"
    with CalibrationStore(path) as st:
        cid = st.add_curve(CAM, make_curve(2.0))
    real_connect = sqlite3.connect
    uris: list[str] = []

    def no_shm(db, sql):
        raise sqlite3.OperationalError("attempt to write a readonly database")

    def connect(target, *a, **k):
        uris.append(str(target))
        db = real_connect(target, *a, **k)
        return db if "immutable=1" in str(target) else _Conn(db, no_shm)

    monkeypatch.setattr(store_mod.sqlite3, "connect", connect)
    with CalibrationStore(path, readonly=True) as st:
        assert st.current_curve(CAM).id == cid
    assert len(uris) == 2 and uris[0].endswith("?mode=ro") and uris[1].endswith("?mode=ro&immutable=1")
    # Changes still in a write-ahead log would be invisible to an immutable read: refused.
    Path(f"{path}-wal").write_bytes(b"\0" * 32)
    with pytest.raises(StoreError, match=r"read-only folder .*write-ahead log s\.sqlite-wal holds changes"):
        CalibrationStore(path, readonly=True)
    Path(f"{path}-wal").unlink()
    # Any other error is not retried.
    monkeypatch.setattr(store_mod.sqlite3, "connect", lambda target, *a, **k: _Conn(
        real_connect(target, *a, **k), lambda db, sql: (_ for _ in ()).throw(sqlite3.DatabaseError("file is not a database"))))
    with pytest.raises(StoreError, match="not a usable calibration store \\(file is not a database\\)"):
        CalibrationStore(path, readonly=True)


def _read_as_nobody(path: Path) -> str:
    """Open ``path`` read-only in a forked child running as uid/gid 65534; the child's one-line result."""
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:  # child: no pytest machinery from here on
        try:
            os.close(r)
            os.setgid(65534)
            os.setuid(65534)
            with CalibrationStore(path, readonly=True) as st:
                msg = f"ok {st.current_curve(CAM).id}"
        except BaseException as exc:  # noqa: BLE001 - reported to the parent
            msg = f"{type(exc).__name__}: {exc}"
        os.write(w, msg.encode())
        os._exit(0)
    os.close(w)
    with os.fdopen(r, "rb") as fh:
        ready, _, _ = select.select([fh], [], [], 60.0)
        if not ready:  # a child stuck (e.g. on a lock inherited through fork): never hang the suite
            os.kill(pid, signal.SIGKILL)
        out = fh.read().decode() if ready else "timed out"
    os.waitpid(pid, 0)
    return out


def test_readonly_store_in_a_readonly_folder_can_be_read():
    """Before: 'not a usable calibration store (attempt to write a readonly database)'."""
    if os.geteuid() == 0 and not hasattr(os, "fork"):
        pytest.skip("needs a non-root user or fork to drop privileges")
    base = Path(tempfile.mkdtemp(prefix="hdrcap-ro-"))
    folder = base / "store"
    folder.mkdir()
    path = folder / "s.sqlite"
    try:
        with CalibrationStore(path) as st:
            cid = st.add_curve(CAM, make_curve(2.0))
        assert sorted(os.listdir(folder)) == ["s.sqlite"]
        base.chmod(0o755)
        path.chmod(0o444)
        folder.chmod(0o555)
        if os.geteuid() == 0:
            assert _read_as_nobody(path) == f"ok {cid}"
        else:
            with CalibrationStore(path, readonly=True) as st:
                assert st.current_curve(CAM).id == cid
        assert sorted(os.listdir(folder)) == ["s.sqlite"]  # nothing was created beside it
    finally:
        folder.chmod(0o755)
        shutil.rmtree(base)


# -- E: JSON curve files, every field type-checked ------------------------------------------------------


@pytest.fixture
def json_doc(tmp_path: Path) -> dict:
    with CalibrationStore(tmp_path / "s.sqlite") as st:
        out = export_curve(st.get_curve(st.add_curve(CAM, make_curve(2.0), {"iso": "100"})), tmp_path / "c.json")
    return json.loads(out.read_text())


def _set(path: list, value):
    def mutate(doc):
        target = doc
        for k in path[:-1]:
            target = target[k]
        target[path[-1]] = value(target[path[-1]]) if callable(value) else value
    return mutate


@pytest.mark.parametrize(
    "mutate, field",
    [
        (_set(["summary"], 5), "'summary': expected an object, got a number"),  # was a raw TypeError
        (_set(["params"], 5), "'params': expected an object, got a number"),
        (_set(["params"], [1, 2]), "'params': expected an object, got a list"),
        (_set(["summary"], "abc"), "'summary': expected an object, got a string"),  # was blamed on 'inverse'
        (_set(["unconstrained", "r"], ["false"] * 256), "'unconstrained.r': element 0 is a string"),  # was all True
        (_set(["unconstrained", "g"], [0] * 256), "'unconstrained.g': element 0 is a number"),
        (_set(["unconstrained", "r"], lambda v: v[:255]), "'unconstrained.r': expected 256 booleans"),
        (_set(["settings", "iso"], None), "'settings.iso': expected a string, got null"),  # was stored as "None"
        (_set(["settings"], ["iso"]), "'settings': expected an object"),
        (_set(["camera", "make"], None), "'camera.make': expected a string, got null"),  # was "None"
        (_set(["camera"], "Canon"), "'camera': expected an object"),
        (_set(["inverse", "b"], lambda v: [str(x) for x in v]), "'inverse.b': element 0 is a string"),
        (_set(["inverse", "r"], lambda v: [True] + v[1:]), "'inverse.r': element 0 is a boolean"),
        (_set(["inverse"], [[1.0] * 256] * 3), "'inverse': expected an object"),
        (_set(["residual"], "nan"), "'residual': expected a number or null, got a string"),
        (_set(["method"], 3), "'method': expected a string, got a number"),
    ],
)
def test_malformed_json_fields_are_named(tmp_path, json_doc, mutate, field):
    mutate(json_doc)
    p = tmp_path / "m.json"
    p.write_text(json.dumps(json_doc))
    with pytest.raises(ValueError) as exc:
        read_curve_file(p)
    text = str(exc.value)
    assert text.startswith(f"{p}: missing or malformed field ") and field in text and "\n" not in text


def test_json_without_summary_or_params_reads(tmp_path, json_doc):
    del json_doc["summary"]
    json_doc["params"] = None
    p = tmp_path / "m.json"
    p.write_text(json.dumps(json_doc))
    curve, cam, settings = read_curve_file(p)
    assert curve.summary == {} and curve.params == {} and cam == CAM and settings == {"iso": "100"}


# -- G: curve files: .npy export, unreadable files, unwritable targets ---------------------------------


@pytest.fixture
def stored(tmp_path: Path):
    with CalibrationStore(tmp_path / "s.sqlite") as st:
        return st.get_curve(st.add_curve(CAM, make_curve(2.2)))


def test_npy_export_writes_an_array_that_reads_back_bit_exactly(tmp_path, stored):
    """Before: export_curve(s, 'x.npy') wrote JSON into the .npy (which then failed to import)."""
    out = export_curve(stored, tmp_path / "c.npy")
    arr = np.load(out, allow_pickle=False)
    assert arr.shape == (3, 256) and arr.dtype == np.float64
    np.testing.assert_array_equal(arr, stored.curve.inverse)
    curve, cam, _ = read_curve_file(out)
    np.testing.assert_array_equal(curve.inverse, stored.curve.inverse)
    assert cam is None
    assert export_curve(stored, tmp_path / "d.npy", "npy").read_bytes() == out.read_bytes()
    with pytest.raises(ValueError, match=r"e\.npy: a \.npy file must hold the curve as a numpy array, not JSON"):
        export_curve(stored, tmp_path / "e.npy", "json")
    with pytest.raises(ValueError, match=r"f\.dat: a \.npy export needs a file name ending in \.npy"):
        export_curve(stored, tmp_path / "f.dat", "npy")
    curve_mod.save_curve(stored.curve, tmp_path / "g.npy")  # calib.curve too writes .npy as an array
    np.testing.assert_array_equal(load_curve(tmp_path / "g.npy").inverse, stored.curve.inverse)


def test_unwritable_export_target_is_a_store_error_naming_it(tmp_path, stored, monkeypatch):
    (tmp_path / "adir.json").mkdir()
    with pytest.raises(StoreError, match=r"adir\.json: is a directory"):
        export_curve(stored, tmp_path / "adir.json")

    def no_permission(*a, **k):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(curve_mod.tempfile, "mkstemp", no_permission)
    with pytest.raises(StoreError, match=r"c\.csv: cannot write the curve file \(Permission denied\)"):
        export_curve(stored, tmp_path / "c.csv")
    monkeypatch.undo()

    def no_rename(*a, **k):
        raise IsADirectoryError(21, "Is a directory")

    monkeypatch.setattr(curve_mod.os, "replace", no_rename)
    for name in ("c.json", "c.csv", "c.npy"):
        with pytest.raises(StoreError, match=rf"{name}: cannot write the curve file \(Is a directory\)"):
            export_curve(stored, tmp_path / name)
    assert sorted(p.name for p in tmp_path.iterdir() if not p.name.startswith("s.sqlite")) == ["adir.json"]


def _npz(p: Path) -> None:
    with open(p, "wb") as fh:
        np.savez(fh, curve=np.ones((3, 256)))


@pytest.mark.parametrize(
    "make, message",
    [
        (lambda p: p.write_bytes(b""), "cannot read .npy curve"),  # was an EOFError traceback
        (_npz, "is an .npz archive, not a .npy array"),  # was an AttributeError
        (lambda p: p.write_bytes(b"PK\x03\x04 not a zip"), "cannot read .npy curve"),  # was BadZipFile
        (lambda p: np.save(p, np.full((3, 256), "1.0")), "must hold real numbers, got dtype <U3"),  # no file name
        (lambda p: np.save(p, np.ones((3, 256), complex)), "must hold real numbers, got dtype complex128"),
        (lambda p: p.write_bytes(np.lib.format.magic(1, 0) + b"\x10\x00{'descr': '<f8',"), "cannot read .npy curve"),
        (lambda p: p.mkdir(), "cannot read .npy curve"),
        (lambda p: p.write_text("code,r,g,b\n" + "0," + "1" * 200000 + ",1,1\n"), None),
    ],
)
def test_every_unreadable_curve_file_is_one_valueerror_naming_it(tmp_path, make, message):
    p = tmp_path / ("c.csv" if message is None else "c.npy")
    make(p)
    for reader in (load_curve, read_curve_file):
        with pytest.raises(ValueError) as exc:
            reader(p)
        text = str(exc.value)
        assert text.startswith(str(p)) and "\n" not in text
        assert message is None or message in text
