"""Silhouette outline noise (``jaxhand.sim.degrade``): it moves the outline and nothing
else, at every noise level the sweeps use."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from jaxhand.sim import Degradation, degrade, named_pose, render_silhouettes


@pytest.fixture(scope="module")
def masks(hand, cams4):
    return render_silhouettes(hand, named_pose("paper-mp10"), cams4)


def _distance_to_outline(m):
    """Per pixel, the distance (px) to the nearest pixel of the other class."""
    inside = (m > 0).astype(np.uint8)
    return np.where(inside > 0, cv2.distanceTransform(inside, cv2.DIST_L2, 5),
                    cv2.distanceTransform(1 - inside, cv2.DIST_L2, 5))


@pytest.mark.parametrize("noise_px", [0.5, 1.0, 2.0, 3.0])
def test_outline_noise_stays_near_the_outline(masks, noise_px):
    out, _ = degrade(masks, Degradation(noise_px=noise_px, seed=3))
    assert out.shape == masks.shape and out.dtype == np.uint8 and set(np.unique(out)) <= {0, 255}
    band = 3.0 * noise_px + 1.0  # the displacement is clipped to 3 std
    n_changed = 0
    for m, o in zip(masks, out):
        changed = (m > 0) != (o > 0)
        dist = _distance_to_outline(m)
        assert changed.any()
        far = changed & (dist > band)
        assert not far.any(), f"{far.sum()} px changed farther than {band} px from the outline"
        n_changed += changed.sum()
        # No speck of the degraded mask lies away from the hand: every connected piece
        # of it touches the band around the true silhouette.
        n, lab = cv2.connectedComponents((o > 0).astype(np.uint8))
        near = (m > 0) | (dist <= band)
        assert all(near[lab == k].any() for k in range(1, n))
        # The area is kept (the displacement has zero mean).
        assert abs(int((o > 0).sum()) - int((m > 0).sum())) < 0.1 * (m > 0).sum()
    # More noise moves more of the outline.
    if noise_px >= 1.0:
        half, _ = degrade(masks, Degradation(noise_px=noise_px / 2, seed=3))
        assert n_changed > ((masks > 0) != (half > 0)).sum()


def test_outline_noise_is_seeded(masks):
    a, _ = degrade(masks, Degradation(noise_px=1.5, seed=1))
    b, _ = degrade(masks, Degradation(noise_px=1.5, seed=1))
    c, _ = degrade(masks, Degradation(noise_px=1.5, seed=2))
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    z, _ = degrade(masks, Degradation(noise_px=0.0))
    assert np.array_equal(z > 0, masks > 0)
