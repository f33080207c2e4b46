"""Shared fixtures: cached simulated brackets with ground truth.

``sim_bracket(center_s=1/60, ev_step=2, count=7, **SimCamera options)``
returns ``(camera, bracket)``; results are cached for the whole session per
argument set, default frames are 480×360, and the cached pixel arrays are
read-only (they are shared ground truth — copy before modifying, and do not
capture more frames from a shared camera).
"""

from __future__ import annotations

from typing import Callable

import sys

import pytest

from capture.bracket import Bracket, capture_bracket, plan_bracket
from capture.cameras.ptp.canon import GRACE_S
from capture.cameras.sim import SimCamera

DEFAULT_SIZE = {"width": 480, "height": 360}
PRODUCT_PTP_GRACE_S = GRACE_S

SimBracketFactory = Callable[..., "tuple[SimCamera, Bracket]"]


@pytest.fixture(scope="session")
def sim_bracket() -> SimBracketFactory:
    cache: dict[tuple, tuple[SimCamera, Bracket]] = {}

    def make(center_s: float = 1 / 60, ev_step: float = 2.0, count: int = 7, **opts) -> tuple[SimCamera, Bracket]:
        options = {**DEFAULT_SIZE, **opts}
        key = (float(center_s), float(ev_step), int(count), tuple(sorted(options.items())))
        if key not in cache:
            camera = SimCamera(**options)
            plan = plan_bracket(center_s, ev_step, count, camera.supported_exposures_s())
            bracket = capture_bracket(camera, plan)
            for frame in bracket.frames:
                frame.pixels.setflags(write=False)
            cache[key] = (camera, bracket)
        return cache[key]

    return make


@pytest.fixture()
def short_ptp_grace(monkeypatch):
    """A PTP camera waits ``GRACE_S`` after its first shot for more files of that shot (RAW+JPEG); a simulated
    camera that stores one file a shot sends none, so the wait only costs time. Tests of such cameras use a
    short grace; RAW+JPEG tests ask for ``product_ptp_grace``, which puts the real one back."""
    from capture.cameras.ptp import camera, canon

    for module in (camera, canon):
        monkeypatch.setattr(module, "GRACE_S", 0.2)


@pytest.fixture()
def product_ptp_grace(short_ptp_grace, monkeypatch):
    from capture.cameras.ptp import camera, canon

    for module in (camera, canon):
        monkeypatch.setattr(module, "GRACE_S", PRODUCT_PTP_GRACE_S)


@pytest.fixture(autouse=True)
def _no_stray_daemons():
    """A daemon subprocess a failed test did not stop is killed, so it cannot outlive the run."""
    yield
    mod = sys.modules.get("daemon_harness")
    if mod is None:
        return
    for proc in mod.Daemon.spawned:
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    mod.Daemon.spawned.clear()
