"""Procedural HDR test scenes and radiance-map file scenes.

Radiometric unit: scene radiance E is expressed in *full wells per second*,
so a frame exposed for the true time t receives the normalised sensor
exposure X = E·t and X = 1 is clipping (see :mod:`capture.cameras.sim.sensor`).

Every scene is a function of continuous pixel coordinates: :meth:`Scene.render`
takes the x coordinates of the columns and the y coordinates of the rows of a
grid and evaluates the scene there, so a translated frame is rendered directly
(no resampling, no border artefacts) and the same coordinates always give the
same values.  Texture is a sum of random plane waves (quasi-periodic, 5–60 px
periods) evaluated separably, sin(a·x + b·y + φ) = sin(a·x+φ)cos(b·y) +
cos(a·x+φ)sin(b·y), i.e. one small matrix product per texture field; regions
are painted with hard edges, so every brightness range carries texture and
edges (what median-threshold-bitmap alignment, Ward 2003, needs).

Levels of the procedural scenes are chosen for the simulator's default
bracket (7 frames 2 EV apart around 1/60 s, true times 2⁻¹² … 1 s): the
darkest textured region sits near E ≈ 0.015 (X ≈ 0.015 in the 1 s frame) and
the brightest non-source region near E ≈ 2500 (X ≈ 0.6 at 1/4096 s), a
contrast above 1:100 000; light sources have E ≥ 1e6 (they clip even at
1/8000 s, whose true time is 2⁻¹³ s).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Protocol

import numpy as np

__all__ = [
    "SOURCE_RADIANCE",
    "FLAT_RADIANCE",
    "TARGETS",
    "Rendered",
    "Scene",
    "WaveTexture",
    "SCENES",
    "scene_names",
    "make_scene",
    "FileScene",
    "load_radiance_map",
]

#: Minimum radiance of a light source: X = 1e6 · 2⁻¹³ ≈ 122 ≫ 1 at 1/8000 s.
SOURCE_RADIANCE = 1.0e6


@dataclass
class Rendered:
    """A rendered grid: radiance (H×W×3 float32, > 0) and the light-source mask (H×W bool)."""

    radiance: np.ndarray
    source: np.ndarray


class Scene(Protocol):
    """A radiance field sampled on pixel grids."""

    name: str

    def render(self, x: np.ndarray, y: np.ndarray) -> Rendered:
        """Evaluate at columns ``x`` (shape (W,)) and rows ``y`` (shape (H,)), pixel units."""
        ...


def _rng(seed: int, *key: int) -> np.random.Generator:
    return np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed), *map(int, key)])))


class WaveTexture:
    """Zero-mean quasi-periodic texture in [-1, 1]: a normalised sum of random plane waves.

    ``n`` waves with log-uniform periods in ``period_px`` and uniform
    orientations and phases; evaluated as ``Bmat @ Amat`` (H×2n by 2n×W).
    """

    def __init__(self, rng: np.random.Generator, n: int = 8, period_px: tuple[float, float] = (5.0, 60.0)) -> None:
        periods = np.exp(rng.uniform(math.log(period_px[0]), math.log(period_px[1]), n))
        theta = rng.uniform(0.0, math.pi, n)
        k = 2.0 * math.pi / periods
        self.kx = k * np.cos(theta)
        self.ky = k * np.sin(theta)
        self.phase = rng.uniform(0.0, 2.0 * math.pi, n)
        amp = periods**0.5  # more energy at coarse scales, like natural images
        self.amp = amp / amp.sum()

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        ax = np.outer(x, self.kx) + self.phase  # (W, n)
        by = np.outer(y, self.ky)  # (H, n)
        left = np.concatenate([np.cos(by) * self.amp, np.sin(by) * self.amp], axis=1)  # (H, 2n)
        right = np.concatenate([np.sin(ax), np.cos(ax)], axis=1).T  # (2n, W)
        return (left @ right).astype(np.float32)


def _stripes(coord: np.ndarray, period: float, phase: float = 0.0) -> np.ndarray:
    """Square wave ±1 along one axis (hard edges)."""
    return np.where(np.sin(2.0 * math.pi * coord / period + phase) >= 0.0, 1.0, -1.0).astype(np.float32)


class _Canvas:
    """Painter's-algorithm compositing of a luminance level map and a colour index map."""

    def __init__(self, x: np.ndarray, y: np.ndarray, height_px: int, palette: list[tuple[float, float, float]]):
        self.px = np.asarray(x, dtype=np.float64)
        self.py = np.asarray(y, dtype=np.float64)
        # geometry in units of the frame height, u to the right, v downwards
        self.u = (self.px / height_px)[None, :]
        self.v = (self.py / height_px)[:, None]
        shape = (self.py.size, self.px.size)
        self.level = np.zeros(shape, dtype=np.float32)
        self.color = np.zeros(shape, dtype=np.uint8)
        self.source = np.zeros(shape, dtype=bool)
        pal = np.asarray(palette, dtype=np.float32)
        self.palette = pal / pal.mean(axis=1, keepdims=True)

    def paint(self, mask: np.ndarray | bool, level: np.ndarray | float, color: int, source: bool = False) -> None:
        mask = np.broadcast_to(mask, self.level.shape)
        np.copyto(self.level, np.broadcast_to(np.asarray(level, dtype=np.float32), self.level.shape), where=mask)
        np.copyto(self.color, np.uint8(color), where=mask)
        np.copyto(self.source, source, where=mask)

    def rect(self, u0: float, v0: float, u1: float, v1: float) -> np.ndarray:
        return ((self.u >= u0) & (self.u < u1)) & ((self.v >= v0) & (self.v < v1))

    def disc(self, uc: float, vc: float, r: float) -> np.ndarray:
        return (self.u - uc) ** 2 + (self.v - vc) ** 2 < r * r

    def dist2(self, uc: float, vc: float) -> np.ndarray:
        return ((self.u - uc) ** 2 + (self.v - vc) ** 2).astype(np.float32)

    def finish(self) -> Rendered:
        rgb = self.level[..., None] * self.palette[self.color]
        np.maximum(rgb, np.float32(1e-6), out=rgb)
        return Rendered(radiance=rgb, source=self.source)


def _factor(tex: np.ndarray, amplitude: float) -> np.ndarray:
    """Texture modulation 1 + a·tex, kept positive."""
    return np.maximum(np.float32(1.0) + np.float32(amplitude) * tex, np.float32(0.05))


class _ProceduralScene(ABC):
    name = "procedural"
    palette: list[tuple[float, float, float]] = [(1.0, 1.0, 1.0)]

    def __init__(self, width: int, height: int, seed: int) -> None:
        self.width, self.height, self.seed = int(width), int(height), int(seed)
        self.aspect = self.width / self.height
        self.fine = WaveTexture(_rng(seed, 1), 8, (4.0, 24.0))
        self.coarse = WaveTexture(_rng(seed, 2), 8, (20.0, 120.0))
        self.layout = _rng(seed, 3)

    def _textures(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return self.fine(x, y), self.coarse(x, y)

    def render(self, x: np.ndarray, y: np.ndarray) -> Rendered:
        cv = _Canvas(x, y, self.height, self.palette)
        self._draw(cv, *self._textures(cv.px, cv.py))
        return cv.finish()

    @abstractmethod
    def _draw(self, cv: _Canvas, fine: np.ndarray, coarse: np.ndarray) -> None:
        """Paint the scene's radiance onto the canvas (each scene its own)."""


class WindowScene(_ProceduralScene):
    """Dark room with wallpapered walls, a lamp lighting the wall, a table and a bright window."""

    name = "window"
    palette = [(1.0, 0.9, 0.75), (0.8, 0.85, 1.2), (0.6, 0.9, 0.5), (1.0, 0.95, 0.9), (1.2, 0.8, 0.5), (1.0, 0.9, 0.7)]

    def _draw(self, cv: _Canvas, fine: np.ndarray, coarse: np.ndarray) -> None:
        a = self.aspect
        lamp_u, lamp_v = 0.22 * a, 0.42
        stripes = _stripes(cv.px, 14.0)[None, :]
        pool = np.float32(1.0) + np.float32(1.5) / (cv.dist2(lamp_u, lamp_v) + np.float32(0.0015))
        wall = 0.022 * pool * _factor(0.45 * fine + 0.35 * coarse + 0.15 * stripes, 1.0)
        cv.paint(True, wall, 0)
        floor = 0.05 * pool * _factor(0.5 * fine + 0.4 * _stripes(cv.py, 9.0)[:, None], 1.0)
        cv.paint(cv.v >= 0.8, floor, 4)
        table = 0.4 * pool * _factor(0.6 * fine + 0.3 * coarse, 1.0)
        cv.paint(cv.rect(0.05 * a, 0.55, 0.42 * a, 0.62), table, 4)
        cv.paint(cv.rect(0.08 * a, 0.62, 0.11 * a, 0.8) | cv.rect(0.36 * a, 0.62, 0.39 * a, 0.8), table * 0.3, 4)
        # window: sill/frame, sky above a stepped skyline, mullions
        u0, u1, v0, v1 = 0.55 * a, 0.92 * a, 0.12, 0.62
        cv.paint(cv.rect(u0 - 0.02, v0 - 0.02, u1 + 0.02, v1 + 0.03), 3.0 * _factor(fine, 0.6), 3)
        glass = cv.rect(u0, v0, u1, v1)
        sky = 1500.0 * _factor(0.4 * coarse + 0.3 * fine, 1.0) * (1.0 - 0.4 * (cv.v - v0) / (v1 - v0))
        cv.paint(glass, sky, 1)
        skyline = v0 + 0.55 * (v1 - v0) + 0.06 * _stripes(cv.px, 37.0, 0.7)[None, :] + 0.03 * _stripes(cv.px, 13.0)[None, :]
        cv.paint(glass & (cv.v >= skyline), 200.0 * _factor(0.6 * fine + 0.4 * coarse, 1.0), 2)
        mull = cv.rect(0.5 * (u0 + u1) - 0.008, v0, 0.5 * (u0 + u1) + 0.008, v1) | cv.rect(u0, 0.5 * (v0 + v1) - 0.008, u1, 0.5 * (v0 + v1) + 0.008)
        cv.paint(mull, 0.8 * _factor(fine, 0.6), 3)
        # lamp: translucent shade (glowing) above a bare bulb
        shade = cv.rect(lamp_u - 0.08, lamp_v - 0.14, lamp_u + 0.08, lamp_v - 0.03)
        cv.paint(shade, 60.0 * _factor(0.5 * fine + 0.3 * _stripes(cv.py, 7.0)[:, None], 1.0), 5)
        cv.paint(cv.rect(lamp_u - 0.006, lamp_v - 0.03, lamp_u + 0.006, lamp_v), 5.0, 3)
        cv.paint(cv.disc(lamp_u, lamp_v + 0.02, 0.028), 1.0e7, 5, source=True)


class SkyScene(_ProceduralScene):
    """Sky gradient with clouds and a sun disc over hills, fields, a tree line and a dark doorway."""

    name = "sky"
    palette = [(0.75, 0.9, 1.3), (1.0, 1.0, 1.0), (0.7, 1.1, 0.5), (0.5, 0.9, 0.45), (1.0, 0.85, 0.7), (1.2, 1.1, 0.8)]

    def _draw(self, cv: _Canvas, fine: np.ndarray, coarse: np.ndarray) -> None:
        a = self.aspect
        sun_u, sun_v = 0.72 * a, 0.17
        glow = np.float32(1.0) + np.float32(0.006) / (cv.dist2(sun_u, sun_v) + np.float32(0.01))
        sky = 450.0 * glow * (0.6 + 0.8 * (1.0 - cv.v)) * _factor(0.1 * fine, 1.0)
        cv.paint(True, sky, 0)
        cloud = (0.7 * coarse + 0.3 * fine) > 0.12
        cv.paint(cloud & (cv.v < 0.5), 1500.0 * glow * _factor(0.35 * fine + 0.2 * coarse, 1.0), 1)
        cv.paint(cv.disc(sun_u, sun_v, 0.035), 1.0e8, 5, source=True)
        horizon = 0.55 + 0.04 * np.sin(2 * math.pi * cv.u / 0.7) + 0.015 * _stripes(cv.px, 23.0)[None, :]
        cv.paint(cv.v >= horizon, 25.0 * _factor(0.5 * fine + 0.3 * _stripes(cv.py, 11.0)[:, None], 1.0), 2)
        cv.paint((cv.v >= horizon) & (cv.v < horizon + 0.1), 1.2 * _factor(0.7 * fine + 0.3 * coarse, 1.0), 3)
        house = cv.rect(0.12 * a, 0.62, 0.45 * a, 0.97)
        cv.paint(house, 4.0 * _factor(0.5 * fine + 0.3 * _stripes(cv.py, 8.0)[:, None], 1.0), 4)
        cv.paint(cv.rect(0.18 * a, 0.72, 0.3 * a, 0.97), 0.025 * _factor(0.5 * fine + 0.4 * coarse, 1.0), 4)
        cv.paint(cv.rect(0.35 * a, 0.7, 0.42 * a, 0.8), 0.3 * _factor(fine, 0.6), 1)


class LampScene(_ProceduralScene):
    """A bare bulb under a shade in a dark room: inverse-square light cone, ambient elsewhere."""

    name = "lamp"
    palette = [(1.0, 0.95, 0.85), (0.9, 0.5, 0.4), (0.5, 0.7, 1.0), (0.6, 1.0, 0.6), (1.1, 0.9, 0.6), (1.0, 0.9, 0.7)]

    def _draw(self, cv: _Canvas, fine: np.ndarray, coarse: np.ndarray) -> None:
        a = self.aspect
        bu, bv = 0.5 * a, 0.3
        d2 = cv.dist2(bu, bv)
        lit = 6.0 / (d2 + np.float32(0.0012))
        cone = (cv.v > bv - 0.02) & (np.abs(cv.u - bu) < 1.1 * (cv.v - bv) + 0.08)
        ambient = np.float32(0.025) * _factor(0.5 * fine + 0.4 * coarse, 1.0)
        albedo_wall = _factor(0.5 * fine + 0.3 * coarse, 1.0) * np.float32(0.4)
        cv.paint(True, ambient, 0)
        cv.paint(cone, albedo_wall * lit + ambient, 0)
        objects = [(0.12, 0.6, 0.3, 0.95, 1), (0.36, 0.75, 0.5, 0.95, 2), (0.6, 0.55, 0.72, 0.95, 3), (0.78, 0.7, 0.95, 0.92, 4)]
        for k, (u0, v0, u1, v1, col) in enumerate(objects):
            m = cv.rect(u0 * a, v0, u1 * a, v1)
            tex = _factor(0.6 * fine + 0.3 * _stripes(cv.px, 6.0 + 3 * k)[None, :], 1.0)
            cv.paint(m, np.where(cone, lit * np.float32(0.2 + 0.15 * k), np.float32(1.0)) * tex * 0.04 + ambient, col)
        cv.paint(cv.rect(bu - 0.12, bv - 0.12, bu + 0.12, bv - 0.025), 0.5 * _factor(fine, 0.7), 4)
        cv.paint(cv.disc(bu, bv, 0.018), 1.0e7, 5, source=True)


class CheckerScene(_ProceduralScene):
    """8×6 textured patches with log-spaced radiances 0.03 … 1800, one patch a light source."""

    name = "checker"
    palette = [(1.0, 1.0, 1.0), (1.2, 0.9, 0.8), (0.8, 1.0, 1.2), (1.0, 1.15, 0.85), (1.15, 1.0, 0.9)]

    def _draw(self, cv: _Canvas, fine: np.ndarray, coarse: np.ndarray) -> None:
        a = self.aspect
        cols, rows = 8, 6
        levels = np.geomspace(0.03, 1800.0, cols * rows - 1)
        order = self.layout.permutation(cols * rows)
        colors = self.layout.integers(0, len(self.palette), cols * rows)
        tex = _factor(0.5 * fine + 0.2 * coarse, 1.0)
        cv.paint(True, 0.02 * tex, 0)
        pw, ph, gap = a / cols, 1.0 / rows, 0.012
        for idx in range(cols * rows):
            i, j = divmod(int(order[idx]), cols)
            m = cv.rect(j * pw + gap, i * ph + gap, (j + 1) * pw - gap, (i + 1) * ph - gap)
            if idx == cols * rows - 1:
                cv.paint(m, 1.0e7, 0, source=True)
            else:
                cv.paint(m, float(levels[idx]) * tex, int(colors[idx]))


#: Radiance of the uniform ``flat`` target, full wells/s per channel (X ≈ 0.19 at 1/64 s).
FLAT_RADIANCE = 12.0


class FlatScene:
    """A uniform, neutral target (R = G = B = :data:`FLAT_RADIANCE`): ground truth for flat-field calibration."""

    name = "flat"

    def __init__(self, width: int, height: int, seed: int) -> None:
        self.width, self.height, self.seed = int(width), int(height), int(seed)

    def render(self, x: np.ndarray, y: np.ndarray) -> Rendered:
        shape = (np.asarray(y).size, np.asarray(x).size)
        return Rendered(radiance=np.full((*shape, 3), FLAT_RADIANCE, dtype=np.float32),
                        source=np.zeros(shape, dtype=bool))


SCENES: dict[str, Callable[[int, int, int], Scene]] = {
    "window": WindowScene,
    "sky": SkyScene,
    "lamp": LampScene,
    "checker": CheckerScene,
}

#: Calibration targets (not HDR test scenes, so not in :data:`SCENES`): ``scene=flat``.
TARGETS: dict[str, Callable[[int, int, int], Scene]] = {"flat": FlatScene}


def scene_names() -> list[str]:
    """Names of the procedural scenes."""
    return list(SCENES)


def load_radiance_map(path: str | Path) -> np.ndarray:
    """Read an ``.exr`` or ``.hdr`` radiance map as H×W×3 RGB float32.

    Decoding is :func:`capture.radiance_io.read_radiance`'s (one code path for the files hdrcap
    reads and writes: EXR R/G/B stacked whatever their pixel types, A ignored, Y-only as grey;
    Radiance EXPOSURE=/COLORCORR= applied). Its errors are re-raised as ValueError (a missing
    file as FileNotFoundError), the message naming the file.
    """
    from capture.radiance_io import RadianceFileError, read_radiance

    p = Path(path)
    if not p.is_file():
        raise FileNotFoundError(f"radiance map {str(p)!r} does not exist")
    suffix = p.suffix.lower()
    if suffix not in (".exr", ".hdr"):
        raise ValueError(f"unsupported radiance map {str(p)!r}: expected .exr or .hdr")
    try:
        img, _ = read_radiance(p)
    except RadianceFileError as exc:
        raise ValueError(str(exc)) from None
    img = np.asarray(img, dtype=np.float32)
    if img.ndim != 3 or img.shape[2] != 3 or img.size == 0:
        raise ValueError(f"radiance map {str(p)!r} is not an H×W×3 image (shape {img.shape})")
    if not np.all(np.isfinite(img)):
        raise ValueError(f"radiance map {str(p)!r} contains non-finite values")
    return img


class FileScene:
    """A radiance map file as a scene, resampled bilinearly to the frame size, edge-replicated.

    Frame pixel (x, y) samples the map at ((x+0.5)·W₀/W − 0.5, (y+0.5)·H₀/H − 0.5);
    outside the map the border is replicated.  Values are multiplied by
    ``scale`` and floored at 1e-6 (the radiometric convention requires E > 0).
    Pixels at or above :data:`SOURCE_RADIANCE` count as light sources.
    """

    def __init__(self, path: str | Path, width: int, height: int, scale: float = 1.0,
                 image: np.ndarray | None = None) -> None:
        self.name = str(path)
        img = load_radiance_map(path) if image is None else np.asarray(image, dtype=np.float32)
        self.image = np.maximum(img * np.float32(scale), np.float32(1e-6))
        self.width, self.height = int(width), int(height)

    def render(self, x: np.ndarray, y: np.ndarray) -> Rendered:
        import cv2

        h0, w0 = self.image.shape[:2]
        mx = ((np.asarray(x, np.float64) + 0.5) * (w0 / self.width) - 0.5).astype(np.float32)
        my = ((np.asarray(y, np.float64) + 0.5) * (h0 / self.height) - 0.5).astype(np.float32)
        map_x = np.broadcast_to(mx[None, :], (my.size, mx.size))
        map_y = np.broadcast_to(my[:, None], (my.size, mx.size))
        out = cv2.remap(self.image, np.ascontiguousarray(map_x), np.ascontiguousarray(map_y),
                        interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
        return Rendered(radiance=out, source=out.max(axis=2) >= SOURCE_RADIANCE)


def make_scene(name: str, width: int, height: int, seed: int, scale: float = 1.0) -> Scene:
    """A procedural scene by name, or a :class:`FileScene` for a path ending in .exr/.hdr."""
    if name in SCENES:
        if scale != 1.0:
            raise ValueError("option 'scale' only applies to radiance-map file scenes")
        return SCENES[name](width, height, seed)
    if name in TARGETS:
        return TARGETS[name](width, height, seed)
    if Path(name).suffix.lower() in (".exr", ".hdr"):
        return FileScene(name, width, height, scale)
    raise ValueError(f"unknown scene {name!r} (choose from {', '.join(SCENES)} or a .exr/.hdr path)")
