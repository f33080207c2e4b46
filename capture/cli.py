"""The ``hdrcap`` command line: parse, call, print.

Each subcommand lives in :mod:`capture.commands` (``register`` adds its
parser, ``run`` does the work). Exit codes (:mod:`capture.errors`): 0 success;
1 an unexpected internal failure; 2 bad input or configuration (a one-line
message, no traceback); 3 a camera that cannot be opened; 4 no usable OpenCL
device. A message names the file, frame or option concerned; OpenCV's own log lines are kept off
stderr unless ``-v`` is given (the daemon keeps them).

Global options (``-v``, ``--cl-device``, ``--store``) and a command's options shared by its own subcommands
(``curves --store``) are accepted before or after the subcommand (:func:`share_options`).
"""

from __future__ import annotations

import argparse
import copy
import logging
import os
import re
import sys
from collections.abc import Sequence

from .commands import (align, calibrate, calibrate_absolute, calibrate_flat, cameras, curves, daemon, merge,
                       reprocess, tonemap)
from .errors import EXIT_CAMERA, EXIT_INTERNAL, EXIT_OK, EXIT_OPENCL, EXIT_USAGE, UserError

__all__ = ["main", "build_parser", "EXIT_OK", "EXIT_USAGE", "EXIT_CAMERA", "EXIT_OPENCL", "EXIT_INTERNAL"]

# Subcommand modules, in the order `hdrcap --help` lists them.
COMMANDS = [merge, align, daemon, tonemap, cameras, calibrate, curves, calibrate_flat, calibrate_absolute, reprocess]


#: What argparse reads as a negative number rather than an option: its own forms, and fractions (-1/250).
_NEGATIVE_NUMBER = re.compile(r"^-\d+$|^-\d*\.\d+$|^-\d+(?:\.\d*)?/\d+(?:\.\d*)?$")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hdrcap", description="Exposure brackets to calibrated HDR radiance maps.")
    p.add_argument("--cl-device", metavar="SPEC",
                   help="OpenCL device: PLATFORM[:DEVICE], platform index or name substring "
                        "(default: $HDRCAP_CL_DEVICE, else PoCL's CPU device)")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    p.add_argument("--store", dest=GLOBAL_STORE, metavar="PATH",
                   help="calibration store, for the commands that use one (the same as their own --store)")
    sub = p.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.register(sub)
    share_options(p, skip={GLOBAL_STORE})
    for parser in (p, *sub.choices.values()):  # "--times -1/250": a value (refused by its check), not an option
        if hasattr(parser, "_negative_number_matcher"):
            parser._negative_number_matcher = _NEGATIVE_NUMBER
    return p


#: Where the top-level ``--store`` is parsed: a subcommand's own ``--store`` default would overwrite a
#: value parsed into the same name before the subcommand (argparse copies the subparser's defaults back).
GLOBAL_STORE = "global_store"


def _subparsers(parser: argparse.ArgumentParser) -> list[argparse.ArgumentParser]:
    """The parsers of ``parser``'s subcommands, once each (aliases share a parser)."""
    found: dict[int, argparse.ArgumentParser] = {}
    for action in parser._actions:  # argparse keeps no public list of a parser's actions
        if isinstance(action, argparse._SubParsersAction):
            for child in action.choices.values():
                found.setdefault(id(child), child)
    return list(found.values())


def share_options(parser: argparse.ArgumentParser, skip: frozenset[str] | set[str] = frozenset()) -> None:
    """Let every subcommand's parser, at every depth, accept the options of the parsers above it.

    ``hdrcap merge … -v`` and ``hdrcap curves list --store S`` then mean what ``hdrcap -v merge …`` and
    ``hdrcap curves --store S list`` mean. Each copy has the default ``SUPPRESS``, so an option left out
    after the subcommand keeps the value parsed before it; an option the subcommand defines itself is
    not copied (its own meaning wins). Options whose ``dest`` is in ``skip`` stay where they are.
    """
    inherited = [a for a in parser._actions
                 if a.option_strings and a.dest not in skip
                 and not isinstance(a, (argparse._HelpAction, argparse._SubParsersAction))]
    for child in _subparsers(parser):
        for action in inherited:
            if any(o in child._option_string_actions for o in action.option_strings):
                continue
            shared = copy.copy(action)
            shared.default = argparse.SUPPRESS
            child._add_action(shared)
        share_options(child)


def _apply_global_store(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    """Move a ``--store`` given before the subcommand to the command's own ``store``, or refuse it."""
    given = getattr(args, GLOBAL_STORE, None)
    delattr(args, GLOBAL_STORE)
    if given is None:
        return
    if not hasattr(args, "store"):
        parser.error(f"--store: hdrcap {args.command} uses no calibration store")
    if args.store is not None and args.store != given:
        parser.error(f"--store given twice with different paths: {given} and {args.store}")
    args.store = given


def _one_line(exc: BaseException) -> str:
    """The exception's message on one line (a message that spans lines is joined)."""
    return " ".join(str(exc).split()) or type(exc).__name__


def _os_error_line(exc: OSError) -> str:
    """``PATH: reason`` for an OSError that escaped a command (it names the file when it knows it)."""
    reason = exc.strerror or _one_line(exc)
    if exc.filename is not None:
        return f"{exc.filename}: {reason}"
    return reason


def _quiet_opencv() -> None:
    """Keep OpenCV's own log lines (libtiff errors on a bad TIFF, …) off stderr: every failure they report
    reaches the user as hdrcap's one-line message. ``-v`` or ``$OPENCV_LOG_LEVEL`` keep them."""
    if "OPENCV_LOG_LEVEL" in os.environ:
        return
    try:
        import cv2

        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_SILENT)
    except (ImportError, AttributeError):  # pragma: no cover - an OpenCV without the logging API
        pass


class _NotRaised(Exception):
    """Stands in an ``except`` clause for an error class whose module was never imported (so never raised)."""


def _loaded(module: str, name: str) -> type[BaseException]:
    """The exception class ``module.name`` when that module has been imported, else :class:`_NotRaised`:
    an ``except`` clause evaluates its classes only when an exception reaches it, and an exception of a
    class can only exist once its module has been loaded, so the CLI need not import every command's
    modules to map their errors to exit codes."""
    mod = sys.modules.get(module)
    return getattr(mod, name) if mod is not None else _NotRaised


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _apply_global_store(parser, args)
    root = logging.getLogger()
    handler = logging.StreamHandler(sys.stderr)  # this call's stderr; removed on return (see _run)
    handler.setFormatter(logging.Formatter("hdrcap: %(levelname)s: %(message)s"))
    saved_level = root.level
    root.addHandler(handler)
    root.setLevel(logging.INFO if args.verbose else logging.WARNING)
    try:
        return _run(args)
    finally:
        root.removeHandler(handler)
        root.setLevel(saved_level)


def _run(args: argparse.Namespace) -> int:
    """Run the parsed command, mapping user errors to one line on stderr and an exit code.

    ``main`` installs its log handler around this call and takes it off again, so a process that calls
    ``main`` more than once (the tests, an embedding application) never logs to an earlier call's stderr.
    """
    if not args.verbose and args.command != "daemon":
        _quiet_opencv()

    from .phases import recording

    try:
        # the device choice only records the spec; the OpenCL modules (pyopencl and the kernels' modules,
        # about a third of a second to import) are left to the commands that use them, which import them
        # while their input decodes
        if args.cl_device is not None or "merge_cl.context" in sys.modules:
            from merge_cl.context import select_device

            select_device(args.cl_device)
        if args.command == "daemon":  # a long-running service: its stages report in its own logs
            return int(args.func(args))
        with recording():
            return int(args.func(args))
    except _loaded("merge_cl.context", "OpenCLUnavailableError") as exc:
        print(f"hdrcap: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_OPENCL
    except _loaded("capture.camera", "CameraError") as exc:
        print(f"hdrcap: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_CAMERA
    except (UserError, _loaded("capture.frames", "FrameReadError"), _loaded("capture.radiance_io", "RadianceFileError"),
            _loaded("calib.store_records", "StoreError"), ValueError) as exc:
        print(f"hdrcap: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:  # a file the command could not read or write (the commands name most themselves)
        print(f"hdrcap: error: {_os_error_line(exc)}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return EXIT_OK


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
