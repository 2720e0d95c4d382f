"""The outside-voxel penalty that both fitters measure.

What it holds: :func:`outside_distance` (per point), :func:`outside_penalty`
(``P = ½ Σ_v d_v²`` over the skinned surface) and :func:`inside_rate` (the paper's
Fig. 14 measure). The literal method's forces and torque, whose identity with ``-∂P/∂θ``
ties the two methods, are in :mod:`jaxhand.fit.paper`; the least-squares residuals built
on the same distance are in :mod:`jaxhand.fit.objective`.
"""

from __future__ import annotations

import jax.numpy as jnp

from ..field import Field, field_distance, field_inside
from ..hand import HandModel, skin

__all__ = ["outside_distance", "outside_penalty", "inside_rate"]


def outside_distance(field: Field, pts):
    """Distance (mm, >= 0) of points outside the voxel model; 0 inside."""
    return jnp.maximum(field_distance(field, pts), 0.0)


def outside_penalty(model: HandModel, field: Field, pose):
    """``P = ½ Σ_v d_v²`` over the surface vertices (mm²)."""
    d = outside_distance(field, skin(model, pose))
    return 0.5 * jnp.sum(d * d)


def inside_rate(model: HandModel, field: Field, pose):
    """Fraction of surface vertices inside the voxel model (the paper's Fig. 14)."""
    return jnp.mean(field_inside(field, skin(model, pose)).astype(jnp.float32))
