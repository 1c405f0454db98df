"""An optional extended score beside NAVSIM v1's PDMS (never in its place).

In the spirit of NAVSIM v2's EPDMS, two multipliers on the faithful v1 PDMS for the synthetic
world's semantic facts, computed on the plan's 8 poses (0.5 .. 4 s, rear-axle frame at t = 0):

    TLC (traffic-light compliance) = 0 where the light is red and the front bumper passes the
        stop line: L(plan) + EGO_FRONT > stop_distance + STOP_TOLERANCE, L = path length
        through the poses from the origin; else 1.
    CRC (closed-road compliance) = 0 where an exit is closed and the plan leaves the PDM route
        (which takes the detour): max_t dist(pose_t, centreline) > ROUTE_TOLERANCE; else 1.
    extended = PDMS * TLC * CRC.

Report TLC, CRC and the extended score as extra columns next to the v1 PDMS.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from cfjax.kinematics.geometry import EGO_LENGTH, EGO_REAR_AXLE_TO_CENTER

EGO_FRONT = EGO_REAR_AXLE_TO_CENTER + EGO_LENGTH / 2  # rear axle -> front bumper [m]
STOP_TOLERANCE = 0.5  # m past the line still counted as stopped at it
ROUTE_TOLERANCE = 2.5  # m from the route centreline: beyond it the plan left its lane
LIGHT_RED = 2


def path_length(plans: Float[Array, "*B T 3"]) -> Float[Array, "*B"]:
    """Path length [m] from the origin through the poses."""
    xy = jnp.concatenate([jnp.zeros_like(plans[..., :1, :2]), plans[..., :2]], axis=-2)
    return jnp.sum(jnp.linalg.norm(jnp.diff(xy, axis=-2), axis=-1), axis=-1)


def traffic_light_compliance(
    plans: Float[Array, "B T 3"], traffic_light: Float[Array, " B"], stop_distance
) -> Float[Array, " B"]:
    """TLC in {0, 1} per scene (module docstring)."""
    crossed = path_length(plans) + EGO_FRONT > stop_distance + STOP_TOLERANCE
    return 1.0 - ((traffic_light == LIGHT_RED) & crossed).astype(plans.dtype)


def distance_to_polyline(
    points: Float[Array, "B T 2"], line: Float[Array, "B C 2"], mask: Bool[Array, "B C"]
) -> Float[Array, "B T"]:
    """Distance of each point to the polyline of the masked (prefix) points."""
    a, b = line[:, None, :-1], line[:, None, 1:]  # (B, 1, C-1, 2)
    seg = b - a
    p = points[:, :, None]  # (B, T, 1, 2)
    u = jnp.clip(jnp.sum((p - a) * seg, -1) / jnp.maximum(jnp.sum(seg * seg, -1), 1e-9), 0, 1)
    d = jnp.linalg.norm(p - (a + u[..., None] * seg), axis=-1)  # (B, T, C-1)
    valid = (mask[:, 1:] & mask[:, :-1])[:, None]
    return jnp.min(jnp.where(valid, d, jnp.inf), axis=-1)


def closed_road_compliance(
    plans: Float[Array, "B T 3"], closed_exit, centerline: Float[Array, "B C 3"], centerline_mask
) -> Float[Array, " B"]:
    """CRC in {0, 1} per scene (module docstring)."""
    off = jnp.max(distance_to_polyline(plans[..., :2], centerline[..., :2], centerline_mask), -1)
    return 1.0 - ((closed_exit >= 0) & (off > ROUTE_TOLERANCE)).astype(plans.dtype)


def extended_scores(pdms: Float[Array, "B K"], plans: Float[Array, "B K T 3"], batch) -> dict:
    """{"pdms", "tlc", "crc", "extended"} (B, K) each: the v1 PDMS unchanged beside the
    multipliers and their product. batch: traffic_light, stop_distance, closed_exit (B,),
    centerline (B, C, 3), centerline_mask (B, C)."""
    k = plans.shape[1]

    def rep(x):  # (B, ...) -> (B * K, ...)
        x = jnp.asarray(x)
        return jnp.repeat(x, k, axis=0)

    flat = plans.reshape((-1,) + plans.shape[2:])
    tlc = traffic_light_compliance(flat, rep(batch["traffic_light"]), rep(batch["stop_distance"]))
    crc = closed_road_compliance(
        flat, rep(batch["closed_exit"]), rep(batch["centerline"]), rep(batch["centerline_mask"])
    )
    tlc, crc = tlc.reshape(pdms.shape), crc.reshape(pdms.shape)
    return {"pdms": pdms, "tlc": tlc, "crc": crc, "extended": pdms * tlc * crc}


__all__ = [
    "path_length",
    "traffic_light_compliance",
    "closed_road_compliance",
    "distance_to_polyline",
    "extended_scores",
]
