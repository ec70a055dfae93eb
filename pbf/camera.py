"""A camera's view of every world of a model: the blood's thickness along each pixel's ray, differentiably.

``CameraView(model, camera)`` renders an image of ``camera.height`` × ``camera.width`` pixels for each world
(``kernels.splat_view_depth``: each active particle that the tissue does not hide spreads ``particle_volume`` over
its footprint of radius ``radius``). Three things read it:

- ``depth(state)``: the thickness D [cm] per world, shape (num_worlds, rows, columns), for a look or a mask;
- ``mismatch(x, status, observed)``: the image loss ``weight · Σ (D − D_observed)²`` per world, recorded on a
  ``wp.Tape`` so that ``x.grad`` is its gradient in the particle positions (``gradient``);
- ``surface``: where each pixel's ray meets the tissue, and the horizontal footprint a pixel covers there [cm²], cast
  once (``kernels.cast_view_rays``), for seeding particles where blood is seen (``mpc.StateCorrector``).

The image a real endoscope gives is colour, not thickness: ``shade`` makes the frame a camera would record of a
thickness image (the tissue's colour attenuated per channel by Beer–Lambert, ``I = I_tissue · exp(−μ D)``, rounded
to 8 bits) and ``unshade`` inverts it (the green channel, the most absorbed that does not saturate first at the
depths of a cavity), so that a controller that is given only frames reads D from them.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from hemosuction import kernels as K

from .model import Model, State

TISSUE_RGB = np.array([220.0, 185.0, 170.0])
"""Unattenuated tissue, pale pink (R, G, B) [0–255]."""
BLOOD_ATTENUATION_RGB = np.array([0.2, 0.8, 1.2])
"""Blood's attenuation μ per channel (R, G, B) [1/cm] in the frames ``shade`` makes: red passes, green and blue are
absorbed (weak enough that green, which ``unshade`` reads, resolves 3 cm of blood to 0.04 cm in 8 bits)."""
MASK_DEPTH = 0.2
"""Thickness above which a pixel counts as blood in a mask [cm] (a quarter of a particle layer at the defaults)."""


class CameraView:
    """``camera`` (a ``scenes.Camera`` with its image size) looking at every world of ``model``."""

    def __init__(self, model: Model, camera, *, radius: float | None = None, particle_volume: float | None = None):
        if camera.width is None or camera.height is None:
            raise ValueError("CameraView: the camera needs an image size (Camera.width and .height) [pixels]")
        self.model = model
        self.camera = camera
        self.shape = (int(camera.height), int(camera.width))
        spacing = model.params.rest_spacing
        self.radius = float(model.params.kernel_radius if radius is None else radius)
        """How far a particle's volume spreads around it [cm] (default: the SPH kernel radius h)."""
        if not (np.isfinite(self.radius) and self.radius > 0):
            raise ValueError(f"CameraView: radius must be a finite length > 0 [cm], got {radius!r}")
        self.particle_volume = float(spacing**3 if particle_volume is None else particle_volume)
        """Volume one particle stands for [cm³] (default: the rest spacing cubed, as ``scenes.from_observation``)."""
        r = camera.pose[:3, :3]
        self._rotation = wp.mat33(*(float(v) for v in r.ravel()))
        self._center = wp.vec3(*(float(v) for v in camera.pose[:3, 3]))
        self._focal = wp.vec2(camera.fx, camera.fy)
        self._principal = wp.vec2(camera.cx, camera.cy)
        dev = model.device
        worlds = model.num_worlds
        self._depth = wp.zeros((worlds, *self.shape), dtype=float, device=dev, requires_grad=True)
        self._observed = wp.zeros((worlds, *self.shape), dtype=float, device=dev)
        self._loss = wp.zeros(worlds, dtype=float, device=dev, requires_grad=True)
        self._pixels = wp.zeros(model.particle_count, dtype=int, device=dev)
        self._seen = wp.zeros(model.particle_count, dtype=int, device=dev)
        self._surface = None
        self._pixel_area = None

    # --- the image ------------------------------------------------------------------------------------------------

    def _splat(self, x: wp.array, status: wp.array, out: wp.array) -> None:
        # The tissue hides some particles (kernels/view.py): a discrete mask, outside the tape.
        wp.launch(K.find_seen_particles, dim=self.model.particle_count,
                  inputs=[self.model.mesh.id, self._center, self.model.params.particle_radius, x, status],
                  outputs=[self._seen], device=self.model.device, record_tape=False)
        wp.launch(K.splat_view_depth, dim=self.model.particle_count,
                  inputs=[self.model.particles_per_world, self._rotation, self._center, self._focal, self._principal,
                          self.radius, self.particle_volume, x, self._seen],
                  outputs=[out], device=self.model.device)

    def depth(self, state: State) -> np.ndarray:
        """Blood thickness along each pixel's ray [cm], shape (num_worlds, rows, columns)."""
        out = wp.zeros((self.model.num_worlds, *self.shape), dtype=float, device=self.model.device)
        self._splat(state.particle_x, state.particle_status, out)
        return out.numpy()

    def seen(self, state: State) -> np.ndarray:
        """Which particle slots the camera sees (active, and no tissue in front of them), shape (particle_count,)
        bool."""
        wp.launch(K.find_seen_particles, dim=self.model.particle_count,
                  inputs=[self.model.mesh.id, self._center, self.model.params.particle_radius, state.particle_x,
                          state.particle_status], outputs=[self._seen], device=self.model.device, record_tape=False)
        return self._seen.numpy() == 1

    def mask(self, state: State) -> np.ndarray:
        """Pixels that show blood (thickness above ``MASK_DEPTH``), shape (num_worlds, rows, columns) bool."""
        return self.depth(state) > MASK_DEPTH

    @property
    def pixel_weight(self) -> float:
        """The loss's weight: a pixel's area on the tissue at the image centre's distance [cm²] (so the loss is an
        integral over the image, in cm² · cm², and does not grow with the resolution)."""
        return float(np.mean(self.surface[1][self.surface[2]])) if self.surface[2].any() else 1.0

    def mismatch(self, x: wp.array, status: wp.array, observed: np.ndarray, *, tape: wp.Tape | None = None
                 ) -> np.ndarray:
        """The image loss per world, ``pixel_weight · Σ (D(x) − observed)²`` [cm⁶], shape (num_worlds,).

        ``observed``: thickness per pixel [cm], shape (rows, columns) for every world or (num_worlds, rows,
        columns). With ``tape`` the launches are recorded there (``x`` must require grad; see ``gradient``)."""
        obs = np.asarray(observed, dtype=np.float32)
        if obs.shape == self.shape:
            obs = np.broadcast_to(obs, (self.model.num_worlds, *self.shape))
        if obs.shape != (self.model.num_worlds, *self.shape):
            raise ValueError(f"CameraView.mismatch: observed image of shape {obs.shape}, expected {self.shape} or "
                             f"({self.model.num_worlds}, {self.shape[0]}, {self.shape[1]})")
        self._observed.assign(np.ascontiguousarray(obs))
        self._depth.zero_()
        self._loss.zero_()
        with tape if tape is not None else _NoTape():
            self._splat(x, status, self._depth)
            wp.launch(K.accumulate_view_mismatch, dim=(self.model.num_worlds, *self.shape),
                      inputs=[self.pixel_weight, self._depth, self._observed], outputs=[self._loss],
                      device=self.model.device)
        return self._loss.numpy().copy()

    def gradient(self, x: wp.array, status: wp.array, observed: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(loss per world, dloss/dx [cm⁵] of shape (particle_count, 3)) for positions ``x`` (a ``wp.array`` of
        vec3 that requires grad); inactive particles get a zero gradient."""
        tape = wp.Tape()
        loss = self.mismatch(x, status, observed, tape=tape)
        tape.backward(grads={self._loss: wp.ones(self.model.num_worlds, dtype=float, device=self.model.device)})
        grad = x.grad.numpy().copy()
        tape.zero()
        return loss, grad

    # --- the tissue under each pixel ----------------------------------------------------------------------------

    @property
    def surface(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(hit points [cm] (rows, columns, 3), footprint [cm²] (rows, columns), hit (rows, columns) bool): where
        each pixel's centre ray meets the tissue and the horizontal area the pixel covers at that height."""
        if self._surface is None:
            self._surface = self._cast_surface()
        return self._surface

    def _cast_surface(self):
        m, dev = self.model, self.model.device
        hits = wp.zeros(self.shape, dtype=wp.vec3, device=dev)
        hit_mask = wp.zeros(self.shape, dtype=int, device=dev)
        reach = float(np.linalg.norm(np.asarray(m.domain_max) - np.asarray(m.domain_min))
                      + np.linalg.norm(self.camera.pose[:3, 3] - 0.5 * (m.domain_max + m.domain_min)))
        wp.launch(K.cast_view_rays, dim=self.shape,
                  inputs=[m.mesh.id, self._rotation, self._center, self._focal, self._principal, reach],
                  outputs=[hits, hit_mask], device=dev)
        points, hit = hits.numpy().astype(float), hit_mask.numpy().astype(bool)
        rows, cols = np.mgrid[0 : self.shape[0], 0 : self.shape[1]]
        cam = self.camera
        # Footprint: the pixel's corner rays met with the horizontal plane at the hit's height (shoelace in x–z).
        corners = []
        for du, dv in ((-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5)):
            d = cam.ray_directions(cols + du, rows + dv)
            dy = np.where(np.abs(d[..., 1]) > 1e-9, d[..., 1], -1e-9)
            s = (points[..., 1] - cam.center[1]) / dy
            corners.append(cam.center[[0, 2]] + s[..., None] * d[..., [0, 2]])
        x = np.stack([c[..., 0] for c in corners], axis=-1)
        z = np.stack([c[..., 1] for c in corners], axis=-1)
        area = 0.5 * np.abs(np.sum(x * np.roll(z, -1, axis=-1) - np.roll(x, -1, axis=-1) * z, axis=-1))
        return points, np.where(hit, area, 0.0), hit

    @property
    def pixel_area(self) -> np.ndarray:
        """The area [cm²] (rows, columns) that turns a pixel's thickness into volume: its cross-section across the
        view at the depth where its ray meets the tissue, (z/fx)(z/fy) with z that point's distance along the
        camera's axis, as the splat spreads a particle's volume (kernels/view.py); 0 where the ray meets no tissue.
        Looking straight down it is the pixel's footprint on the floor; looking obliquely it is smaller than the
        footprint by the slant, so that ``volume`` does not grow with the camera's tilt."""
        if self._pixel_area is None:
            points, _, hit = self.surface
            z = (points - self.camera.pose[:3, 3]) @ self.camera.pose[:3, 2]
            self._pixel_area = np.where(hit, (z / self.camera.fx) * (z / self.camera.fy), 0.0)
        return self._pixel_area

    def volume(self, depth) -> float:
        """The blood a thickness image (rows, columns) [cm] shows, Σ D · ``pixel_area`` [cm³ = ml]."""
        return float(np.sum(np.asarray(depth, dtype=float) * self.pixel_area))

    def pixels(self, state: State) -> np.ndarray:
        """The pixel (row · columns + column) each particle slot falls in, −1 where it is not active or not in the
        image, shape (particle_count,)."""
        wp.launch(K.find_view_pixels, dim=self.model.particle_count,
                  inputs=[self._rotation, self._center, self._focal, self._principal, self.shape[0], self.shape[1],
                          state.particle_x, state.particle_status], outputs=[self._pixels], device=self.model.device)
        return self._pixels.numpy()


class _NoTape:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def shade(depth) -> np.ndarray:
    """The frame (…, 3) uint8 a camera records of blood of thickness ``depth`` [cm] over the tissue (Beer–Lambert,
    module docstring)."""
    d = np.maximum(np.asarray(depth, dtype=float), 0.0)[..., None]
    return np.clip(np.round(TISSUE_RGB * np.exp(-BLOOD_ATTENUATION_RGB * d)), 0, 255).astype(np.uint8)


def unshade(frame) -> np.ndarray:
    """Blood thickness [cm] read back from a frame that ``shade`` made (its green channel), shape frame.shape[:-1]."""
    g = np.asarray(frame)[..., 1].astype(float)
    return np.maximum(np.log(TISSUE_RGB[1] / np.maximum(g, 0.5)) / BLOOD_ATTENUATION_RGB[1], 0.0)


__all__ = ["BLOOD_ATTENUATION_RGB", "CameraView", "MASK_DEPTH", "TISSUE_RGB", "shade", "unshade"]
