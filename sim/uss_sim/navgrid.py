"""Free space of a scene: a clearance map, line-of-sight tests and A* paths on a 2D grid.

Everything is in world metres on the floor plane (+x, +y). The grid stores, per cell, the distance to the
nearest wall or obstacle (metres), so one map answers "is a disc of radius r free here" for the walkers
(people, r about 0.3 m) and for the robot (r = 0.25 m plus a margin) alike.
"""

from __future__ import annotations

import heapq
import math

import cv2
import numpy as np

_NEIGHBOURS = [(1, 0), (-1, 0), (0, 1), (0, -1), (1, 1), (1, -1), (-1, 1), (-1, -1)]


class NavGrid:
    """Clearance map over [0, width] x [0, depth] metres at `resolution` metres per cell."""

    def __init__(self, width: float, depth: float, resolution: float = 0.1):
        if resolution <= 0:
            raise ValueError(f"resolution must be > 0 metres, got {resolution!r}")
        self.width, self.depth, self.res = float(width), float(depth), float(resolution)
        self.nx = int(math.ceil(width / resolution))
        self.ny = int(math.ceil(depth / resolution))
        self.blocked = np.zeros((self.ny, self.nx), dtype=bool)  # [row = y, col = x]
        self.clearance = np.zeros((self.ny, self.nx), dtype=np.float32)

    # --- building ---------------------------------------------------------------------------------------
    def block_box(self, cx: float, cy: float, hx: float, hy: float, yaw: float = 0.0) -> None:
        """Mark an (optionally rotated) rectangle, centre (cx, cy), half sizes (hx, hy) metres, as blocked."""
        c, s = math.cos(yaw), math.sin(yaw)
        corners = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
        pts = corners @ np.array([[c, s], [-s, c]]) + [cx, cy]
        img = self.blocked.view(np.uint8)
        cv2.fillConvexPoly(img, np.round(pts / self.res * 16).astype(np.int32), 1, shift=4)

    def block_disc(self, cx: float, cy: float, r: float) -> None:
        img = self.blocked.view(np.uint8)
        cv2.circle(
            img, (round(cx / self.res * 16), round(cy / self.res * 16)), round(r / self.res * 16), 1, -1, shift=4
        )

    def finish(self) -> None:
        """Compute the clearance map after all walls and obstacles are blocked; outside the map counts as wall."""
        free = (~self.blocked).astype(np.uint8)
        free[0, :] = free[-1, :] = 0
        free[:, 0] = free[:, -1] = 0
        self.clearance = cv2.distanceTransform(free, cv2.DIST_L2, 5).astype(np.float32) * self.res

    # --- queries ----------------------------------------------------------------------------------------
    def cell(self, x: float, y: float) -> tuple[int, int]:
        """(col, row) of a point, clipped into the grid."""
        return (min(max(int(x / self.res), 0), self.nx - 1), min(max(int(y / self.res), 0), self.ny - 1))

    def clearance_at(self, points: np.ndarray) -> np.ndarray:
        """Clearance (metres) at world points [..., 2]; 0 outside the map."""
        p = np.asarray(points, dtype=np.float64)
        col = np.floor(p[..., 0] / self.res).astype(np.int64)
        row = np.floor(p[..., 1] / self.res).astype(np.int64)
        inside = (col >= 0) & (col < self.nx) & (row >= 0) & (row < self.ny)
        out = np.zeros(col.shape, dtype=np.float32)
        out[inside] = self.clearance[row[inside], col[inside]]
        return out

    def is_free(self, x: float, y: float, radius: float) -> bool:
        return bool(self.clearance_at(np.array([x, y]))[()] >= radius)

    def line_of_sight(self, a: np.ndarray, b: np.ndarray, radius: float) -> bool:
        """True when a disc of `radius` can slide straight from a to b (sampled every half cell)."""
        a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
        n = max(2, int(np.linalg.norm(b - a) / (self.res * 0.5)) + 1)
        pts = a + (b - a) * np.linspace(0.0, 1.0, n)[:, None]
        return bool(np.all(self.clearance_at(pts) >= radius))

    def sample_free(self, rng: np.random.Generator, radius: float, tries: int = 500) -> np.ndarray:
        """A uniformly drawn point with at least `radius` metres of clearance."""
        for _ in range(tries):
            p = rng.uniform([0.0, 0.0], [self.width, self.depth])
            if self.is_free(p[0], p[1], radius):
                return p
        raise RuntimeError(f"no free point with clearance {radius} m found in {tries} tries")

    def nearest_free(self, p: np.ndarray, radius: float, max_dist: float = 2.0) -> np.ndarray | None:
        """The free cell centre (clearance >= radius) nearest to p within max_dist metres, or None."""
        col, row = self.cell(p[0], p[1])
        k = int(max_dist / self.res)
        r0, r1, c0, c1 = max(row - k, 0), min(row + k + 1, self.ny), max(col - k, 0), min(col + k + 1, self.nx)
        window = self.clearance[r0:r1, c0:c1] >= radius
        if not window.any():
            return None
        rows, cols = np.nonzero(window)
        centres = np.stack([(cols + c0 + 0.5) * self.res, (rows + r0 + 0.5) * self.res], axis=-1)
        d = np.linalg.norm(centres - p, axis=-1)
        i = int(np.argmin(d))
        return centres[i] if d[i] <= max_dist else None

    def connected(self, radius: float) -> tuple[np.ndarray, int]:
        """Labels [ny, nx] of the 8-connected free regions for a disc of `radius` (0 = blocked) and their count."""
        n, labels = cv2.connectedComponents((self.clearance >= radius).astype(np.uint8), connectivity=8)
        return labels, n - 1

    # --- paths ------------------------------------------------------------------------------------------
    def astar(
        self, start: np.ndarray, goal: np.ndarray, radius: float, max_expansions: int = 60000
    ) -> list[np.ndarray]:
        """Shortest 8-connected grid path for a disc of `radius`, smoothed by line of sight; [] if none.

        The returned polyline starts at `start` and ends at `goal` (both in world metres). Cells with
        little clearance cost extra so that paths keep off walls where there is room.
        """
        sc, gc = self.cell(*start), self.cell(*goal)
        ok = self.clearance >= radius
        if not ok[sc[1], sc[0]] or not ok[gc[1], gc[0]]:
            return []
        if self.line_of_sight(start, goal, radius):
            return [np.asarray(start, dtype=np.float64), np.asarray(goal, dtype=np.float64)]
        # Soft cost: up to +1 per cell when hugging a wall, fading out 0.6 m beyond the radius.
        penalty = np.clip(1.0 - (self.clearance - radius) / 0.6, 0.0, 1.0)
        gx, gy = gc
        best = {sc: 0.0}
        parent: dict[tuple[int, int], tuple[int, int]] = {}
        heap = [(0.0, 0.0, sc)]
        expansions = 0
        while heap:
            _, g, cur = heapq.heappop(heap)
            if cur == gc:
                break
            if g > best.get(cur, math.inf):
                continue
            expansions += 1
            if expansions > max_expansions:
                return []
            cx, cy = cur
            for dx, dy in _NEIGHBOURS:
                nx_, ny_ = cx + dx, cy + dy
                if not (0 <= nx_ < self.nx and 0 <= ny_ < self.ny) or not ok[ny_, nx_]:
                    continue
                step = (1.4142135 if dx and dy else 1.0) * (1.0 + penalty[ny_, nx_])
                ng = g + step
                nxt = (nx_, ny_)
                if ng < best.get(nxt, math.inf):
                    best[nxt] = ng
                    parent[nxt] = cur
                    h = math.hypot(gx - nx_, gy - ny_)
                    heapq.heappush(heap, (ng + h, ng, nxt))
        if gc not in parent and gc != sc:
            return []
        cells = [gc]
        while cells[-1] != sc:
            cells.append(parent[cells[-1]])
        cells.reverse()
        pts = [np.asarray(start, dtype=np.float64)]
        pts += [np.array([(c + 0.5) * self.res, (r + 0.5) * self.res]) for c, r in cells[1:-1]]
        pts.append(np.asarray(goal, dtype=np.float64))
        return self.smooth(pts, radius)

    def smooth(self, pts: list[np.ndarray], radius: float) -> list[np.ndarray]:
        """Greedy string pulling: keep a vertex only where the straight shortcut would hit something."""
        out = [pts[0]]
        i = 0
        while i < len(pts) - 1:
            j = len(pts) - 1
            while j > i + 1 and not self.line_of_sight(pts[i], pts[j], radius):
                j -= 1
            out.append(pts[j])
            i = j
        return out


def path_length(path: list[np.ndarray]) -> float:
    return float(sum(np.linalg.norm(b - a) for a, b in zip(path[:-1], path[1:], strict=False)))


def point_along(path: list[np.ndarray], s: float) -> np.ndarray:
    """The point at arc length s (metres) along a polyline, clamped to its ends."""
    if s <= 0:
        return np.asarray(path[0], dtype=np.float64)
    for a, b in zip(path[:-1], path[1:], strict=False):
        seg = float(np.linalg.norm(b - a))
        if s <= seg and seg > 0:
            return a + (b - a) * (s / seg)
        s -= seg
    return np.asarray(path[-1], dtype=np.float64)
