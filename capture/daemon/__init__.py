"""``hdrcap daemon``: the long-running, pipelined capture daemon (issue 4).

Modules, one concern each: :mod:`.config` (TOML, validation), :mod:`.schedule`
and :mod:`.solar` (when to capture; NOAA sunrise/sunset), :mod:`.autobracket`
(exposures from the last map), :mod:`.queues` and :mod:`.pipeline` (the stages' wiring; the stages in
:mod:`.capture_stage`, :mod:`.stages`, :mod:`.disk`, :mod:`.watchdog`, :mod:`.buffers`, :mod:`.job`),
:mod:`.calibration` (the stored calibration, drift),
:mod:`.catalog` (SQLite), :mod:`.retention` (age, free space), :mod:`.http`
and :mod:`.metrics` (observability), :mod:`.logs` (text/JSON),
:mod:`.faults` (injected ENOSPC), :mod:`.runner` (start, signals, exit).
"""

from .config import ConfigError, DaemonConfig, load_config
from .runner import run_daemon

__all__ = ["run_daemon", "load_config", "DaemonConfig", "ConfigError"]
