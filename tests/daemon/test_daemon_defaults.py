"""The daemon's defaults are an unattended camera's: one bracket a minute, a bracket that covers a sunlit room,
the same in the help, the example config and the code."""

from __future__ import annotations

import tomllib
from datetime import datetime, timedelta, timezone
from pathlib import Path

import numpy as np

from capture.bracket import capture_bracket, plan_bracket
from capture.cli import main
from capture.daemon.config import load_config
from capture.daemon.schedule import Schedule
from capture.cameras.sim import SimCamera
from merge_cl.merge import merge_debevec

ROOT = Path(__file__).resolve().parents[2]


def test_no_config_captures_one_bracket_a_minute():
    cfg = load_config(None, {"camera.uri": "sim://"})
    assert (cfg.schedule_mode, cfg.interval_s, cfg.bracket_mode, cfg.frames, cfg.ev_step) == \
        ("interval", 60.0, "fixed", 7, 2.0)
    now = datetime(2026, 1, 1, 12, 0, tzinfo=timezone.utc)
    sched = Schedule(cfg)
    assert sched.decide(now, None).wait_s == 0.0  # the first bracket at once
    d = sched.decide(now + timedelta(seconds=5), now)
    assert d.reason == "interval" and abs(d.wait_s - 55.0) < 1e-9
    # --interval 0 (what the demo passes): one bracket after the other
    fast = Schedule(load_config(None, {"camera.uri": "sim://", "schedule.interval_s": 0.0}))
    assert fast.decide(now + timedelta(seconds=5), now).wait_s == 0.0


def test_a_watched_folder_is_not_paced_by_the_default_interval(tmp_path, monkeypatch):
    """Without a config, a folder:// camera's brackets are taken as they arrive (interval 0)."""
    import capture.daemon

    seen = {}
    monkeypatch.setattr(capture.daemon, "run_daemon",
                        lambda path, overrides, brackets=None: seen.update(overrides) or 0)
    main(["daemon", "--camera", f"folder://{tmp_path}", "--brackets", "1"])
    assert seen.get("schedule.interval_s") == 0.0
    seen.clear()
    main(["daemon", "--camera", "sim://", "--brackets", "1"])
    assert "schedule.interval_s" not in seen


def test_help_and_example_config_state_the_defaults(capsys):
    try:
        main(["daemon", "--help"])
    except SystemExit:
        pass
    out = " ".join(capsys.readouterr().out.split())
    assert "one bracket every 60 s" in out and "7 frames 2 stops apart" in out and "--interval 0" in out
    assert "frames per bracket (default 7)" in out
    example = tomllib.loads((ROOT / "hdrcap.example.toml").read_text())
    defaults = load_config(None, {"camera.uri": "sim://"})
    assert example["schedule"]["mode"] == defaults.schedule_mode
    assert example["schedule"]["interval_s"] == defaults.interval_s
    assert example["bracket"]["frames"] == defaults.frames and example["bracket"]["ev_step"] == defaults.ev_step


def test_default_bracket_covers_the_window_scene():
    """The default plan (7 frames, 2 stops apart, centred on 1/60 s) leaves the simulated sunlit window
    almost unclipped; the former 5-frame default clipped a tenth of it."""
    cfg = load_config(None, {"camera.uri": "sim://"})
    shares = {}
    for frames in (5, cfg.frames):
        cam = SimCamera(scene="window", curve="filmic", seed=1, width=320, height=240)
        br = capture_bracket(cam, plan_bracket(cfg.center_s, cfg.ev_step, frames, cam.supported_exposures_s()))
        r = merge_debevec(br.pixels, br.times_s, cam.truth.inverse_response)
        shares[frames] = np.count_nonzero(r.clipped) / r.clipped.size
    assert shares[cfg.frames] < 0.01 < 0.05 < shares[5], shares
