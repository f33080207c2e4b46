"""`hdrcap calibrate`, `hdrcap curves …` and `hdrcap merge --camera-id` / EXIF identity against a real store file."""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from PIL import Image

from calib.store import CalibrationStore, CameraKey
from capture.cli import main
from capture.radiance_io import read_radiance
from capture.cameras.sim import inverse_response

ROOT = Path(__file__).resolve().parents[2]
SIM = "sim://?width=240&height=180&curve=gamma&seed=3"


def run_cli(args, capsys):
    rc = main([str(a) for a in args])
    out, err = capsys.readouterr()
    return rc, out, err


def store_dump(path: Path):
    db = sqlite3.connect(path)
    rows = db.execute("SELECT * FROM curves ORDER BY id").fetchall()
    db.close()
    return rows


@pytest.mark.slow
@pytest.mark.parametrize("method", ["debevec", "robertson", "mitsunaga-nayar"])
def test_calibrate_sim_camera_each_method(tmp_path, capsys, method):
    store = tmp_path / "s.sqlite"
    rc, out, err = run_cli(["calibrate", "--camera", SIM, "--method", method, "--frames", "5",
                            "--store", store, *(["--plot", tmp_path / "c.png"] if method == "debevec" else [])], capsys)
    assert rc == 0, err
    assert f"in {store}" in out and "stored curve 1 for hdrcap/SimCam/SIM-0003" in out
    with CalibrationStore(store, readonly=True) as st:
        cur = st.current_curve(CameraKey("hdrcap", "SimCam", "SIM-0003"))
        assert cur.id == 1 and cur.curve.summary["n_frames"] == 5 and method.split("-")[0] in cur.curve.method
        # the curve is the camera's (gamma 2.2), not just any monotone curve
        true = 2.2 * np.log2(np.arange(20, 236) / 255.0)
        d = np.log2(cur.curve.inverse[:, 20:236]) - true
        d -= d.mean(axis=1, keepdims=True)
        assert np.sqrt(np.mean(d**2)) < 0.1
    if method == "mitsunaga-nayar":
        assert out.count("exposure ratio") == 4
    if method == "debevec":
        png = tmp_path / "c.png"
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        im = np.asarray(Image.open(png).convert("RGB"))
        assert im.shape[0] > 100 and (im[..., 0] > 200).sum() and (im[..., 2] > 200).sum()


def _write_bracket(tmp_path, n=4, exif=True, make="Canon", model="EOS 550D", serial="42"):
    from capture.bracket import capture_bracket, plan_bracket
    from capture.cameras.sim import SimCamera

    cam = SimCamera(width=200, height=150, curve="srgb", seed=5)
    br = capture_bracket(cam, plan_bracket(1 / 60, 2.0, n, cam.supported_exposures_s()))
    paths = []
    for k, (px, t) in enumerate(zip(br.pixels, br.times_s)):
        p = tmp_path / f"f{k}.jpg"
        im = Image.fromarray(px)
        ex = Image.Exif()
        if exif:
            ex[0x010F], ex[0x0110] = make, model
            ex.get_ifd(0x8769)[0x829A] = float(t)
            ex.get_ifd(0x8769)[0xA431] = serial
            ex.get_ifd(0x8769)[0x8827] = 200
        im.save(p, quality=95, exif=ex)
        paths.append(p)
    return paths, br.times_s


def test_calibrate_from_files_exif_and_times(tmp_path, capsys, monkeypatch):
    paths, times = _write_bracket(tmp_path)
    store = tmp_path / "env.sqlite"
    monkeypatch.setenv("HDRCAP_STORE", str(store))  # no --store: the environment picks the file
    rc, out, err = run_cli(["calibrate", "--from", *paths, "--camera-id", "Canon/EOS 550D/42"], capsys)
    assert rc == 0, err and store.is_file()
    rc, out, err = run_cli(["calibrate", "--from", *paths, "--times", *[repr(float(t)) for t in times],
                            "--camera-id", "lab-cam", "--method", "robertson"], capsys)
    assert rc == 0, err
    with CalibrationStore(store, readonly=True) as st:
        a = st.current_curve(CameraKey("Canon", "EOS 550D", "42"))
        b = st.current_curve(CameraKey.parse("lab-cam"))
        assert a.settings == {"iso": "200"} and a.curve.summary["times_s"] == pytest.approx(list(times), rel=1e-6)
        assert b.curve.summary["times_s"] == pytest.approx(list(times))


def test_curves_list_show_export_import_pin(tmp_path, capsys):
    store = tmp_path / "s.sqlite"
    for _ in range(2):
        assert run_cli(["calibrate", "--camera", SIM, "--frames", "4", "--store", store], capsys)[0] == 0
    rc, out, _ = run_cli(["curves", "--store", store, "list"], capsys)
    assert rc == 0 and len(out.splitlines()) == 2 and "hdrcap/SimCam/SIM-0003" in out
    rc, out, _ = run_cli(["curves", "--store", store, "show", "1"], capsys)
    assert rc == 0 and json.loads(out.split("\n", 1)[1])["summary"]["n_frames"] == 4
    assert run_cli(["curves", "--store", store, "export", "1", "-o", tmp_path / "c.json"], capsys)[0] == 0
    assert run_cli(["curves", "--store", store, "export", "1", "-o", tmp_path / "c.txt", "--format", "csv"],
                   capsys)[0] == 0
    assert (tmp_path / "c.txt").read_text().startswith("code,r,g,b\n0,")
    rc, out, _ = run_cli(["curves", "--store", store, "import", tmp_path / "c.json"], capsys)
    assert rc == 0 and "as curve 3 for hdrcap/SimCam/SIM-0003" in out
    rc, _, err = run_cli(["curves", "--store", store, "import", tmp_path / "c.txt", "--camera-id", "other"], capsys)
    assert rc == 2 and "unsupported curve file type" in err  # the extension decides how a file is read
    (tmp_path / "c.txt").rename(tmp_path / "c2.csv")
    rc, out, _ = run_cli(["curves", "--store", store, "import", tmp_path / "c2.csv", "--camera-id", "other"], capsys)
    assert rc == 0 and "as curve 4 for other" in out
    with CalibrationStore(store, readonly=True) as st:
        np.testing.assert_array_equal(st.get_curve(3).curve.inverse, st.get_curve(1).curve.inverse)
        assert st.current_curve(CameraKey("hdrcap", "SimCam", "SIM-0003")).id == 3
    assert run_cli(["curves", "--store", store, "pin", "1"], capsys)[0] == 0
    rc, out, _ = run_cli(["curves", "--store", store, "list"], capsys)
    assert out.splitlines()[0].split()[0] == "1*"
    with CalibrationStore(store, readonly=True) as st:
        assert st.current_curve(CameraKey("hdrcap", "SimCam", "SIM-0003")).id == 1


def test_merge_picks_the_stored_curve(tmp_path, capsys):
    paths, _ = _write_bracket(tmp_path, n=3)
    store = tmp_path / "s.sqlite"
    rc, out, err = run_cli(["calibrate", "--from", *paths, "--camera-id", "Canon/EOS 550D/42", "--store", store],
                           capsys)
    assert rc == 0, err
    rc, out, err = run_cli(["merge", *paths, "--store", store, "-o", tmp_path / "a.exr"], capsys)
    assert rc == 0, err and f"store:{store}#1" in out  # EXIF identity picked curve 1
    _, meta = read_radiance(tmp_path / "a.exr")
    assert meta["curve"] == f"store:{store}#1"
    assert run_cli(["curves", "--store", store, "import", tmp_path / "missing.csv", "--camera-id", "x"],
                   capsys)[0] == 2
    np.savetxt(tmp_path / "lin.csv", np.c_[np.arange(256), np.tile(np.arange(1, 257) / 129.0, (3, 1)).T],
               delimiter=",", header="code,r,g,b", comments="", fmt=["%d", "%.17g", "%.17g", "%.17g"])
    assert run_cli(["curves", "--store", store, "import", tmp_path / "lin.csv", "--camera-id", "bench"],
                   capsys)[0] == 0
    rc, out, err = run_cli(["merge", *paths, "--store", store, "--camera-id", "bench", "-o", tmp_path / "b.exr"],
                           capsys)
    assert rc == 0, err and f"store:{store}#2" in out
    a, _ = read_radiance(tmp_path / "a.exr")
    b, _ = read_radiance(tmp_path / "b.exr")
    assert not np.allclose(a, b, rtol=0.05)  # a different curve really was used
    rc, _, err = run_cli(["merge", *paths, "--store", store, "--camera-id", "nobody", "-o", tmp_path / "c.exr"],
                         capsys)
    assert rc == 2 and "no curve stored for nobody" in err and not (tmp_path / "c.exr").exists()


@pytest.mark.parametrize(
    "args, message",
    [
        (["calibrate"], "give --camera URI or --from"),
        (["calibrate", "--from", "{f0}", "{f1}"], "--from needs --camera-id"),
        (["calibrate", "--from", "{f0}", "{f1}", "--camera-id", "a/b"], "MAKE/MODEL/SERIAL"),
        (["calibrate", "--from", "{f0}", "{f1}", "--camera-id", "x", "--times", "1/60"], "--times gives 1 values"),
        (["calibrate", "--from", "{f0}", "{nope}", "--camera-id", "x"], "nope.png: no such file"),
        (["calibrate", "--camera", SIM, "--frames", "1"], "--frames 1"),
        (["calibrate", "--camera", SIM, "--plot", "{tmp}/c.jpg"], "c.jpg: unsupported output format '.jpg' (use .png)"),
        (["curves", "show", "99"], "no curve with id 99"),
        (["curves", "pin", "99"], "no curve with id 99"),
        (["curves", "export", "1", "-o", "{tmp}/no/dir/c.json"], "does not exist"),
        (["curves", "import", "{bad}", "--camera-id", "x"], "header must be 'code,r,g,b'"),
        (["curves", "import", "{tmp}/c.csv"], "carries no camera identity"),
    ],
)
def test_bad_input_exit_2_one_line_store_intact(tmp_path, capsys, args, message):
    store = tmp_path / "s.sqlite"
    assert run_cli(["calibrate", "--camera", SIM, "--frames", "3", "--store", store], capsys)[0] == 0
    assert run_cli(["curves", "--store", store, "export", "1", "-o", tmp_path / "c.csv"], capsys)[0] == 0
    px = np.full((20, 20, 3), 100, np.uint8)
    for k in range(2):
        cv2.imwrite(str(tmp_path / f"f{k}.png"), px)
    (tmp_path / "bad.csv").write_text("a,b\n")
    before = store_dump(store)
    fmt = {"f0": tmp_path / "f0.png", "f1": tmp_path / "f1.png", "nope": tmp_path / "nope.png",
           "tmp": tmp_path, "bad": tmp_path / "bad.csv"}
    argv = [a.format(**fmt) for a in args]
    argv = argv[:1] + ["--store", str(store)] + argv[1:] if argv[0] == "curves" else argv + ["--store", str(store)]
    rc, out, err = run_cli(argv, capsys)
    assert rc == 2
    assert err.startswith("hdrcap: error: ") and message in err and err.count("\n") == 1
    assert store_dump(store) == before


def test_cli_subprocess_no_traceback(tmp_path):
    """Through the real entry point: exit 2, one line, no traceback, nothing written."""
    p = subprocess.run([sys.executable, "-m", "capture.cli", "curves", "--store", str(tmp_path / "s.sqlite"),
                        "show", "1"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode == 2 and "Traceback" not in p.stderr and p.stderr.count("\n") == 1


def test_calibrate_stores_a_noise_model_that_merge_uses(tmp_path, capsys):
    """`calibrate` fits the sensor's noise (photon transfer) and stores it; `merge` of that camera uses it."""
    import cv2

    from calib.store import CalibrationStore, CameraKey
    from capture.bracket import capture_bracket, plan_bracket
    from capture.cli import main
    from capture.radiance_io import read_radiance
    from capture.cameras.sim import SimCamera

    store = tmp_path / "store.sqlite"
    uri = "sim://?scene=window&curve=filmic&width=240&height=180&full_well=4000&seed=3"
    assert main(["calibrate", "--camera", uri, "--frames", "5", "--store", str(store)]) == 0
    assert "stored noise model" in capsys.readouterr().out
    cam = SimCamera.from_uri(uri)
    key = CameraKey(cam.identity.make, cam.identity.model, cam.identity.serial)
    with CalibrationStore(store, readonly=True) as s:
        model = s.current_noise_model(key)
    assert model is not None
    assert abs(1.0 / model.value["gain"] - 4000) / 4000 < 0.2  # electrons at white, within 20 %
    br = capture_bracket(cam, plan_bracket(1 / 60, 2.0, 3, cam.supported_exposures_s()))
    paths = []
    for i, f in enumerate(br.frames):
        p = tmp_path / f"f{i}.png"
        cv2.imwrite(str(p), cv2.cvtColor(f.pixels, cv2.COLOR_RGB2BGR))
        paths.append(str(p))
    out = tmp_path / "m.exr"
    args = ["merge", *paths, "--times", *(repr(float(t)) for t in br.times_s), "--store", str(store),
            "--camera-id", f"{key.make}/{key.model}/{key.serial}", "-o", str(out)]
    assert main(args) == 0
    _, meta = read_radiance(out)
    assert meta["noise_model"].startswith(f"store:{store}#{model.id}")


def _marked_bracket(sim_bracket, tmp_path):
    """A sim bracket as PNG files with a pure-blue marker block in every other frame (as memorial's scans)."""
    _, br = sim_bracket(curve="gamma", shake=0, width=320, height=240)
    paths = []
    for k, p in enumerate(br.pixels):
        q = p.copy()
        if k % 2 == 0:
            q[40:200, 20:180] = (0, 0, 255)
        path = tmp_path / f"f{k}.png"
        cv2.imwrite(str(path), q[..., ::-1])
        paths.append(path)
    times = [f"{t:.10g}" for t in br.times_s]
    return paths, times


def _stored_error(store: Path, name: str, curve: str = "gamma") -> float:
    with CalibrationStore(store, readonly=True) as st:
        inv = st.current_curve(CameraKey.parse(name)).curve.inverse
    d = np.log2(inv[:, 10:246]) - np.log2(inverse_response(curve)[:, 10:246])
    d -= d.mean(axis=1, keepdims=True)
    return float(np.sqrt(np.mean(d**2)))


def test_calibrate_mask_file_and_marker_colour(sim_bracket, tmp_path, capsys):
    paths, times = _marked_bracket(sim_bracket, tmp_path)
    store = tmp_path / "s.sqlite"
    base = ["calibrate", "--from", *paths, "--times", *times, "--store", store]
    assert run_cli([*base, "--camera-id", "plain"], capsys)[0] == 0
    assert run_cli([*base, "--camera-id", "colour", "--mask-colour", "0,0,255"], capsys)[0] == 0
    keep = np.full((240, 320), 255, np.uint8)
    keep[40:200, 20:180] = 0
    cv2.imwrite(str(tmp_path / "keep.png"), keep)
    assert run_cli([*base, "--camera-id", "file", "--mask", tmp_path / "keep.png"], capsys)[0] == 0
    plain, colour, file = (_stored_error(store, n) for n in ("plain", "colour", "file"))
    print(f"[calibrate --mask] curve error plain {plain:.4f} colour {colour:.4f} file {file:.4f} stops RMS")
    assert colour < 0.05 and file < 0.05, (colour, file)
    assert plain > 10 * max(colour, file), (plain, colour, file)
    # exactly the API's masked solve on the same frames
    from calib.debevec import calibrate_debevec

    px = [cv2.imread(str(p))[..., ::-1] for p in paths]
    from calib.sampling import default_sampling

    # the CLI's default sampling for PNG files, on the masked pixels of the registered frames
    api = calibrate_debevec(px, [float(t) for t in times], mask=keep > 0, sampling=default_sampling(False)).inverse
    with CalibrationStore(store, readonly=True) as st:
        for name in ("colour", "file"):
            np.testing.assert_allclose(st.current_curve(CameraKey.parse(name)).curve.inverse, api, rtol=1e-9)


def test_calibrate_mask_errors(sim_bracket, tmp_path, capsys):
    paths, times = _marked_bracket(sim_bracket, tmp_path)
    store = tmp_path / "s.sqlite"
    base = ["calibrate", "--from", *paths, "--times", *times, "--store", store, "--camera-id", "x"]
    cv2.imwrite(str(tmp_path / "small.png"), np.full((10, 10), 255, np.uint8))
    cv2.imwrite(str(tmp_path / "black.png"), np.zeros((240, 320), np.uint8))
    (tmp_path / "junk.png").write_bytes(b"not an image")
    cases = [(["--mask", tmp_path / "small.png"], "small.png: 10×10 but the frames are 320×240"),
             (["--mask", tmp_path / "black.png"], "the mask leaves no pixel"),
             (["--mask", tmp_path / "junk.png"], "junk.png: not an image"),
             (["--mask", tmp_path / "none.png"], "none.png: no such file"),
             (["--mask-colour", "0,0"], "--mask-colour 0,0: expected R,G,B"),
             (["--mask-colour", "0,0,256"], "--mask-colour 0,0,256: expected R,G,B")]
    for extra, msg in cases:
        rc, out, err = run_cli([*base, *extra], capsys)
        assert rc == 2 and msg in err and "Traceback" not in err, (extra, err)
        assert len(err.strip().splitlines()) == 1
    assert not store.exists() or store_dump(store) == []


def test_calibrate_sampling_defaults_by_file_kind_and_refuses_other_methods(sim_bracket, tmp_path, capsys):
    """PNG frames and the same frames as JPEG files: pairs (with MTB registration) by default, and for JPEG a
    curve closer to the truth than the bracket histograms give there.
    Robertson and Mitsunaga–Nayar take the same choice; `--sampling both` (two sample sets in one fit) is
    Debevec's and Robertson's only, so with Mitsunaga–Nayar it is a one-line error and nothing is stored."""
    _, br = sim_bracket(curve="srgb", scene="window", seed=5, width=640, height=480)
    times = [f"{t:.10g}" for t in br.times_s]
    store = tmp_path / "s.sqlite"
    for ext in ("png", "jpg"):
        paths = []
        for k, p in enumerate(br.pixels):
            path = tmp_path / f"f{k}.{ext}"
            cv2.imwrite(str(path), p[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, 90])
            paths.append(path)
        for sampling in (None, "bracket"):
            name = f"{ext}-{sampling or 'default'}"
            args = ["calibrate", "--from", *paths, "--times", *times, "--store", store, "--camera-id", name]
            rc, out, _ = run_cli(args + ([] if sampling is None else ["--sampling", sampling]), capsys)
            assert rc == 0
            used = sampling or "pairs"
            assert f"(method debevec, {used} sampling," in out
    rc, out, _ = run_cli(["calibrate", "--from", *paths, "--times", *times, "--store", store, "--camera-id",
                          "jpg-robertson", "--method", "robertson"], capsys)
    assert rc == 0 and "(method robertson, pairs sampling," in out
    err = {n: _stored_error(store, n, "srgb") for n in ("png-default", "jpg-default", "jpg-bracket", "jpg-robertson")}
    assert err["jpg-robertson"] < 0.03
    assert err["png-default"] < 0.01 and err["jpg-default"] < 0.03 and err["jpg-bracket"] > 3 * err["jpg-default"]
    rc, out, _ = run_cli(["calibrate", "--from", *paths, "--times", *times, "--store", store, "--camera-id",
                          "jpg-mn", "--method", "mitsunaga-nayar"], capsys)
    assert rc == 0 and "(method mitsunaga-nayar, pairs sampling," in out
    assert _stored_error(store, "jpg-mn", "srgb") < 0.015  # the whole bracket's histograms: 0.022
    before = store_dump(store)
    rc, out, e = run_cli(["calibrate", "--from", *paths, "--times", *times, "--store", store, "--camera-id", "x",
                          "--method", "mitsunaga-nayar", "--sampling", "both"], capsys)
    assert rc == 2 and "--sampling both" in e and "mitsunaga-nayar" in e and len(e.strip().splitlines()) == 1
    assert store_dump(store) == before



def test_calibrate_jpeg_files_too_small_for_pairs_take_the_whole_bracket(sim_bracket, tmp_path, capsys):
    """JPEG files choose the pair sampling, but two small frames mostly clipped around leave it too few
    samples: the command then solves from the whole bracket's histograms and says so in its line; asked
    for explicitly, `--sampling pairs` is a one-line error instead."""
    _, br = sim_bracket(width=96, height=72, count=2, ev_step=2.0)
    paths = []
    for k, p in enumerate(br.pixels):
        paths.append(tmp_path / f"f{k}.jpg")
        cv2.imwrite(str(paths[-1]), p[..., ::-1])
    times = [f"{t:.10g}" for t in br.times_s]
    base = ["calibrate", "--from", *paths, "--times", *times, "--store", tmp_path / "s.sqlite"]
    rc, out, _ = run_cli([*base, "--camera-id", "small"], capsys)
    assert rc == 0 and "(method debevec, bracket sampling," in out
    rc, _, err = run_cli([*base, "--camera-id", "small2", "--sampling", "pairs"], capsys)
    assert rc == 2 and "under-determined" in err and len(err.strip().splitlines()) == 1
