"""Phase recording: marks charged to the phase they end, in order, only inside a recording; ``hdrcap -v``
logs a command's phases, without ``-v`` nothing."""

from __future__ import annotations

import re
import threading

import cv2
import pytest

from capture import phases
from capture.cli import EXIT_OK, main


def test_marks_are_charged_in_order_and_repeats_fold_into_one_phase():
    with phases.recording(startup=None) as rec:
        phases.mark("a")
        for _ in range(3):
            phases.mark("b")
        phases.mark("a")
    assert [p.name for p in rec.phases] == ["a", "b", "a"]
    assert all(p.seconds >= 0 and p.peak_mb > 0 for p in rec.phases)
    lines = rec.lines()
    assert lines[-1].startswith("phase total") and len(lines) == 4


def test_mark_outside_a_recording_or_on_another_thread_records_nothing():
    phases.mark("nowhere")  # no recording open: nothing to fail
    with phases.recording(startup=None) as rec:
        t = threading.Thread(target=phases.mark, args=("other thread",))
        t.start()
        t.join()
        phases.mark("here")
    assert [p.name for p in rec.phases] == ["here"]


def test_startup_phase_is_the_process_age():
    age = phases.process_age_s()
    assert age is None or age > 0
    with phases.recording() as rec:
        pass
    if age is not None:
        assert rec.phases[0].name == "interpreter and imports" and rec.phases[0].seconds >= age


@pytest.fixture()
def frames(tmp_path, sim_bracket):
    _, br = sim_bracket(count=3, ev_step=2.0, width=160, height=120)
    paths = []
    for i, f in enumerate(br.frames):
        p = tmp_path / f"f{i}.png"
        cv2.imwrite(str(p), cv2.cvtColor(f.pixels, cv2.COLOR_RGB2BGR))
        paths.append(str(p))
    return paths, [repr(float(t)) for t in br.times_s]


def test_verbose_merge_logs_its_phases_in_order(tmp_path, capsys, frames):
    paths, times = frames
    argv = ["merge", *paths, "--times", *times, "--preview", str(tmp_path / "p.jpg"), "-o", str(tmp_path / "o.hdr")]
    assert main(["-v", *argv]) == EXIT_OK
    err = capsys.readouterr().err
    # the name is what stands before the phase's seconds ("NAME  1.234 s ..."), however wide the figure
    names = [re.split(r"\s+[0-9.]+ s\b", line.split("phase ", 1)[1], maxsplit=1)[0].strip()
             for line in err.splitlines() if "INFO: phase " in line]
    want = ["imports and OpenCL start", "decode", "calibration store", "align", "curve and exposure check", "merge", "preview tone map",
            "encode .hdr", "encode preview", "commit", "total"]
    assert [n for n in names if n != "interpreter and imports"] == want
    assert main(argv) == EXIT_OK
    assert "phase " not in capsys.readouterr().err
