"""Tests of the mesh primitives in avatar.geometry: fast paths against numpy's own."""

from __future__ import annotations

import numpy as np
import pytest

from avatar.geometry.mesh import unique_rows


@pytest.mark.parametrize("columns", [2, 3])
def test_unique_rows_is_numpys_unique_along_rows(columns):
    rows = np.random.default_rng(columns).integers(0, 40, (2000, columns))
    expected = np.unique(rows, axis=0, return_inverse=True, return_counts=True)
    got = unique_rows(rows, return_inverse=True, return_counts=True)
    np.testing.assert_array_equal(got[0], expected[0])
    np.testing.assert_array_equal(got[1], expected[1].reshape(-1))
    np.testing.assert_array_equal(got[2], expected[2])
    np.testing.assert_array_equal(unique_rows(rows), expected[0])


def test_cube_dilation_and_cell_points_are_scipys_dilations():
    from scipy import ndimage

    from avatar.geometry.grid import cell_points, dilate_cube

    cube = np.ones((3, 3, 3), bool)
    mask = np.random.default_rng(0).random((9, 7, 5)) > 0.93
    mask[0, 0, 0] = mask[-1, -1, -1] = True  # on the border
    for iterations in (1, 2):
        np.testing.assert_array_equal(dilate_cube(mask, iterations),
                                      ndimage.binary_dilation(mask, cube, iterations))
    centres = np.zeros((19, 15, 11), bool)
    centres[1::2, 1::2, 1::2] = mask
    np.testing.assert_array_equal(cell_points(mask), ndimage.binary_dilation(centres, cube))
