"""3D boxes from Gaussians: each Gaussian's extent along the world axes, and a box that reaches the
object's surface instead of stopping at the outermost centres."""

from __future__ import annotations

import numpy as np
import pytest

from saaf.query.boxes import axis_extents, locate


def test_axis_extents_of_a_rotated_gaussian():
    """sqrt(diag(R S^2 R^T)): a Gaussian of scales (2, 1, 0.5) turned 45 degrees about z spreads
    sqrt((4 + 1) / 2) along x and y and 0.5 along z; unrotated, its scales."""
    c, s = np.cos(np.pi / 8), np.sin(np.pi / 8)  # wxyz of a 45-degree turn about z
    quats = np.array([[c, 0, 0, s], [1, 0, 0, 0]])
    scales = np.array([[2.0, 1.0, 0.5], [2.0, 1.0, 0.5]])
    ext = axis_extents(quats, scales)
    np.testing.assert_allclose(ext[0], [np.sqrt(2.5), np.sqrt(2.5), 0.5], rtol=1e-6)
    np.testing.assert_allclose(ext[1], [2.0, 1.0, 0.5], rtol=1e-6)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_box_reaches_the_surface_the_gaussians_cover(seed):
    """Gaussians of std 1 cm whose centres lie 2 std inside a 10 cm cube (as a fitted splat's surface
    Gaussians do): the box of the centres is 4 cm short per axis, the 2-sigma box matches the cube; the
    centroid is the centres' box centre either way."""
    rng = np.random.default_rng(seed)
    n, sigma = 4000, 0.01
    means = rng.uniform(2 * sigma, 0.1 - 2 * sigma, (n, 3))
    feats = np.tile([1.0, 0.0, 0.0], (n, 1))
    opac = np.full(n, 0.9)
    ext = np.full((n, 3), sigma)
    q = np.array([1.0, 0.0, 0.0])
    plain = locate(means, feats, opac, q, 0.5, voxel=0.01)
    wide = locate(means, feats, opac, q, 0.5, voxel=0.01, extents=ext, box_sigmas=2.0)
    cube = np.array([[0.0] * 3, [0.1] * 3])
    assert np.all(np.abs(plain.box - cube) > 0.015)  # short by ~2 std at each face
    np.testing.assert_allclose(wide.box, cube, atol=0.004)
    np.testing.assert_allclose(wide.centroid, plain.centroid)
    np.testing.assert_array_equal(wide.indices, plain.indices)
