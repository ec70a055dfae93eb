"""Blood-volume error on rendered realistic frames (issue 17, item 7); run from a checkout:

    python docs/results/bloodvolume_realistic.py

Calibrates ``tools.bloodvolume`` on plain frames (uniform tissue and light, plain Beer–Lambert: the model the
calibration assumes), then estimates frames rendered with another model (tests/_realistic_frames.py: uneven pools
with thin margins, specular highlights, uneven lighting, tissue-colour variation and vessels, other attenuation and a
veiling glare, shot noise), with the estimator's features for such frames on (the defaults) and off (a global
background, no margins, no highlights: what the estimator did before them). Seeds 0–15 are the test's set; 16–79 were
not looked at while the estimator was built.
"""

import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tests"))
import _realistic_frames as R  # noqa: E402

from hemosuction.tools import bloodvolume as B  # noqa: E402

images, volumes = R.calibration_set()
calibrations = {
    "features on (default)": B.calibrate(images, volumes, R.PIXEL_AREA),
    "features off": B.calibrate(images, volumes, R.PIXEL_AREA, local_background=False, margin_px=0, highlights=False),
}
sets = {"seeds 0-15 (the test's)": list(R.TEST_SEEDS), "seeds 16-79 (unseen)": list(range(16, 80))}
print("| frames | estimator | mean abs error | max abs error | frames over 5 % |")
print("|---|---|---:|---:|---:|")
for label, seeds in sets.items():
    frames = [R.realistic_frame(s) for s in seeds]
    for name, calibration in calibrations.items():
        e = np.array([100 * (B.estimate(im, calibration).volume_ml - v) / v for im, v in frames])
        print(f"| {label} | {name} | {np.abs(e).mean():.1f} % | {np.abs(e).max():.1f} % | "
              f"{int((np.abs(e) > 5).sum())} of {len(e)} |")
