"""``hemosuction bloodvolume``: blood volume from endoscope images (paper §IV-B, Fig. 7).

    hemosuction bloodvolume calibrate IMAGES… --volumes V… --pixel-area A --out calib.json
    hemosuction bloodvolume estimate IMAGE --calibration calib.json    prints one JSON object with volume_ml
    hemosuction bloodvolume curve FOLDER --calibration calib.json --out curve.csv [--png curve.png] [--fps 30]

Blood is segmented by HSV thresholds (OpenCV units: hue 0-179, saturation and value 0-255; red wraps around hue 0,
so the default takes hues 0-10 and 170-179), grown into its thin margins and with the specular highlights on it
counted; its depth comes from a per-channel Beer-Lambert fit to images of known volumes, over the tissue colour seen
around the blood in each frame (which follows uneven lighting); volume = sum over blood pixels of depth [cm] x pixel
area [cm^2] = ml. See tools/bloodvolume.py for the model.
"""

from __future__ import annotations

import argparse
import json
import sys

from .cli_types import integer, number

MAX_VOLUME_ML = 10_000.0
"""Largest --volumes entry [ml]: 10 l, twice an adult's blood."""
MAX_PIXEL_AREA = 100.0
"""Largest --pixel-area [cm^2 per pixel]: a 10 cm x 10 cm pixel; a larger one is a unit mistake."""
MAX_SMOOTH = 1000.0
"""Largest --smooth sigma [pixels]."""
MAX_FPS = 1e6
"""Largest --fps [1/s]."""


def _hue_range(text: str) -> tuple[int, int]:
    try:
        lo, hi = (int(v) for v in text.replace(",", "-").split("-"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected LOW-HIGH in 0-179 (OpenCV hue), got {text!r}") from None
    if not 0 <= lo <= hi <= 179:
        raise argparse.ArgumentTypeError(f"need 0 <= LOW <= HIGH <= 179, got {text!r}")
    return lo, hi


POOR_FIT = 0.1
"""A calibration that misses one of its own images' volumes by more than this share is reported (stderr)."""


def register(subparsers) -> None:
    """Add the ``bloodvolume`` subcommand and its actions."""
    parser = subparsers.add_parser(
        "bloodvolume",
        help="blood volume from endoscope images: calibrate, estimate, suction curve",
        description=(
            "Blood volume from images (paper §IV-B): HSV segmentation, a Beer-Lambert depth model fitted per colour "
            "channel to images of known volumes, volume = sum of depth x pixel area over the blood pixels. Lengths "
            "in cm, areas in cm^2 per pixel, volumes in ml (= cm^3)."
        ),
    )
    actions = parser.add_subparsers(dest="bloodvolume_action", metavar="ACTION")
    parser.set_defaults(func=lambda args: (parser.print_help(), 2)[1])

    cal = actions.add_parser(
        "calibrate",
        help="fit the depth model to images of known volumes",
        description="Fit the Beer-Lambert depth model (per channel) to two or more images of known blood volumes, all "
                    "of one size, taken with the camera and lighting of the later estimates; write it as JSON.",
    )
    cal.add_argument("images", nargs="+", metavar="IMAGE", help="images of the cavity holding known volumes")
    cal.add_argument("--volumes", nargs="+", type=number(0.0, MAX_VOLUME_ML), required=True, metavar="V",
                     help=f"the volume each image shows [ml], in [0, {MAX_VOLUME_ML:g}], in the same order")
    cal.add_argument("--pixel-area", type=_pixel_area, required=True, metavar="A|MAP.npy",
                     help=f"tissue area one pixel covers [cm^2 per pixel], in (0, {MAX_PIXEL_AREA:g}]; or a .npy "
                          "file of it per pixel, the images' size (a tilted camera: 'hemosuction render' writes "
                          "its pixel_area.npy), kept in the calibration")
    cal.add_argument("--background", metavar="IMAGE",
                     help="an image of the empty cavity for the tissue colour I0 (default: the non-blood pixels)")
    cal.add_argument("--hue", type=_hue_range, action="append", metavar="LOW-HIGH",
                     help="a blood hue range in OpenCV units 0-179; repeat for red's two ranges "
                          "(default 0-10 and 170-179)")
    cal.add_argument("--sat-min", type=integer(0, 255), default=100,
                     help="lowest blood saturation, 0-255 (default 100)")
    cal.add_argument("--sat-max", type=integer(0, 255), default=255, help="highest blood saturation (default 255)")
    cal.add_argument("--val-min", type=integer(0, 255), default=20, help="lowest blood value, 0-255 (default 20)")
    cal.add_argument("--val-max", type=integer(0, 255), default=255, help="highest blood value (default 255)")
    cal.add_argument("--smooth", type=number(0.0, MAX_SMOOTH), default=1.0, metavar="PX",
                     help=f"Gaussian sigma applied to every image before segmentation and depth [pixels], in "
                          f"[0, {MAX_SMOOTH:g}] (default 1; 0: off); kept in the calibration")
    cal.add_argument("--out", required=True, metavar="JSON", help="the calibration file to write")
    cal.set_defaults(func=_calibrate)

    est = actions.add_parser("estimate", help="the blood volume one image shows (prints JSON)",
                             description="Print one JSON object: image, volume_ml, blood_pixels, area_cm2, "
                                         "mean_depth_cm, highlight_pixels.")
    est.add_argument("image", metavar="IMAGE")
    est.add_argument("--calibration", "--calib", dest="calib", required=True, metavar="JSON",
                     help="a file written by 'bloodvolume calibrate' (the flag's name in 'run --observe DIR'; "
                     "--calib is the same flag)")
    est.set_defaults(func=_estimate)

    curve = actions.add_parser(
        "curve",
        help="volume over a folder of frames, normalised by the first (Fig. 7): CSV and PNG",
        description="Estimate every image of a folder (sorted by name; png, jpg, bmp, tif) and write the volume and "
                    "the volume normalised by the first frame as CSV, and a plot of the normalised curve as PNG.",
    )
    curve.add_argument("folder", metavar="FOLDER")
    curve.add_argument("--calibration", "--calib", dest="calib", required=True, metavar="JSON",
                       help="a file written by 'bloodvolume calibrate'")
    curve.add_argument("--out", required=True, metavar="CSV", help="columns frame,file,[time_s,]volume_ml,normalized")
    curve.add_argument("--png", metavar="PNG", help="the plot (default: --out with the suffix .png)")
    curve.add_argument("--fps", type=number(0.0, MAX_FPS, strict_minimum=True), metavar="HZ",
                       help="frame rate, to add a time column and axis [1/s]")
    curve.set_defaults(func=_curve)


def _fail(message: str) -> int:
    print(f"hemosuction bloodvolume: {message}", file=sys.stderr)
    return 2


def _pixel_area(text: str):
    """--pixel-area: a number, or the path of a .npy map (read here, so a bad one is a usage error naming the
    flag)."""
    if text.lower().endswith(".npy"):
        import numpy as np

        try:
            area = np.load(text, allow_pickle=False)
        except FileNotFoundError:
            raise argparse.ArgumentTypeError(f"no such file {text!r}") from None
        except (OSError, ValueError) as exc:
            raise argparse.ArgumentTypeError(f"{text!r} is not a .npy array ({exc})") from None
        if area.ndim != 2 or not np.issubdtype(area.dtype, np.number) or not np.all(np.isfinite(area)) \
                or area.min() < 0 or not area.max() > 0 or area.max() > MAX_PIXEL_AREA:
            raise argparse.ArgumentTypeError(f"{text!r}: expected an (H, W) map of areas in [0, {MAX_PIXEL_AREA:g}] "
                                             f"cm^2, some > 0; got shape {area.shape}")
        return area
    return number(0.0, MAX_PIXEL_AREA, strict_minimum=True)(text)


def _calibrate(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .bloodvolume import HSVThresholds, calibrate, read_image
    from .outputs import OutputError, OutputPaths

    with OutputPaths() as outputs:  # the output checked before the images are read; no empty folder left
        try:
            outputs.file("--out", args.out)
            if len(args.images) != len(args.volumes):
                raise ValueError(f"{len(args.images)} images but {len(args.volumes)} --volumes (one volume per image)")
            thresholds = HSVThresholds(hue_ranges=args.hue or [(0, 10), (170, 179)], sat_min=args.sat_min,
                                       sat_max=args.sat_max, val_min=args.val_min, val_max=args.val_max)
            images = [read_image(p) for p in args.images]
            background = read_image(args.background) if args.background else None
            calib = calibrate(images, args.volumes, args.pixel_area, thresholds=thresholds,
                              background_image=background, smooth=args.smooth,
                              names=[Path(p).name for p in args.images])
            calib.save(args.out)
        except (OutputError, ValueError) as exc:
            return _fail(("--pixel-area: " if str(exc).startswith("pixel area map") else "") + str(exc))
        except OSError as exc:
            return _fail(f"cannot write {args.out!r}: {exc}")
    print(json.dumps({"calibration": str(args.out), "attenuation_per_cm": dict(zip("BGR", calib.attenuation)),
                      "background": dict(zip("BGR", calib.background)), **calib.fit}))
    for line in _fit_warnings(calib.fit):
        print(f"hemosuction bloodvolume: warning: {line}", file=sys.stderr)
    return 0


PARTLY_UNREADABLE = 0.1
"""``estimate`` and ``curve`` warn of an image more than this share of which cannot be read (the JSON and the
``unreadable_share`` always give it): the tool in view leaves 2–4 % of a frame unknown, which is no news."""

COVERED_PIXELS = 20
"""A calibration image with this many pixels beside its pool that the reading leaves unknown is warned of."""


def _fit_warnings(fit: dict) -> list[str]:
    """What a calibration's fit of its own images should make its user check: a relative error above ``POOR_FIT``,
    and an image of 0 ml (no relative error: ``null``) read as more than ``POOR_FIT`` of the smallest volume given."""
    volumes, estimated = fit.get("volumes_ml", []), fit.get("estimated_ml", [])
    errors = [abs(float(e)) for e in fit.get("relative_error", []) if e is not None]
    lines = []
    if errors and max(errors) > POOR_FIT:
        lines.append(f"the calibration misses its own images by up to {100 * max(errors):.0f} % (relative_error "
                     "above); check the thresholds, the --background image and that every image shows blood")
    positive = [v for v in volumes if v > 0]
    for name, v, e in zip(fit.get("images") or [f"image {k + 1}" for k in range(len(volumes))], volumes, estimated):
        if v == 0 and positive and abs(e) > POOR_FIT * min(positive):
            lines.append(f"{name}, given as 0 ml, reads {e:.3g} ml (the smallest volume given is "
                         f"{min(positive):.3g} ml); check the thresholds and the --background image")
    names = fit.get("images") or [f"image {k + 1}" for k in range(len(volumes))]
    covered = [(n, k) for n, k in zip(names, fit.get("unknown_beside_blood", [])) if k >= COVERED_PIXELS]
    if covered:
        lines.append("dark pixels beside the pool without blood's colour (the tool, a shadow) in "
                     + ", ".join(f"{n} ({k} pixels)" for n, k in covered)
                     + ": blood under them is in the volume given but not in what is read, which scales every "
                     "reading up; calibrate on frames where nothing covers the pool")
    return lines


def _estimate(args: argparse.Namespace) -> int:
    from pathlib import Path

    from .bloodvolume import UNREADABLE_SHARE, Calibration, estimate, read_image

    try:
        calib = Calibration.load(args.calib)
        result = estimate(read_image(args.image), calib, Path(args.image).name)
    except ValueError as exc:
        return _fail(str(exc))
    if result.unreadable_share > PARTLY_UNREADABLE:
        print(f"hemosuction bloodvolume: warning: {args.image}: {result.unreadable_share:.0%} of its pixels cannot "
              "be read (black, blown out white off the blood, or dark beside the blood without its colour, as the "
              "tool's shaft); the volume is of the rest"
              + (" only, and with so little to read it is no reading of the pool"
                 if result.unreadable_share > UNREADABLE_SHARE else ""), file=sys.stderr)
    print(json.dumps({"image": str(args.image), **result.to_dict()}))
    return 0


def _curve(args: argparse.Namespace) -> int:
    from pathlib import Path

    import numpy as np

    from .bloodvolume import UNREADABLE_SHARE, Calibration, frame_files, plot_curve, volume_curve
    from .outputs import OutputError, OutputPaths, write_csv

    with OutputPaths() as outputs:  # both outputs checked before any frame is read; no empty folder left
        try:
            out = outputs.file("--out", args.out)
            png = outputs.file("--png" if args.png else "--png (default: --out as .png)",
                               args.png if args.png else out.with_suffix(".png"))
            if png.resolve() == out.resolve():
                return _fail("--out and --png must name different files")
            calib = Calibration.load(args.calib)
            files = frame_files(args.folder)
            shares: list[float] = []
            volumes, normalized = volume_curve(files, calib, shares)
            header = ["frame", "file"] + (["time_s"] if args.fps else []) + ["volume_ml", "normalized"]
            rows = [[k, f.name] + ([k / args.fps] if args.fps else []) +
                    (["", ""] if np.isnan(v) else [float(v), float(n)])
                    for k, (f, v, n) in enumerate(zip(files, volumes, normalized))]
            write_csv(out, header, rows)
            plot_curve(png, normalized, fps=args.fps, title=f"blood volume, {Path(args.folder).name}")
        except (OutputError, ValueError) as exc:
            return _fail(str(exc))
        except OSError as exc:
            return _fail(f"cannot write the curve: {exc}")
    partly = [(f.name, u) for f, v, u in zip(files, volumes, shares) if not np.isnan(v) and u > PARTLY_UNREADABLE]
    if partly:
        print(f"hemosuction bloodvolume curve: warning: {len(partly)} frame(s) cannot be read in part (black, blown "
              "out white off the blood, or dark beside the blood without its colour, as the tool's shaft), so their "
              "volume is of the rest only: "
              + ", ".join(f"{name} ({u:.0%})" for name, u in partly[:5]) + (" …" if len(partly) > 5 else ""),
              file=sys.stderr)
    blank = [f.name for f, v in zip(files, volumes) if np.isnan(v)]
    if blank:
        print(f"hemosuction bloodvolume curve: warning: {len(blank)} frame(s) show nothing over more than "
              f"{UNREADABLE_SHARE:.0%} of their pixels (black or blown out) and have no volume in the curve (empty "
              f"cells): {', '.join(blank[:5])}{' …' if len(blank) > 5 else ''}", file=sys.stderr)
    last = max(k for k, v in enumerate(volumes) if not np.isnan(v))  # the first frame has one
    print(f"wrote {out} and {png}: {len(files)} frames, volume {volumes[0]:.3g} -> {volumes[last]:.3g} ml "
          f"({normalized[last]:.1%} of the first frame" + (f", at {files[last].name})" if last < len(files) - 1 else ")"))
    return 0


__all__ = ["register"]
