"""`hdrcap cameras`: list the cameras hdrcap can open here (simulated, USB PTP, V4L2)."""

from __future__ import annotations

import argparse

from ..errors import EXIT_OK


def list_cameras() -> list[str]:
    """One line per camera or per empty category; says plainly when none is present."""
    lines = ["sim://?scene=window   simulated camera (hdrcap SimCam; scenes window, sky, lamp, checker)"]
    from ..cameras.ptp.errors import PTPError
    from ..cameras.ptp.usb import device_node, find_ptp_devices

    try:
        devices = find_ptp_devices()
        if devices:
            for d in devices:
                lines.append(f"ptp-usb://{d.idVendor:04x}:{d.idProduct:04x}   USB PTP camera at {device_node(d)}")
        else:
            lines.append("ptp-usb://   no USB PTP camera connected")
    except PTPError as exc:
        lines.append(f"ptp-usb://   cannot list USB devices: {exc}")
    from ..cameras.v4l2 import list_video_devices

    videos = list_video_devices()
    lines += [f"v4l2://{v}   V4L2 video device" for v in videos] or ["v4l2://   no V4L2 video device (/dev/video*)"]
    lines.append("ptpip://HOST[:PORT]   PTP/IP cameras are not discovered; give the camera's address")
    return lines


def run(args: argparse.Namespace) -> int:
    for line in list_cameras():
        print(line)
    return EXIT_OK


def register(sub: argparse._SubParsersAction) -> None:
    c = sub.add_parser("cameras", help="list the simulated, USB PTP and V4L2 cameras present")
    c.set_defaults(func=run)
