"""Pinhole projection of the target into the tip camera (docs/method.md §3), pure JAX and differentiable."""

from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp


@dataclasses.dataclass(frozen=True)
class CameraConfig:
    """The tip camera's intrinsics; the MJCF camera must match (fovy 45°, 960x720)."""

    width: int = 960
    """Image width in pixels."""
    height: int = 720
    """Image height in pixels."""
    fovy_deg: float = 45.0
    """Vertical field of view in degrees."""
    pixel_scale: float = 0.1
    """Observation units per pixel: w, l = pixel_scale x (target pixel - image centre)."""

    def __post_init__(self):
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"camera.width/height must be positive, got {self.width}x{self.height}")
        if not 0.0 < self.fovy_deg < 180.0:
            raise ValueError(f"camera.fovy_deg must be in (0, 180), got {self.fovy_deg}")
        if self.pixel_scale <= 0:
            raise ValueError(f"camera.pixel_scale must be > 0, got {self.pixel_scale}")

    @property
    def focal_px(self) -> float:
        """Focal length in pixels (square pixels, so the same for both axes)."""
        return 0.5 * self.height / math.tan(math.radians(self.fovy_deg) / 2.0)

    @property
    def half_extent(self) -> tuple[float, float]:
        """Largest |w| and |l| a target inside the image can have."""
        return 0.5 * self.width * self.pixel_scale, 0.5 * self.height * self.pixel_scale


def project(cam: CameraConfig, cam_pos: jnp.ndarray, cam_mat: jnp.ndarray, target: jnp.ndarray):
    """Image coordinates of a world point seen by a MuJoCo camera.

    MuJoCo cameras look along their local -z with +x to the right and +y up in the image, so
    `w` grows to the right and `l` grows downwards (image rows), as an OpenCV detector reports.

    Returns `(w, l, distance, visible)`; `visible` is False for a point behind the camera (its
    `w, l` are then meaningless and set to 0).
    """
    rel = cam_mat.T @ (target - cam_pos)
    depth = -rel[2]
    visible = depth > 1e-6
    safe_depth = jnp.where(visible, depth, 1.0)
    k = cam.pixel_scale * cam.focal_px
    w = jnp.where(visible, k * rel[0] / safe_depth, 0.0)
    l = jnp.where(visible, -k * rel[1] / safe_depth, 0.0)
    return w, l, jnp.linalg.norm(target - cam_pos), visible
