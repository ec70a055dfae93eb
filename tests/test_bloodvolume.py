"""Blood volume from images: HSV segmentation, the Beer–Lambert calibration, the CLI (calibrate, estimate, curve).

The images are synthetic: a pale tissue bowl under a pool of dyed water whose flat surface sits at a given level,
rendered per channel by Beer–Lambert (blood attenuates G and B strongly, R weakly), with pixel noise, in BGR; and
realistic-looking frames (``tests/_realistic_frames.py``: uneven pools with thin margins, specular highlights,
uneven lighting, tissue-colour variation, another attenuation and a veiling glare) estimated with a calibration
made on the plain bowl frames.
"""

from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import _realistic_frames as RF
import cv2
import numpy as np
import pytest

from hemosuction.tools import bloodvolume_cli
from hemosuction.tools.bloodvolume import (
    Calibration,
    HSVThresholds,
    blood_mask,
    calibrate,
    depth_map,
    estimate,
    segment,
)

H, W = 120, 160
PIXEL_AREA = 0.01
"""cm² per pixel (1 mm pixels)."""
TISSUE = np.array([170.0, 185.0, 220.0])
"""I0, pale pink tissue (B, G, R)."""
MU = np.array([8.0, 6.0, 0.4])
"""Attenuation of the dyed water (B, G, R) [1/cm]."""
CALIBRATION_LEVELS = (0.3, 0.6, 1.0)
HELD_OUT_LEVELS = (0.2, 0.45, 0.8, 1.2)


def _cli(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="hemosuction")
    bloodvolume_cli.register(parser.add_subparsers())
    args = parser.parse_args(argv)
    return args.func(args)


def render(level: float, seed: int, noise: float = 1.5, shape=(H, W)) -> tuple[np.ndarray, float]:
    """A BGR image of the pool whose surface is at ``level`` [cm] above the bowl's bottom, and its true volume."""
    h, w = shape
    yy, xx = np.mgrid[0:h, 0:w]
    bowl = 1.2 * (((xx - w / 2) / (0.375 * w)) ** 2 + ((yy - h / 2) / (0.375 * h)) ** 2)  # tissue height [cm]
    depth = np.maximum(level - bowl, 0.0)
    image = TISSUE * np.exp(-MU * depth[..., None]) + np.random.default_rng(seed).normal(0.0, noise, (h, w, 3))
    return np.clip(np.rint(image), 0, 255).astype(np.uint8), float(depth.sum() * PIXEL_AREA)


@pytest.fixture(scope="module")
def calib() -> Calibration:
    images, volumes = zip(*(render(level, seed) for seed, level in enumerate(CALIBRATION_LEVELS)))
    return calibrate(list(images), list(volumes), PIXEL_AREA)


def test_segmentation_takes_red_on_both_sides_of_hue_zero_and_leaves_pale_tissue():
    """Reds of hue ≈ 2 and ≈ 175 (OpenCV) are blood; pale tissue, a saturated green and a dark pixel are not."""
    colours_bgr = [(20, 30, 200), (60, 10, 200), (170, 185, 220), (30, 200, 30), (3, 3, 12)]
    image = np.array([colours_bgr], dtype=np.uint8)
    hues = cv2.cvtColor(image, cv2.COLOR_BGR2HSV)[0, :, 0]
    assert hues[0] < 10 and hues[1] > 170  # the two sides of hue 0
    assert segment(image).tolist() == [[True, True, False, False, False]]
    one_range = HSVThresholds(hue_ranges=[(0, 10)])
    assert segment(image, one_range).tolist() == [[True, False, False, False, False]]


def test_volume_within_5_percent_on_images_not_used_in_calibration(calib):
    """Held-out levels, inside and outside the calibrated range, are estimated within 5 % of the true volume."""
    errors = []
    for seed, level in enumerate(HELD_OUT_LEVELS, start=100):
        image, truth = render(level, seed)
        errors.append(abs(estimate(image, calib).volume_ml - truth) / truth)
    assert max(errors) < 0.05, errors
    # Blood attenuates B and G far more than R, and the fit finds that.
    b, g, r = calib.attenuation
    assert b > g > 5 * r > 0


def test_calibration_round_trips_through_json(calib, tmp_path):
    """A saved calibration loads back to the same estimates."""
    path = calib.save(tmp_path / "calib.json")
    again = Calibration.load(path)
    image, _ = render(0.5, 7)
    assert estimate(image, again).volume_ml == pytest.approx(estimate(image, calib).volume_ml, rel=1e-12)


def test_bad_calibration_input_is_named():
    """Fewer than two volumes, a count mismatch, images of different sizes, a bad pixel area: ValueErrors."""
    a, va = render(0.4, 0)
    b, vb = render(0.8, 1)
    small, vs = render(0.8, 2, shape=(60, 80))
    with pytest.raises(ValueError, match="at least two"):
        calibrate([a], [va], PIXEL_AREA)
    with pytest.raises(ValueError, match="one volume per image"):
        calibrate([a, b], [va], PIXEL_AREA)
    with pytest.raises(ValueError, match="different sizes"):
        calibrate([a, small], [va, vs], PIXEL_AREA)
    with pytest.raises(ValueError, match="pixel area"):
        calibrate([a, b], [va, vb], float("nan"))
    with pytest.raises(ValueError, match="finite"):
        calibrate([a, b], [va, float("inf")], PIXEL_AREA)


def test_estimate_refuses_an_image_of_another_size(calib):
    """The pixel area belongs to the calibration's image size; another size is an error that says both."""
    image, _ = render(0.5, 3, shape=(60, 80))
    with pytest.raises(ValueError, match="80x60.*160x120"):
        estimate(image, calib)


def _calibration_files(folder):
    """The calibration levels rendered to PNG files in ``folder``: (paths, true volumes [ml])."""
    paths, volumes = [], []
    for seed, level in enumerate(CALIBRATION_LEVELS):
        image, v = render(level, seed)
        paths.append(str(folder / f"cal{seed}.png"))
        cv2.imwrite(paths[-1], image)
        volumes.append(v)
    return paths, volumes


def test_cli_calibrate_estimate_and_curve(tmp_path, capsys):
    """calibrate writes JSON, estimate prints JSON with volume_ml, curve writes a CSV (first frame = 1) and a PNG."""
    paths, volumes = _calibration_files(tmp_path)
    volumes = [str(v) for v in volumes]
    calib_path = tmp_path / "calib.json"
    assert _cli(["bloodvolume", "calibrate", *paths, "--volumes", *volumes, "--pixel-area", str(PIXEL_AREA),
                 "--out", str(calib_path)]) == 0
    assert json.loads(calib_path.read_text())["format"] == "hemosuction-bloodvolume-calibration"
    capsys.readouterr()

    image, truth = render(0.7, 42)
    cv2.imwrite(str(tmp_path / "frame.png"), image)
    assert _cli(["bloodvolume", "estimate", str(tmp_path / "frame.png"), "--calib", str(calib_path)]) == 0
    printed = json.loads(capsys.readouterr().out)
    assert printed["volume_ml"] == pytest.approx(truth, rel=0.05)

    frames = tmp_path / "frames"
    frames.mkdir()
    levels = (1.0, 0.8, 0.6, 0.4)
    for k, level in enumerate(levels):
        cv2.imwrite(str(frames / f"f{k:03d}.png"), render(level, 50 + k)[0])
    out = tmp_path / "curve.csv"
    assert _cli(["bloodvolume", "curve", str(frames), "--calib", str(calib_path), "--out", str(out)]) == 0
    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
    normalized = [float(r["normalized"]) for r in rows]
    assert len(rows) == 4 and normalized[0] == 1.0 and all(np.diff(normalized) < 0)
    truths = [render(level, 0)[1] for level in levels]
    np.testing.assert_allclose(normalized, np.array(truths) / truths[0], rtol=0.06)
    assert (tmp_path / "curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_bad_input_exits_2_with_the_message(tmp_path, capsys):
    """One volume, or frames of different sizes, give exit 2 and the reason on stderr (no traceback)."""
    image, v = render(0.5, 0)
    cv2.imwrite(str(tmp_path / "a.png"), image)
    assert _cli(["bloodvolume", "calibrate", str(tmp_path / "a.png"), "--volumes", str(v), "--pixel-area", "0.01",
                 "--out", str(tmp_path / "c.json")]) == 2
    err = capsys.readouterr().err
    assert "at least two" in err and "Traceback" not in err and not (tmp_path / "c.json").exists()

    images = [render(0.4, 1)[0], render(0.8, 2)[0]]
    calib = calibrate(images, [render(0.4, 1)[1], render(0.8, 2)[1]], PIXEL_AREA)
    calib.save(tmp_path / "c.json")
    frames = tmp_path / "frames"
    frames.mkdir()
    cv2.imwrite(str(frames / "0.png"), images[0])
    cv2.imwrite(str(frames / "1.png"), render(0.4, 3, shape=(60, 80))[0])
    assert _cli(["bloodvolume", "curve", str(frames), "--calib", str(tmp_path / "c.json"), "--out",
                 str(tmp_path / "curve.csv")]) == 2
    assert "different sizes" in capsys.readouterr().err
    # a render's frames from step 0, before any blood: the curve is not normalised, and the reason points to the
    # render's --control-only
    rendered = tmp_path / "rendered"
    rendered.mkdir()
    cv2.imwrite(str(rendered / "frame_00000.png"), render(0.0, 4)[0])
    cv2.imwrite(str(rendered / "frame_00005.png"), images[1])
    assert _cli(["bloodvolume", "curve", str(rendered), "--calib", str(tmp_path / "c.json"), "--out",
                 str(tmp_path / "curve.csv")]) == 2
    assert "frame_00000.png shows no blood" in (err := capsys.readouterr().err) and "--control-only" in err
    assert _cli(["bloodvolume", "estimate", str(tmp_path / "missing.png"), "--calib", str(tmp_path / "c.json")]) == 2
    assert "missing.png" in capsys.readouterr().err


def test_cli_bad_output_paths_are_refused_before_reading_frames(tmp_path, capsys):
    """`curve` and `calibrate` check --out (and --png) first: a folder, a file used as a folder or a device is exit
    2 naming the flag; a folder made for --out goes again when a later check fails."""
    (tmp_path / "file.txt").write_text("x")
    cases = [
        (["curve", str(tmp_path / "frames"), "--calib", "c.json", "--out", str(tmp_path)], "--out", "is a folder"),
        (["curve", str(tmp_path / "frames"), "--calib", "c.json", "--out", str(tmp_path / "new" / "c.csv"),
          "--png", str(tmp_path / "file.txt" / "c.png")], "--png", "is a file, not a folder"),
        (["calibrate", "a.png", "b.png", "--volumes", "1", "2", "--pixel-area", "0.01", "--out", "/dev/null"],
         "--out", "not a regular file"),
    ]
    for argv, flag, words in cases:
        assert _cli(["bloodvolume", *argv]) == 2
        err = capsys.readouterr().err
        assert f"{flag} " in err and words in err and "Traceback" not in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file.txt"]


# ----------------------------------------------------------------------------------------------------------
# Realistic frames (issue 17, item 7): thin margins, highlights, uneven lighting, tissue colour, another model.
# ----------------------------------------------------------------------------------------------------------

LEGACY = {"local_background": False, "margin_px": 0, "highlights": False}
"""The new features off: the estimator as it was before issue 17 item 7."""


@pytest.fixture(scope="module")
def plain_calib() -> Calibration:
    """Calibrated on plain bowl frames (the estimator's own model), as a user would on a dish of known volumes."""
    images, volumes = RF.calibration_set()
    return calibrate(images, volumes, RF.PIXEL_AREA)


def _error(image, truth: float, calib: Calibration) -> float:
    return (estimate(image, calib).volume_ml - truth) / truth


def _plain(depth, light=None, alpha=None, tissue=None, seed: int = 0) -> tuple[np.ndarray, float]:
    """A frame of the calibration's own attenuation (no veil) with one ingredient of the realistic frames added."""
    shape = depth.shape
    image = RF.compose(depth, np.broadcast_to(RF.TISSUE, shape + (3,)) if tissue is None else tissue,
                       np.ones(shape) if light is None else light, np.zeros(shape) if alpha is None else alpha,
                       np.random.default_rng(seed), mu=RF.MU, veil=0.0)
    return image, float(depth.sum() * RF.PIXEL_AREA)


def _bowl(level: float) -> np.ndarray:
    yy, xx = np.mgrid[0:RF.H, 0:RF.W]
    return np.maximum(level - 1.2 * (((xx - RF.W / 2) / (0.375 * RF.W)) ** 2
                                     + ((yy - RF.H / 2) / (0.375 * RF.H)) ** 2), 0.0)


def test_realistic_frames_within_5_percent_each(plain_calib):
    """Every frame of the fixed realistic set (16 seeds, 0.9–6.3 ml, rendered with another model than the
    calibration's) is estimated within 5 %; with the new features off most are not (so the test can fail)."""
    frames = RF.frame_set()
    volumes = [v for _, v in frames]
    assert min(volumes) < 1.0 and max(volumes) > 6.0  # the set spans a range of volumes
    errors = np.array([_error(image, v, plain_calib) for image, v in frames])
    assert np.abs(errors).max() <= 0.05, np.round(100 * errors, 1).tolist()
    assert np.abs(errors).mean() <= 0.03, np.round(100 * errors, 1).tolist()
    legacy = Calibration(**{**vars(plain_calib), **LEGACY})
    old = np.array([_error(image, v, legacy) for image, v in frames])
    assert (np.abs(old) > 0.05).sum() >= 8 and np.abs(old).max() > 0.15, np.round(100 * old, 1).tolist()


def test_black_pixels_are_not_read_as_deep_blood(plain_calib):
    """A black patch on a pool (the sensor without signal there, a frame gone black): every channel clipped, so the
    channels' fallback weights read its absorbance ln(I0 / 0.5) as blood 5–7 cm deep, and the margins grew into it
    (a trial's lab frame: 12.0 ml read as 22.5 with a 20 x 20 black patch). It is not blood and is reported as
    unreadable; the pool outside it reads as before, and a blown-out white frame is unreadable too."""
    image, truth = _plain(_bowl(0.45))
    clean = estimate(image, plain_calib)
    spoiled = image.copy()
    patch = np.zeros(image.shape[:2], bool)
    h, w = image.shape[:2]
    patch[h // 2 - 8: h // 2 + 8, w // 2 - 30: w // 2 - 14] = True  # on the pool, off its middle
    spoiled[patch] = 0
    found = estimate(spoiled, plain_calib)
    inside = float(np.sum(depth_map(image, plain_calib)[patch]) * plain_calib.pixel_area)
    assert inside > 0.05 * truth  # the patch hid blood
    assert found.volume_ml == pytest.approx(clean.volume_ml - inside, abs=0.01 * truth)
    assert found.unreadable_share == pytest.approx(patch.mean()) and clean.unreadable_share == 0.0
    assert np.all(depth_map(spoiled, plain_calib)[patch] == 0.0)
    white = estimate(np.full_like(image, 255), plain_calib)
    assert white.volume_ml == 0.0 and white.unreadable_share == 1.0


def test_a_grey_object_beside_the_pool_is_not_read_as_blood(plain_calib):
    """A grey object (the tool's shaft, (40, 40, 40)) at the pool's edge is dark in every channel alike: the depth's
    fit, its brightness held to the tissue's spread, read it as blood and the margins grew into it (a trial's frame
    of 11.3 ml read 20.0). By its colour, the brightness left free, it is no blood: not counted, and unknown, since
    it may hide blood under it."""
    from hemosuction.tools.bloodvolume import depth_and_unknown

    image, truth = _plain(_bowl(0.45))
    clean = estimate(image, plain_calib)
    blood = depth_map(image, plain_calib) > 0
    ys, xs = np.nonzero(blood)
    patch = np.zeros(blood.shape, bool)
    y0, x0 = int(ys.mean()), int(xs.max())  # the pool's right edge, half on it and half off
    patch[y0 - 8: y0 + 8, x0 - 8: x0 + 8] = True
    spoiled = image.copy()
    spoiled[patch] = 40
    found = estimate(spoiled, plain_calib)
    depth, unknown = depth_and_unknown(spoiled, plain_calib)
    under = float(np.sum(depth_map(image, plain_calib)[patch]) * plain_calib.pixel_area)
    assert found.volume_ml <= clean.volume_ml - 0.5 * under  # what it hides is not counted, and nothing more is
    assert np.all(depth[patch & unknown] == 0.0) and (patch & unknown).sum() >= 0.3 * patch.sum()
    assert found.unreadable_share > 0.3 * patch.mean()


def test_cli_calibrate_warns_of_frames_where_something_covers_the_pool(tmp_path, capsys):
    """A calibration frame with a grey object over the pool's edge: the volume given counts the blood under it, the
    reading cannot see it, so the fit would scale every reading up; calibrate says so, naming the frame."""
    paths, volumes = _calibration_files(tmp_path)
    image = cv2.imread(paths[-1])
    blood = segment(image)
    ys, xs = np.nonzero(blood)
    y0, x0 = int(ys.mean()), int(xs.max())
    image[y0 - 8: y0 + 8, x0 - 8: x0 + 8] = 40
    cv2.imwrite(paths[-1], image)
    capsys.readouterr()
    assert _cli(["bloodvolume", "calibrate", *paths, "--volumes", *[str(v) for v in volumes], "--pixel-area",
                 str(PIXEL_AREA), "--out", str(tmp_path / "c.json")]) == 0
    err = capsys.readouterr().err
    assert "dark pixels beside the pool without blood's colour (the tool, a shadow) in " in err, err
    assert Path(paths[-1]).name in err and "calibrate on frames where nothing covers the pool" in err
    fit = json.loads((tmp_path / "c.json").read_text())["fit"]
    assert fit["unknown_beside_blood"][-1] >= 20 and fit["unknown_beside_blood"][0] == 0


def test_cli_curve_leaves_a_black_or_blown_frame_out(tmp_path, capsys):
    """A black and a white frame in a folder: no volume in the curve (an empty pool there read as 100 % removed),
    empty cells, and a warning naming them; estimate warns of what its volume could not see."""
    paths, volumes = _calibration_files(tmp_path)
    calib_path = tmp_path / "calib.json"
    assert _cli(["bloodvolume", "calibrate", *paths, "--volumes", *[str(v) for v in volumes], "--pixel-area",
                 str(PIXEL_AREA), "--out", str(calib_path)]) == 0
    frames = tmp_path / "frames"
    frames.mkdir()
    for k, level in enumerate((1.0, 0.8, 0.6)):
        cv2.imwrite(str(frames / f"f{k:03d}.png"), render(level, 50 + k)[0])
    first = cv2.imread(str(frames / "f000.png"))
    cv2.imwrite(str(frames / "f001.png"), np.zeros_like(first))
    cv2.imwrite(str(frames / "f002.png"), np.full_like(first, 255))
    half = render(0.5, 60)[0]
    half[: half.shape[0] // 2] = 0
    cv2.imwrite(str(frames / "f003.png"), half)  # half black: read, over the other half, and said so
    speck = render(0.45, 61)[0]
    speck[:31, :31] = 0  # 5 %: as much as the tool in view leaves unknown, no news
    cv2.imwrite(str(frames / "f004.png"), speck)
    capsys.readouterr()
    out = tmp_path / "curve.csv"
    assert _cli(["bloodvolume", "curve", str(frames), "--calib", str(calib_path), "--out", str(out)]) == 0
    with open(out, newline="") as f:
        rows = list(csv.DictReader(f))
    assert [r["volume_ml"] == "" for r in rows] == [False, True, True, False, False] and rows[0]["normalized"] == "1"
    captured = capsys.readouterr()
    assert "1 frame(s) cannot be read in part (black, blown out white off the blood, or dark beside the blood " \
        "without its colour, as the tool's shaft), so their volume is of the rest only: f003.png (50%)" in captured.err
    assert "2 frame(s) show nothing over more than 50% of their pixels (black or blown out) and have no volume" \
        in captured.err and "f001.png, f002.png" in captured.err
    assert _cli(["bloodvolume", "estimate", str(frames / "f001.png"), "--calib", str(calib_path)]) == 0
    captured = capsys.readouterr()
    assert json.loads(captured.out)["unreadable_share"] == 1.0
    assert "f001.png: 100% of its pixels cannot be read" in captured.err and "no reading of the pool" in captured.err
    cv2.imwrite(str(frames / "f000.png"), np.zeros_like(first))
    assert _cli(["bloodvolume", "curve", str(frames), "--calib", str(calib_path), "--out", str(out)]) == 2
    assert "the first frame f000.png shows nothing over more than 50% of its pixels" in capsys.readouterr().err
    (bad := tmp_path / "other.json").write_text('{"format": "something else"}')
    assert _cli(["bloodvolume", "estimate", str(frames / "f003.png"), "--calib", str(bad)]) == 2
    assert f"{bad}: " in capsys.readouterr().err  # which of a user's files it is


def test_a_highlight_on_a_pool_keeps_its_volume(plain_calib):
    """Two saturated highlights on a pool: counted as blood with the depth around them (within 1 %), where
    reading them as no blood loses volume; a highlight on the dry tissue is not counted."""
    depth = _bowl(0.8)
    alpha = np.maximum(RF._blob(depth.shape, 80, 60, 1.5, 2.0), RF._blob(depth.shape, 60, 50, 1.2, 2.0))
    image, truth = _plain(depth, alpha=alpha)
    result = estimate(image, plain_calib)
    assert abs(result.volume_ml - truth) / truth < 0.01 and result.highlight_pixels > 50
    off = Calibration(**{**vars(plain_calib), "highlights": False})
    assert _error(image, truth, off) < -0.02

    dry = RF._blob(depth.shape, 12, 12, 1.5, 2.0)
    image, truth = _plain(depth, alpha=dry)
    result = estimate(image, plain_calib)
    assert result.highlight_pixels == 0 and abs(result.volume_ml - truth) / truth < 0.01
    assert not blood_mask(image, plain_calib)[8:17, 8:17].any()


def test_uneven_lighting_alone_does_not_bias_the_volume(plain_calib):
    """A vignetting (0.85 in the corners) times a ±20 % gradient over the calibration's own model: within 1.5 % at
    three levels, where one global I0 is off by more."""
    yy, xx = np.mgrid[0:RF.H, 0:RF.W]
    u, v = (xx - RF.W / 2) / (RF.W / 2), (yy - RF.H / 2) / (RF.H / 2)
    light = (1 - 0.3 * (u**2 + v**2) / 2) * (1 + 0.15 * u)
    glob = Calibration(**{**vars(plain_calib), "local_background": False})
    for level in (0.4, 0.6, 0.8):
        image, truth = _plain(_bowl(level), light=light, seed=int(10 * level))
        assert abs(_error(image, truth, plain_calib)) < 0.015, level
        assert abs(_error(image, truth, glob)) > 0.03, level


def test_tissue_of_another_colour_does_not_bias_the_volume(plain_calib):
    """Tissue darker and redder than the calibration's, with a smooth ±4 % texture: within 2 % (the I0 comes from
    the frame's own tissue), where the calibration's I0 is far off."""
    rng = np.random.default_rng(3)
    tissue = RF.TISSUE * np.array([0.92, 0.9, 0.95]) * np.exp(0.04 * RF.smooth_field(rng, (RF.H, RF.W), 50))[..., None]
    image, truth = _plain(_bowl(0.8), tissue=tissue)
    assert abs(_error(image, truth, plain_calib)) < 0.02
    assert abs(_error(image, truth, Calibration(**{**vars(plain_calib), "local_background": False}))) > 0.1


def test_thin_margins_are_counted(plain_calib):
    """A thin sheet (0.12 cm) whose rim tapers to 0 over 15 pixels, 5 % of its volume thinner than the 0.03 cm the
    saturation threshold needs: within 1 % with the margins grown, more than 5 % short without; the margins do not
    spread over the tissue."""
    yy, xx = np.mgrid[0:RF.H, 0:RF.W]
    r = np.hypot(xx - RF.W / 2, yy - RF.H / 2)
    depth = 0.12 * np.clip((40 - r) / 15, 0, 1) ** 2
    image, truth = _plain(depth)
    assert abs(_error(image, truth, plain_calib)) < 0.01
    assert _error(image, truth, Calibration(**{**vars(plain_calib), "margin_px": 0})) < -0.05
    mask = blood_mask(image, plain_calib)
    assert mask[depth > 0.005].mean() > 0.95 and not mask[r > 44].any()


def test_calibration_settings_round_trip_and_version_1_still_loads(plain_calib, tmp_path):
    """Version 2 files keep the settings; a version 1 file (no settings) loads with the new features off; a bad
    setting is a ValueError naming it."""
    custom = Calibration(**{**vars(plain_calib), "margin_px": 3, "highlights": False})
    again = Calibration.load(custom.save(tmp_path / "c.json"))
    assert (again.local_background, again.margin_px, again.highlights) == (True, 3, False)
    data = json.loads((tmp_path / "c.json").read_text())
    assert data["version"] == 2
    for key in ("local_background", "margin_px", "highlights"):
        del data[key]
    data["version"] = 1
    old = Calibration.from_dict(data)
    assert (old.local_background, old.margin_px, old.highlights) == (False, 0, False)
    data["version"] = 3
    with pytest.raises(ValueError, match="version 3"):
        Calibration.from_dict(data)
    with pytest.raises(ValueError, match="margin_px"):
        Calibration(**{**vars(plain_calib), "margin_px": -1})
    with pytest.raises(ValueError, match="local_background"):
        Calibration(**{**vars(plain_calib), "local_background": "yes"})
    images, volumes = RF.calibration_set()
    with pytest.raises(ValueError, match="margin_px"):
        calibrate(images, volumes, RF.PIXEL_AREA, margin_px=2.5)


def test_cli_calibrate_warns_when_it_misses_its_own_images(tmp_path, capsys):
    """One volume given twice too large: the fit cannot match every image, and the command says so."""
    paths, volumes = _calibration_files(tmp_path)
    volumes = [str(2 * v if k == 0 else v) for k, v in enumerate(volumes)]
    assert _cli(["bloodvolume", "calibrate", *paths, "--volumes", *volumes, "--pixel-area", str(PIXEL_AREA),
                 "--out", str(tmp_path / "calib.json")]) == 0
    assert "warning: the calibration misses its own images by up to" in capsys.readouterr().err


def test_cli_calibrate_takes_an_image_of_the_empty_cavity_at_0_ml(tmp_path, capsys):
    """An image of 0 ml among the calibration's (a render's first frame) has no relative error (``null`` in the
    JSON): the command still ends with exit 0 and its summary, and no traceback (it raised a TypeError after
    writing the calibration). The empty image fits near 0 ml, so no warning; one given as 0 ml that shows blood is
    named in a warning."""
    paths, volumes = _calibration_files(tmp_path)
    empty, _ = render(0.0, 99)
    cv2.imwrite(str(tmp_path / "empty.png"), empty)
    out = tmp_path / "calib.json"
    assert _cli(["bloodvolume", "calibrate", str(tmp_path / "empty.png"), *paths, "--volumes", "0",
                 *map(str, volumes), "--pixel-area", str(PIXEL_AREA), "--out", str(out)]) == 0
    captured = capsys.readouterr()
    printed = json.loads(captured.out)
    assert printed["relative_error"][0] is None and "Traceback" not in captured.err
    assert "warning" not in captured.err and out.exists()
    assert _cli(["bloodvolume", "calibrate", paths[1], *paths, "--volumes", "0", *map(str, volumes),
                 "--pixel-area", str(PIXEL_AREA), "--out", str(tmp_path / "bad.json")]) == 0
    assert "cal1.png, given as 0 ml, reads" in capsys.readouterr().err


def test_estimate_takes_the_calibration_by_the_flag_run_uses(tmp_path, capsys):
    """``bloodvolume estimate`` takes the calibration as ``--calibration``, the name ``run --observe DIR`` uses, and
    as ``--calib``: the two give the same estimate."""
    paths, volumes = _calibration_files(tmp_path)
    calib_path = tmp_path / "calib.json"
    assert _cli(["bloodvolume", "calibrate", *paths, "--volumes", *map(str, volumes), "--pixel-area",
                 str(PIXEL_AREA), "--out", str(calib_path)]) == 0
    cv2.imwrite(str(tmp_path / "frame.png"), render(0.7, 42)[0])
    capsys.readouterr()
    outs = []
    for flag in ("--calibration", "--calib"):
        assert _cli(["bloodvolume", "estimate", str(tmp_path / "frame.png"), flag, str(calib_path)]) == 0
        outs.append(json.loads(capsys.readouterr().out)["volume_ml"])
    assert outs[0] == outs[1] > 0


def test_a_calibration_with_an_empty_cavity_estimates_as_its_fit_did(tmp_path):
    """Calibrated with ``--background`` (the empty cavity: I0 per pixel), the calibration keeps that image, so an
    estimate of one of its own images gives the fit's value, also after a round trip through its JSON. (It kept
    only the image's median: an estimate then took I0 from the image's own tissue and read a new user's frames up
    to 43 % below the fit.)"""
    images, volumes = zip(*(render(level, seed) for seed, level in enumerate(CALIBRATION_LEVELS)))
    empty, _ = render(0.0, 99)
    cal = calibrate(list(images), list(volumes), PIXEL_AREA, background_image=empty)
    assert cal.background_image is not None and cal.background_image.shape == empty.shape
    cal.save(tmp_path / "c.json")
    loaded = Calibration.load(tmp_path / "c.json")
    np.testing.assert_array_equal(loaded.background_image, empty)
    for image, fitted in zip(images, cal.fit["estimated_ml"]):
        assert estimate(image, cal).volume_ml == pytest.approx(fitted, rel=1e-9)
        assert estimate(image, loaded).volume_ml == pytest.approx(fitted, rel=1e-9)
    without = calibrate(list(images), list(volumes), PIXEL_AREA)
    assert without.background_image is None and "background_image_png" not in without.to_dict()


def test_a_per_pixel_area_map_gives_volumes_and_the_thickness_itself(tmp_path, capsys):
    """Through a tilted camera each pixel covers its own area. Calibrated with that map (``--pixel-area MAP.npy``,
    as ``hemosuction render`` writes it), held-out volumes are within 5 % and the thickness read from a frame (what
    ``run --observe`` multiplies by the camera's own areas) is the true one; calibrated with the map's mean, the
    volumes still fit but the thickness is off by the pool's area over the mean (the re-trial's 45 %)."""
    from hemosuction.tools.bloodvolume import depth_map

    yy, xx = np.mgrid[0:H, 0:W]
    area = 0.004 + 0.03 * (xx / W) ** 2  # [cm²]: the pool in the middle sits where pixels are smaller than on average

    def frame(level, seed):
        bowl = 1.2 * (((xx - W / 2) / (0.375 * W)) ** 2 + ((yy - H / 2) / (0.375 * H)) ** 2)
        depth = np.maximum(level - bowl, 0.0)
        image = TISSUE * np.exp(-MU * depth[..., None]) + np.random.default_rng(seed).normal(0.0, 1.5, (H, W, 3))
        return np.clip(np.rint(image), 0, 255).astype(np.uint8), depth, float(np.sum(depth * area))

    cal_frames = [frame(level, seed) for seed, level in enumerate(CALIBRATION_LEVELS)]
    images, volumes = [f[0] for f in cal_frames], [f[2] for f in cal_frames]
    mapped = calibrate(images, volumes, area)
    flat = calibrate(images, volumes, float(area.mean()))
    assert mapped.pixel_area_map is not None and flat.pixel_area_map is None
    image, depth, truth = frame(0.8, 41)
    assert estimate(image, mapped).volume_ml == pytest.approx(truth, rel=0.05)
    thick = depth_map(image, mapped)
    assert thick.sum() == pytest.approx(depth.sum(), rel=0.05)
    assert abs(depth_map(image, flat).sum() / depth.sum() - 1.0) > 0.1  # the mean is not the pool's area
    # The map goes through the JSON and the CLI.
    mapped.save(tmp_path / "m.json")
    again = Calibration.load(tmp_path / "m.json")
    np.testing.assert_array_equal(again.pixel_area_map, mapped.pixel_area_map)
    assert estimate(image, again).volume_ml == estimate(image, mapped).volume_ml
    np.save(tmp_path / "area.npy", area.astype(np.float32))
    paths = []
    for k, im in enumerate(images):
        paths.append(str(tmp_path / f"c{k}.png"))
        cv2.imwrite(paths[-1], im)
    assert _cli(["bloodvolume", "calibrate", *paths, "--volumes", *map(str, volumes), "--pixel-area",
                 str(tmp_path / "area.npy"), "--out", str(tmp_path / "cli.json")]) == 0
    assert Calibration.load(tmp_path / "cli.json").pixel_area_map.shape == (H, W)
    np.save(tmp_path / "small.npy", area[:10, :10])
    assert _cli(["bloodvolume", "calibrate", *paths, "--volumes", *map(str, volumes), "--pixel-area",
                 str(tmp_path / "small.npy"), "--out", str(tmp_path / "bad.json")]) == 2
    assert "--pixel-area: pixel area map: 10x10 pixels, the images are 160x120" in capsys.readouterr().err


def test_frames_of_hemosuction_render_read_within_five_percent_while_the_suction_works(tmp_path):
    """`hemosuction render` frames (case1, fixed-middle, 64 pixels wide), calibrated on warm-up frames with the empty
    cavity: the control phase's frames read within 5 % of the render's own volume, with no highlight found (a
    render has none).
    (The highlight test compared the raw frame with the empty frame smoothed, which the void beside the cavity's rim
    darkens: bare tissue there read as a highlight on blood, and a new user's estimates ran 6–35 % high once the
    suction moved the pool.)"""
    from hemosuction.tools import cli

    out = tmp_path / "r"
    assert cli.main(["render", "--scene", "case1", "--policy", "fixed-middle", "--warmup", "40", "--steps", "20",
                     "--every", "5", "--width", "64", "--device", "cpu", "--out", str(out)]) == 0
    info = json.loads((out / "render.json").read_text())
    frames = {f["step"]: f for f in info["frames"]}
    read = lambda f: cv2.imread(str(out / f["frame"]))  # noqa: E731
    warm = [frames[s] for s in (10, 20, 30, 40)]
    cal = calibrate([read(f) for f in warm], [f["volume_ml"] for f in warm], np.load(out / "pixel_area.npy"),
                    background_image=cv2.imread(str(out / "empty.png")))
    control = [f for f in info["frames"] if f["phase"] == "control"]
    assert len(control) >= 4
    for f in control:
        got = estimate(read(f), cal)
        assert got.volume_ml == pytest.approx(f["volume_ml"], rel=0.05), (f["step"], got, f["volume_ml"])
        assert got.highlight_pixels == 0
