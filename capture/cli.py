"""The ``hdrcap`` command line: parse, call, print.

Each subcommand lives in :mod:`capture.commands` (``register`` adds its
parser, ``run`` does the work). Exit codes (:mod:`capture.errors`): 0 success;
1 an unexpected internal failure; 2 bad input or configuration (a one-line
message, no traceback); 3 a camera that cannot be opened; 4 no usable OpenCL
device.
"""

from __future__ import annotations

import argparse
import logging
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


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="hdrcap: %(levelname)s: %(message)s")

    from merge_cl.context import OpenCLUnavailableError, select_device

    from .camera import CameraError
    from .frames import FrameReadError
    from .radiance_io import RadianceFileError
    from calib.store import StoreError

    try:
        select_device(args.cl_device)
        return int(args.func(args))
    except OpenCLUnavailableError as exc:
        print(f"hdrcap: error: {exc}", file=sys.stderr)
        return EXIT_OPENCL
    except CameraError as exc:
        print(f"hdrcap: error: {exc}", file=sys.stderr)
        return EXIT_CAMERA
    except (UserError, FrameReadError, RadianceFileError, StoreError, ValueError) as exc:
        print(f"hdrcap: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        return EXIT_OK


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
