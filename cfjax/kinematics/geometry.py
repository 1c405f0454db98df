"""Planar geometry: angle wrapping, SE(2) frame changes, oriented boxes, NAVSIM resampling.

Conventions (NAVSIM v1): poses are (x, y, heading) in metres and radians, x forward, y left,
heading counter-clockwise from +x, wrapped to (-pi, pi].
Every function accepts any number of leading batch dimensions.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Float

# nuPlan's Chrysler Pacifica parameters, the ego vehicle of NAVSIM.
EGO_LENGTH = 5.176  # m
EGO_WIDTH = 2.297  # m
EGO_REAR_AXLE_TO_CENTER = 1.461  # m, box centre ahead of the rear axle
EGO_WHEELBASE = 3.089  # m

# NAVSIM's BBCoordsIndex order for box corners.
FRONT_LEFT, REAR_LEFT, REAR_RIGHT, FRONT_RIGHT = 0, 1, 2, 3


def wrap_angle(angle: Float[Array, "..."]) -> Float[Array, "..."]:
    """Wrap to (-pi, pi] as atan2(sin a, cos a), the official Chain's convention.

    Differentiable everywhere (d wrap / d a = 1), unlike a modulo.
    """
    return jnp.arctan2(jnp.sin(angle), jnp.cos(angle))


def principal_value(angle: Float[Array, "..."]) -> Float[Array, "..."]:
    """Wrap to [-pi, pi) as (a + pi) mod 2 pi - pi, nuPlan's `principal_value`."""
    return jnp.mod(angle + jnp.pi, 2.0 * jnp.pi) - jnp.pi


def rotation(heading: Float[Array, "..."]) -> Float[Array, "... 2 2"]:
    """2x2 rotation matrices R(heading), so that v_global = R @ v_local."""
    c, s = jnp.cos(heading), jnp.sin(heading)
    return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def local_to_global(
    poses: Float[Array, "... 3"], origin: Float[Array, "... 3"]
) -> Float[Array, "... 3"]:
    """Poses in the frame of `origin` -> global frame.

    x = x0 + cos h0 rx - sin h0 ry; y = y0 + sin h0 rx + cos h0 ry; h = wrap(h0 + rh).
    `origin` broadcasts against `poses` over the leading dims (e.g. origin (B, 1, 3) against
    poses (B, T, 3)).
    """
    x0, y0, h0 = origin[..., 0], origin[..., 1], origin[..., 2]
    c, s = jnp.cos(h0), jnp.sin(h0)
    rx, ry, rh = poses[..., 0], poses[..., 1], poses[..., 2]
    return jnp.stack([x0 + c * rx - s * ry, y0 + s * rx + c * ry, wrap_angle(h0 + rh)], -1)


def global_to_local(
    poses: Float[Array, "... 3"], origin: Float[Array, "... 3"]
) -> Float[Array, "... 3"]:
    """Inverse of `local_to_global`: global poses -> frame of `origin`."""
    x0, y0, h0 = origin[..., 0], origin[..., 1], origin[..., 2]
    c, s = jnp.cos(h0), jnp.sin(h0)
    dx, dy = poses[..., 0] - x0, poses[..., 1] - y0
    return jnp.stack([c * dx + s * dy, -s * dx + c * dy, wrap_angle(poses[..., 2] - h0)], -1)


def box_corners(
    x: Float[Array, "..."],
    y: Float[Array, "..."],
    heading: Float[Array, "..."],
    length: Float[Array, "..."] | float,
    width: Float[Array, "..."] | float,
    center_offset: Float[Array, "..."] | float = 0.0,
) -> Float[Array, "... 4 2"]:
    """Corners of an oriented box, order front-left, rear-left, rear-right, front-right.

    (x, y) is the reference point; the box centre lies `center_offset` metres ahead of it
    along the heading (1.461 m for the ego's rear axle, 0 for agents whose reference is the
    centre).
    """
    c, s = jnp.cos(heading), jnp.sin(heading)
    cx = x + center_offset * c
    cy = y + center_offset * s
    hl = jnp.broadcast_to(jnp.asarray(length) / 2.0, cx.shape)
    hw = jnp.broadcast_to(jnp.asarray(width) / 2.0, cx.shape)
    # Local (forward, left) offsets of the four corners.
    fwd = jnp.stack([hl, -hl, -hl, hl], -1).astype(cx.dtype)
    left = jnp.stack([hw, hw, -hw, -hw], -1).astype(cx.dtype)
    px = cx[..., None] + c[..., None] * fwd - s[..., None] * left
    py = cy[..., None] + s[..., None] * fwd + c[..., None] * left
    return jnp.stack([px, py], -1)


def ego_box_corners(pose: Float[Array, "... 3"]) -> Float[Array, "... 4 2"]:
    """Corners of the ego box for rear-axle poses (x, y, heading)."""
    return box_corners(
        pose[..., 0], pose[..., 1], pose[..., 2], EGO_LENGTH, EGO_WIDTH, EGO_REAR_AXLE_TO_CENTER
    )


def resample_trajectory(
    poses: Float[Array, "... 8 3"],
    current: Float[Array, "... 3"] | None = None,
    dt_in: float = 0.5,
    dt_out: float = 0.1,
) -> Float[Array, "... 41 3"]:
    """NAVSIM's resampling: current pose + T poses at `dt_in` -> poses at `dt_out`.

    Knots are the current pose at t = 0 (the origin (0, 0, 0) when `current` is None, as for
    a trajectory in its own rear-axle frame) and pose k at t = k * dt_in. Positions are linear
    in time; the heading is unwrapped over the knots, interpolated linearly and wrapped back
    with nuPlan's principal value, i.e. shortest-angle interpolation between knots.
    Output: T * dt_in / dt_out + 1 poses (41 for 8 poses at 0.5 s -> 0.1 s), row 0 = current.
    """
    if current is None:
        current = jnp.zeros(poses.shape[:-2] + (3,), poses.dtype)
    knots = jnp.concatenate([current[..., None, :], poses], axis=-2)  # (..., T+1, 3)
    n_knots = knots.shape[-2]
    ratio = int(round(dt_in / dt_out))
    n_out = (n_knots - 1) * ratio + 1
    heading = knots[..., 2]
    dh = wrap_angle(jnp.diff(heading, axis=-1))
    unwrapped = jnp.concatenate(
        [heading[..., :1], heading[..., :1] + jnp.cumsum(dh, axis=-1)], axis=-1
    )
    knot_vals = jnp.concatenate([knots[..., :2], unwrapped[..., None]], axis=-1)
    # Fractional knot coordinate of every output sample; the weights are static constants.
    u = jnp.arange(n_out) / ratio
    lo = jnp.minimum(jnp.floor(u).astype(jnp.int32), n_knots - 2)
    w = (u - lo).astype(poses.dtype)
    a = jnp.take(knot_vals, lo, axis=-2)
    b = jnp.take(knot_vals, lo + 1, axis=-2)
    out = a + w.reshape((1,) * (a.ndim - 2) + (n_out, 1)) * (b - a)
    return jnp.concatenate([out[..., :2], principal_value(out[..., 2:])], axis=-1)


def polyline_arclength(points: Float[Array, "... N 2"]) -> Float[Array, "... N"]:
    """Cumulative arc length along a polyline, 0 at the first point."""
    seg = jnp.linalg.norm(jnp.diff(points, axis=-2), axis=-1)
    return jnp.concatenate([jnp.zeros_like(seg[..., :1]), jnp.cumsum(seg, axis=-1)], axis=-1)


__all__ = [
    "EGO_LENGTH",
    "EGO_WIDTH",
    "EGO_REAR_AXLE_TO_CENTER",
    "EGO_WHEELBASE",
    "wrap_angle",
    "principal_value",
    "rotation",
    "local_to_global",
    "global_to_local",
    "box_corners",
    "ego_box_corners",
    "resample_trajectory",
    "polyline_arclength",
]
