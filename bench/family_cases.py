"""The robustness family: simulated brackets from camera models and scenes that hdrcap's own simulated
camera (``capture.cameras.sim``) does not have, with their ground truth (response curve and radiance).

Each case is drawn from its index alone (``make_case(i)``, seeded), so a case is the same on every machine.
What varies is what real cameras and scenes vary:

* scenes (linear RGB radiance): piecewise-flat blocks (walls, sky, boxes: spiky histograms) with or without
  fine texture, smooth gradients, small very bright sources that clip in all but the shortest frames, large
  dark areas, grey and saturated colours, and a real radiance map (Debevec's ``memorial.hdr`` from
  ``$HDRCAP_TEST_DATA`` when present);
* responses (normalised exposure ``x`` in 0..1 to code fraction ``y``): gamma 1.8–2.6, sRGB (IEC 61966-2-1),
  filmic toe and shoulder with different parameters per channel, S-curves, knees, a linear segment near black
  (ITU-R BT.709 style) and a black offset;
* 3–9 frames 1–3 stops apart, integer shifts 0–40 px, PNG or JPEG quality 80–95 (Pillow, 4:2:0 chroma),
  shot and read noise from bright daylight (40000 e- full well, 1 e- read noise) to high-ISO night
  (2000 e-, 6 e-);
* phone-like per-frame processing on some cases: the exposure differs from the metadata by a per-frame
  gain, noise reduction (a blur of strength that follows the frame's noise) and local tone mapping (a
  low-frequency gain in code space), so no single global response and fixed exposure ratios fit the bracket.

The family is split into halves ``"A"`` (choose defaults on them) and ``"B"`` (report only), so what is
tuned on one can be checked on the other: even indices in A for the blocks of eight indices 0–7, 16–23, …,
odd ones for 8–15, 24–31, … (:func:`half_of`). Each half then holds every response kind and four of the
eight phone cases (indices 5 mod 8, all odd).
"""

from __future__ import annotations

import io
import os
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from PIL import Image
from scipy.ndimage import gaussian_filter, zoom

__all__ = ["FamilyCase", "make_case", "case_indices", "half_of", "N_CASES", "MAX_SHIFT", "curve_error"]

N_CASES = 64
MAX_SHIFT = 40
WIDTH, HEIGHT = 320, 256  # 256 rows: MTB's pyramid reaches +-63 px
_CODES = np.arange(256, dtype=np.float64)
_FINE = np.concatenate(([0.0], np.geomspace(1e-7, 1.0, 1 << 16)))  # exposure grid, fine at the toe


@dataclass
class FamilyCase:
    """One bracket of the family and its ground truth.

    ``frames`` H×W×3 uint8 in exposure order (shortest first), ``times_s`` the metadata exposure times,
    ``inverse_response`` the true 3×256 inverse response (relative exposure of each code's centre),
    ``shifts`` each frame's integer ``(dx, dy)`` displacement of the content (the middle exposure's is 0), ``radiance_at(k)`` the true
    radiance in frame ``k``'s coordinates.
    """

    index: int
    label: str
    frames: list[NDArray[np.uint8]]
    times_s: NDArray[np.float64]
    inverse_response: NDArray[np.float64]
    shifts: list[tuple[int, int]]
    jpeg: bool
    phone: bool
    canvas: NDArray[np.float64] = field(repr=False)

    @property
    def half(self) -> str:
        return half_of(self.index)

    def radiance_at(self, k: int) -> NDArray[np.float64]:
        dx, dy = self.shifts[k]
        return self.canvas[MAX_SHIFT + dy : MAX_SHIFT + dy + HEIGHT, MAX_SHIFT + dx : MAX_SHIFT + dx + WIDTH]


def half_of(index: int) -> str:
    """The half of case ``index``: ``"A"`` when ``index + index // 8`` is even (the parity flips every eight
    cases, so the phone cases, every eighth from 5, fall in both halves), else ``"B"``."""
    return "A" if (index + index // 8) % 2 == 0 else "B"


def case_indices(half: str | None = None) -> list[int]:
    """The case indices of half ``"A"``, ``"B"`` (:func:`half_of`) or all (``None``)."""
    if half is None:
        return list(range(N_CASES))
    return [i for i in range(N_CASES) if half_of(i) == half]


def curve_error(inverse: NDArray[np.float64], truth: NDArray[np.float64]) -> float:
    """Stops RMS of a 3×256 inverse response against the truth over codes 10..245, one scale per channel."""
    d = np.log2(np.asarray(inverse, np.float64)[:, 10:246]) - np.log2(truth[:, 10:246])
    d -= d.mean(axis=1, keepdims=True)
    return float(np.sqrt(np.mean(d**2)))


# ---------------------------------------------------------------- responses: x in 0..1 -> y in 0..1


def _srgb(x: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055)


def _response_fns(kind: str, rng: np.random.Generator) -> tuple[str, list]:
    """Three per-channel response functions of ``kind`` with drawn parameters, and a label."""
    if kind == "gamma":
        g = rng.uniform(1.8, 2.6)
        return f"gamma {g:.2f}", [lambda x, g=g: np.power(x, 1 / g)] * 3
    if kind == "srgb":
        return "sRGB", [_srgb] * 3
    if kind == "filmic":
        # toe/shoulder of a Reinhard-style rational curve on a power law, different per channel
        ps, ks = rng.uniform(0.9, 1.6, 3), rng.uniform(0.15, 0.6, 3)

        def filmic(x, p, k):
            u = np.power(x, 1 / 2.2)
            return np.power(u, p) * (1 + k**p) / (np.power(u, p) + k**p)

        return "filmic " + "/".join(f"{p:.2f},{k:.2f}" for p, k in zip(ps, ks)), [
            lambda x, p=p, k=k: filmic(x, p, k) for p, k in zip(ps, ks)]
    if kind == "s-curve":
        c = rng.uniform(2.0, 5.0)

        def s_curve(x, c=c):
            u = np.power(x, 1 / 2.2)
            return 0.5 + 0.5 * np.tanh(c * (u - 0.5)) / np.tanh(c / 2)

        return f"S-curve {c:.1f}", [s_curve] * 3
    if kind == "knee":
        k, r = rng.uniform(0.6, 0.85), rng.uniform(0.2, 0.5)

        def knee(x, k=k, r=r):
            u = np.power(x, 1 / 2.2)
            y = np.where(u < k, u, k + (u - k) * r)
            return y / (k + (1 - k) * r)

        return f"knee {k:.2f}x{r:.2f}", [knee] * 3
    if kind == "linear-toe":
        # BT.709-style: linear below x0, a power above, continuous with continuous slope
        gam = rng.uniform(0.4, 0.55)
        x0 = rng.uniform(0.005, 0.03)
        # y = (1+c) x^gam - c above x0, s x below; continuity of value and slope fixes c and s
        c = x0**gam * (1 - gam) / (1 - x0**gam * (1 - gam)) if x0**gam * (1 - gam) < 1 else 0.1
        s = (1 + c) * gam * x0 ** (gam - 1)

        def lin_toe(x, gam=gam, x0=x0, c=c, s=s):
            return np.where(x < x0, s * x, (1 + c) * np.power(x, gam) - c)

        return f"linear toe {gam:.2f}/{x0:.3f}", [lin_toe] * 3
    if kind == "black-offset":
        b, g = rng.uniform(0.008, 0.02), rng.uniform(1.8, 2.6)
        return f"black {b * 255:.1f} + gamma {g:.2f}", [lambda x, b=b, g=g: b + (1 - b) * np.power(x, 1 / g)] * 3
    raise ValueError(kind)


def _inverse_table(fns: list) -> NDArray[np.float64]:
    """The true inverse response: for each code ``z`` the exposure ``x`` with ``f(x) = z / 255`` (3×256)."""
    inv = np.empty((3, 256))
    for c, f in enumerate(fns):
        y = np.maximum.accumulate(f(_FINE))
        y = y + 1e-12 * np.arange(y.size)  # strictly increasing for interpolation
        inv[c] = np.interp(_CODES / 255.0, y, _FINE)
    # codes below the response's black level (black offset) have no exposure: give them the smallest one
    return np.maximum(inv, 1e-7)


# ---------------------------------------------------------------- scenes (linear radiance, canvas size)


def _colour(rng: np.random.Generator, saturated: bool) -> NDArray[np.float64]:
    if not saturated:
        return np.ones(3) * rng.uniform(0.9, 1.1)
    c = rng.uniform(0.05, 1.0, 3)
    c[rng.integers(3)] = 1.0
    return c / c.mean()


def _blocks(rng, h, w, texture: bool) -> NDArray[np.float64]:
    img = np.full((h, w, 3), 10 ** rng.uniform(-1.5, -0.5))
    for _ in range(int(rng.integers(12, 30))):
        bh, bw = int(rng.integers(h // 12, h // 2)), int(rng.integers(w // 12, w // 2))
        y0, x0 = int(rng.integers(0, h - bh)), int(rng.integers(0, w - bw))
        img[y0 : y0 + bh, x0 : x0 + bw] = 10 ** rng.uniform(-2.5, 0.5) * _colour(rng, rng.random() < 0.4)
    if texture:
        tex = gaussian_filter(rng.standard_normal((h, w)), rng.uniform(0.6, 1.5))
        img *= np.exp(rng.uniform(0.1, 0.35) * tex / tex.std())[..., None]
    return img


def _gradient(rng, h, w) -> NDArray[np.float64]:
    yy, xx = np.mgrid[0:h, 0:w] / np.array([h, w])[:, None, None]
    top, bottom = rng.uniform(-0.5, 1.0), rng.uniform(-3.0, -1.0)
    sky = 10 ** (top + (bottom - top) * yy + 0.3 * np.sin(6 * xx + rng.uniform(0, 6)))
    return sky[..., None] * _colour(rng, rng.random() < 0.5)[None, None, :]


def _memorial(h: int, w: int) -> NDArray[np.float64] | None:
    path = Path(os.environ.get("HDRCAP_TEST_DATA", Path(__file__).resolve().parents[1] / ".." / "shared" / "data"))
    return _memorial_cached(str(path / "memorial" / "memorial.hdr"), h, w)


@lru_cache(maxsize=4)
def _memorial_cached(path: str, h: int, w: int) -> NDArray[np.float64] | None:
    if not Path(path).is_file():
        return None
    from capture.radiance_io import read_radiance

    rad, _ = read_radiance(path)
    rad = np.asarray(rad, np.float64)
    s = max(h / rad.shape[0], w / rad.shape[1])
    rad = zoom(rad, (s, s, 1), order=1)[:h, :w]
    return np.maximum(rad, rad[rad > 0].min())


def _scene(kind: str, rng: np.random.Generator, h: int, w: int) -> NDArray[np.float64]:
    img = _memorial(h, w) if kind == "memorial" else None
    if img is not None:
        img = img / np.median(img)
        _ramps(img, rng)
        return img
    if kind == "memorial":
        kind = "mixed"
    if kind == "blocks":
        img = _blocks(rng, h, w, texture=False)
    elif kind == "textured-blocks":
        img = _blocks(rng, h, w, texture=True)
    elif kind == "gradient":
        img = _gradient(rng, h, w)
    else:  # mixed: sky gradient above, textured blocks below, a large dark area
        img = _blocks(rng, h, w, texture=True)
        cut = int(h * rng.uniform(0.3, 0.5))
        img[:cut] = _gradient(rng, cut, w)
        y0 = int(h * 0.7)
        img[y0:, : w // 3] *= 10 ** rng.uniform(-2.5, -1.5)
    # bright windows and a small sun that clip in all but the shortest frames
    for _ in range(int(rng.integers(0, 4))):
        bh, bw = int(rng.integers(8, h // 5)), int(rng.integers(8, w // 5))
        y0, x0 = int(rng.integers(0, h - bh)), int(rng.integers(0, w - bw))
        img[y0 : y0 + bh, x0 : x0 + bw] = 10 ** rng.uniform(1.0, 2.0) * _colour(rng, False)
    if rng.random() < 0.6:
        yy, xx = np.mgrid[0:h, 0:w]
        cy, cx, r = rng.uniform(0.1, 0.5) * h, rng.uniform(0.1, 0.9) * w, rng.uniform(2, 6)
        img[(yy - cy) ** 2 + (xx - cx) ** 2 <= r * r] = 10 ** rng.uniform(3.0, 4.0)
    img = img / np.median(img)
    _ramps(img, rng)
    return img


def _ramps(img: NDArray[np.float64], rng: np.random.Generator) -> None:
    """A deep shadow and a bright ramp (log-spaced radiance) inside the part of the canvas every frame sees.

    They make every bracket show every code with a partner in a neighbouring frame, as a real bracket of a
    scene wider than its span does (the shortest frame's shadows near black, the longest frame's highlights
    clipped), so that the curve error over codes 10..245 measures the solver, not codes the bracket never
    recorded.
    """
    h, w = img.shape[:2]
    inner_h, inner_w = h - 2 * MAX_SHIFT, w - 2 * MAX_SHIFT
    for lo, hi in ((-6.5, -1.0), (0.0, 4.5)):
        t = int(rng.integers(10, 20))
        if rng.random() < 0.5:  # a horizontal strip, ramping left to right
            y0 = MAX_SHIFT + int(rng.integers(0, inner_h - t))
            ramp = np.logspace(lo, hi, inner_w)
            img[y0 : y0 + t, MAX_SHIFT : MAX_SHIFT + inner_w] = ramp[None, :, None]
        else:
            x0 = MAX_SHIFT + int(rng.integers(0, inner_w - t))
            ramp = np.logspace(lo, hi, inner_h)
            img[MAX_SHIFT : MAX_SHIFT + inner_h, x0 : x0 + t] = ramp[:, None, None]


# ---------------------------------------------------------------- the camera


def _expose(x: NDArray[np.float64], full_well: float, read_e: float, rng) -> NDArray[np.float64]:
    """Shot (Poisson) and read (Gaussian) noise on normalised exposure ``x``, clipped at the full well."""
    e = rng.poisson(np.clip(x, 0, 1.5) * full_well).astype(np.float64) + rng.normal(0, read_e, x.shape)
    return np.clip(e / full_well, 0.0, 1.0)


def _encode(y: NDArray[np.float64], jpeg_quality: int | None) -> NDArray[np.uint8]:
    codes = np.clip(np.round(y * 255.0), 0, 255).astype(np.uint8)
    if jpeg_quality is None:
        return codes
    buf = io.BytesIO()
    Image.fromarray(codes).save(buf, format="JPEG", quality=int(jpeg_quality))
    return np.asarray(Image.open(io.BytesIO(buf.getvalue())).convert("RGB"))


def _apply(fns: list, x: NDArray[np.float64]) -> NDArray[np.float64]:
    return np.stack([fns[c](x[..., c]) for c in range(3)], axis=-1)


_RESPONSES = ("gamma", "srgb", "filmic", "s-curve", "knee", "linear-toe", "black-offset", "filmic")
_SCENES = ("blocks", "textured-blocks", "gradient", "mixed", "memorial", "textured-blocks", "mixed")


def make_case(index: int) -> FamilyCase:
    """Case ``index`` of the family (0..N_CASES-1), drawn from a generator seeded by the index."""
    rng = np.random.default_rng(1_000_003 + 7919 * int(index))
    resp_kind = _RESPONSES[index % len(_RESPONSES)]
    scene_kind = _SCENES[(index // 2) % len(_SCENES)]
    resp_label, fns = _response_fns(resp_kind, rng)
    n = int(rng.integers(3, 10))
    stops = float(rng.choice([1.0, 1.5, 2.0, 2.5, 3.0]))
    max_shift = int(rng.choice([0, 4, 12, 25, 40]))
    jpeg_quality = None if rng.random() < 0.5 else int(rng.integers(80, 96))
    full_well = float(10 ** rng.uniform(np.log10(2000), np.log10(40000)))
    read_e = float(rng.uniform(1.0, 6.0))
    phone = index % 8 == 5
    canvas = _scene(scene_kind, rng, HEIGHT + 2 * MAX_SHIFT, WIDTH + 2 * MAX_SHIFT)
    # the middle exposure puts the scene's median at a mid code; the rest 'stops' apart
    t_mid = 0.18
    rel = 2.0 ** (stops * (np.arange(n) - (n - 1) / 2))
    times = t_mid * rel
    # the middle exposure (hdrcap's and OpenCV's reference) unshifted, the others up to max_shift from it
    shifts = [(int(rng.integers(-max_shift, max_shift + 1)), int(rng.integers(-max_shift, max_shift + 1)))
              for _ in range(n)]
    shifts[n // 2] = (0, 0)
    gains = np.ones(n)
    if phone:
        gains = 2.0 ** np.sort(rng.uniform(-0.7, 0.15, n))[::-1]  # long frames darker than their metadata
    frames = []
    for k in range(n):
        dx, dy = shifts[k]
        e = canvas[MAX_SHIFT + dy : MAX_SHIFT + dy + HEIGHT, MAX_SHIFT + dx : MAX_SHIFT + dx + WIDTH]
        x = _expose(e * times[k] * gains[k], full_well, read_e, rng)
        if phone:
            x = _phone_denoise(x, full_well, rng)
        y = _apply(fns, x)
        if phone:
            y = _phone_local_tonemap(y, rng)
        frames.append(_encode(np.clip(y, 0, 1), jpeg_quality))
    label = (f"{scene_kind}, {resp_label}, {n}x{stops:g} stops, shift {max_shift}, "
             f"{'JPEG q%d' % jpeg_quality if jpeg_quality else 'PNG'}, {full_well:.0f} e-"
             + (", phone" if phone else ""))
    return FamilyCase(index=index, label=label, frames=frames, times_s=np.asarray(times), shifts=shifts,
                      inverse_response=_inverse_table(fns), jpeg=jpeg_quality is not None, phone=phone,
                      canvas=canvas)


def _phone_denoise(x: NDArray[np.float64], full_well: float, rng) -> NDArray[np.float64]:
    """Noise reduction whose strength follows the frame's noise (stronger at high ISO)."""
    sigma = rng.uniform(0.6, 1.2) * np.sqrt(2000.0 / full_well)
    return gaussian_filter(x, (sigma, sigma, 0)) if sigma > 0.3 else x


def _phone_local_tonemap(y: NDArray[np.float64], rng) -> NDArray[np.float64]:
    """A local tone mapping: a low-frequency gain in code space that lifts dark surroundings."""
    luma = y.mean(axis=-1)
    base = gaussian_filter(luma, 12.0)
    strength = rng.uniform(0.1, 0.35)
    return y * (1.0 + strength * (0.5 - base))[..., None]
