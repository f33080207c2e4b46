"""Orphans after a kill at the wrong moment (issue 16, case 6): the startup sweep adopts a complete bracket no
catalog row names, removes what cannot be adopted, and leaves files of other names alone.

The kill between the radiance map's rename and its catalog row is reproduced exactly by deleting the row of
a bracket a real daemon wrote (a SIGKILL aimed at that moment would depend on timing).
"""

from __future__ import annotations

import json
import sqlite3

import pytest

from daemon_harness import CAM, Daemon, assert_outputs_consistent, catalog_rows


@pytest.mark.daemon
def test_startup_sweep_adopts_orphans_and_removes_what_cannot_be_adopted(tmp_path):
    d = Daemon(tmp_path, "--camera", CAM, "--brackets", "2", "--frames", "3")
    assert d.wait_exit(60) == 0
    rows = [r for r in catalog_rows(d.out) if r["status"] == "written"]
    orphan = rows[-1]
    db = sqlite3.connect(d.out / "catalog.sqlite")
    db.execute("DELETE FROM brackets WHERE id = ?", (orphan["id"],))  # killed before the row was committed
    db.commit()
    db.close()
    folder = d.out / orphan["radiance_path"].split("/")[-2]
    broken = folder / "hdrcap_SimCam_SIM-0000_20260101T000000000Z.exr"
    broken.write_bytes(b"v/1\x01" + b"\0" * 100)  # not a readable EXR
    (folder / "hdrcap_SimCam_SIM-0000_20260101T000000000Z.jpg").write_bytes(b"\xff\xd8")
    lone_preview = folder / "hdrcap_SimCam_SIM-0000_20260102T000000000Z.jpg"
    lone_preview.write_bytes(b"\xff\xd8\xff\xd9")
    theirs = [folder / "notes.txt", folder / "holiday.jpg"]
    for p in theirs:
        p.write_text("not the daemon's")

    d2 = Daemon(tmp_path, "--camera", CAM, "--brackets", "1", "--frames", "3")
    assert d2.wait_exit(60) == 0
    adopted = [e for e in d2.events if e.get("event") == "orphan_adopted"]
    removed = {e["path"] for e in d2.events if e.get("event") == "orphan_removed"}
    assert [e["path"] for e in adopted] == [orphan["radiance_path"]]
    assert removed == {str(broken), str(broken.with_suffix(".jpg")), str(lone_preview)}
    assert all(p.read_text() == "not the daemon's" for p in theirs)
    for p in theirs:
        p.unlink()
    rows = assert_outputs_consistent(d.out)  # every output on disk has its row again, and vice versa
    back = next(r for r in rows if r["radiance_path"] == orphan["radiance_path"])
    assert back["status"] == "written" and back["reason"] == "adopted" and back["preview_path"] == orphan["preview_path"]
    assert back["captured_at"] == orphan["captured_at"] and back["camera"] == orphan["camera"]
    assert json.loads(back["true_s"]) == json.loads(orphan["true_s"])
