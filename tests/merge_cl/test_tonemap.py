"""Tone mapping: OpenCL operators against float64 numpy references, the bilateral grid against the exact
bilateral filter, paper properties, the dispatch, the pipeline's preview and `hdrcap tonemap`.

Tolerance (kernels vs reference_tonemap.py, float32 vs float64): every pixel within 1 8-bit level and at
most 0.1 % of the channel values off by that one level (rounding ties, and Reinhard-local scale choices
that flip where |V| sits on ε). Input: the simulated camera's noise-free radiance (window scene, a lamp
and a sunlit window, ~9 decades of dynamic range).
"""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

import reference_tonemap as ref
from capture.cli import EXIT_OK, EXIT_USAGE, main
from capture.pipeline import process_bracket
from capture.radiance_io import write_radiance
from merge_cl.tonemap import OPERATORS, drago, durand, reinhard_global, reinhard_local, tonemap
from merge_cl.tonemap_durand import bilateral_grid

DATA = Path(os.environ.get("HDRCAP_TEST_DATA", Path(__file__).resolve().parents[2] / ".." / "shared" / "data"))

REFERENCES = {
    "reinhard": ref.reinhard_global,
    "reinhard-local": ref.reinhard_local,
    "drago": ref.drago,
    "durand": ref.durand,
}


@pytest.fixture(scope="module")
def scene(sim_bracket) -> np.ndarray:
    cam, br = sim_bracket(count=3, width=240, height=180)
    return cam.truth.radiance(br.frames[1]).astype(np.float32)


def _levels(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.abs(a.astype(np.int16) - b.astype(np.int16))


def _assert_matches(ours: np.ndarray, theirs: np.ndarray) -> None:
    d = _levels(ours, theirs)
    assert ours.shape == theirs.shape and ours.dtype == np.uint8
    assert d.max() <= 1, f"max difference {d.max()} levels"
    assert np.mean(d > 0) <= 1e-3, f"{np.mean(d > 0):.2%} of values differ"


@pytest.mark.parametrize(
    "operator, params",
    [
        ("reinhard", {}),
        ("reinhard", {"key": 0.36, "white": 5e4}),
        ("reinhard-local", {}),
        ("reinhard-local", {"key": 0.09, "phi": 4.0, "epsilon": 0.1}),
        ("drago", {}),
        ("drago", {"bias": 0.7}),
        ("durand", {}),
        ("durand", {"contrast": 20.0, "sigma_space": 6.0, "sigma_range": 0.25}),
    ],
)
def test_kernels_match_float64_reference(scene, operator, params):
    ours = tonemap(scene, operator, **params)
    theirs = ref.encode_srgb8(REFERENCES[operator](scene.astype(np.float64), **params))
    _assert_matches(ours, theirs)
    assert 20 < ours.mean() < 235, "a usable preview is neither black nor white"


@pytest.mark.parametrize("operator", list(OPERATORS))
def test_kernels_match_reference_at_an_odd_size(scene, operator):
    """237×171: the width is not a multiple of the 16-column strips of the Reinhard-local blurs (their
    padded plane columns) nor of the reduction chunks; the height not a multiple of the 128-row strips."""
    crop = np.ascontiguousarray(scene[:171, :237])
    _assert_matches(tonemap(crop, operator), ref.encode_srgb8(REFERENCES[operator](crop.astype(np.float64))))


@pytest.mark.parametrize("operator", list(OPERATORS))
def test_negative_channels_count_as_zero_as_in_the_reference(scene, operator):
    """EXR maps from other tools carry negative values (ringing, colour conversions): every operator takes a
    negative channel as 0, in its luminance and in its output, as the reference does (the global operator's
    log-average and pixel kernels once used the raw values: the pixel below went black, the log-average
    of every operator that shares it moved)."""
    m = scene.copy()
    m[::7, ::5, 1] = -0.5 * m[::7, ::5, 0]  # green negative on a grid of pixels
    m[10, 10] = (2.0, -1.0, 0.5)
    _assert_matches(tonemap(m, operator), ref.encode_srgb8(REFERENCES[operator](m.astype(np.float64))))


@pytest.mark.parametrize("h, w", [(1, 1), (3, 17), (16, 1), (7, 129), (130, 64)])
def test_reinhard_local_tiny_and_thin_maps(scene, h, w):
    """Maps narrower than one 16-column vector, single rows and columns, exact multiples of 16."""
    crop = np.ascontiguousarray(scene[40:40 + h, 60:60 + w])
    _assert_matches(reinhard_local(crop), ref.encode_srgb8(ref.reinhard_local(crop.astype(np.float64))))


def test_operators_differ_from_each_other(scene):
    """Guards against a dispatch that maps every name to the same function."""
    outs = {name: tonemap(scene, name) for name in OPERATORS}
    names = list(outs)
    for i, a in enumerate(names):
        for b in names[i + 1:]:
            assert np.mean(_levels(outs[a], outs[b]) > 5) > 0.01, (a, b)


def test_bilateral_grid_kernel_matches_numpy_grid(scene):
    logi = np.log10(scene.astype(np.float64) @ ref.DURAND_WEIGHTS + 1e-6)
    ours = bilateral_grid(logi, 7.0, 0.4)
    theirs = ref.bilateral_grid(logi, 7.0, 0.4)
    assert np.abs(ours - theirs).max() < 1e-4


def test_bilateral_grid_approximates_exact_bilateral(scene):
    """The documented approximation: base layer within 0.015 log10 on average, 0.1 at worst (small image)."""
    small = cv2.resize(scene, (128, 96), interpolation=cv2.INTER_AREA).astype(np.float64)
    logi = np.log10(small @ ref.DURAND_WEIGHTS + 1e-6)
    exact = ref.bilateral_brute_force(logi, 6.0, 0.4)
    approx = bilateral_grid(logi, 6.0, 0.4)
    err = np.abs(approx - exact)
    assert err.mean() < 0.015 and err.max() < 0.1, (err.mean(), err.max())
    # a plain Gaussian of the same σ_s (no range kernel) is far worse: the grid really preserves edges
    gauss = ref.gaussian_blur(logi, 6.0)
    assert np.abs(gauss - exact).mean() > 5 * err.mean()
    ours = durand(small.astype(np.float32), sigma_space=6.0)
    brute = ref.encode_srgb8(ref.durand(small, sigma_space=6.0, brute_force=True))
    d = _levels(ours, brute)
    assert d.mean() < 1.5 and np.percentile(d, 99) <= 6, (d.mean(), np.percentile(d, 99))


def test_bilateral_grid_keeps_a_step_edge():
    img = np.zeros((40, 60))
    img[:, 30:] = 3.0  # 3 decades, far above σ_r = 0.4
    out = bilateral_grid(img, 5.0, 0.4)
    assert np.abs(out - img).max() < 1e-3


def test_reinhard_local_with_no_tolerance_is_the_global_operator(scene):
    """ε → 0: every pixel stops at the smallest scale (σ = 1/4 px), so Ld → Lm / (1 + Lm).

    Only beside edges of 10^3 and more (lamp, window) do the σ = 1/4 px side taps (3e-4) still matter."""
    local = reinhard_local(scene, epsilon=1e-12)
    glob = reinhard_global(scene, white=1e30)
    d = _levels(local, glob)
    assert np.mean(d <= 1) > 0.985 and np.mean(d <= 3) > 0.995


def test_reinhard_local_dodges_and_burns(scene):
    """Against Lm / (1 + Lm), the local operator darkens pixels whose surround is brighter than they are
    (burning, e.g. beside the lamp) and brightens others (dodging, where V1(s_m) < Lm)."""
    local = reinhard_local(scene).astype(np.int16)
    glob = reinhard_global(scene, white=1e30).astype(np.int16)
    d = (local - glob).max(axis=2) + (local - glob).min(axis=2)
    lw = ref.luminance(scene)
    surround = ref.gaussian_blur(lw, 1.6**8 / 4.0) / np.maximum(lw, 1e-12)
    burnt, dodged = d < -5, d > 5
    assert 0.005 < np.mean(burnt | dodged) < 0.3
    assert burnt.sum() > 20 and dodged.sum() > 20
    assert np.median(surround[burnt]) > 1.5


def test_drago_maps_the_brightest_pixel_to_white_and_is_monotone():
    ramp = np.logspace(-3, 4, 256)[None, :, None].repeat(3, axis=2).repeat(2, axis=0).astype(np.float32)
    out = drago(ramp)[0, :, 1].astype(int)
    assert out[-1] == 255
    assert np.all(np.diff(out) >= 0) and out[0] < 20
    brighter = drago(ramp, bias=0.6)[0, :, 1].astype(int)  # lower bias: more contrast kept in the darks
    assert brighter[64:200].mean() > out[64:200].mean()


def test_colours_keep_their_ratios():
    """A pure-red pixel stays pure red for every operator (colour scaled by Ld / Lw)."""
    img = np.full((16, 16, 3), 0.5, np.float32)
    img[4:8, 4:8] = (3.0, 0.0, 0.0)
    for name in OPERATORS:
        out = tonemap(img, name)
        assert out[5, 5, 1] == 0 and out[5, 5, 2] == 0 and out[5, 5, 0] > 0, name
        assert len(set(out[12, 12].tolist())) == 1, name  # grey stays grey


def test_dispatch_refuses_bad_input(scene):
    with pytest.raises(ValueError, match="unknown tone-mapping operator 'mantiuk'"):
        tonemap(scene, "mantiuk")
    with pytest.raises(ValueError, match="no option 'bias'"):
        tonemap(scene, "reinhard", bias=0.8)
    with pytest.raises(ValueError, match="bias must be between 0 and 1"):
        tonemap(scene, "drago", bias=1.5)
    bad = scene.copy()
    bad[3, 4, 1] = np.nan
    for name in OPERATORS:
        with pytest.raises(ValueError, match="1 NaN or infinite"):
            tonemap(bad, name)
    with pytest.raises(ValueError, match="H×W×3"):
        tonemap(scene[..., 0], "durand")
    # counted in the luminance pass: whole vectors and the pixel-by-pixel tail (237 × 171 leaves 15
    # pixels after the last 16-pixel vector), NaN and both infinities
    odd = np.ascontiguousarray(scene[:171, :237])
    odd[0, 0, 0] = np.inf
    odd[90, 100, 2] = -np.inf
    odd[-1, -1, 1] = np.nan
    odd[-1, -2, 0] = np.nan
    for name in OPERATORS:
        with pytest.raises(ValueError, match="has 4 NaN or infinite"):
            tonemap(odd, name)


def test_pipeline_preview_uses_the_chosen_operator(sim_bracket):
    cam, br = sim_bracket(count=3, width=160, height=120)
    res = process_bracket(br.pixels, br.times_s, inverse_response=cam.truth.inverse_response,
                          align=False, tonemap_operator="drago")
    assert np.array_equal(res.preview, tonemap(res.radiance, "drago"))
    assert not np.array_equal(res.preview, tonemap(res.radiance, "reinhard"))
    with pytest.raises(ValueError, match="tonemap_operator 'nope'"):
        process_bracket(br.pixels, br.times_s, align=False, tonemap_operator="nope")


# ---- hdrcap tonemap ----------------------------------------------------------------------------------

def _cli(capsys, argv):
    code = main(argv)
    return code, capsys.readouterr()


@pytest.fixture()
def exr(tmp_path, scene) -> Path:
    return write_radiance(tmp_path / "in.exr", scene, {"camera": "sim"}, float32=True)


@pytest.mark.parametrize("operator", list(OPERATORS))
def test_cli_writes_the_operator_output(tmp_path, capsys, exr, scene, operator):
    out = tmp_path / "out.png"  # lossless, so the file must hold exactly the operator's output
    code, cap = _cli(capsys, ["tonemap", str(exr), "-o", str(out), "--operator", operator])
    assert code == EXIT_OK, cap.err
    got = cv2.cvtColor(cv2.imread(str(out)), cv2.COLOR_BGR2RGB)
    assert np.array_equal(got, tonemap(scene, operator))
    assert [p.name for p in tmp_path.iterdir() if ".tmp" in p.name] == []


def test_cli_passes_operator_options(tmp_path, capsys, exr, scene):
    out = tmp_path / "out.png"
    code, cap = _cli(capsys, ["tonemap", str(exr), "-o", str(out), "--operator", "durand",
                              "--contrast", "12", "--sigma-space", "4"])
    assert code == EXIT_OK, cap.err
    got = cv2.cvtColor(cv2.imread(str(out)), cv2.COLOR_BGR2RGB)
    assert np.array_equal(got, durand(scene, contrast=12.0, sigma_space=4.0))


def _write_nan_pfm(path: Path, scene: np.ndarray) -> Path:
    bad = scene.copy()
    bad[0, 0, 0] = np.nan
    cv2.imwrite(str(path), cv2.cvtColor(bad, cv2.COLOR_RGB2BGR))
    return path


@pytest.mark.parametrize(
    "make_input, extra, message",
    [
        (lambda d, s: d / "missing.exr", [], "missing.exr: no such file"),
        (lambda d, s: (d / "junk.exr").write_bytes(b"not an exr") and d / "junk.exr", [], "junk.exr: not a readable"),
        (lambda d, s: _write_nan_pfm(d / "nan.pfm", s), [], "nan.pfm: radiance map has 1 NaN"),
        (lambda d, s: write_radiance(d / "ok.exr", s), ["--operator", "drago", "--bias", "1.5"], "ok.exr: bias must be"),
        (lambda d, s: write_radiance(d / "ok.exr", s), ["--operator", "reinhard", "--bias", "0.5"], "ok.exr: operator 'reinhard' has no option 'bias'"),
        (lambda d, s: write_radiance(d / "ok.exr", s), ["--operator", "mantiuk"], "--operator mantiuk: unknown"),
    ],
)
def test_cli_bad_input_names_the_file(tmp_path, capsys, scene, make_input, extra, message):
    src = make_input(tmp_path, scene)
    out = tmp_path / "out.jpg"
    code, cap = _cli(capsys, ["tonemap", str(src), "-o", str(out), *extra])
    assert code == EXIT_USAGE
    assert message in cap.err and cap.err.count("\n") == 1 and "Traceback" not in cap.err
    assert not out.exists() and not [p for p in tmp_path.iterdir() if ".tmp" in p.name]


@pytest.mark.parametrize("target, message", [("out.tif", "out.tif: unsupported output format"),
                                             ("nodir/out.jpg", "does not exist")])
def test_cli_bad_output_names_the_file(tmp_path, capsys, exr, target, message):
    code, cap = _cli(capsys, ["tonemap", str(exr), "-o", str(tmp_path / target)])
    assert code == EXIT_USAGE and message in cap.err and cap.err.count("\n") == 1


@pytest.mark.real_data
def test_cli_real_radiance_map(tmp_path, capsys):
    """Debevec's memorial.hdr (header with a VIEW= line first) through every operator."""
    src = DATA / "memorial" / "memorial.hdr"
    if not src.is_file():
        pytest.skip(f"real data not found at {src} (set HDRCAP_TEST_DATA)")
    for name in OPERATORS:
        out = tmp_path / f"{name}.jpg"
        code, cap = _cli(capsys, ["tonemap", str(src), "-o", str(out), "--operator", name])
        assert code == EXIT_OK, cap.err
        img = cv2.imread(str(out))
        assert img.shape == (768, 512, 3) and 20 < img.mean() < 235, name


def test_srgb8_encoder_rounds_exactly_at_every_code_boundary():
    """The bucket-table encoder (tonemap.cl srgb8) equals float64 IEC 61966-2-1 rounding, also one
    float32 step either side of each of the 255 code boundaries; negatives, 0, NaN -> 0; >= 1 -> 255."""
    from merge_cl.tonemap_common import const_buffer, encode_srgb8, in_buffer, srgb8_host_tables

    _, t = srgb8_host_tables()
    edges = t[:255]
    rng = np.random.default_rng(0)
    v = np.concatenate([
        edges, np.nextafter(edges, np.float32(0)), np.nextafter(edges, np.float32(2)),
        np.exp(rng.uniform(np.log(1e-7), np.log(2.0), 20000)).astype(np.float32),
        np.array([-1.0, 0.0, 1.0, 5.0, np.inf], np.float32),
    ]).astype(np.float32)
    v = np.concatenate([v, np.zeros((-v.size) % 3, np.float32)])
    rgb = np.ascontiguousarray(v.reshape(1, -1, 3))
    npix = rgb.shape[1]
    got = encode_srgb8(in_buffer(rgb), const_buffer(np.ones(npix, np.float32)), (1, npix)).ravel()
    np.testing.assert_array_equal(got, ref.encode_srgb8(v.astype(np.float64)))
    nan = np.full((1, 1, 3), np.nan, np.float32)
    assert encode_srgb8(in_buffer(nan), const_buffer(np.ones(1, np.float32)), (1, 1)).ravel().tolist() == [0, 0, 0]
