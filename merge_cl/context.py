"""The one OpenCL context of the process, its queue and its program cache.

Device choice, in order of precedence:

1. an explicit ``select_device(spec)`` call (the CLI's ``--cl-device``);
2. the ``HDRCAP_CL_DEVICE`` environment variable;
3. automatic: PoCL's CPU device when present, else the first device found.

A *spec* is ``"PLATFORM[:DEVICE]"`` where PLATFORM is a platform index or a
case-insensitive substring of the platform name (``"pocl"``, ``"nvidia"``,
``"0"``) and DEVICE a device index within it (default 0).

The context is built once, on first use, and reused for every bracket; each
``.cl`` file is compiled once per process (:func:`program`).
"""

from __future__ import annotations

import os
import re
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyopencl as cl

ENV_DEVICE = "HDRCAP_CL_DEVICE"

_KERNEL_DIR = Path(__file__).resolve().parent


class OpenCLUnavailableError(RuntimeError):
    """No usable OpenCL platform/device (or the requested one does not exist)."""


@dataclass(frozen=True)
class ClRuntime:
    """The process-wide OpenCL objects."""

    context: cl.Context
    queue: cl.CommandQueue
    device: cl.Device

    @property
    def description(self) -> str:
        return f"{self.device.platform.name.strip()} / {self.device.name.strip()}"

    @property
    def is_cpu(self) -> bool:
        return bool(self.device.type & cl.device_type.CPU)


_lock = threading.RLock()
_runtime: ClRuntime | None = None
_requested_spec: str | None = None
_programs: dict[tuple[str, str], cl.Program] = {}


def _platforms() -> list[cl.Platform]:
    try:
        return list(cl.get_platforms())
    except cl.Error as exc:  # ICD loader present but no platform registered
        raise OpenCLUnavailableError(
            "no OpenCL platform found (install the 'pocl-binary-distribution' package, "
            f"or another OpenCL driver): {exc}"
        ) from None


def _pick(spec: str | None) -> cl.Device:
    platforms = _platforms()
    if not platforms:
        raise OpenCLUnavailableError(
            "no OpenCL platform found (install the 'pocl-binary-distribution' package, "
            "or another OpenCL driver)"
        )
    if spec:
        plat_part, _, dev_part = spec.partition(":")
        if plat_part.isdigit():
            idx = int(plat_part)
            if idx >= len(platforms):
                raise OpenCLUnavailableError(
                    f"OpenCL device '{spec}': platform index {idx} out of range "
                    f"({len(platforms)} platform(s))"
                )
            chosen = [platforms[idx]]
        else:
            chosen = [p for p in platforms if plat_part.lower() in p.name.lower()]
            if not chosen:
                names = ", ".join(p.name for p in platforms)
                raise OpenCLUnavailableError(
                    f"OpenCL device '{spec}': no platform matches '{plat_part}' (have: {names})"
                )
        devices = chosen[0].get_devices()
        dev_idx = int(dev_part) if dev_part else 0
        if not dev_part.isdigit() and dev_part:
            raise OpenCLUnavailableError(f"OpenCL device '{spec}': device part must be an index")
        if dev_idx >= len(devices):
            raise OpenCLUnavailableError(
                f"OpenCL device '{spec}': device index {dev_idx} out of range "
                f"({len(devices)} device(s))"
            )
        return devices[dev_idx]
    # automatic: prefer PoCL's CPU device, then any device
    for p in platforms:
        if "portable computing language" in p.name.lower() or "pocl" in p.name.lower():
            devs = p.get_devices()
            if devs:
                return devs[0]
    for p in platforms:
        devs = p.get_devices()
        if devs:
            return devs[0]
    raise OpenCLUnavailableError("OpenCL platforms exist but none has a device")


def select_device(spec: str | None) -> None:
    """Request a device before first use (the CLI's ``--cl-device``).

    Raises :class:`RuntimeError` if the context already exists on another device.
    """
    global _requested_spec
    with _lock:
        if _runtime is not None and spec and spec != _requested_spec:
            raise RuntimeError("the OpenCL context is already built; select the device first")
        _requested_spec = spec


def runtime() -> ClRuntime:
    """The process-wide context, queue and device, built on first call."""
    global _runtime
    with _lock:
        if _runtime is None:
            spec = _requested_spec or os.environ.get(ENV_DEVICE) or None
            device = _pick(spec)
            ctx = cl.Context([device])
            queue = cl.CommandQueue(ctx, properties=cl.command_queue_properties.PROFILING_ENABLE)
            _runtime = ClRuntime(ctx, queue, device)
        return _runtime


_INCLUDE = re.compile(r'^[ \t]*#[ \t]*include[ \t]+"([A-Za-z0-9_]+\.cl)"[ \t]*$', re.M)


def _source(cl_file: str, _seen: frozenset[str] = frozenset()) -> str:
    """The text of ``merge_cl/<cl_file>`` with ``#include "other.cl"`` lines inlined.

    Inlining on the host (instead of the compiler's ``-I``) keeps the whole
    source in the program text, so PoCL's kernel cache, keyed by that text,
    notices a change to an included file.
    """
    if cl_file in _seen:
        raise ValueError(f"merge_cl/{cl_file}: recursive #include")
    text = (_KERNEL_DIR / cl_file).read_text()
    return _INCLUDE.sub(lambda m: _source(m.group(1), _seen | {cl_file}), text)


# Prepended to every program. Clang-based compilers (PoCL, ROCm, Intel) warn on a host without AVX-512 that a
# 512-bit vector argument "changes the ABI" (-Wpsabi): true only across separately compiled units, and the
# kernels' helper functions live in one unit, so the warning says nothing, yet pyopencl turns any build log
# into a Python warning on stderr (which broke the daemon's one-JSON-object-per-line logs on an AVX2 host).
_PRELUDE = "#ifdef __clang__\n#pragma clang diagnostic ignored \"-Wpsabi\"\n#endif\n"


def program(cl_file: str, options: str = "") -> cl.Program:
    """The compiled program of ``merge_cl/<cl_file>``, built once per process."""
    key = (cl_file, options)
    with _lock:
        prg = _programs.get(key)
        if prg is None:
            rt = runtime()
            src = _PRELUDE + _source(cl_file)
            prg = cl.Program(rt.context, src).build(options=options.split() if options else [])
            _programs[key] = prg
        return prg


_thread_kernels = threading.local()


def kernel(cl_file: str, name: str, options: str = "") -> cl.Kernel:
    """A kernel object of ``program(cl_file, options)``, cached per thread.

    Kernel objects carry their arguments, so each thread (e.g. each daemon
    pipeline stage) keeps its own instead of sharing one.
    """
    cache = getattr(_thread_kernels, "cache", None)
    if cache is None:
        cache = _thread_kernels.cache = {}
    key = (cl_file, options, name)
    knl = cache.get(key)
    if knl is None:
        knl = cache[key] = cl.Kernel(program(cl_file, options), name)
    return knl


def in_buffer(a: np.ndarray) -> cl.Buffer:
    """Read-only device view of a frame: zero-copy on CPU devices when the array allows it.

    A read-only or non-contiguous array (e.g. a cached test fixture) cannot
    back a USE_HOST_PTR buffer, so it is copied.
    """
    rt = runtime()
    mf = cl.mem_flags
    if rt.is_cpu and a.flags.c_contiguous and a.flags.writeable:
        return cl.Buffer(rt.context, mf.READ_ONLY | mf.USE_HOST_PTR, hostbuf=a)
    return cl.Buffer(rt.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=np.ascontiguousarray(a))


def out_buffer(host: np.ndarray) -> cl.Buffer:
    """Write-only buffer of ``host``: the host memory itself on CPU devices (zero-copy)."""
    rt = runtime()
    mf = cl.mem_flags
    if rt.is_cpu:
        return cl.Buffer(rt.context, mf.WRITE_ONLY | mf.USE_HOST_PTR, hostbuf=host)
    return cl.Buffer(rt.context, mf.WRITE_ONLY, host.nbytes)


def read_back(buf: cl.Buffer, host: np.ndarray) -> None:
    """Make ``host`` hold the buffer's contents (a map/unmap on CPU devices, else a copy)."""
    rt = runtime()
    if rt.is_cpu:
        mapped, mevt = cl.enqueue_map_buffer(rt.queue, buf, cl.map_flags.READ, 0, host.shape, host.dtype)
        mevt.wait()
        mapped.base.release()
    else:
        cl.enqueue_copy(rt.queue, host, buf).wait()
