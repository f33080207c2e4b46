"""``hdrcap daemon``: the long-running, pipelined capture daemon (issue 4).

Modules, one concern each: :mod:`.config` (TOML, validation), :mod:`.schedule`
and :mod:`.solar` (when to capture; NOAA sunrise/sunset), :mod:`.autobracket`
(exposures from the last map), :mod:`.queues` and :mod:`.pipeline` (stages,
back-pressure, faults, watchdog), :mod:`.calibration` (store curve, drift),
:mod:`.catalog` (SQLite), :mod:`.retention` (age, free space), :mod:`.http`
and :mod:`.metrics` (observability), :mod:`.logs` (text/JSON),
:mod:`.faults` (injected ENOSPC), :mod:`.runner` (start, signals, exit).
"""

from .config import ConfigError, DaemonConfig, load_config
from .runner import run_daemon

__all__ = ["run_daemon", "load_config", "DaemonConfig", "ConfigError"]
