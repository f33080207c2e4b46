"""RAW frames: a 12-bit linear bracket (the simulated camera's raw mode, ``sim://?raw=12``) merges linearly.

A DNG is not generated here (no DNG writer among the dependencies); rawpy decoding is
checked for its error path, and the merge's linear path with the sim's raw frames.
"""

from __future__ import annotations

import numpy as np
import pytest

from capture.pipeline import process_bracket
from capture.raw import RawDecodeError, decode_raw
from tests.metrics import log2_errors_after_scale, rms


def test_raw_bracket_merges_linearly(sim_bracket):
    cam, br = sim_bracket(count=3, ev_step=2.0, raw_bits=12, width=160, height=120)
    assert br.frames[0].pixels.dtype == np.uint16 and br.frames[0].meta.bit_depth == 12
    res = process_bracket(br.pixels, br.times_s, align=False, preview=False)
    assert res.curve_source == "linear"
    truth = cam.truth.radiance(br.frames[0])
    x = truth[..., None] * br.times_s  # seen well exposed by some frame
    mask = ((x > 0.01) & (x < 0.9)).any(axis=-1)
    err = rms(log2_errors_after_scale(res.radiance, truth, mask))
    assert err < 0.08, err  # measured 0.059 (shot + read noise of single-frame pixels)


def test_undecodable_raw_is_a_one_line_error(tmp_path):
    with pytest.raises(RawDecodeError, match="IMG_0001.CR2: not a decodable RAW file"):
        decode_raw(b"\x00" * 1000, "IMG_0001.CR2")
    p = tmp_path / "x.dng"
    p.write_bytes(b"II*\x00garbage")
    with pytest.raises(RawDecodeError, match="x.dng"):
        decode_raw(p)
