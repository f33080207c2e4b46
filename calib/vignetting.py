"""Vignetting (flat-field) calibration from frames of a uniform target; pure numpy/scipy.

A lens passes less light away from its axis (natural cos⁴ falloff, mechanical
vignetting, pixel vignetting), so a uniform target images as V(x, y)·L with
the gain V ≤ 1.  Calibration (the flat-field method of e.g. Goldman & Chen,
"Vignette and exposure calibration and compensation", ICCV 2005, and
Kim & Pollefeys, PAMI 2008, reduced to the case of a known-uniform target):

1. each linear frame (radiance or linear sensor values) is divided by its own
   mean, so frames of different exposures can be averaged, and the frames are
   averaged (noise falls as 1/√n);
2. low-pass: the average is block-averaged onto a coarse grid
   (``cv2.resize`` with ``INTER_AREA``, area-weighted means);
3. a compact model is fitted:

   * ``"radial"``: one achromatic even polynomial about a fitted optical
     centre, V(r) = 1 + a₁ρ² + a₂ρ⁴ + a₃ρ⁶, ρ = r / (half-diagonal), fitted
     with the centre (cx, cy) and an overall level by nonlinear least squares
     (``scipy.optimize.least_squares``) to the channel mean of the grid, and
     normalised to 1 on the optical centre;
   * ``"map"``: the per-channel grid itself (captures colour shading and
     non-radial falloff), normalised to its maximum per channel; on use it is
     interpolated bilinearly to full resolution and extrapolated linearly
     beyond the outermost cell centres (``scipy.interpolate.interp1d`` applied
     separably: V = A_y · G · A_xᵀ).

**Positive gain over the whole frame.**  A gain V ≤ 0 anywhere makes the
correction meaningless (division by ≤ 0: negative or exploding radiance), and
it is what an even polynomial fitted to a flat field that leaves the corners
out (clipped, masked) can extrapolate to: a strong cos⁴ falloff fitted on
ρ < 0.85 reached V = −0.025 at the corners.  Physically V is positive (and
non-increasing in ρ for the radial model).  So every model is checked over the
full image — the radial polynomial exactly over the ρ range of the frame
(its minimum over ρ² is at an end or a root of the derivative), the map at
the knots of its piecewise-bilinear interpolation, which hold its extremes —
in :class:`VignettingModel` itself, and :func:`calibrate_vignetting` refuses
a fit that fails, saying which ρ is not constrained, rather than clamping.

Choices where the issue is silent: ``kind="auto"`` takes the map from
:data:`MAP_MIN_FRAMES` frames on (the map has ~100× more free parameters, so
with few frames the 4-parameter polynomial is the better estimator), else the
polynomial; the map grid has :data:`GRID_COLUMNS` columns and rows in
proportion to the aspect; pixels clipped in any frame (the caller passes a
``valid`` mask) are excluded from both models.  Applying the model divides
radiance by V (:func:`correct_vignetting`): the optical centre keeps its value,
the periphery is lifted.  A model applies only to images of the size it was
calibrated at.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

__all__ = [
    "GRID_COLUMNS",
    "KINDS",
    "MAP_MIN_FRAMES",
    "VignettingModel",
    "calibrate_vignetting",
    "correct_vignetting",
    "fit_radial",
    "map_min_gain",
    "radial_min_gain",
]

KINDS = ("auto", "radial", "map")
#: ``kind="auto"`` uses the gain map from this many frames on, else the radial polynomial.
MAP_MIN_FRAMES = 4
#: Columns of the gain-map grid (rows follow the aspect ratio).
GRID_COLUMNS = 32
#: The radial fit runs on a grid about this many cells wide (low-pass and speed).
_FIT_COLUMNS = 64
_N_COEFFS = 3


@dataclass(frozen=True)
class VignettingModel:
    """A fitted vignetting gain V(x, y) ≤ 1 for ``width``×``height`` images.

    ``kind`` is ``"radial"`` (``centre`` in pixels, ``coeffs`` a₁…a₃ of
    1 + Σ aₖ ρ²ᵏ with ρ = r / ``half_diagonal``) or ``"map"`` (``grid``
    3×gh×gw, per-channel gain at the cell centres).  ``residual`` is the RMS
    relative misfit of the model to the low-passed calibration average.
    """

    kind: str
    width: int
    height: int
    centre: tuple[float, float]
    coeffs: tuple[float, ...]
    grid: np.ndarray | None = None
    n_frames: int = 0
    residual: float = float("nan")
    info: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.kind not in ("radial", "map"):
            raise ValueError(f"vignetting model: kind must be 'radial' or 'map', got {self.kind!r}")
        if self.width < 2 or self.height < 2:
            raise ValueError(f"vignetting model: size {self.width}x{self.height} is too small")
        if self.kind == "radial":
            if len(self.coeffs) != _N_COEFFS:
                raise ValueError(f"vignetting model: radial needs {_N_COEFFS} coefficients, got {len(self.coeffs)}")
            if not all(math.isfinite(v) for v in (*self.centre, *self.coeffs)):
                raise ValueError("vignetting model: radial centre and coefficients must be finite")
            vmin, rho = radial_min_gain(self.centre, self.coeffs, self.width, self.height)
            if not vmin > 0:
                raise ValueError(f"vignetting model: radial gain reaches {vmin:.3g} <= 0 at rho={rho:.3f} "
                                 f"inside the {self.width}x{self.height} frame")
        if self.kind == "map":
            g = None if self.grid is None else np.asarray(self.grid)
            if g is None or g.ndim != 3 or g.shape[0] != 3 or min(g.shape[1:]) < 2:
                raise ValueError("vignetting model: map needs a 3×gh×gw grid (gh, gw >= 2)")
            if not np.all(np.isfinite(g)) or np.any(g <= 0):
                raise ValueError("vignetting model: map gains must be finite and > 0")
            vmin, x, y = map_min_gain(g, self.width, self.height)
            if not vmin > 0:
                raise ValueError(f"vignetting model: map gain extrapolates to {vmin:.3g} <= 0 at pixel "
                                 f"({x:.0f}, {y:.0f}) of the {self.width}x{self.height} frame")

    @property
    def half_diagonal(self) -> float:
        return 0.5 * math.hypot(self.width - 1, self.height - 1)

    def gain(self) -> np.ndarray:
        """V at every pixel: H×W×3 float32 (the radial model repeats one plane over the channels)."""
        return np.ascontiguousarray(np.broadcast_to(self._gain_planes(), (self.height, self.width, 3)))

    def _gain_planes(self) -> np.ndarray:
        """H×W×1 (radial) or H×W×3 (map) float32, broadcastable against an image."""
        if self.kind == "radial":
            return _poly_gain(self.centre, self.coeffs, self.width, self.height)
        grid = np.asarray(self.grid, dtype=np.float64)
        _, gh, gw = grid.shape
        ay = _interp_matrix(self.height, gh)  # H×gh
        ax = _interp_matrix(self.width, gw)  # W×gw
        ay32 = ay.astype(np.float32)
        out = np.empty((self.height, self.width, 3), dtype=np.float32)
        for c in range(3):  # float32 GEMMs, one H×W plane at a time
            out[..., c] = ay32 @ (grid[c] @ ax.T).astype(np.float32)
        return out

    # -- records (calib.store) ---------------------------------------------
    def to_record(self) -> tuple[dict[str, Any], bytes]:
        """(JSON-able parameters, little-endian float64 grid bytes or b"") for the calibration store."""
        params = {"kind": self.kind, "width": self.width, "height": self.height,
                  "centre": [float(c) for c in self.centre], "coeffs": [float(a) for a in self.coeffs],
                  "n_frames": int(self.n_frames),
                  "residual": None if not math.isfinite(self.residual) else float(self.residual),
                  "info": self.info}
        if self.grid is None:
            return params, b""
        params["grid_shape"] = list(np.asarray(self.grid).shape)
        return params, np.ascontiguousarray(self.grid, dtype="<f8").tobytes()

    @classmethod
    def from_record(cls, params: Mapping[str, Any], data: bytes) -> "VignettingModel":
        """Inverse of :meth:`to_record`; ValueError naming the field on malformed input."""
        try:
            grid = None
            if params.get("grid_shape") is not None:
                grid = np.frombuffer(data, dtype="<f8").reshape([int(n) for n in params["grid_shape"]]).copy()
            residual = params.get("residual")
            return cls(kind=str(params["kind"]), width=int(params["width"]), height=int(params["height"]),
                       centre=(float(params["centre"][0]), float(params["centre"][1])),
                       coeffs=tuple(float(a) for a in params["coeffs"]), grid=grid,
                       n_frames=int(params.get("n_frames", 0)),
                       residual=float("nan") if residual is None else float(residual),
                       info=dict(params.get("info") or {}))
        except (KeyError, TypeError, IndexError) as exc:
            raise ValueError(f"vignetting record: missing or malformed field {exc}") from None

    def describe(self) -> str:
        """One line for logs and the CLI."""
        if self.kind == "radial":
            a = ", ".join(f"{c:+.4f}" for c in self.coeffs)
            return (f"radial, centre ({self.centre[0]:.1f}, {self.centre[1]:.1f}) px, a = [{a}], "
                    f"corner gain {self.corner_gain():.3f}, residual {self.residual:.2%}")
        g = np.asarray(self.grid)
        return (f"map {g.shape[2]}×{g.shape[1]} per channel, min gain {float(g.min()):.3f}, "
                f"residual {self.residual:.2%}")

    def corner_gain(self) -> float:
        """Smallest gain at the four image corners (mean over channels)."""
        v = self.gain().mean(axis=2)
        return float(min(v[0, 0], v[0, -1], v[-1, 0], v[-1, -1]))


def _poly(rho2: np.ndarray, coeffs: Sequence[float]) -> np.ndarray:
    out = np.zeros_like(rho2)  # Horner: ((a₃ρ² + a₂)ρ² + a₁)ρ² + 1
    for a in reversed(list(coeffs)):
        out += a
        out *= rho2
    out += 1
    return out


def _cell_centres(n: int, cells: int) -> np.ndarray:
    """Pixel coordinates of the cell centres of an n-pixel axis (cv2 INTER_AREA / pixel-centre convention)."""
    return (np.arange(cells) + 0.5) * (n / cells) - 0.5


def _interp_matrix(n: int, cells: int, at: np.ndarray | None = None) -> np.ndarray:
    """len(at)×cells weights that interpolate values at the cell centres of an n-pixel axis at the
    coordinates ``at`` (default every pixel 0..n-1); linear, extrapolated beyond the outermost centres."""
    from scipy.interpolate import interp1d  # on use (see fit_radial)

    f = interp1d(_cell_centres(n, cells), np.eye(cells), kind="linear", axis=0, fill_value="extrapolate",
                 assume_sorted=True)
    return f(np.arange(n, dtype=np.float64) if at is None else np.asarray(at, dtype=np.float64))


def _rho2_range(centre: tuple[float, float], width: int, height: int) -> tuple[float, float]:
    """Smallest and largest ρ² = r² / half-diagonal² over the pixel rectangle [0, W-1]×[0, H-1]."""
    cx, cy = centre
    hd2 = (0.5 * math.hypot(width - 1, height - 1)) ** 2
    near_x, near_y = cx - min(max(cx, 0.0), width - 1.0), cy - min(max(cy, 0.0), height - 1.0)
    far_x, far_y = max(abs(cx), abs(width - 1.0 - cx)), max(abs(cy), abs(height - 1.0 - cy))
    return (near_x**2 + near_y**2) / hd2, (far_x**2 + far_y**2) / hd2


def radial_min_gain(centre: tuple[float, float], coeffs: Sequence[float], width: int,
                    height: int) -> tuple[float, float]:
    """Exact minimum of V = 1 + Σ aₖ ρ²ᵏ over the frame, and the ρ where it is reached.

    V is a cubic in u = ρ² on the frame's range [u₀, u₁] (:func:`_rho2_range`), so its minimum is at
    an end or at a real root of dV/du = a₁ + 2a₂u + 3a₃u² inside the range.
    """
    u0, u1 = _rho2_range(centre, width, height)
    a = [float(c) for c in coeffs]
    crit = np.roots([3.0 * a[2], 2.0 * a[1], a[0]]) if any(a[1:]) else np.empty(0)
    crit = crit[np.isreal(crit)].real if crit.size else crit
    u = np.concatenate(([u0, u1], crit[(crit > u0) & (crit < u1)]))
    v = _poly(u, a)
    k = int(np.argmin(v))
    return float(v[k]), float(math.sqrt(u[k]))


def map_min_gain(grid: np.ndarray, width: int, height: int) -> tuple[float, float, float]:
    """Minimum of the map's interpolated gain over the frame, and the pixel (x, y) where it is reached.

    The separable linear interpolation/extrapolation is bilinear between neighbouring knots (the cell
    centres and the frame edges 0 and n-1), so its extremes over the frame rectangle lie on those knots
    (no pixel reads lower).
    """
    g = np.asarray(grid, dtype=np.float64)
    _, gh, gw = g.shape

    def knots(n: int, cells: int) -> np.ndarray:
        c = _cell_centres(n, cells)
        return np.unique(np.concatenate(([0.0, n - 1.0], c[(c > 0) & (c < n - 1)])))

    kx, ky = knots(width, gw), knots(height, gh)
    ax, ay = _interp_matrix(width, gw, kx), _interp_matrix(height, gh, ky)
    vals = np.stack([ay @ g[c] @ ax.T for c in range(g.shape[0])])  # 3×len(ky)×len(kx)
    _, iy, ix = np.unravel_index(int(np.argmin(vals)), vals.shape)
    return float(vals.min()), float(kx[ix]), float(ky[iy])


def _grid_shape(width: int, height: int, columns: int) -> tuple[int, int]:
    gw = max(2, min(columns, width))
    gh = max(2, min(height, round(columns * height / width)))
    return gh, gw


def _block_mean(img: np.ndarray, weight: np.ndarray, gh: int, gw: int) -> tuple[np.ndarray, np.ndarray]:
    """Weighted area means of an H×W×C image onto gh×gw cells, and the cells' valid weight."""
    w = weight.astype(np.float32)
    num = cv2.resize(np.ascontiguousarray(img * w[..., None], dtype=np.float32), (gw, gh), interpolation=cv2.INTER_AREA)
    den = cv2.resize(w, (gw, gh), interpolation=cv2.INTER_AREA)
    if num.ndim == 2:
        num = num[..., None]
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = num.astype(np.float64) / den[..., None]
    return mean, den.astype(np.float64)


def _average_frames(frames: Sequence[np.ndarray], valid: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    if len(frames) < 1:
        raise ValueError("vignetting calibration needs at least one frame of a uniform target")
    shape = np.asarray(frames[0]).shape
    if len(shape) != 3 or shape[2] != 3:
        raise ValueError(f"frame 0: expected an H×W×3 linear image, got shape {shape}")
    ok = np.ones(shape[:2], dtype=bool) if valid is None else np.asarray(valid, dtype=bool)
    if ok.shape != shape[:2]:
        raise ValueError(f"valid mask has shape {ok.shape}, frames are {shape[1]}x{shape[0]}")
    acc = np.zeros(shape, dtype=np.float64)
    for k, f in enumerate(frames):
        a = np.asarray(f, dtype=np.float64)
        if a.shape != shape:
            raise ValueError(f"frame {k}: size {a.shape[1]}x{a.shape[0]} differs from frame 0's {shape[1]}x{shape[0]}")
        if not np.all(np.isfinite(a)):
            raise ValueError(f"frame {k}: contains non-finite values")
        level = a[ok].mean(axis=0) if ok.any() else np.zeros(3)
        if not np.all(level > 0):
            raise ValueError(f"frame {k}: mean level is not positive in every channel (dark or empty frame)")
        acc += a / level
    if np.count_nonzero(ok) < 0.5 * ok.size:
        raise ValueError(f"only {np.count_nonzero(ok) / ok.size:.0%} of the pixels are usable (clipped or dark)")
    return acc / len(frames), ok


def fit_radial(grid: np.ndarray, weight: np.ndarray, width: int, height: int) -> tuple[tuple[float, float], tuple[float, ...], float]:
    """Fit V(r) (even polynomial, centre free) to an achromatic gh×gw grid of cell means.

    Returns (centre px, coefficients a₁…a₃, RMS relative residual).  Cells with
    zero ``weight`` are ignored.  The polynomial is normalised to 1 on the centre.
    """
    gh, gw = grid.shape
    xs = (np.arange(gw) + 0.5) * (width / gw) - 0.5
    ys = (np.arange(gh) + 0.5) * (height / gh) - 0.5
    xx, yy = np.meshgrid(xs, ys)
    use = (weight > 0.5) & np.isfinite(grid)
    x, y, v, w = xx[use], yy[use], grid[use], np.sqrt(weight[use])
    half_diag = 0.5 * math.hypot(width - 1, height - 1)

    def model(p: np.ndarray) -> np.ndarray:
        rho2 = ((x - p[0]) ** 2 + (y - p[1]) ** 2) / half_diag**2
        return p[2] * _poly(rho2, p[3:])

    def resid(p: np.ndarray) -> np.ndarray:
        return w * (model(p) - v) / p[2]

    p0 = np.array([0.5 * (width - 1), 0.5 * (height - 1), float(np.max(v)), *([0.0] * _N_COEFFS)])
    lo = [-0.5 * width, -0.5 * height, 1e-12, *([-np.inf] * _N_COEFFS)]
    hi = [1.5 * width, 1.5 * height, np.inf, *([np.inf] * _N_COEFFS)]
    from scipy.optimize import least_squares  # on use: a merge that only applies a model needs no scipy.optimize

    sol = least_squares(resid, p0, bounds=(lo, hi), x_scale="jac", method="trf")
    p = sol.x
    rms = float(np.sqrt(np.mean(((model(p) - v) / model(p)) ** 2)))
    return (float(p[0]), float(p[1])), tuple(float(a) for a in p[3:]), rms


def calibrate_vignetting(
    frames: Sequence[np.ndarray],
    valid: np.ndarray | None = None,
    kind: str = "auto",
    grid_columns: int = GRID_COLUMNS,
) -> VignettingModel:
    """Vignetting model from linear H×W×3 images of a uniform target (see the module docstring).

    ``frames`` are linear (radiance, or linear sensor values; any exposure each),
    ``valid`` an optional H×W mask of pixels unclipped in every frame.
    """
    if kind not in KINDS:
        raise ValueError(f"vignetting model kind {kind!r}: use one of {', '.join(KINDS)}")
    mean, ok = _average_frames(frames, valid)
    h, w = mean.shape[:2]
    if kind == "auto":
        kind = "map" if len(frames) >= MAP_MIN_FRAMES else "radial"
    fh, fw = _grid_shape(w, h, _FIT_COLUMNS)
    fit_grid, fit_w = _block_mean(mean, ok, fh, fw)
    centre, coeffs, rms = fit_radial(fit_grid.mean(axis=2), fit_w, w, h)
    info = {"centre_fit_px": [centre[0], centre[1]], "radial_coeffs": list(coeffs), "radial_residual": rms}
    if kind == "radial":
        _check_radial_fit(centre, coeffs, ok)
        return VignettingModel("radial", w, h, centre, coeffs, None, len(frames), rms, info)
    gh, gw = _grid_shape(w, h, int(grid_columns))
    grid, gwt = _block_mean(mean, ok, gh, gw)
    holes = ~(gwt > 0.5) | ~np.all(np.isfinite(grid), axis=2)
    if holes.any():  # cells without enough valid pixels: take the radial fit there
        _check_radial_fit(centre, coeffs, ok)
        radial = _poly_gain(centre, coeffs, w, h)
        rgrid, _ = _block_mean(radial, np.ones((h, w), bool), gh, gw)
        scale = np.nanmedian(grid[~holes] / rgrid[~holes], axis=0)
        grid[holes] = rgrid[holes] * scale
    grid = np.moveaxis(grid, 2, 0)
    grid = grid / grid.reshape(3, -1).max(axis=1)[:, None, None]
    vmin, x, y = map_min_gain(grid, w, h)
    if not vmin > 0:
        raise ValueError(f"the flat field does not constrain the frame's edges: the gain map extrapolates to "
                         f"{vmin:.3g} <= 0 at pixel ({x:.0f}, {y:.0f}); cover more of the frame with the "
                         "uniform target (fewer clipped or masked pixels near the edges)")
    model = VignettingModel("map", w, h, centre, coeffs, grid, len(frames), float("nan"), info)
    return VignettingModel("map", w, h, centre, coeffs, grid, len(frames), _residual(model, fit_grid, fit_w), info)


def _poly_gain(centre: tuple[float, float], coeffs: Sequence[float], width: int, height: int) -> np.ndarray:
    """H×W×1 float32 radial polynomial (no positivity check: the hole fill checks its cells itself)."""
    hd = 0.5 * math.hypot(width - 1, height - 1)
    xs = ((np.arange(width) - centre[0]) / hd).astype(np.float32)
    ys = ((np.arange(height) - centre[1]) / hd).astype(np.float32)
    return _poly(xs[None, :] ** 2 + ys[:, None] ** 2, [np.float32(a) for a in coeffs])[..., None]


def _check_radial_fit(centre: tuple[float, float], coeffs: Sequence[float], ok: np.ndarray) -> None:
    """Refuse a radial fit whose gain is ≤ 0 somewhere in the frame (it extrapolated past the usable pixels)."""
    h, w = ok.shape
    vmin, rho = radial_min_gain(centre, coeffs, w, h)
    if vmin > 0:
        return
    yy, xx = np.nonzero(ok)
    hd = 0.5 * math.hypot(w - 1, h - 1)
    reach = float(np.sqrt(((xx - centre[0]) ** 2 + (yy - centre[1]) ** 2).max())) / hd if xx.size else 0.0
    corner = math.sqrt(_rho2_range(centre, w, h)[1])
    raise ValueError(
        f"the flat field does not constrain the corners: the radial fit reaches gain {vmin:.3g} <= 0 at "
        f"rho={rho:.3f} (the usable pixels reach rho={reach:.3f}, the frame's corners rho={corner:.3f}); "
        "cover more of the frame with the uniform target (fewer clipped or masked pixels in the corners)"
    )


def _residual(model: VignettingModel, fit_grid: np.ndarray, fit_w: np.ndarray) -> float:
    """RMS relative misfit of ``model`` to the low-passed average (on the fit grid, level-free)."""
    g, _ = _block_mean(model.gain(), np.ones((model.height, model.width), bool), *fit_grid.shape[:2])
    use = fit_w > 0.5
    ratio = fit_grid[use] / g[use]
    ratio = ratio / np.median(ratio, axis=0)
    return float(np.sqrt(np.mean((ratio - 1.0) ** 2)))


def correct_vignetting(radiance: np.ndarray, model: VignettingModel) -> np.ndarray:
    """Radiance divided by the model's gain (H×W×3 float32, a new array); ValueError on a size mismatch.

    The gain is > 0 over the whole frame (checked when the model is made, see the module docstring).
    """
    r = np.asarray(radiance)
    if r.ndim != 3 or r.shape[2] != 3:
        raise ValueError(f"radiance must be H×W×3, got {r.shape}")
    if r.shape[:2] != (model.height, model.width):
        raise ValueError(f"vignetting model is for {model.width}x{model.height} images, "
                         f"the radiance map is {r.shape[1]}x{r.shape[0]}")
    return np.divide(r, model._gain_planes(), dtype=np.float32)


def model_to_json(model: VignettingModel) -> str:
    """Compact JSON of the parameters (without the grid), for metadata."""
    params, _ = model.to_record()
    params.pop("info", None)
    return json.dumps(params, sort_keys=True, separators=(",", ":"))
