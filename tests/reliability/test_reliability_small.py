"""Small ones (issue 16, case 9): negative fractional times, nothing created by a failed camera open, the
unknown-scheme message naming every scheme the daemon takes."""

from __future__ import annotations

import subprocess
import sys

import pytest

from capture.cli import main
from daemon_harness import ROOT, patience


def test_a_negative_fraction_in_times_is_refused_by_its_check_not_argparse(tmp_path, capfd):
    code = main(["merge", str(tmp_path / "a.png"), str(tmp_path / "b.png"), "--times", "-1/250", "1/60",
                 "-o", str(tmp_path / "o.exr")])
    err = capfd.readouterr().err
    assert code == 2 and "expected at least one argument" not in err
    assert "-1/250" in err or "--times" in err, err


@pytest.mark.daemon
@pytest.mark.parametrize("uri", ["sim://?scene=nowhere", "nosuch://cam", "ptpip://127.0.0.1:1"])
def test_a_camera_that_cannot_be_opened_creates_nothing(tmp_path, uri):
    out = tmp_path / "o"
    p = subprocess.run([sys.executable, "-m", "capture.cli", "daemon", "--out", str(out), "--listen", "",
                        "--camera", uri], cwd=ROOT, capture_output=True, text=True, timeout=patience(60),
                       env={"HDRCAP_STORE": str(tmp_path / "none.sqlite"), "PATH": "/usr/bin:/bin",
                            "PYTHONPATH": str(ROOT)})
    assert p.returncode == 3, p.stderr
    assert not out.exists()
    if uri.startswith("nosuch"):
        assert "folder://" in p.stderr and "sim://" in p.stderr and len(p.stderr.strip().splitlines()) == 1
