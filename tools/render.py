"""What a scene's camera sees of a run (issue 17, item 1): RGB frames and blood masks, as an endoscope would record.

``FrameRenderer(model, camera)`` images world 0 of a model through a pinhole camera (``scenes.Camera``; a scene's
own is ``scenes.scene_camera(scene)``):

- **the tissue**: each pixel's ray meets the tissue solid (``pbf.CameraView.surface``); the tissue's colour
  ``TISSUE_RGB`` is lit by a light at the camera, as an endoscope's is: ``AMBIENT + (1 − AMBIENT) · max(0, n · l)``
  with n the surface normal (from the hit points of neighbouring pixels) and l the direction back to the camera.
  A pixel whose ray meets no tissue is ``VOID_RGB``;
- **the blood**: its thickness D [cm] along each pixel's ray, the particles splatted to the image
  (``pbf.CameraView.depth``: each that the tissue does not hide spreads its volume, spacing³, over a disc of radius
  h), attenuates each channel by
  Beer–Lambert, ``I = I_tissue · exp(−μ · D)`` with ``pbf.camera.BLOOD_ATTENUATION_RGB``: the model that
  ``tools.bloodvolume`` inverts (per-channel attenuation over the tissue's colour);
- **the tool**: its column (tip to tip + height, ``NOZZLE_RADIUS``) drawn in ``TOOL_RGB`` where the tissue does not
  stand in front of it.

A pixel is blood in the **mask** where D > ``pbf.camera.MASK_DEPTH``. ``volume(depth)`` is what the view holds,
Σ D · A [cm³ = ml] with A the pixel's cross-section across the view where its ray meets the tissue
(``CameraView.pixel_area``), which a frame's ground truth records for checking a volume estimate
(``hemosuction bloodvolume``).

``render_run`` runs an episode (``mpc.Episode``) and calls a writer at step 0, at t0 and every ``every`` steps before
and after it, and at the last step (``frame_steps``); ``hemosuction render`` (``tools.render_cli``) writes its
frames, masks and ``render.json``.
"""

from __future__ import annotations

from typing import Callable

import numpy as np

from hemosuction.pbf.camera import BLOOD_ATTENUATION_RGB, MASK_DEPTH, TISSUE_RGB, CameraView

AMBIENT = 0.3
"""Share of the light that reaches a surface whatever its slope."""
VOID_RGB = np.array([30.0, 30.0, 30.0])
"""Colour of a pixel whose ray meets no tissue (R, G, B)."""
TOOL_RGB = np.array([70.0, 75.0, 80.0])
"""Colour of the suction tool (R, G, B), a dull steel."""
NOZZLE_RADIUS = 0.25
"""Radius of the tool's column [cm] (the tool is a 0.5 × height × 0.5 column, DESIGN §3b)."""


def surface_normals(points: np.ndarray, hit: np.ndarray, toward: np.ndarray) -> np.ndarray:
    """Unit normals (rows, columns, 3) of the surface that the hit points (rows, columns, 3) [cm] sample, from central
    differences between neighbouring pixels (one-sided at the image's edges and next to a pixel without a hit), each
    turned toward the point ``toward`` (the camera). A pixel without a hit gets (0, 0, 0)."""
    p = np.where(hit[..., None], points, np.nan)

    def difference(axis: int) -> np.ndarray:
        forward = np.diff(p, axis=axis, append=np.take(p, [-1], axis=axis) * np.nan)
        backward = np.diff(p, axis=axis, prepend=np.take(p, [0], axis=axis) * np.nan)
        both = 0.5 * (forward + backward)
        return np.where(np.isnan(both), np.where(np.isnan(forward), backward, forward), both)

    n = np.cross(difference(1), difference(0))
    n = np.nan_to_num(n, nan=0.0)
    length = np.linalg.norm(n, axis=-1, keepdims=True)
    n = np.where(length > 1e-12, n / np.maximum(length, 1e-12), 0.0)
    facing = np.sum(n * (toward - np.nan_to_num(points)), axis=-1, keepdims=True)
    n = np.where(facing < 0.0, -n, n)
    return np.where(hit[..., None], n, 0.0)


class FrameRenderer:
    """RGB frames, masks and thickness images of world 0 of ``model`` through ``camera`` (module docstring)."""

    def __init__(self, model, camera, *, tool_height: float = 5.0):
        self.view = CameraView(model, camera)
        self.camera = camera
        self.tool_height = float(tool_height)
        """Length of the tool's column above its tip [cm] (``Scene.suction.height``)."""
        points, _, self.hit = self.view.surface
        self.pixel_area = self.view.pixel_area
        """Each pixel's cross-section across the view at the tissue [cm²] (``CameraView.pixel_area``)."""
        self._surface_depth = np.where(self.hit, (points - camera.center) @ camera.pose[:3, 2], np.inf)
        toward = camera.center
        normals = surface_normals(points, self.hit, toward)
        to_camera = toward - points
        to_camera /= np.maximum(np.linalg.norm(to_camera, axis=-1, keepdims=True), 1e-12)
        light = AMBIENT + (1.0 - AMBIENT) * np.clip(np.sum(normals * to_camera, axis=-1), 0.0, 1.0)
        self.background = np.where(self.hit[..., None], TISSUE_RGB * light[..., None], VOID_RGB)
        """The empty cavity's frame before rounding (rows, columns, 3), RGB in 0–255."""

    @property
    def shape(self) -> tuple[int, int]:
        """(rows, columns) of every image."""
        return self.view.shape

    def depth(self, state) -> np.ndarray:
        """The blood's thickness along each pixel's ray [cm], (rows, columns)."""
        return self.view.depth(state)[0]

    def volume(self, depth: np.ndarray) -> float:
        """The blood a thickness image shows, Σ D · ``pixel_area`` [cm³ = ml]."""
        return self.view.volume(depth)

    def frame(self, depth: np.ndarray, nozzle=None) -> np.ndarray:
        """The RGB frame (rows, columns, 3) uint8 of a thickness image [cm], with the tool at ``nozzle`` [cm] (its
        tip) drawn over it, or none."""
        d = np.maximum(np.asarray(depth, dtype=float), 0.0)[..., None]
        image = self.background * np.exp(-BLOOD_ATTENUATION_RGB * d)
        if nozzle is not None:
            image[self.tool_mask(nozzle)] = TOOL_RGB
        return np.clip(np.round(image), 0, 255).astype(np.uint8)

    def mask(self, depth: np.ndarray) -> np.ndarray:
        """Blood pixels (rows, columns) bool: thickness above ``MASK_DEPTH``."""
        return np.asarray(depth) > MASK_DEPTH

    def tool_mask(self, nozzle) -> np.ndarray:
        """Pixels (rows, columns) bool where the tool's column is seen: discs of ``NOZZLE_RADIUS`` projected along
        its axis from the tip up, where they lie in front of the camera and of the tissue that pixel's ray meets."""
        cam = self.camera
        tip = np.asarray(nozzle, dtype=float).reshape(3)
        rows, cols = self.shape
        out = np.zeros((rows, cols), dtype=bool)
        v, u = np.mgrid[0:rows, 0:cols]
        for s in np.linspace(0.0, self.tool_height, 32):
            p = tip + np.array([0.0, s, 0.0])
            depth = float((p - cam.center) @ cam.pose[:3, 2])
            if depth <= 1e-6:
                continue
            pu, pv = cam.project(p)
            radius = NOZZLE_RADIUS * cam.fx / depth
            disc = (u - pu) ** 2 + (v - pv) ** 2 <= max(radius, 0.5) ** 2
            out |= disc & (depth - NOZZLE_RADIUS <= self._surface_depth)
        return out


def frame_steps(warmup: int, total: int, every: int, first: int = 0) -> list[int]:
    """The steps ``render_run`` writes a frame at, counted from the start of the warm-up: ``first`` (0, or t0 =
    ``warmup`` for the control steps only), t0 and every ``every`` steps before and after it from ``first`` on, and
    the last step ``total``. The warm-up's frames keep t0's step grid, so that a run correcting every multiple of
    ``every`` finds a frame at each of its corrections whatever the warm-up's length (counted from step 0, a warm-up
    that is not a multiple of ``every`` left no frame at t0)."""
    if every < 1:
        raise ValueError(f"render every: expected a whole number of steps ≥ 1, got {every!r}")
    return sorted({s for s in range(first, total + 1) if (s - warmup) % every == 0} | {first, total})


def render_run(episode, renderer: FrameRenderer, write: Callable[[dict], None], *, every: int = 10,
               stop: Callable[[], bool] | None = None, first: int = 0) -> dict:
    """Run ``episode`` (its warm-up, then its first variant) and hand ``write`` a frame record at each of
    ``frame_steps`` (``first``: 0, or the warm-up's length t0 for the control steps only): ``{"step", "phase",
    "depth", "frame", "mask", "volume_ml", "particles", "particles_seen", "nozzle"}``. ``stop()`` True ends the run
    at the next step (the returned dict says ``interrupted``). ``particles`` counts the blood in the cavity,
    ``particles_seen`` the particles the tissue does not hide from the camera (some may lie outside the image, so
    the volume in view can be less than theirs; from a camera straight above the tissue hides none). Returns
    ``{"frames", "interrupted", "steps_done", "phase", "policy", "variants"}`` (``steps_done``, ``phase``: the last
    step simulated, counted from the start of the warm-up, and its phase: "warmup", "start" (the warm-up done, in the
    start-point search) or "control", as ``hemosuction run``'s JSON names them)."""
    from hemosuction.mpc import Interrupted

    warmup = episode.settings.warmup
    last = warmup + (episode.settings.steps if episode.policies else 0)
    steps = set(frame_steps(warmup, last, every, first))
    written = {"frames": 0}
    nozzle_start = np.asarray(episode.scene.suction.start, dtype=float)

    def record(step: int, phase: str, state, nozzle) -> None:
        depth = renderer.depth(state)
        n = episode.model.particles_per_world
        status = state.particle_status.numpy()[:n]
        seen = renderer.view.seen(state)[:n]
        write({"step": step, "phase": phase, "depth": depth, "frame": renderer.frame(depth, nozzle),
               "mask": renderer.mask(depth), "volume_ml": renderer.volume(depth), "particles": int(np.sum(status == 1)),
               "particles_seen": int(np.sum(seen)), "nozzle": np.asarray(nozzle, dtype=float).reshape(3).tolist()})
        written["frames"] += 1

    reached = {"step": 0, "phase": "warmup"}  # the last step simulated: where an interruption came

    def observer(r) -> None:
        step = r.step + 1
        reached["step"], reached["phase"] = step, r.phase
        if step in steps:
            record(step, r.phase, r.state, r.nozzle)

    interrupted = False
    if first == 0:
        record(0, "warmup", episode.loop.state if episode.initial is None else episode.initial, nozzle_start)
    try:
        episode.warm_up(observer=observer, stop=stop)
        if reached["step"] >= warmup:
            reached["phase"] = "start"  # the start-point search (Algorithm 3), until the first control step
        policy = episode.policies[0] if episode.policies else None
        if policy is not None:
            results = episode.run_policy(policy, observer=observer, stop=stop)
            interrupted = bool(results[0].interrupted)
    except Interrupted:
        interrupted = True
    return {"frames": written["frames"], "interrupted": interrupted, "steps_done": reached["step"],
            "phase": reached["phase"],
            "policy": episode.policies[0].name if episode.policies else None, "variants": len(episode.policies)}


__all__ = ["AMBIENT", "FrameRenderer", "NOZZLE_RADIUS", "TOOL_RGB", "VOID_RGB", "frame_steps", "render_run",
           "surface_normals"]
