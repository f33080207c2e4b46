"""The daemon's configuration: one TOML file (stdlib :mod:`tomllib`), validated up front.

Every key, its type, default and meaning is documented in docs/daemon.md
("Daemon configuration") and in ``hdrcap.example.toml``. Unknown sections or
keys and bad values raise :class:`ConfigError` naming the dotted key
(``schedule.interval_s: must be >= 0, got -1``), which the CLI turns into exit
code 2 with one line.

Command-line options override the file (``--camera`` → ``camera.uri``,
``--out`` → ``output.dir``, ``--interval`` → ``schedule.interval_s`` and
``schedule.mode = "interval"`` …): :func:`load_config` takes them as a flat
``{"section.key": value}`` mapping, validated by the same rules.
"""

from __future__ import annotations

import ipaddress
import math
import os
import re
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import time as dtime
from pathlib import Path
from typing import Any, Callable
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

from merge_cl.merge import DEFAULT_WEIGHTING, WEIGHTINGS
from merge_cl.registration import MODELS as REGISTRATION_MODELS
from merge_cl.tonemap import OPERATORS as TONEMAP_OPERATORS

from ..bracket import parse_exposure_time
from ..pipeline import EXPOSURE_SOURCES
from ..radiance_io import DEFAULT_EXR_COMPRESSION, EXR_COMPRESSIONS
from ..errors import UserError

__all__ = ["ConfigError", "DaemonConfig", "Window", "load_config", "parse_listen", "DEFAULT_LISTEN"]

DEFAULT_LISTEN = "127.0.0.1:8765"


class ConfigError(UserError):
    """A configuration file or value is unusable; the message names the key (exit code 2)."""


@dataclass(frozen=True)
class Window:
    """A daily capture window. ``start``/``end`` are ``"HH:MM"`` (local to ``schedule.timezone``) or
    ``"sunrise"``/``"sunset"`` (from ``schedule.latitude``/``longitude``), each shifted by its offset."""

    start: str
    end: str
    start_offset_min: float = 0.0
    end_offset_min: float = 0.0


@dataclass(frozen=True)
class DaemonConfig:
    # [camera]
    camera_uri: str = ""
    reopen_backoff_s: float = 1.0
    reopen_backoff_max_s: float = 60.0
    max_consecutive_errors: int = 3
    # [bracket]
    bracket_mode: str = "fixed"  # fixed | auto
    center_s: float = 1 / 60
    ev_step: float = 2.0
    frames: int = 7  # 12 stops between the ends at 2 stops apart: a room with a sunlit window
    auto_max_ev_step: float = 2.0
    auto_min_frames: int = 2
    auto_max_frames: int = 9
    min_exposure_s: float = 1 / 8000
    max_exposure_s: float = 30.0
    # [schedule]
    schedule_mode: str = "interval"  # continuous | interval | windows
    interval_s: float = 60.0  # one bracket a minute: an unattended camera does not fill its disk in minutes
    timezone: str = "UTC"
    latitude: float | None = None
    longitude: float | None = None
    windows: tuple[Window, ...] = ()
    # [output]
    out_dir: Path = Path("out")
    fmt: str = ".exr"
    exr_compression: str = DEFAULT_EXR_COMPRESSION  # capture.radiance_io.EXR_COMPRESSIONS
    save_frames: bool = False
    preview_quality: int = 92
    units: str = "relative"  # relative | cd/m2 (the stored absolute scale; exr only)
    # [calibration]
    store_path: Path | None = None  # None: calib.store.default_store_path()
    on_missing_curve: str = "recover"  # recover | refuse
    drift_threshold_stops: float = 0.15
    drift_window: int = 5
    flat_field: bool = False  # divide by the camera's stored vignetting model
    calib_lens: str | None = None  # settings that pick the stored vignetting model / absolute scale
    calib_aperture: float | None = None
    # [pipeline]
    queue_size: int = 2
    on_full: str = "wait"  # wait | drop_oldest
    align: bool = True
    stall_s: float = 120.0
    shutdown_grace_s: float = 5.0
    # [merge] (capture.pipeline's stages, as `hdrcap merge`)
    weighting: str = DEFAULT_WEIGHTING  # merge_cl.merge.WEIGHTINGS
    deghost: bool = False
    registration: str = "mtb"  # mtb | translation | euclidean | affine | homography (merge_cl.registration)
    exposure_source: str = "metadata"  # metadata | pixels
    verify_exposures: bool = True
    # [preview]
    preview_operator: str = "reinhard"  # merge_cl.tonemap.OPERATORS
    # [retention]
    max_age_days: float = 0.0  # 0: keep forever
    min_free_gb: float = 1.0
    min_free_percent: float = 5.0
    check_interval_s: float = 30.0
    # [catalog]
    catalog_path: Path | None = None  # None: OUT/catalog.sqlite
    # [http]
    listen: str = DEFAULT_LISTEN  # "" disables
    token: str = ""
    # [log]
    log_format: str = "text"  # text | json
    log_level: str = "info"
    # not from the file: --brackets N
    brackets: int | None = None
    source: Path | None = field(default=None, compare=False)

    @property
    def catalog_file(self) -> Path:
        return self.catalog_path if self.catalog_path is not None else self.out_dir / "catalog.sqlite"

    def resolved(self) -> "DaemonConfig":
        """This config with ``output.dir`` and ``catalog.path`` made absolute and normalised.

        A relative ``output.dir`` (the default ``out``) is relative to the directory the daemon was
        started in; the running daemon works with, and catalogs, absolute paths only, so a later run
        from another directory (a systemd unit) finds the same files. Symlinks are kept as configured
        (``os.path.abspath``, not ``resolve``): catalogs of earlier versions stored the configured
        absolute path, and retention matches catalogued paths against this folder by prefix.
        """
        from dataclasses import replace

        return replace(self, out_dir=Path(os.path.abspath(self.out_dir)),
                       catalog_path=None if self.catalog_path is None else Path(os.path.abspath(self.catalog_path)))


# -- value checkers: each returns the parsed value or raises ValueError(reason) ------------------

def _str(v: Any) -> str:
    if not isinstance(v, str):
        raise ValueError(f"must be a string, got {v!r}")
    return v


def _bool(v: Any) -> bool:
    if not isinstance(v, bool):
        raise ValueError(f"must be true or false, got {v!r}")
    return v


def _num(lo: float | None = None, hi: float | None = None, lo_open: bool = False) -> Callable[[Any], float]:
    def check(v: Any) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise ValueError(f"must be a finite number, got {v!r}")
        if lo is not None and (v <= lo if lo_open else v < lo):
            raise ValueError(f"must be {'>' if lo_open else '>='} {lo:g}, got {v!r}")
        if hi is not None and v > hi:
            raise ValueError(f"must be <= {hi:g}, got {v!r}")
        return float(v)
    return check


def _int(lo: int, hi: int | None = None) -> Callable[[Any], int]:
    def check(v: Any) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise ValueError(f"must be an integer, got {v!r}")
        if v < lo or (hi is not None and v > hi):
            raise ValueError(f"must be in {lo}..{hi if hi is not None else '∞'}, got {v!r}")
        return v
    return check


def _choice(*options: str) -> Callable[[Any], str]:
    def check(v: Any) -> str:
        if v not in options:
            raise ValueError(f"must be one of {', '.join(repr(o) for o in options)}, got {v!r}")
        return v
    return check


def _time_s(v: Any) -> float:
    if isinstance(v, bool):
        raise ValueError(f"must be seconds like \"1/60\" or 0.5, got {v!r}")
    if isinstance(v, (int, float)):
        v = repr(v)
    return parse_exposure_time(_str(v))


def _path(v: Any) -> Path:
    s = _str(v)
    if not s.strip():
        raise ValueError("must not be empty")
    if "\0" in s:
        raise ValueError(f"must not contain a NUL character, got {s!r}")
    return Path(s).expanduser()


def _format(v: Any) -> str:
    return "." + _choice("exr", "hdr")(v)


def _lens(v: Any) -> str:
    s = _str(v).strip()
    if not s:
        raise ValueError("must not be empty (leave the key out to match any lens)")
    return s


def _tz(v: Any) -> str:
    s = _str(v)
    try:
        ZoneInfo(s)
    except (ZoneInfoNotFoundError, ValueError, OSError):
        # OSError: a name that is a folder of the zone database ("Europe": IsADirectoryError) or unreadable
        raise ValueError(f"unknown time zone {s!r} (use an IANA name such as 'Europe/Berlin' or 'UTC')") from None
    return s


_CLOCK = re.compile(r"^([01]?\d|2[0-3]):([0-5]\d)$")


def _window_edge(v: Any) -> str:
    s = _str(v).strip().lower()
    if s in ("sunrise", "sunset") or _CLOCK.match(s):
        return s
    raise ValueError(f"must be \"HH:MM\", \"sunrise\" or \"sunset\", got {v!r}")


def clock_time(text: str) -> dtime:
    m = _CLOCK.match(text)
    assert m is not None
    return dtime(int(m.group(1)), int(m.group(2)))


def parse_listen(v: Any) -> str:
    """``HOST:PORT`` (``[v6]:PORT`` for IPv6) or ``""`` (HTTP off)."""
    s = _str(v).strip()
    if not s:
        return ""
    host, port = split_listen(s)
    if not 0 <= port <= 65535:
        raise ValueError(f"port must be 0..65535, got {port}")
    if not host:
        raise ValueError(f"needs a host, e.g. 127.0.0.1:{port}")
    return s


def split_listen(s: str) -> tuple[str, int]:
    m = re.match(r"^\[([0-9A-Fa-f:.]+)\]:(\d+)$", s) or re.match(r"^([^:\[\]]*):(\d+)$", s)
    if m is None:
        raise ValueError(f"must be HOST:PORT, got {s!r}")
    return m.group(1), int(m.group(2))


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


# section → key → (DaemonConfig field, checker)
_SCHEMA: dict[str, dict[str, tuple[str, Callable[[Any], Any]]]] = {
    "camera": {
        "uri": ("camera_uri", _str),
        "reopen_backoff_s": ("reopen_backoff_s", _num(0.0, 3600.0, lo_open=True)),
        "reopen_backoff_max_s": ("reopen_backoff_max_s", _num(0.0, 86400.0, lo_open=True)),
        "max_consecutive_errors": ("max_consecutive_errors", _int(1, 1000)),
    },
    "bracket": {
        "mode": ("bracket_mode", _choice("fixed", "auto")),
        "center": ("center_s", _time_s),
        "ev_step": ("ev_step", _num(0.0, 8.0, lo_open=True)),
        "frames": ("frames", _int(2, 32)),
        "auto_max_ev_step": ("auto_max_ev_step", _num(0.0, 8.0, lo_open=True)),
        "auto_min_frames": ("auto_min_frames", _int(2, 32)),
        "auto_max_frames": ("auto_max_frames", _int(2, 32)),
        "min_exposure": ("min_exposure_s", _time_s),
        "max_exposure": ("max_exposure_s", _time_s),
    },
    "schedule": {
        "mode": ("schedule_mode", _choice("continuous", "interval", "windows")),
        "interval_s": ("interval_s", _num(0.0, 86400.0 * 7)),
        "timezone": ("timezone", _tz),
        "latitude": ("latitude", _num(-90.0, 90.0)),
        "longitude": ("longitude", _num(-180.0, 180.0)),
        "windows": ("windows", lambda v: v),  # checked by _windows (needs per-item key names)
    },
    "output": {
        "dir": ("out_dir", _path),
        "format": ("fmt", _format),
        "exr_compression": ("exr_compression", _choice(*EXR_COMPRESSIONS)),
        "save_frames": ("save_frames", _bool),
        "preview_quality": ("preview_quality", _int(1, 100)),
        "units": ("units", _choice("relative", "cd/m2")),
    },
    "calibration": {
        "store": ("store_path", _path),
        "on_missing_curve": ("on_missing_curve", _choice("recover", "refuse")),
        "drift_threshold_stops": ("drift_threshold_stops", _num(0.0, 10.0, lo_open=True)),
        "drift_window": ("drift_window", _int(1, 1000)),
        "flat_field": ("flat_field", _bool),
        "lens": ("calib_lens", _lens),
        "aperture": ("calib_aperture", _num(0.0, 1000.0, lo_open=True)),
    },
    "pipeline": {
        "queue_size": ("queue_size", _int(1, 64)),
        "on_full": ("on_full", _choice("wait", "drop_oldest")),
        "align": ("align", _bool),
        "stall_s": ("stall_s", _num(0.0, 86400.0, lo_open=True)),
        "shutdown_grace_s": ("shutdown_grace_s", _num(0.0, 600.0)),
    },
    "merge": {
        "weighting": ("weighting", _choice(*WEIGHTINGS)),
        "deghost": ("deghost", _bool),
        "registration": ("registration", _choice("mtb", *REGISTRATION_MODELS)),
        "exposure_source": ("exposure_source", _choice(*EXPOSURE_SOURCES)),
        "verify_exposures": ("verify_exposures", _bool),
    },
    "preview": {"operator": ("preview_operator", _choice(*TONEMAP_OPERATORS))},
    "retention": {
        "max_age_days": ("max_age_days", _num(0.0)),
        "min_free_gb": ("min_free_gb", _num(0.0)),
        "min_free_percent": ("min_free_percent", _num(0.0, 99.0)),
        "check_interval_s": ("check_interval_s", _num(0.0, 86400.0, lo_open=True)),
    },
    "catalog": {"path": ("catalog_path", _path)},
    "http": {"listen": ("listen", parse_listen), "token": ("token", _str)},
    "log": {"format": ("log_format", _choice("text", "json")),
            "level": ("log_level", _choice("debug", "info", "warning", "error"))},
}
_WINDOW_KEYS = {"start", "end", "start_offset_min", "end_offset_min"}


def _windows(value: Any) -> tuple[Window, ...]:
    if not isinstance(value, list):
        raise ConfigError(f"schedule.windows: must be an array of tables like {{start = \"sunrise\", end = \"sunset\"}}, got {value!r}")
    out = []
    for i, w in enumerate(value):
        key = f"schedule.windows[{i}]"
        if not isinstance(w, dict):
            raise ConfigError(f"{key}: must be a table with start and end, got {w!r}")
        for k in w:
            if k not in _WINDOW_KEYS:
                raise ConfigError(f"{key}.{k}: unknown key (known: {', '.join(sorted(_WINDOW_KEYS))})")
        for k in ("start", "end"):
            if k not in w:
                raise ConfigError(f"{key}.{k}: missing")
        try:
            start, end = _window_edge(w["start"]), _window_edge(w["end"])
        except ValueError as exc:
            bad = "start" if not _is_edge(w["start"]) else "end"
            raise ConfigError(f"{key}.{bad}: {exc}") from None
        offs = []
        for k in ("start_offset_min", "end_offset_min"):
            try:
                offs.append(_num(-720.0, 720.0)(w.get(k, 0.0)))
            except ValueError as exc:
                raise ConfigError(f"{key}.{k}: {exc}") from None
        out.append(Window(start, end, offs[0], offs[1]))
    return tuple(out)


def _is_edge(v: Any) -> bool:
    try:
        _window_edge(v)
        return True
    except ValueError:
        return False


def load_config(path: str | Path | None, overrides: Mapping[str, Any] | None = None) -> DaemonConfig:
    """Read and validate a config file (``None``: defaults only), then apply ``overrides``.

    Raises :class:`ConfigError` with the file and the dotted key in the message.
    """
    values: dict[str, Any] = {}
    where = ""
    if path is not None:
        p = Path(path)
        where = f"{p}: "
        try:
            with open(p, "rb") as f:
                data = tomllib.load(f)
        except FileNotFoundError:
            raise ConfigError(f"{p}: config file not found") from None
        except OSError as exc:
            raise ConfigError(f"{p}: cannot read config: {exc.strerror}") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"{p}: not valid TOML: {exc}") from None
        except UnicodeDecodeError as exc:
            raise ConfigError(f"{p}: not a UTF-8 text file (TOML config expected): byte 0x{exc.object[exc.start]:02x} "
                              f"at offset {exc.start}") from None
        for section, table in data.items():
            if section not in _SCHEMA:
                raise ConfigError(f"{where}{section}: unknown section (known: {', '.join(_SCHEMA)})")
            if not isinstance(table, dict):
                raise ConfigError(f"{where}{section}: must be a table [{section}]")
            for key, value in table.items():
                values[f"{section}.{key}"] = value
    flat = dict(values)
    for key, value in (overrides or {}).items():
        flat[key] = value
    kwargs: dict[str, Any] = {"source": Path(path) if path is not None else None}
    for dotted, value in flat.items():
        section, _, key = dotted.partition(".")
        origin = where if dotted in values and dotted not in (overrides or {}) else ""
        if section not in _SCHEMA or key not in _SCHEMA[section]:
            known = ", ".join(_SCHEMA.get(section, {})) or "none"
            raise ConfigError(f"{origin}{dotted}: unknown key (known in [{section}]: {known})")
        name, check = _SCHEMA[section][key]
        if dotted == "schedule.windows":
            try:
                kwargs[name] = _windows(value)
            except ConfigError as exc:
                raise ConfigError(f"{origin}{exc}") from None
            continue
        try:
            kwargs[name] = check(value)
        except ValueError as exc:
            raise ConfigError(f"{origin}{dotted}: {exc}") from None
    cfg = DaemonConfig(**kwargs)
    _cross_check(cfg, where)
    return cfg


def _cross_check(cfg: DaemonConfig, where: str) -> None:
    if not cfg.camera_uri.strip():
        raise ConfigError(f"{where}camera.uri: missing (give --camera URI or set it in the config)")
    if cfg.reopen_backoff_max_s < cfg.reopen_backoff_s:
        raise ConfigError(f"{where}camera.reopen_backoff_max_s: must be >= camera.reopen_backoff_s")
    if cfg.max_exposure_s < cfg.min_exposure_s:
        raise ConfigError(f"{where}bracket.max_exposure: must be >= bracket.min_exposure")
    if cfg.auto_max_frames < cfg.auto_min_frames:
        raise ConfigError(f"{where}bracket.auto_max_frames: must be >= bracket.auto_min_frames")
    if cfg.units == "cd/m2" and cfg.fmt != ".exr":
        raise ConfigError(f"{where}output.units: \"cd/m2\" needs output.format = \"exr\" "
                          f"(only OpenEXR carries the units attributes), got \"{cfg.fmt.lstrip('.')}\"")
    if cfg.schedule_mode == "windows":
        if not cfg.windows:
            raise ConfigError(f"{where}schedule.windows: mode \"windows\" needs at least one window")
        solar = any(e in ("sunrise", "sunset") for w in cfg.windows for e in (w.start, w.end))
        if solar and (cfg.latitude is None or cfg.longitude is None):
            raise ConfigError(f"{where}schedule.latitude: sunrise/sunset windows need latitude and longitude")
    if cfg.listen:
        host, _ = split_listen(cfg.listen)
        if not is_loopback(host) and not cfg.token:
            raise ConfigError(f"{where}http.token: listening on {cfg.listen} (not loopback) requires a token")
    if cfg.token and len(cfg.token) < 16:
        raise ConfigError(f"{where}http.token: must be at least 16 characters")
