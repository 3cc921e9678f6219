"""Random target routes: uniform cubic B-splines through random polar points (docs/method.md §4)."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

# Uniform cubic B-spline basis: point(t) = [t^3, t^2, t, 1] @ _BSPLINE @ [p0, p1, p2, p3].
_BSPLINE = np.array([[-1.0, 3.0, -3.0, 1.0], [3.0, -6.0, 3.0, 0.0], [-3.0, 0.0, 3.0, 0.0], [1.0, 4.0, 1.0, 0.0]]) / 6.0


@dataclasses.dataclass(frozen=True)
class RouteConfig:
    """Shape of the random routes; lengths in the model's units (the ref's, scale 1)."""

    control_points: int = 20
    """Random polar control points of the spline."""
    max_radius: float = 1.5
    """Control point radii are drawn from U[0, max_radius)."""
    turns: float = 2.0
    """Control point angles are linspace(0, 2*pi*turns, control_points)."""
    padding: int = 3
    """Zero control points added at each end, so routes start and end under the tip."""
    samples_per_segment: int = 4
    """Waypoints sampled per spline segment."""
    sphere_radius: float = 2.0
    """Routes lie on a sphere of this radius centred on the robot's axis above the start point."""
    view_distance: float = 2.6
    """Height of the resting tip camera above the route's start point."""

    def __post_init__(self):
        if self.control_points < 2:
            raise ValueError(f"route.control_points must be >= 2, got {self.control_points}")
        if not 0.0 < self.max_radius < self.sphere_radius:
            raise ValueError(
                f"route.max_radius must be in (0, route.sphere_radius={self.sphere_radius}), got {self.max_radius}"
            )
        if self.padding < 1 or self.samples_per_segment < 1:
            raise ValueError("route.padding and route.samples_per_segment must be >= 1")

    @property
    def num_waypoints(self) -> int:
        segments = self.control_points + 2 * self.padding - 3
        return segments * self.samples_per_segment

    def height(self, radius):
        """Height above the start point of a route point at lateral distance `radius`."""
        r2 = self.sphere_radius**2
        if isinstance(radius, float):
            return self.sphere_radius - math.sqrt(r2 - radius**2)
        return self.sphere_radius - jnp.sqrt(r2 - radius**2)


def sample_route(config: RouteConfig, key: jax.Array) -> jnp.ndarray:
    """A route of `num_waypoints` 3-D points relative to the start point (the first is the origin)."""
    radius = jax.random.uniform(key, (config.control_points,), maxval=config.max_radius)
    angle = jnp.linspace(0.0, 2.0 * jnp.pi * config.turns, config.control_points)
    xy = jnp.stack([radius * jnp.cos(angle), radius * jnp.sin(angle)], axis=-1)
    pad = jnp.zeros((config.padding, 2))
    ctrl = jnp.concatenate([pad, xy, pad])
    segments = jnp.stack([ctrl[i : i + 4] for i in range(ctrl.shape[0] - 3)])  # (S, 4, 2)
    t = jnp.arange(config.samples_per_segment) / config.samples_per_segment
    powers = jnp.stack([t**3, t**2, t, jnp.ones_like(t)], axis=-1)  # (T, 4)
    weights = powers @ _BSPLINE  # (T, 4)
    xy_points = jnp.einsum("tk,skd->std", weights, segments).reshape(-1, 2)
    z = config.height(jnp.linalg.norm(xy_points, axis=-1))
    return jnp.concatenate([xy_points, z[:, None]], axis=-1)
