"""The ``hdrcap`` command line: parse, call, print.

Each subcommand lives in :mod:`capture.commands` (``register`` adds its
parser, ``run`` does the work). Exit codes (:mod:`capture.errors`): 0 success;
1 an unexpected internal failure; 2 bad input or configuration (a one-line
message, no traceback); 3 a camera that cannot be opened; 4 no usable OpenCL
device. A message names the file, frame or option concerned; OpenCV's own log lines are kept off
stderr unless ``-v`` is given (the daemon keeps them).
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from collections.abc import Sequence

from .commands import align, calibrate, calibrate_absolute, calibrate_flat, cameras, curves, daemon, merge, tonemap
from .errors import EXIT_CAMERA, EXIT_INTERNAL, EXIT_OK, EXIT_OPENCL, EXIT_USAGE, UserError

__all__ = ["main", "build_parser", "EXIT_OK", "EXIT_USAGE", "EXIT_CAMERA", "EXIT_OPENCL", "EXIT_INTERNAL"]

# Subcommand modules, in the order `hdrcap --help` lists them.
COMMANDS = [merge, align, daemon, tonemap, cameras, calibrate, curves, calibrate_flat, calibrate_absolute]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="hdrcap", description="Exposure brackets to calibrated HDR radiance maps.")
    p.add_argument("--cl-device", metavar="SPEC",
                   help="OpenCL device: PLATFORM[:DEVICE], platform index or name substring "
                        "(default: $HDRCAP_CL_DEVICE, else PoCL's CPU device)")
    p.add_argument("-v", "--verbose", action="store_true", help="log progress to stderr")
    sub = p.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.register(sub)
    return p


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


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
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

    from merge_cl.context import OpenCLUnavailableError, select_device

    from .camera import CameraError
    from .frames import FrameReadError
    from .radiance_io import RadianceFileError
    from calib.store import StoreError

    from .phases import recording

    try:
        select_device(args.cl_device)
        if args.command == "daemon":  # a long-running service: its stages report in its own logs
            return int(args.func(args))
        with recording():
            return int(args.func(args))
    except OpenCLUnavailableError as exc:
        print(f"hdrcap: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_OPENCL
    except CameraError as exc:
        print(f"hdrcap: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_CAMERA
    except (UserError, FrameReadError, RadianceFileError, StoreError, ValueError) as exc:
        print(f"hdrcap: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:  # a file the command could not read or write (the commands name most themselves)
        print(f"hdrcap: error: {_os_error_line(exc)}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return EXIT_OK


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
