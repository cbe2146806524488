"""scikit-image's ``skimage.draw.polygon(r, c)`` in numpy (the rule the legacy ego footprint is built with).

scikit-image walks the integer pixels of the polygon's bounding box, from ``int(max(0, min))`` to
``ceil(max)`` on each axis, and keeps a pixel when its point-in-polygon test (O'Rourke's crossing test,
``skimage/_shared/geometry.pyx``) returns anything but OUTSIDE: inside, on an edge, or within 1e-12 of a
vertex. So boundary pixels are kept. Pixels with negative coordinates are never produced.
"""

from __future__ import annotations

import math

import numpy as np

_VERTEX_EPS = 1e-12


def point_in_polygon(xp: np.ndarray, yp: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Whether points (x, y) lie inside or on the polygon (xp, yp), vectorised over points.

    Args:
        xp, yp: [V] polygon vertices.
        x, y: [P] query points.

    Returns:
        [P] bool: True for INSIDE, EDGE or VERTEX, False for OUTSIDE.
    """
    xp, yp = np.asarray(xp, np.float64), np.asarray(yp, np.float64)
    x, y = np.asarray(x, np.float64), np.asarray(y, np.float64)
    r_cross = np.zeros(x.shape, np.int64)
    l_cross = np.zeros(x.shape, np.int64)
    vertex = np.zeros(x.shape, bool)
    x1, y1 = xp[-1] - x, yp[-1] - y  # the edge (i-1, i) starts at the last vertex
    for i in range(len(xp)):
        x0, y0 = xp[i] - x, yp[i] - y
        vertex |= (np.abs(x0) < _VERTEX_EPS) & (np.abs(y0) < _VERTEX_EPS)
        with np.errstate(divide="ignore", invalid="ignore"):
            cross = (x0 * y1 - x1 * y0) / (y1 - y0)  # x where the edge meets the ray's line
        r_cross += ((y0 > 0) != (y1 > 0)) & (cross > 0)
        l_cross += ((y0 < 0) != (y1 < 0)) & (cross < 0)
        x1, y1 = x0, y0
    on_edge = (r_cross & 1) != (l_cross & 1)
    inside = (r_cross & 1) == 1
    return vertex | on_edge | inside


def polygon(r, c) -> tuple[np.ndarray, np.ndarray]:
    """``skimage.draw.polygon(r, c)`` without ``shape``: row and column indices of the pixels kept.

    Args:
        r: [V] row coordinates of the vertices. c: [V] column coordinates.

    Returns:
        (rr, cc) int arrays, rows outer and columns inner, as scikit-image orders them.
    """
    r, c = np.atleast_1d(np.asarray(r, np.float64)), np.atleast_1d(np.asarray(c, np.float64))
    minr, maxr = int(max(0, r.min())), int(math.ceil(r.max()))
    minc, maxc = int(max(0, c.min())), int(math.ceil(c.max()))
    rows, cols = np.meshgrid(np.arange(minr, maxr + 1), np.arange(minc, maxc + 1), indexing="ij")
    rows, cols = rows.ravel(), cols.ravel()
    keep = point_in_polygon(c, r, cols.astype(np.float64), rows.astype(np.float64))
    return rows[keep].astype(np.intp), cols[keep].astype(np.intp)
