"""Start, run and stop the daemon: config → camera → curve → catalog → pipeline → HTTP; signals.

Exit codes (:mod:`capture.errors`):

* 0 — a clean stop: SIGTERM/SIGINT, or ``--brackets N`` with N brackets
  *written*;
* 1 (:data:`EXIT_FAILURE`) — the daemon stopped on a failure of its own once
  running: a pipeline thread died of an unexpected exception (``stage_died``
  event with the traceback; the other stages finish what is queued, as on
  SIGTERM), so that a supervisor (``Restart=on-failure``) restarts it; or a
  ``--brackets N`` run was stopped (signal) before N brackets were written.
  Either way the last log line is an ``exit_failure`` error event, one line
  naming the cause and how many brackets were written;
* 2 — configuration error (raised as :class:`~.config.ConfigError` before
  anything is captured);
* 3 — the camera cannot be opened at start
  (:class:`~capture.camera.CameraError` propagates to the CLI).

Once running, camera failures are retried (with capped backoff), never fatal.

SIGHUP re-reads the config file: schedule, bracket plan, queue policy and
size, retention, drift, ``merge.*``, ``preview.*`` and log settings apply to
the next bracket; a file that cannot be used — for any reason, a
:class:`~.config.ConfigError` or anything else — is logged
(``reload_failed``) and the running config kept; changes to ``camera.uri``,
``output.dir``, ``catalog.path``, ``calibration.*`` store settings or
``http.*`` need a restart (logged).
"""

from __future__ import annotations

import logging
import signal
import threading
import time
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

from calib.camera_calibration import CameraCalibration

from ..errors import EXIT_INTERNAL, EXIT_OK
from .calibration import choose_calibration
from .catalog import Catalog, CatalogError
from .orphans import sweep_orphans
from .config import DEFAULT_LISTEN, ConfigError, DaemonConfig, load_config
from .http import HttpServer
from .logs import event, setup_logging, teardown_logging
from .pipeline import Pipeline
from ..cameras import open_source

__all__ = ["run_daemon", "EXIT_FAILURE"]

#: Exit code of a run that stopped on a failure once running (a dead stage; ``--brackets N`` not reached).
EXIT_FAILURE = EXIT_INTERNAL

log = logging.getLogger("hdrcap.daemon")
_RESTART_FIELDS = ("camera_uri", "out_dir", "catalog_path", "store_path", "on_missing_curve", "listen", "token", "fmt")


def _sweep_temps(out_dir: Path) -> None:
    """Remove temporary files a killed run left behind (``.<name>.XXXX.tmp<ext>`` in dated folders)."""
    for p in out_dir.glob("[0-9][0-9][0-9][0-9]-[0-9][0-9]-[0-9][0-9]/.*.tmp*"):
        try:
            p.unlink()
            event(log, logging.INFO, "stale_temp_removed", f"removed {p} left by an interrupted run", path=str(p))
        except OSError:
            pass


def _calibration(cfg: DaemonConfig, identity) -> tuple[CameraCalibration, bool]:
    """The camera's stored calibration (:func:`.calibration.choose_calibration`) and whether drift is checked."""
    cal = choose_calibration(identity, cfg.store_path, cfg.on_missing_curve, cfg.flat_field, cfg.units,
                             cfg.calib_lens, cfg.calib_aperture)
    try:
        import calib.consistency  # noqa: F401
        drift = True
    except ModuleNotFoundError:
        drift = False
        event(log, logging.WARNING, "no_drift_check", "calib.consistency unavailable: calibration drift not checked")
    return cal, drift


def run_daemon(config_path: str | Path | None, overrides: Mapping[str, Any] | None = None,
               brackets: int | None = None) -> int:
    """Run until stopped or ``brackets`` are written; returns the exit code (see the module docstring)."""
    cfg = replace(load_config(config_path, overrides), brackets=brackets).resolved()
    setup_logging(cfg.log_format, cfg.log_level)
    try:
        return _run(cfg, config_path, overrides)
    finally:
        teardown_logging()


def _run(cfg: DaemonConfig, config_path: str | Path | None, overrides: Mapping[str, Any] | None) -> int:
    camera = open_source(cfg.camera_uri)  # CameraError → exit 3, before anything is created in output.dir
    try:
        cfg.out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"output.dir: cannot create {cfg.out_dir}: {exc.strerror}") from None
    _sweep_temps(cfg.out_dir)
    try:
        catalog = Catalog(cfg.catalog_file)
    except CatalogError as exc:
        raise ConfigError(f"catalog.path: {exc}") from None
    sweep_orphans(cfg.out_dir, catalog)  # outputs no row names: adopted or removed (.orphans)
    server: HttpServer | None = None
    try:
        calibration, drift = _calibration(cfg, camera.identity)
        pipe = Pipeline(cfg, camera, calibration, catalog, drift)
        if cfg.listen:
            try:
                server = HttpServer(pipe, cfg.listen, cfg.token)
            except OSError as exc:
                if cfg.listen != DEFAULT_LISTEN or (overrides and "http.listen" in overrides):
                    raise ConfigError(f"http.listen: cannot listen on {cfg.listen}: {exc.strerror}") from None
                event(log, logging.WARNING, "http_unavailable",
                      f"default HTTP address {cfg.listen} unavailable ({exc.strerror}); running without HTTP")
        ident = camera.identity
        plan = ", ".join(_fmt_time(t) for t in pipe.current_plan())
        auto = " (first bracket; auto-bracketing after it)" if cfg.bracket_mode == "auto" else ""
        if not camera.commands_exposure:
            plan, auto = "as grouped from the folder", ""
        pipe.say(f"camera {ident.make} {ident.model} {ident.serial}: bracket {plan}{auto}")
        return _drive(pipe, server, config_path, overrides)
    finally:
        if server is not None:
            server.close()
        catalog.close()


def _drive(pipe: Pipeline, server: HttpServer | None, config_path, overrides) -> int:
    reload = threading.Event()
    previous: dict[int, Any] = {}
    in_main = threading.current_thread() is threading.main_thread()

    stopped_by: list[str] = []

    def on_stop(signum, _frame) -> None:
        if not stopped_by:
            stopped_by.append(f"signal {signal.Signals(signum).name}")
        if not pipe.stop.is_set():
            event(log, logging.WARNING, "stopping", f"signal {signal.Signals(signum).name}: stopping "
                  f"(finishing queued brackets for up to {pipe.cfg.shutdown_grace_s:g} s)")
        pipe.stop.set()

    if in_main:
        for sig in (signal.SIGTERM, signal.SIGINT):
            previous[sig] = signal.signal(sig, on_stop)
        previous[signal.SIGHUP] = signal.signal(signal.SIGHUP, lambda *_: reload.set())
    try:
        pipe.start()
        if server is not None:
            server.start()
        event(log, logging.INFO, "started", "daemon started", camera=pipe.cfg.camera_uri, out=str(pipe.cfg.out_dir))
        while not pipe.stop.is_set() and not pipe.finished():
            if reload.is_set():
                reload.clear()
                _reload(pipe, config_path, overrides)
            if pipe.died:
                break
            if not pipe.threads[0].is_alive() and not any(t.is_alive() for t in pipe.threads[1:4]):
                break
            pipe.stop.wait(0.1)
        pipe.stop.set()
        pipe.state = "stopping"
        deadline = time.monotonic() + pipe.cfg.shutdown_grace_s
        for t in pipe.threads[:4]:
            t.join(max(0.0, deadline - time.monotonic()))
        pipe.abandon.set()  # grace over: what is still queued is discarded
        writer = pipe.threads[3]
        writer.join(15.0 if pipe.busy("write") else 1.0)  # a write in progress finishes (no temp files left)
        for t in pipe.threads:
            t.join(0.5)  # align/merge may be inside a long kernel: not waited for (the process exits anyway)
        for q in pipe.queues.values():
            for job in q.drain():
                pipe._discard(job, "shutdown", "still queued at exit")
        pipe.backlog.flush(pipe.catalog.add) or pipe.backlog.drop_all()  # rows a full disk refused (.write_health)
        summary = {
            "written": int(pipe.metrics.total("hdrcap_brackets_written_total")),
            "captured": int(pipe.metrics.total("hdrcap_brackets_captured_total")),
            "dropped": int(pipe.metrics.total("hdrcap_brackets_dropped_total")),
            "discarded": int(pipe.metrics.total("hdrcap_brackets_discarded_total")),
            "camera_errors": int(pipe.metrics.total("hdrcap_camera_errors_total")),
            "uptime_s": round(time.monotonic() - pipe.metrics.started, 3),
            "stages": pipe.metrics.stage_summary(),
        }
        event(log, logging.INFO, "stopped", "daemon stopped", **summary)
        return _exit_code(pipe, summary["written"], stopped_by[0] if stopped_by else "")
    finally:
        pipe.stop.set()
        pipe.abandon.set()
        if in_main:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
        if pipe.camera is not None:
            try:
                pipe.camera.close()
            except Exception:
                pass


def _exit_code(pipe: Pipeline, written: int, stopped_by: str) -> int:
    """0, or :data:`EXIT_FAILURE` with one ``exit_failure`` line naming why (see the module docstring)."""
    n = pipe.cfg.brackets
    target = f" of {n}" if n is not None else ""
    if pipe.died:
        why = "; ".join(f"stage {name} died ({err})" for name, err in sorted(pipe.died.items()))
    elif n is not None and written < n:
        why = f"--brackets {n}: stopped by {stopped_by or 'the pipeline'} before {n} were written"
    else:
        return EXIT_OK
    event(log, logging.ERROR, "exit_failure", f"exit {EXIT_FAILURE}: {why}; {written}{target} bracket(s) written",
          code=EXIT_FAILURE, written=written, reason=why)
    return EXIT_FAILURE


def _reload(pipe: Pipeline, config_path, overrides) -> None:
    if config_path is None:
        event(log, logging.WARNING, "reload_skipped", "SIGHUP: no config file to reload (started without --config)")
        return
    old = pipe.cfg
    try:
        new = replace(load_config(config_path, overrides), brackets=old.brackets).resolved()
        # Settings that only a restart can change keep their running values.
        changed = [f for f in _RESTART_FIELDS if getattr(old, f) != getattr(new, f)]
        new = replace(new, **{f: getattr(old, f) for f in changed})
        pipe.apply_config(new)
    except Exception as exc:  # whatever is wrong with the new file, the running daemon keeps going
        text = str(exc) if isinstance(exc, (ConfigError, ValueError)) else f"{type(exc).__name__}: {exc}"
        event(log, logging.ERROR, "reload_failed", f"SIGHUP: config not reloaded, keeping the running one: {text}",
              error=text)
        return
    setup_logging(new.log_format, new.log_level)
    if changed:
        event(log, logging.WARNING, "reload_needs_restart",
              f"SIGHUP: {', '.join(changed)} changed; takes effect after a restart")
    event(log, logging.INFO, "reloaded", f"SIGHUP: config {config_path} reloaded")


def _fmt_time(t: float) -> str:
    return f"1/{round(1 / t):d}" if t < 1 else f"{t:g}"
