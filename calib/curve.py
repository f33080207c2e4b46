"""Inverse camera response curves: the value type, validation and file I/O.

An *inverse response* maps an 8-bit code ``z`` to the relative exposure
``X = E * dt`` that produced it, i.e. ``exp(g(z))`` in the notation of
Debevec & Malik 1997, "Recovering High Dynamic Range Radiance Maps from
Photographs", SIGGRAPH.  The absolute scale of ``g`` is unknowable from a
bracket alone (the paper fixes it with ``g(Z_mid) = 0``), so every curve in
this package is normalised **per channel** so that ``inverse[c, 128] == 1.0``.
Consequence: a neutral patch that reads code 128 in all channels maps to equal
relative radiance in all channels; any white balance beyond that is the merge
stage's business.

Layout is always ``(3, 256)`` float64, channel-major, **RGB** order.

Files
-----
* CSV with header ``code,r,g,b`` and 256 rows ``z, inv_r(z), inv_g(z),
  inv_b(z)`` for ``z = 0..255`` (written with Python's shortest round-trip
  ``repr``, so a save/load round trip is bit-exact).
* ``.npy`` of shape ``(3, 256)`` (RGB, this package's layout, what
  :func:`save_curve` writes for a ``.npy`` name) or ``(256, 1, 3)`` (OpenCV's
  ``CalibrateDebevec`` output, **BGR** channel order; converted to RGB on
  load); real numbers only.

Loaded curves are re-normalised at code 128 (a no-op for curves this package
wrote).
"""

from __future__ import annotations

import csv
import io
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

N_CODES = 256
N_CHANNELS = 3
NORM_CODE = 128
CSV_HEADER = ("code", "r", "g", "b")

__all__ = [
    "NORM_CODE",
    "ResponseCurve",
    "MAX_CODE_STEP",
    "atomic_write_bytes",
    "bound_extrapolation",
    "curve_csv_text",
    "curve_npy_bytes",
    "load_curve",
    "measured_codes",
    "normalise_inverse",
    "save_curve",
    "validate_inverse_response",
]


def validate_inverse_response(arr: Any) -> NDArray[np.float64]:
    """Check an inverse response array and return it as a float64 copy.

    Requirements: shape ``(3, 256)``, all finite, all ``> 0`` and
    non-decreasing along the code axis in every channel (an inverse response
    is monotone by construction: Debevec & Malik 1997, sec. 2.1).

    Raises ``ValueError`` with a one-line message naming the first violation.
    """
    a = np.array(arr, dtype=np.float64, copy=True)
    if a.shape != (N_CHANNELS, N_CODES):
        raise ValueError(
            f"inverse response must have shape (3, 256), got {a.shape}"
        )
    bad = ~np.isfinite(a)
    if bad.any():
        c, z = np.argwhere(bad)[0]
        raise ValueError(
            f"inverse response is not finite at channel {c}, code {z} ({a[c, z]})"
        )
    if (a <= 0).any():
        c, z = np.argwhere(a <= 0)[0]
        raise ValueError(
            f"inverse response must be > 0, got {a[c, z]} at channel {c}, code {z}"
        )
    drops = np.diff(a, axis=1) < 0
    if drops.any():
        c, z = np.argwhere(drops)[0]
        raise ValueError(
            f"inverse response must be non-decreasing, channel {c} drops from "
            f"{a[c, z]:.6g} at code {z} to {a[c, z + 1]:.6g} at code {z + 1}"
        )
    return a


def normalise_inverse(arr: NDArray[np.float64]) -> NDArray[np.float64]:
    """Divide each channel by its value at code 128 (``inverse[c, 128] == 1``)."""
    a = np.asarray(arr, dtype=np.float64)
    return a / a[:, NORM_CODE : NORM_CODE + 1]


@dataclass(frozen=True, eq=False)
class ResponseCurve:
    """A recovered (or loaded) inverse camera response.

    Attributes
    ----------
    inverse:
        ``(3, 256)`` float64, RGB, relative exposure per code, ``> 0``,
        non-decreasing (strictly increasing when produced by
        :func:`calib.debevec.calibrate_debevec`), ``inverse[c, 128] == 1``.
    method:
        How it was obtained, e.g. ``"debevec-malik-1997/grossberg-nayar"`` or
        ``"file:csv"``.
    residual:
        RMS of the weighted data term of the fit, in natural-log units
        (``nan`` for loaded curves).
    unconstrained:
        ``(3, 256)`` bool: True where no uncensored sample pinned the code
        (its value came from smoothness interpolation or extrapolation).
    summary:
        Facts about the input: number of frames, exposure times, samples,
        image size.
    params:
        Fit parameters (smoothness, weights floor, ...), or the source path.
    """

    inverse: NDArray[np.float64]
    method: str
    residual: float
    unconstrained: NDArray[np.bool_]
    summary: dict[str, Any] = field(default_factory=dict)
    params: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        inv = validate_inverse_response(self.inverse)
        mask = np.asarray(self.unconstrained, dtype=bool)
        if mask.shape != (N_CHANNELS, N_CODES):
            raise ValueError(
                f"unconstrained mask must have shape (3, 256), got {mask.shape}"
            )
        inv.setflags(write=False)
        mask = mask.copy()
        mask.setflags(write=False)
        object.__setattr__(self, "inverse", inv)
        object.__setattr__(self, "unconstrained", mask)
        self.measured  # noqa: B018 - a malformed recorded range is refused here, not at first use

    @property
    def log_inverse(self) -> NDArray[np.float64]:
        """``g(z) = ln inverse(z)``, shape ``(3, 256)``, ``g[:, 128] == 0``."""
        return np.log(self.inverse)

    @property
    def measured(self) -> NDArray[np.int64]:
        """``(3, 2)`` lowest and highest code per channel that the samples measured.

        Recorded by :func:`bound_extrapolation` as ``summary["measured_codes"]``;
        a curve without it (a file, an older record) is measured from its first
        to its last constrained code (all 256 codes when nothing is flagged).
        Codes outside it are extrapolated: the merge treats them like clipped codes.
        """
        rec = self.summary.get("measured_codes")
        if rec is not None:
            a = np.asarray(rec)
            if (a.shape == (N_CHANNELS, 2) and a.dtype.kind in "iu" and np.all(a >= 0)
                    and np.all(a < N_CODES) and np.all(a[:, 0] <= a[:, 1])):
                return a.astype(np.int64)
            raise ValueError(f"summary.measured_codes must be 3 pairs of codes lo <= hi in 0..255, got {rec!r}")
        out = np.empty((N_CHANNELS, 2), dtype=np.int64)
        for c in range(N_CHANNELS):
            idx = np.flatnonzero(~self.unconstrained[c])
            out[c] = (idx[0], idx[-1]) if idx.size else (0, N_CODES - 1)
        return out


#: Largest step of ``ln g`` between neighbouring codes that still measures exposure: one stop. A code
#: whose neighbour lies more than a factor 2 away quantises the exposure to worse than ±1/2 stop (a
#: linear 8-bit sensor's steepest genuine step, code 1 to 2, is exactly this); steeper steps at the
#: ends of a fit come from samples piled on a floor or a clip level (a film scan's base fog), not from
#: a response.
MAX_CODE_STEP = float(np.log(2.0))


def measured_codes(log_inverse: NDArray[np.float64], constrained: NDArray[np.bool_],
                   max_step: float = MAX_CODE_STEP) -> NDArray[np.int64]:
    """``(3, 2)`` measured code range per channel: the constrained codes around the middle code 128 up to
    the first step of ``ln g`` (from the middle outwards) that exceeds ``max_step`` (ln units)."""
    g = np.asarray(log_inverse, dtype=np.float64)
    out = np.empty((g.shape[0], 2), dtype=np.int64)
    for c in range(g.shape[0]):
        idx = np.flatnonzero(constrained[c])
        lo, hi = (int(idx[0]), int(idx[-1])) if idx.size else (0, N_CODES - 1)
        mid = min(max(NORM_CODE, lo), hi)
        steep = np.flatnonzero(np.diff(g[c]) > max_step)  # step z -> z + 1
        below, above = steep[steep < mid], steep[steep >= mid]
        if below.size:
            lo = max(lo, int(below[-1]) + 1)
        if above.size:
            hi = min(hi, int(above[0]))
        out[c] = lo, hi
    return out


def bound_extrapolation(curve: ResponseCurve, max_step: float = MAX_CODE_STEP) -> ResponseCurve:
    """The curve with its ends outside the measured range bounded by what the samples support.

    Below the lowest measured code ``lo`` (:func:`measured_codes`) the solver's
    extrapolation is kept where it falls no faster than a linear sensor's toe
    from there, ``ln g(z) >= ln g(lo) + ln((z + 1) / (lo + 1))`` (exposure
    proportional to the code: the steepest toe whose codes still measure
    exposure), and clipped to that bound where it falls faster; above the
    highest measured code ``hi`` the same bound, mirrored:
    ``ln g(z) <= ln g(hi) + ln((256 - hi) / (256 - z))``. An extrapolation from
    codes piled on a floor otherwise runs off: Debevec & Malik's solve of film
    scans with a base-fog floor puts the codes below it far below any exposure
    the frames measured. The codes outside the range are flagged ``unconstrained``
    and the range is recorded as ``summary["measured_codes"]``
    (:attr:`ResponseCurve.measured`); the result is renormalised at code 128 and
    stays strictly increasing (the maximum / minimum of two increasing curves).
    """
    g = np.log(curve.inverse)
    rng = measured_codes(g, ~curve.unconstrained, max_step)
    unc = curve.unconstrained.copy()
    z = np.arange(N_CODES, dtype=np.float64)
    for c in range(N_CHANNELS):
        lo, hi = (int(v) for v in rng[c])
        g[c, :lo] = np.maximum(g[c, :lo], g[c, lo] + np.log((z[:lo] + 1.0) / (lo + 1.0)))
        g[c, hi + 1 :] = np.minimum(g[c, hi + 1 :], g[c, hi] + np.log((N_CODES - hi) / (N_CODES - z[hi + 1 :])))
        unc[c, :lo] = True
        unc[c, hi + 1 :] = True
    g -= g[:, NORM_CODE : NORM_CODE + 1]
    summary = dict(curve.summary, measured_codes=rng.tolist())
    return ResponseCurve(inverse=np.exp(g), method=curve.method, residual=curve.residual,
                         unconstrained=unc, summary=summary, params=dict(curve.params))


def _read_umask() -> int:
    # read once at import: os.umask is process-wide, so toggling it later could race other threads
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_UMASK = _read_umask()


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temp file in the same directory + ``os.replace``.

    ``path`` either keeps its old content or gets all of ``data``; on any error the temp file is
    removed and the error (``OSError`` for the file system's) propagates. The file gets the
    permissions a plain ``open()`` would give (0666 less the umask), not ``mkstemp``'s owner-only 0600.
    """
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        os.fchmod(fd, 0o666 & ~_UMASK)
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def curve_csv_text(curve: ResponseCurve) -> str:
    """The CSV form: header ``code,r,g,b`` and 256 rows, shortest round-trip ``repr`` (bit-exact)."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(CSV_HEADER)
    inv = curve.inverse
    for z in range(N_CODES):
        w.writerow([z] + [repr(float(inv[c, z])) for c in range(N_CHANNELS)])
    return buf.getvalue()


def curve_npy_bytes(curve: ResponseCurve) -> bytes:
    """The ``.npy`` form: ``(3, 256)`` float64 RGB, this package's layout (bit-exact round trip)."""
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(curve.inverse, dtype=np.float64), allow_pickle=False)
    return buf.getvalue()


def save_curve(curve: ResponseCurve, path: str | os.PathLike[str]) -> None:
    """Save ``curve.inverse`` atomically: ``.npy`` → ``(3, 256)`` float64 RGB, any other name → CSV ``code,r,g,b``.

    Only the curve itself is stored; ``method``/``residual``/``summary`` are not.
    """
    p = Path(path)
    if p.suffix.lower() == ".npy":
        atomic_write_bytes(p, curve_npy_bytes(curve))
    else:
        atomic_write_bytes(p, curve_csv_text(curve).encode("utf-8"))


def _read_csv(p: Path) -> NDArray[np.float64]:
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{p}: cannot read curve file: {exc}") from exc
    try:
        rows = [r for r in csv.reader(io.StringIO(text)) if r and any(x.strip() for x in r)]
    except csv.Error as exc:
        raise ValueError(f"{p}: not a CSV curve file ({exc})") from None
    if not rows:
        raise ValueError(f"{p}: empty curve file, expected header 'code,r,g,b'")
    header = tuple(x.strip().lower() for x in rows[0])
    if header != CSV_HEADER:
        raise ValueError(f"{p}: header must be 'code,r,g,b', got {','.join(rows[0])!r}")
    body = rows[1:]
    if len(body) != N_CODES:
        raise ValueError(f"{p}: expected 256 data rows (codes 0..255), got {len(body)}")
    out = np.empty((N_CHANNELS, N_CODES), dtype=np.float64)
    for z, row in enumerate(body):
        line = z + 2
        if len(row) != 4:
            raise ValueError(f"{p}: line {line}: expected 4 fields, got {len(row)}")
        try:
            code = int(row[0])
            vals = [float(x) for x in row[1:]]
        except ValueError as exc:
            raise ValueError(f"{p}: line {line}: not a number ({exc})") from exc
        if code != z:
            raise ValueError(f"{p}: line {line}: expected code {z}, got {code}")
        out[:, z] = vals
    return out


def _read_npy(p: Path) -> NDArray[np.float64]:
    """The ``.npy`` array as ``(3, 256)`` float64 RGB; every failure is a ``ValueError`` naming ``p``.

    ``np.load`` fails in many ways on a bad file (``EOFError`` on an empty one, ``BadZipFile`` on a
    broken zip, ``tokenize.TokenError`` on a truncated header, an ``NpzFile`` instead of an array for
    an ``.npz`` saved as ``.npy``), so any exception it raises is this file's error; and a string or
    complex array would convert (or silently drop its imaginary part): only real numbers are read.
    """
    try:
        a = np.load(p, allow_pickle=False)
    except Exception as exc:  # noqa: BLE001 - whatever numpy's parser raises, the file is unreadable
        raise ValueError(f"{p}: cannot read .npy curve: {str(exc) or type(exc).__name__}") from None
    if not isinstance(a, np.ndarray):
        if hasattr(a, "close"):
            a.close()
        raise ValueError(f"{p}: is an .npz archive, not a .npy array (save the curve with numpy.save)")
    if a.dtype.kind not in "iuf":
        raise ValueError(f"{p}: .npy curve must hold real numbers, got dtype {a.dtype}")
    if a.shape == (N_CHANNELS, N_CODES):
        return np.asarray(a, dtype=np.float64)
    if a.shape == (N_CODES, 1, N_CHANNELS):
        # OpenCV CalibrateDebevec/Robertson layout: (256, 1, 3), BGR.
        return np.asarray(a[:, 0, ::-1].T, dtype=np.float64)
    raise ValueError(
        f"{p}: .npy curve must have shape (3, 256) RGB or (256, 1, 3) OpenCV BGR, "
        f"got {a.shape}"
    )


def load_curve(path: str | os.PathLike[str]) -> ResponseCurve:
    """Load a curve from CSV (``code,r,g,b``) or ``.npy`` ((3,256) RGB or OpenCV (256,1,3) BGR).

    The result is validated (:func:`validate_inverse_response`) and normalised
    so that code 128 is 1.0 per channel.  ``method`` is ``"file:csv"`` or
    ``"file:npy"``, ``residual`` is ``nan``, the unconstrained mask is all
    False (the file carries no such information).  Every failure (missing,
    unreadable, empty, malformed, wrong type or shape, not a valid curve) is a
    one-line ``ValueError`` naming the file.
    """
    p = Path(path)
    suffix = p.suffix.lower()
    if suffix == ".csv":
        raw = _read_csv(p)
    elif suffix == ".npy":
        raw = _read_npy(p)
    else:
        raise ValueError(f"{p}: unsupported curve file type {suffix!r} (use .csv or .npy)")
    try:
        inv = validate_inverse_response(raw)
    except ValueError as exc:
        raise ValueError(f"{p}: {exc}") from None
    return ResponseCurve(
        inverse=normalise_inverse(inv),
        method=f"file:{suffix[1:]}",
        residual=float("nan"),
        unconstrained=np.zeros((N_CHANNELS, N_CODES), dtype=bool),
        summary={"source": str(p)},
        params={},
    )
