"""Plan geometry of a synthetic floor: axis-aligned walls with door apertures, line of
sight, and the angle conventions shared with the real data (heading clockwise from +y).

Walls are stored as two arrays (vertical lines x=c and horizontal lines y=c, each row
``c, lo, hi``) so that line-of-sight tests for thousands of segments are a few numpy
operations instead of Python loops.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

TWO_PI = 2.0 * math.pi
EPS = 1e-9
# How far past a wall's end point a crossing still counts as blocked, so rays cannot
# slip through the seam where two wall segments meet.
SEAM = 0.02


@dataclass
class Walls:
    """Wall segments of one floor: ``vertical[k] = (x, y_lo, y_hi)``, ``horizontal[k] = (y, x_lo, x_hi)``."""

    vertical: np.ndarray
    horizontal: np.ndarray

    @staticmethod
    def build(segments: list[tuple[str, float, float, float]], apertures: list[tuple[str, float, float, float]],
              jamb: float = 0.1) -> "Walls":
        """Cut the apertures (door openings, shrunk by ``jamb`` on each side) out of the segments.

        Each item is ``(axis, c, lo, hi)`` where axis "v" is the line x=c and "h" the line y=c.
        """
        out: dict[str, list[tuple[float, float, float]]] = {"v": [], "h": []}
        for axis, c, lo, hi in segments:
            pieces = [(lo, hi)]
            for a_axis, a_c, a_lo, a_hi in apertures:
                if a_axis != axis or abs(a_c - c) > 1e-6:
                    continue
                cut_lo, cut_hi = a_lo + jamb, a_hi - jamb
                if cut_hi <= cut_lo:
                    continue
                nxt = []
                for p_lo, p_hi in pieces:
                    if cut_hi <= p_lo or cut_lo >= p_hi:
                        nxt.append((p_lo, p_hi))
                        continue
                    if cut_lo > p_lo:
                        nxt.append((p_lo, cut_lo))
                    if cut_hi < p_hi:
                        nxt.append((cut_hi, p_hi))
                pieces = nxt
            out[axis].extend((c, p_lo, p_hi) for p_lo, p_hi in pieces if p_hi - p_lo > 1e-6)
        vertical = np.array(sorted(set(out["v"])), dtype=np.float64).reshape(-1, 3)
        horizontal = np.array(sorted(set(out["h"])), dtype=np.float64).reshape(-1, 3)
        return Walls(vertical, horizontal)

    def clear(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """For segments p[k] -> q[k] (shape (m, 2)), True where no wall is crossed."""
        p = np.atleast_2d(np.asarray(p, dtype=np.float64))
        q = np.atleast_2d(np.asarray(q, dtype=np.float64))
        p, q = np.broadcast_arrays(p, q)
        blocked = np.zeros(p.shape[0], dtype=bool)
        for walls, along, across in ((self.vertical, 1, 0), (self.horizontal, 0, 1)):
            if walls.shape[0] == 0:
                continue
            c, lo, hi = walls[:, 0][None, :], walls[:, 1][None, :], walls[:, 2][None, :]
            s1 = p[:, across, None] - c
            s2 = q[:, across, None] - c
            crossing = s1 * s2 < -EPS
            denom = np.where(crossing, s1 - s2, 1.0)
            at = p[:, along, None] + (q[:, along, None] - p[:, along, None]) * (s1 / denom)
            hit = crossing & (at >= lo - SEAM) & (at <= hi + SEAM)
            # a segment lying inside a wall line (both ends on it) is inside the wall
            on_line = (np.abs(s1) < 1e-6) & (np.abs(s2) < 1e-6)
            seg_lo = np.minimum(p[:, along, None], q[:, along, None])
            seg_hi = np.maximum(p[:, along, None], q[:, along, None])
            inside = on_line & (seg_lo < hi - 1e-6) & (seg_hi > lo + 1e-6)
            blocked |= (hit | inside).any(axis=1)
        return ~blocked


def heading_of(dx, dy):
    """Heading in radians, clockwise from +y, in [0, 2pi) (works on arrays)."""
    return np.mod(np.arctan2(dx, dy), TWO_PI)


def wrap(angle):
    """Wrap to (-pi, pi] (works on arrays)."""
    if isinstance(angle, (float, int)):
        w = math.fmod(angle + math.pi, TWO_PI)
        if w <= 0.0:
            w += TWO_PI
        return w - math.pi
    a = np.mod(np.asarray(angle, dtype=np.float64) + math.pi, TWO_PI) - math.pi
    a = np.where(a <= -math.pi, a + TWO_PI, a)
    return float(a) if a.ndim == 0 else a


def angular_span(origin: np.ndarray, corners: np.ndarray) -> tuple[float, float, float]:
    """Horizontal extent of a footprint seen from origin: (centre heading, lo offset, hi offset) in radians.

    Offsets are relative to the centre heading; a footprint that contains the origin spans
    the full circle.
    """
    d = corners[:, :2] - origin[None, :2]
    centre = corners[:, :2].mean(axis=0) - origin[:2]
    xs, ys = corners[:, 0], corners[:, 1]
    if xs.min() <= origin[0] <= xs.max() and ys.min() <= origin[1] <= ys.max():
        return float(heading_of(centre[0], centre[1])), -math.pi, math.pi
    c = float(heading_of(centre[0], centre[1]))
    offsets = wrap(heading_of(d[:, 0], d[:, 1]) - c)
    return c, float(np.min(offsets)), float(np.max(offsets))


def angular_spans(origin: np.ndarray, corners: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """angular_span for many boxes at once, plus elevation spans.

    corners: (k, c, 3). Returns centre heading, lo, hi offsets, elevation lo, hi (each (k,)).
    """
    d = corners - origin[None, None, :]
    centre = d[:, :, :2].mean(axis=1)
    c = np.mod(np.arctan2(centre[:, 0], centre[:, 1]), TWO_PI)
    h = np.arctan2(d[:, :, 0], d[:, :, 1])
    offsets = np.mod(h - c[:, None] + math.pi, TWO_PI) - math.pi
    lo, hi = offsets.min(axis=1), offsets.max(axis=1)
    xs, ys = corners[:, :, 0], corners[:, :, 1]
    inside = (xs.min(axis=1) <= origin[0]) & (origin[0] <= xs.max(axis=1)) & \
             (ys.min(axis=1) <= origin[1]) & (origin[1] <= ys.max(axis=1))
    lo = np.where(inside, -math.pi, lo)
    hi = np.where(inside, math.pi, hi)
    horiz = np.maximum(np.hypot(d[:, :, 0], d[:, :, 1]), 0.05)
    elev = np.arctan2(d[:, :, 2], horiz)
    return c, lo, hi, elev.min(axis=1), elev.max(axis=1)


def yaw_pose(x: float, y: float, z: float, heading: float) -> list[float]:
    """A Matterport-style camera pose (row-major 4x4): x right, y down, z forward at ``heading``."""
    s, c = math.sin(heading), math.cos(heading)
    right = (c, -s, 0.0)
    down = (0.0, 0.0, -1.0)
    forward = (s, c, 0.0)
    rows = [
        [right[0], down[0], forward[0], x],
        [right[1], down[1], forward[1], y],
        [right[2], down[2], forward[2], z],
        [0.0, 0.0, 0.0, 1.0],
    ]
    return [v for row in rows for v in row]
