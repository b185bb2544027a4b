"""Exact nearest neighbours within a fixed radius, for the many small queries of ICP.

``scipy.spatial.cKDTree.query(x, distance_upper_bound=r)`` costs about 1.3 microseconds a query on the
initial cloud's 235 000 points; pose refinement makes 12 000 of them a keyframe (8 iterations of 1500
points), 16 of its 20 ms. With the radius known when the structure is built, the points can be bucketed into
cells at least the radius wide, and a query needs only the 27 cells around its own: the same neighbour,
found by one compiled loop (:func:`pickscan_tasks.kernels.nearest_within_into`).
"""

from __future__ import annotations

import numpy as np

from pickscan_tasks.kernels import nearest_within_into

#: The cell grid's start table holds one int64 per cell; cells grow (by doubling) until there are at most this
#: many (128 MiB), which only a scene several metres wide at a centimetre radius reaches.
MAX_CELLS = 1 << 24


class NearestWithin:
    """The nearest of a fixed point set strictly closer than ``radius`` to each query point.

    Its answers are those of ``cKDTree(points).query(queries, distance_upper_bound=radius)``: distance
    (float64) and row of the nearest point, ``inf`` and ``len(points)`` where none is closer than ``radius``.

    Args:
        points: (N,3) metres (float32 kept, other types converted).
        radius: metres, > 0.
    """

    def __init__(self, points: np.ndarray, radius: float) -> None:
        points = np.asarray(points, np.float32).reshape(-1, 3)
        if not radius > 0:
            raise ValueError(f"radius must be positive, got {radius}")
        self.radius = float(radius)
        self.num_points = len(points)
        lo = points.min(axis=0).astype(np.float64) if len(points) else np.zeros(3)
        hi = points.max(axis=0).astype(np.float64) if len(points) else np.zeros(3)
        cell = self.radius
        while True:
            dims = np.floor((hi - lo) / cell).astype(np.int64) + 1
            if int(np.prod(dims)) <= MAX_CELLS:
                break
            cell *= 2
        ijk = np.clip(np.floor((points - lo) / cell).astype(np.int64), 0, dims - 1)
        key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
        #: rows of ``points`` in cell order: ``sorted_points = points[order]``
        self.order = np.argsort(key, kind="stable")
        #: (N,3) float32, the points sorted by cell
        self.sorted_points = np.ascontiguousarray(points[self.order])
        #: (X*Y*Z+1,) int64: cell c holds ``sorted_points[cell_start[c]:cell_start[c + 1]]``
        cells = int(np.prod(dims))
        self.cell_start = np.zeros(cells + 1, np.int64)
        np.cumsum(np.bincount(key, minlength=cells), out=self.cell_start[1:])
        #: (3,) int64 cells per axis; cell (i,j,k) is c = (i*Y + j)*Z + k
        self.dims = dims
        #: (3,) float64 corner of cell (0,0,0), metres
        self.origin = lo
        #: cell size, metres (>= radius)
        self.cell = cell

    def query(self, queries: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(M,3) query points -> ((M,) float64 distances, (M,) int64 rows of ``points``); NaN rows find nothing."""
        q = np.ascontiguousarray(queries, np.float64).reshape(-1, 3)
        dist = np.empty(len(q), np.float64)
        index = np.empty(len(q), np.int64)
        nearest_within_into(q, self.sorted_points, self.cell_start, self.dims, self.origin, self.cell, self.radius, dist, index)
        found = index < self.num_points
        index[found] = self.order[index[found]]
        return dist, index
