"""Global options (``-v``, ``--cl-device``, ``--store``) before or after the subcommand, at every depth."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture.cli import EXIT_OK, EXIT_OPENCL, EXIT_USAGE, build_parser, main
from merge_cl.context import ENV_DEVICE

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture()
def frames(tmp_path, sim_bracket):
    _, br = sim_bracket(count=3, ev_step=2.0, width=96, height=72)
    paths = []
    for i, f in enumerate(br.frames):
        p = tmp_path / f"f{i}.png"
        cv2.imwrite(str(p), cv2.cvtColor(f.pixels, cv2.COLOR_RGB2BGR))
        paths.append(str(p))
    return paths, [repr(float(t)) for t in br.times_s]


@pytest.fixture()
def curve_file(tmp_path):
    """An increasing 3×256 inverse response, as ``curves import`` reads it from ``.npy``."""
    p = tmp_path / "curve.npy"
    np.save(p, np.tile(np.linspace(1e-3, 2.0, 256) ** 2.2, (3, 1)))
    return p


def _parsed(argv: list[str]) -> dict[str, object]:
    args = vars(build_parser().parse_args(argv))
    args.pop("func", None)
    return args


@pytest.mark.parametrize("before, after", [
    (["-v", "tonemap", "in.exr", "-o", "o.jpg"], ["tonemap", "in.exr", "-o", "o.jpg", "-v"]),
    (["--cl-device", "0:1", "align", "a.png", "b.png"], ["align", "a.png", "b.png", "--cl-device", "0:1"]),
    (["-v", "--cl-device", "pocl", "merge", "a.png", "b.png", "-o", "o.exr"],
     ["merge", "a.png", "b.png", "-v", "-o", "o.exr", "--cl-device", "pocl"]),
    (["-v", "curves", "--store", "s.sqlite", "list"], ["curves", "list", "--store", "s.sqlite", "-v"]),
    (["--cl-device", "1", "curves", "show", "3"], ["curves", "show", "3", "--cl-device", "1"]),
    (["-v", "daemon", "--camera", "sim://", "--brackets", "1"], ["daemon", "--camera", "sim://", "--brackets", "1", "-v"]),
    (["-v", "calibrate-flat", "--from", "a.png", "--camera-id", "c", "--lens", "L", "--aperture", "4"],
     ["calibrate-flat", "--from", "a.png", "--camera-id", "c", "--lens", "L", "--aperture", "4", "-v"]),
])
def test_options_after_the_subcommand_parse_as_before_it(before, after):
    b, a = _parsed(before), _parsed(after)
    assert a == b
    assert b["verbose"] or b["cl_device"]  # the case really sets a global option


def test_option_left_out_after_the_subcommand_keeps_the_value_before_it():
    args = _parsed(["-v", "--cl-device", "0", "curves", "--store", "s.sqlite", "list"])
    assert args["verbose"] is True and args["cl_device"] == "0" and args["store"] == "s.sqlite"
    quiet = _parsed(["curves", "list"])
    assert quiet["verbose"] is False and quiet["cl_device"] is None and quiet["store"] is None


def test_every_subcommand_accepts_the_global_options_after_it():
    parser = build_parser()
    sub = next(a for a in parser._actions if a.dest == "command")
    for name, child in sub.choices.items():
        assert "-v" in child._option_string_actions, name
        assert "--cl-device" in child._option_string_actions, name


@pytest.mark.parametrize("where", ["after", "before", "between"])
def test_curves_list_reads_the_store_given_anywhere(tmp_path, capsys, curve_file, where):
    store = tmp_path / "s.sqlite"
    assert main(["curves", "--store", str(store), "import", str(curve_file), "--camera-id", "Acme/One/7"]) == EXIT_OK
    capsys.readouterr()
    argv = {"after": ["curves", "list", "--store", str(store)],
            "before": ["--store", str(store), "curves", "list"],
            "between": ["curves", "--store", str(store), "list"]}[where]
    assert main(argv) == EXIT_OK
    out = capsys.readouterr().out
    assert "Acme/One/7" in out
    # another store does not hold it: the option really chose the store
    other = tmp_path / "other.sqlite"
    assert main(["curves", "import", str(curve_file), "--camera-id", "Other/Cam/1", "--store", str(other)]) == EXIT_OK
    capsys.readouterr()
    assert main(["curves", "list", "--store", str(other)]) == EXIT_OK
    listed = capsys.readouterr().out
    assert "Other/Cam/1" in listed and "Acme/One/7" not in listed


def test_verbose_after_the_subcommand_logs_progress(tmp_path, capsys, frames, monkeypatch):
    """``-v`` after the subcommand turns on the INFO log lines, as before it (an INFO line is made to
    appear on every run by logging from the device selection every command goes through)."""
    import logging

    import merge_cl.context

    select = merge_cl.context.select_device

    def logged_select(spec):
        logging.getLogger("hdrcap.test").info("device selected for this run")
        return select(spec)

    monkeypatch.setattr(merge_cl.context, "select_device", logged_select)
    paths, times = frames
    lines = {}
    for name, extra_before, extra_after in (("quiet", [], []), ("before", ["-v"], []), ("after", [], ["-v"])):
        argv = [*extra_before, "merge", *paths, "--times", *times, "-o", str(tmp_path / f"{name}.exr"), *extra_after]
        assert main(argv) == EXIT_OK
        lines[name] = capsys.readouterr().err
    assert "device selected" not in lines["quiet"]
    assert "hdrcap: INFO: device selected for this run" in lines["before"]
    assert "hdrcap: INFO: device selected for this run" in lines["after"]


def test_cl_device_after_the_subcommand_selects_the_device(tmp_path, frames):
    """In a fresh process (one OpenCL context per process): a device that does not exist, named after the
    subcommand, is refused with the OpenCL exit code, so the option reached the device choice."""
    paths, times = frames
    out = tmp_path / "o.exr"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop(ENV_DEVICE, None)
    proc = subprocess.run([sys.executable, "-m", "capture.cli", "merge", *paths, "--times", *times, "-o", str(out),
                           "--cl-device", "no-such-platform-xyz"], capture_output=True, text=True, env=env, cwd=ROOT)
    assert proc.returncode == EXIT_OPENCL, proc.stderr
    assert "no-such-platform-xyz" in proc.stderr and proc.stderr.count("\n") == 1
    assert not out.exists()


def test_store_before_a_command_without_a_store_is_refused(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--store", "s.sqlite", "align", "a.png", "b.png"])
    assert exc.value.code == EXIT_USAGE
    assert "--store: hdrcap align uses no calibration store" in capsys.readouterr().err


def test_two_different_stores_are_refused(capsys, tmp_path):
    with pytest.raises(SystemExit) as exc:
        main(["--store", str(tmp_path / "a.sqlite"), "curves", "list", "--store", str(tmp_path / "b.sqlite")])
    assert exc.value.code == EXIT_USAGE
    assert "--store given twice" in capsys.readouterr().err
