"""Compiled (numba) kernels of the sample stage's hot loops, with numpy/scipy as reference.

The sampler reads the object's distance grid tens of millions of times per run. scipy's
``ndimage.map_coordinates`` (order 1) is general (any order, mode and rank) and pays for it
per point; :func:`grid_distance` evaluates the same trilinear interpolation for the points
well inside the grid with the same arithmetic in the same order -- weights ``1 - f`` and
``1 - (1 - f)`` (scipy's spline weights for order 1), each corner's value multiplied by its
x, y, z weights in turn and summed from 0.0 in scipy's corner order -- so the answers are
bitwise scipy's (tests/test_sample.py compares them). Points near or beyond the grid's
faces are flagged for the caller to pass to scipy.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.kernels import AVAILABLE, _compile

__all__ = ["AVAILABLE", "grid_distance"]


@_compile
def grid_distance(values, coords):
    """Trilinear interpolation of a 3-D grid at grid coordinates, scipy's order-1 arithmetic.

    Args:
        values: (nx, ny, nz) float64 node values.
        coords: (N, 3) grid coordinates ((point - origin) / spacing).

    Returns:
        dist (N,) interpolated values, and edge (N,) bool: True where a point is not strictly
        inside the grid's cells (0 <= coordinate < n - 1 on every axis); there ``dist`` is
        not set and the caller asks scipy.
    """
    n = coords.shape[0]
    nx, ny, nz = values.shape
    dist = np.empty(n)
    edge = np.zeros(n, dtype=np.bool_)
    for i in range(n):
        cx, cy, cz = coords[i, 0], coords[i, 1], coords[i, 2]
        if not (cx >= 0.0 and cy >= 0.0 and cz >= 0.0 and cx < nx - 1 and cy < ny - 1 and cz < nz - 1):
            edge[i] = True
            continue
        fx, fy, fz = math.floor(cx), math.floor(cy), math.floor(cz)
        ix, iy, iz = int(fx), int(fy), int(fz)
        tx, ty, tz = cx - fx, cy - fy, cz - fz
        wx0, wy0, wz0 = 1.0 - tx, 1.0 - ty, 1.0 - tz
        wx1, wy1, wz1 = 1.0 - wx0, 1.0 - wy0, 1.0 - wz0
        total = 0.0
        for a in range(2):
            wx = wx0 if a == 0 else wx1
            for b in range(2):
                wy = wy0 if b == 0 else wy1
                for c in range(2):
                    wz = wz0 if c == 0 else wz1
                    total += values[ix + a, iy + b, iz + c] * wx * wy * wz
        dist[i] = total
    return dist, edge
