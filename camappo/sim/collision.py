"""Collisions between rotated rectangles (highway-env 1.12 ``RoadObject._is_colliding``).

For every pair (i < j) of vehicles, and every vehicle with the merge-end obstacle: a spherical
pre-check (centre distance against half the two diagonals plus ``speed_i * dt``), then the
separating-axis test of the two boxes where box i's projection is swept by the relative
displacement ``(v_i - v_j) * dt``. highway-env marks a pair crashed when the boxes overlap now and
pushes them apart when they *will* overlap (crashing them one frame later); here both cases crash
the pair at once and nobody is pushed. The difference is at most one frame (1/15 s) of crash time
and the push of a few centimetres.
"""

from __future__ import annotations

import jax.numpy as jnp


def _separated(delta, ra, rb, vp):
    """Is this axis separating? Interval distance after sweeping box i's interval by vp."""
    sweep = jnp.maximum(jnp.where(delta >= 0, vp, -vp), 0.0)
    return jnp.abs(delta) - ra - rb - sweep > 0


def collisions(x, y, cos_h, sin_h, speed, half_length, half_width, present, dt):
    """Which entities collide this frame, as a [E] bool mask.

    Entity arrays have shape [E]; all of them are boxes with centre (x, y), heading given by its
    cosine and sine, and half extents. ``present`` masks absent slots out. The [E, E] pair
    matrix is computed whole and its upper triangle (i < j, highway-env's loop) kept: with a
    dozen vehicles that is faster on CPU than gathering the pairs.
    """
    n = x.shape[0]
    cx = x[None, :] - x[:, None]  # row i, column j: centre of j minus centre of i
    cy = y[None, :] - y[:, None]
    ci, si = cos_h[:, None], sin_h[:, None]
    cj, sj = cos_h[None, :], sin_h[None, :]
    cosd = jnp.abs(ci * cj + si * sj)  # |cos| and |sin| of the relative heading
    sind = jnp.abs(sj * ci - cj * si)
    hli, hwi = half_length[:, None], half_width[:, None]
    hlj, hwj = half_length[None, :], half_width[None, :]
    vel_x, vel_y = speed * cos_h * dt, speed * sin_h * dt
    rx = vel_x[:, None] - vel_x[None, :]  # relative displacement over the frame
    ry = vel_y[:, None] - vel_y[None, :]

    # The four candidate separating axes: the edge normals u_i, w_i, u_j, w_j.
    sep = _separated(cx * ci + cy * si, hli, hlj * cosd + hwj * sind, rx * ci + ry * si)
    sep |= _separated(cy * ci - cx * si, hwi, hlj * sind + hwj * cosd, ry * ci - rx * si)
    sep |= _separated(cx * cj + cy * sj, hli * cosd + hwi * sind, hlj, rx * cj + ry * sj)
    sep |= _separated(cy * cj - cx * sj, hli * sind + hwi * cosd, hwj, ry * cj - rx * sj)

    diag = 2.0 * jnp.sqrt(half_length**2 + half_width**2)
    reach = (diag[:, None] + diag[None, :]) / 2.0 + jnp.abs(speed)[:, None] * dt
    near = cx**2 + cy**2 <= reach**2
    upper = jnp.arange(n)[None, :] > jnp.arange(n)[:, None]
    hit = upper & near & ~sep & present[:, None] & present[None, :]
    return jnp.any(hit, axis=1) | jnp.any(hit, axis=0)
