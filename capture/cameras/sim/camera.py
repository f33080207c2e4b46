"""The simulated camera ``sim://``: scene → optics (shake, mover) → sensor → response.

Pipeline of one frame with sequence number k and marked speed t_nom:

1. true time t = :func:`~capture.bracket.true_time_for_nominal` of t_nom
   (1/60 → 1/64 s);
2. scene radiance E in the frame's pixel grid: pixel (x, y) shows the scene
   point (x − sx_k, y − sy_k), (sx_k, sy_k) the integer hand-shake offset
   drawn uniformly from [−N, N]², plus the moving disc at its k-th position;
3. normalised exposure X = E·t (1 = full well) and the noisy, clipped X' of
   :class:`~capture.cameras.sim.sensor.SensorModel`;
4. 8-bit codes round(255·f_c(X')) (:mod:`capture.cameras.sim.response`), or in raw
   mode linear uint16 round(X'·(2^bits − 1)).

Everything random is a PCG64 stream keyed by (seed, k): frames are
reproducible and :attr:`SimCamera.truth` gives the noise-free ground truth.

URI options (``sim://?scene=window&seed=3&curve=filmic&…``): ``scene``
(name or .exr/.hdr path), ``scale`` (file scenes), ``seed``, ``curve``,
``width``, ``height``, ``shake``, ``mover`` (0/1), ``raw`` (0, 12, 14),
``full_well``, ``read_noise``, ``iso``, ``vignette`` (0 ≤ V < 1: cos⁴ falloff,
:func:`vignetting_gain`), ``vignette_cx``/``vignette_cy`` (optical centre as a
fraction of the frame, default 0.5).

Optics: frame pixel (x, y) receives E·V(x, y), the vignetting gain fixed to the
sensor (it does not move with the shake); :attr:`SimTruth.radiance` stays the
scene radiance, :meth:`SimTruth.vignetting` gives V.

Absolute scale: the scene's linear RGB (full wells/s) is taken in linear sRGB
primaries and one unit is :data:`CD_M2_PER_UNIT` cd/m², so a pixel's true
luminance is ``CD_M2_PER_UNIT · (0.2126 R + 0.7152 G + 0.0722 B)``
(:meth:`SimTruth.luminance`).

Fault injection (for the daemon's fault tests; all off by default):
``fail_every=N`` — every N-th call of :meth:`SimCamera.capture` on one opened
instance raises :class:`~capture.camera.CameraDisconnected` and the instance
stays disconnected until it is closed and a new one opened (as a USB camera
that was unplugged); ``truncate_every=N`` — every N-th capture returns a frame
whose pixel array lost its bottom half (a truncated transfer; the frame's
metadata is unchanged, so only a size check notices); ``delay=S`` — each
capture takes S extra seconds (a slow camera); ``timeout_every=N`` — every
N-th capture raises :class:`~capture.camera.CameraTimeout` (the device stays
usable, as a camera that missed one trigger); ``misreport=F`` — each frame's
metadata reports F times the exposure it really had (a camera whose EXIF
ExposureTime is wrong; the pixels are right); ``misreport_property=F`` — the
camera's own exposure property (``FrameMeta.property_exposure_s``, the time
it says it set; else the true time) reports F times it.

Speed (soak runs): ``cache=1`` renders each marked exposure once and returns
copies of those pixels afterwards (fresh metadata, the sequence still
counts), so a 12 MP soak measures the daemon rather than the simulator's
per-frame noise generation (about 2–5 s per 12 MP frame on two cores).
Ground truth (``truth.shift`` …) then describes the first frame rendered at
each exposure; not for accuracy tests.
"""

from __future__ import annotations

import math
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable
from urllib.parse import urlencode, urlsplit

import numpy as np

from capture.shutter import nominal_shutter_speeds, snap_to_supported, true_time_for_nominal
from capture.camera import CameraBase, CameraDisconnected, CameraError, CameraIdentity, CameraTimeout, Frame, FrameMeta
from capture.cameras.sim.response import CURVES, encode_8bit, inverse_response
from capture.cameras.sim.scenes import SCENES, TARGETS, FileScene, Rendered, WaveTexture, make_scene
from capture.cameras.sim.sensor import SensorModel, noise_rng
from capture.cameras.uri import parse_bool, parse_options

__all__ = ["SimCamera", "SimTruth", "MOVER_RADIANCE", "CD_M2_PER_UNIT", "vignetting_gain"]

#: Photometric scale of the simulator: luminance (cd/m²) of one unit of scene radiance (full well/s).
CD_M2_PER_UNIT = 100.0

#: Mean radiance of the moving disc: mid-range (X ≈ 0.08 at 1/60 s).
MOVER_RADIANCE = 5.0
_SHAKE_STREAM = 0x5AA4E
_MOVER_STREAM = 0x30BE
_DEFAULT_SIZE = (640, 480)
_MIN_SIZE = 16
_MAX_SIZE = 16384


def vignetting_gain(width: int, height: int, vignette: float, cx: float = 0.5, cy: float = 0.5) -> np.ndarray:
    """Natural vignetting of the simulator, H×W float64: cos⁴θ = (1 + (r/f)²)⁻².

    r is the distance (px) of a pixel centre from the optical centre
    (cx·(W−1), cy·(H−1)); f is chosen so that the gain is 1 − ``vignette`` at
    the half-diagonal 0.5·hypot(W−1, H−1) (a corner, for a centred axis).
    """
    if vignette == 0.0:
        return np.ones((height, width))
    half_diag = 0.5 * math.hypot(width - 1, height - 1)
    f = half_diag / math.sqrt((1.0 - vignette) ** -0.5 - 1.0)
    xs = (np.arange(width) - cx * (width - 1)) / f
    ys = (np.arange(height) - cy * (height - 1)) / f
    return (1.0 + xs[None, :] ** 2 + ys[:, None] ** 2) ** -2.0


def _sequence_of(frame: Frame | int) -> int:
    if isinstance(frame, Frame):
        return int(frame.meta.sequence)
    if isinstance(frame, (int, np.integer)) and not isinstance(frame, bool) and frame >= 0:
        return int(frame)
    raise TypeError(f"expected a Frame or a sequence number >= 0, got {frame!r}")


class SimTruth:
    """Noise-free ground truth of a :class:`SimCamera`, looked up by ``frame.meta.sequence``."""

    def __init__(self, camera: "SimCamera") -> None:
        self._cam = camera

    def radiance(self, frame: Frame | int) -> np.ndarray:
        """Scene radiance (full wells/s) in that frame's pixel grid, H×W×3 float64."""
        return self._cam._frame_scene(_sequence_of(frame)).radiance.astype(np.float64)

    def source_mask(self, frame: Frame | int) -> np.ndarray:
        """Pixels of that frame showing a light source (radiance >= 1e6), H×W bool."""
        return self._cam._frame_scene(_sequence_of(frame)).source.copy()

    def shift(self, frame: Frame | int) -> tuple[int, int]:
        """(sx, sy): pixel (x, y) of the frame shows scene point (x − sx, y − sy)."""
        return self._cam._shift(_sequence_of(frame))

    def expected_offset(self, frame: Frame | int, reference_frame: Frame | int) -> tuple[int, int]:
        """Translation (dx, dy) to apply to ``frame`` so it lines up with ``reference_frame``.

        OpenCV convention (as ``cv2.warpAffine`` with [[1,0,dx],[0,1,dy]]):
        (sx_r − sx_k, sy_r − sy_k).
        """
        sxk, syk = self.shift(frame)
        sxr, syr = self.shift(reference_frame)
        return (sxr - sxk, syr - syk)

    def mover_mask(self, frame: Frame | int) -> np.ndarray:
        """Pixels of that frame covered by the moving disc, H×W bool (all False without mover)."""
        seq = _sequence_of(frame)
        mask = np.zeros((self._cam.height, self._cam.width), dtype=bool)
        if self._cam.mover:
            ys, xs, local = self._cam._mover_window(seq)
            mask[ys, xs] = local
        return mask

    def vignetting(self) -> np.ndarray:
        """The optics' vignetting gain V (H×W float64, 1 on the axis); frame pixels receive E·V."""
        return self._cam._vignetting.copy()

    def luminance(self, frame: Frame | int) -> np.ndarray:
        """True photometric luminance (cd/m², H×W float64) in that frame's pixel grid (see CD_M2_PER_UNIT)."""
        e = self.radiance(frame)
        return CD_M2_PER_UNIT * (0.2126 * e[..., 0] + 0.7152 * e[..., 1] + 0.0722 * e[..., 2])

    @property
    def inverse_response(self) -> np.ndarray | None:
        """True inverse response (3, 256) float64 (f⁻¹(z/255)); None in raw mode."""
        if self._cam.raw_bits:
            return None
        return self._cam._inverse.copy()


class SimCamera(CameraBase):
    """Physically based simulated camera (see the module docstring for the pipeline).

    ``width``/``height`` default to 640×480 for procedural scenes and to the
    file's size for radiance-map scenes.  Invalid settings raise
    :class:`CameraError`.
    """

    def __init__(
        self,
        scene: str = "window",
        seed: int = 0,
        curve: str = "filmic",
        width: int | None = None,
        height: int | None = None,
        shake: int = 0,
        mover: bool = False,
        raw_bits: int = 0,
        full_well: float = 20000.0,
        read_noise: float = 3.0,
        iso: float = 100.0,
        scale: float = 1.0,
        uri: str | None = None,
        fail_every: int = 0,
        truncate_every: int = 0,
        delay: float = 0.0,
        timeout_every: int = 0,
        misreport: float = 1.0,
        misreport_property: float = 1.0,
        cache: bool = False,
        vignette: float = 0.0,
        vignette_cx: float = 0.5,
        vignette_cy: float = 0.5,
    ) -> None:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise CameraError(f"sim camera: seed must be an integer >= 0, got {seed!r}")
        if curve not in CURVES:
            raise CameraError(f"sim camera: unknown curve {curve!r} (choose from {', '.join(CURVES)})")
        if raw_bits not in (0, 12, 14):
            raise CameraError(f"sim camera: raw must be 0 (8-bit), 12 or 14, got {raw_bits!r}")
        if not isinstance(scale, (int, float)) or not math.isfinite(scale) or scale <= 0:
            raise CameraError(f"sim camera: scale must be > 0, got {scale!r}")
        try:
            self.sensor = SensorModel(float(full_well), float(read_noise), float(iso))
        except (ValueError, TypeError) as exc:
            raise CameraError(f"sim camera: {exc}") from None
        self.seed, self.curve, self.raw_bits = int(seed), str(curve), int(raw_bits)
        self.mover = bool(mover)
        self.scene_name = str(scene)
        self.width, self.height, self.scene = self._make_scene(str(scene), width, height, float(scale))
        if isinstance(shake, bool) or not isinstance(shake, (int, np.integer)) or shake < 0:
            raise CameraError(f"sim camera: shake must be an integer >= 0 pixels, got {shake!r}")
        if 2 * shake >= min(self.width, self.height):
            raise CameraError(f"sim camera: shake {shake} px is too large for a {self.width}x{self.height} frame")
        self.shake = int(shake)
        for name, v in (("fail_every", fail_every), ("truncate_every", truncate_every),
                        ("timeout_every", timeout_every)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
                raise CameraError(f"sim camera: {name} must be an integer >= 0, got {v!r}")
        if not isinstance(delay, (int, float)) or not math.isfinite(delay) or not 0 <= delay <= 60:
            raise CameraError(f"sim camera: delay must be 0..60 s, got {delay!r}")
        self.fail_every, self.truncate_every, self.delay = int(fail_every), int(truncate_every), float(delay)
        self.timeout_every, self.cache = int(timeout_every), bool(cache)
        for name, v in (("misreport", misreport), ("misreport_property", misreport_property)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise CameraError(f"sim camera: {name} must be a positive factor, got {v!r}")
        self.misreport, self.misreport_property = float(misreport), float(misreport_property)
        self._cached: dict[float, tuple[np.ndarray, int]] = {}
        for name, v, hi in (("vignette", vignette, 0.95), ("vignette_cx", vignette_cx, 1.0), ("vignette_cy", vignette_cy, 1.0)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not 0 <= v <= hi:
                raise CameraError(f"sim camera: {name} must be in 0..{hi}, got {v!r}")
        self.vignette, self.vignette_cx, self.vignette_cy = float(vignette), float(vignette_cx), float(vignette_cy)
        self._vignetting = vignetting_gain(self.width, self.height, self.vignette, self.vignette_cx, self.vignette_cy)
        self._calls = 0
        self._disconnected = False
        self.identity = CameraIdentity("hdrcap", "SimCam", f"SIM-{self.seed:04d}")
        self.uri = uri or self._canonical_uri(scale)
        self._supported = nominal_shutter_speeds(1 / 8000, 30.0)
        self._nominal = snap_to_supported(1 / 60, self._supported)
        self._sequence = 0
        self._closed = False
        self._inverse = inverse_response(self.curve)
        self._static: Rendered | None = None
        self._mover_texture = WaveTexture(
            np.random.Generator(np.random.PCG64(np.random.SeedSequence([self.seed, _MOVER_STREAM]))), 6, (3.0, 16.0)
        )
        self.truth = SimTruth(self)

    # -- construction helpers ------------------------------------------------
    def _make_scene(self, scene: str, width: int | None, height: int | None, scale: float):
        is_file = scene not in SCENES and scene not in TARGETS
        if is_file and Path(scene).suffix.lower() not in (".exr", ".hdr"):
            raise CameraError(
                f"sim camera: unknown scene {scene!r} (choose from {', '.join(SCENES)} or a .exr/.hdr path)"
            )
        if not is_file and scale != 1.0:
            raise CameraError("sim camera: option 'scale' only applies to radiance-map file scenes")
        image = None
        if is_file:
            try:
                from capture.cameras.sim.scenes import load_radiance_map

                image = load_radiance_map(scene)
            except (OSError, ValueError) as exc:
                raise CameraError(f"sim camera: cannot load scene: {exc}") from None
            h0, w0 = image.shape[:2]
        else:
            w0, h0 = _DEFAULT_SIZE
        for name, v in (("width", width), ("height", height)):
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not _MIN_SIZE <= v <= _MAX_SIZE):
                raise CameraError(f"sim camera: {name} must be an integer in {_MIN_SIZE}..{_MAX_SIZE}, got {v!r}")
        if width is None and height is None:
            w, h = w0, h0
        elif height is None:
            w, h = int(width), max(_MIN_SIZE, round(int(width) * h0 / w0))
        elif width is None:
            w, h = max(_MIN_SIZE, round(int(height) * w0 / h0)), int(height)
        else:
            w, h = int(width), int(height)
        if is_file:
            return w, h, FileScene(scene, w, h, scale, image=image)
        return w, h, make_scene(scene, w, h, self.seed)

    def _canonical_uri(self, scale: float) -> str:
        opts = {"scene": self.scene_name, "seed": self.seed, "curve": self.curve, "width": self.width,
                "height": self.height, "shake": self.shake, "mover": int(self.mover), "raw": self.raw_bits,
                "full_well": self.sensor.full_well, "read_noise": self.sensor.read_noise, "iso": self.sensor.iso}
        if scale != 1.0:
            opts["scale"] = scale
        if self.vignette:
            opts.update(vignette=self.vignette, vignette_cx=self.vignette_cx, vignette_cy=self.vignette_cy)
        return "sim://?" + urlencode(opts)

    @classmethod
    def from_uri(cls, uri: str) -> "SimCamera":
        """Build from ``sim://?option=value&…``; unknown/invalid options raise :class:`CameraError`."""
        parts = urlsplit(uri)
        if parts.scheme.lower() != "sim":
            raise CameraError(f"not a sim camera URI: {uri!r}")
        if parts.netloc or parts.path not in ("", "/"):
            raise CameraError(
                f"unexpected {(parts.netloc + parts.path)!r} in camera URI {uri!r}; "
                "give options as a query, e.g. sim://?scene=window&seed=3"
            )
        converters: dict[str, Callable[[str], object]] = {
            "scene": str, "seed": int, "curve": str, "width": int, "height": int, "shake": int,
            "mover": parse_bool, "raw": int, "full_well": float, "read_noise": float, "iso": float, "scale": float,
            "fail_every": int, "truncate_every": int, "delay": float, "timeout_every": int, "cache": parse_bool,
            "misreport": float, "misreport_property": float, "vignette": float, "vignette_cx": float, "vignette_cy": float,
        }
        options = parse_options(parts.query, uri, converters)
        kwargs = {("raw_bits" if k == "raw" else k): v for k, v in options.items()}
        try:
            return cls(uri=uri, **kwargs)  # type: ignore[arg-type]
        except CameraError as exc:
            raise CameraError(f"{exc} (camera URI {uri!r})") from None

    # -- Camera protocol -------------------------------------------------------
    def supported_exposures_s(self) -> list[float]:
        """The marked 1/3-stop series 1/8000 s … 30 s, ascending."""
        return list(self._supported)

    def set_exposure(self, nominal_s: float) -> float:
        """Snap to the nearest supported marked speed (log2) and select it."""
        self._check_open()
        try:
            self._nominal = snap_to_supported(float(nominal_s), self._supported)
        except (TypeError, ValueError) as exc:
            raise CameraError(f"sim camera: invalid exposure time: {exc}") from None
        return self._nominal

    @property
    def exposure_s(self) -> float:
        """The currently selected nominal exposure time."""
        return self._nominal

    def capture(self) -> Frame:
        """Render, expose, add noise and encode one frame; increments the sequence."""
        self._check_open()
        self._calls += 1
        if self._disconnected or (self.fail_every and self._calls % self.fail_every == 0):
            self._disconnected = True
            raise CameraDisconnected(f"camera {self.uri!r} disconnected (simulated, fail_every={self.fail_every})")
        if self.delay:
            time.sleep(self.delay)
        if self.timeout_every and self._calls % self.timeout_every == 0:
            raise CameraTimeout(f"camera {self.uri!r}: capture timed out (simulated, timeout_every={self.timeout_every})")
        seq = self._sequence
        t_true = true_time_for_nominal(self._nominal)
        hit = self._cached.get(self._nominal) if self.cache else None
        if hit is not None:
            pixels, bits = hit[0].copy(), hit[1]
        else:
            radiance = self._frame_scene(seq).radiance
            x = radiance * np.float32(t_true)
            if self.vignette:
                x *= self._vignetting[..., None].astype(np.float32)
            xp = self.sensor.expose(x, noise_rng(self.seed, seq))
            if self.raw_bits:
                xp *= np.float32(2**self.raw_bits - 1)
                pixels = np.rint(xp).astype(np.uint16)
                bits = self.raw_bits
            else:
                pixels = encode_8bit(xp, self.curve)
                bits = 8
            if self.cache:
                self._cached[self._nominal] = (pixels.copy(), bits)
        self._sequence += 1
        if self.truncate_every and self._calls % self.truncate_every == 0:
            pixels = pixels[: pixels.shape[0] // 2]
        meta = FrameMeta(
            camera=self.identity, nominal_exposure_s=float(self._nominal), true_exposure_s=t_true * self.misreport,
            iso=float(self.sensor.iso), f_number=None, captured_at=datetime.now(timezone.utc),
            sequence=seq, bit_depth=bits, property_exposure_s=t_true * self.misreport_property,
        )
        return Frame(pixels=pixels, meta=meta)

    def close(self) -> None:
        """Release the (simulated) device; :attr:`truth` stays usable."""
        self._closed = True
        self._static = None
        self._cached.clear()

    def _check_open(self) -> None:
        if self._closed:
            raise CameraError(f"camera {self.uri!r} is closed")

    # -- rendering -----------------------------------------------------------
    def _shift(self, seq: int) -> tuple[int, int]:
        if self.shake == 0:
            return (0, 0)
        rng = np.random.Generator(np.random.PCG64(np.random.SeedSequence([self.seed, seq, _SHAKE_STREAM])))
        sx, sy = rng.integers(-self.shake, self.shake + 1, size=2)
        return (int(sx), int(sy))

    def _static_padded(self) -> Rendered:
        """Static scene on the grid [−N, W+N) × [−N, H+N) (N = shake), rendered once."""
        if self._static is None:
            n = self.shake
            xs = np.arange(-n, self.width + n, dtype=np.float64)
            ys = np.arange(-n, self.height + n, dtype=np.float64)
            self._static = self.scene.render(xs, ys)
        return self._static

    def _mover_centre(self, seq: int) -> tuple[float, float, float]:
        """Scene coordinates (cx, cy) and radius of the disc in frame ``seq`` (moves W/12 per frame, wraps)."""
        r = min(self.width, self.height) / 10.0
        span = self.width + 2.0 * r
        cx = (0.1 * self.width + r + seq * self.width / 12.0) % span - r
        return cx, 0.62 * self.height, r

    def _mover_window(self, seq: int) -> tuple[slice, slice, np.ndarray]:
        """Bounding box (rows, cols) of the disc in frame ``seq`` and its mask inside it."""
        sx, sy = self._shift(seq)
        cx, cy, r = self._mover_centre(seq)
        fx, fy = cx + sx, cy + sy  # disc centre in frame pixel coordinates
        x0, x1 = max(0, math.floor(fx - r)), min(self.width, math.ceil(fx + r) + 1)
        y0, y1 = max(0, math.floor(fy - r)), min(self.height, math.ceil(fy + r) + 1)
        xs = np.arange(x0, x1, dtype=np.float64) - sx - cx
        ys = np.arange(y0, y1, dtype=np.float64) - sy - cy
        local = (xs[None, :] ** 2 + ys[:, None] ** 2) < r * r
        return slice(y0, y1), slice(x0, x1), local

    def _frame_scene(self, seq: int) -> Rendered:
        """Noise-free radiance and source mask in the pixel grid of frame ``seq``."""
        n = self.shake
        sx, sy = self._shift(seq)
        static = self._static_padded()
        rows = slice(n - sy, n - sy + self.height)
        cols = slice(n - sx, n - sx + self.width)
        radiance = static.radiance[rows, cols].copy()
        source = static.source[rows, cols].copy()
        if self.mover:
            ys, xs, local = self._mover_window(seq)
            if local.any():
                cx, cy, r = self._mover_centre(seq)
                lx = np.arange(xs.start, xs.stop, dtype=np.float64) - sx - cx
                ly = np.arange(ys.start, ys.stop, dtype=np.float64) - sy - cy
                tex = self._mover_texture(lx, ly)
                rings = np.where(np.sin(np.hypot(lx[None, :], ly[:, None]) * (2 * math.pi / 9.0)) > 0, 0.35, -0.35)
                level = MOVER_RADIANCE * np.maximum(1.0 + 0.55 * tex + rings, 0.1)
                colour = np.array([1.2, 0.9, 0.9], dtype=np.float32)
                patch = radiance[ys, xs]
                patch[local] = (level[..., None] * colour)[local]
                source[ys, xs][local] = False
        return Rendered(radiance=radiance, source=source)
