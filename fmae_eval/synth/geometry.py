"""Small 2-D polyline helpers used by the synthetic map and agent generators.

All functions take and return numpy arrays of shape (N, 2) (x, y) unless stated otherwise.
"""

from __future__ import annotations

import numpy as np

DT = 0.1  # seconds between AV2 timesteps (10 Hz)


def cumulative_lengths(points: np.ndarray) -> np.ndarray:
    """Cumulative arc length at each vertex, starting at 0."""
    out = np.zeros(len(points))
    if len(points) > 1:
        np.cumsum(np.hypot(*np.diff(points[:, :2], axis=0).T), out=out[1:])
    return out


def dedupe(points: np.ndarray, eps: float = 1e-3) -> np.ndarray:
    """Drop consecutive points closer than eps (keeps the first point)."""
    if len(points) < 2:
        return points
    distances = np.hypot(*np.diff(points[:, :2], axis=0).T)
    keep = np.concatenate([[True], distances > eps])
    return points[keep]


def resample(points: np.ndarray, n: int) -> np.ndarray:
    """n points equally spaced by arc length along the polyline (all columns interpolated)."""
    points = dedupe(points)
    if len(points) == 1:
        return np.repeat(points, n, axis=0)
    s = cumulative_lengths(points)
    t = np.linspace(0.0, s[-1], n)
    return np.column_stack([np.interp(t, s, points[:, k]) for k in range(points.shape[1])])


def left_normals(points: np.ndarray) -> np.ndarray:
    """Unit normals pointing to the left of the direction of travel, one per vertex."""
    tangents = np.gradient(points[:, :2], axis=0) if len(points) > 2 else np.repeat(
        (points[-1:, :2] - points[:1, :2]), len(points), axis=0)
    tangents = tangents / np.maximum(np.hypot(tangents[:, 0], tangents[:, 1]), 1e-9)[:, None]
    return np.column_stack([-tangents[:, 1], tangents[:, 0]])


def vertex_headings(points: np.ndarray) -> np.ndarray:
    """Unwrapped heading (rad) at each vertex: mean of the adjacent segment headings."""
    segments = np.diff(points[:, :2], axis=0)
    segment_headings = np.arctan2(segments[:, 1], segments[:, 0])
    if len(segment_headings) > 1:
        change = np.diff(segment_headings)
        change = (change + np.pi) % (2 * np.pi) - np.pi
        segment_headings = segment_headings[0] + np.concatenate([[0.0], np.cumsum(change)])
    out = np.empty(len(points))
    out[0] = segment_headings[0]
    out[-1] = segment_headings[-1]
    out[1:-1] = 0.5 * (segment_headings[:-1] + segment_headings[1:])
    return out


def total_turn(points: np.ndarray) -> float:
    """Signed heading change from the first to the last segment (rad, left positive, |.| < pi)."""
    if len(points) < 3:
        return 0.0
    a = points[1] - points[0]
    b = points[-1] - points[-2]
    return float(np.arctan2(a[0] * b[1] - a[1] * b[0], a[0] * b[0] + a[1] * b[1]))


def max_chord_deviation(points: np.ndarray) -> float:
    """Largest distance of a vertex from the chord between the end points."""
    chord = points[-1, :2] - points[0, :2]
    chord_length = float(np.hypot(chord[0], chord[1]))
    if chord_length < 1e-9:
        return 0.0
    offsets = points[:, :2] - points[0, :2]
    return float(np.max(np.abs(offsets[:, 0] * chord[1] - offsets[:, 1] * chord[0]))) / chord_length


def bezier(p0: np.ndarray, h0: float, p1: np.ndarray, h1: float, step: float = 1.0,
           handle: float | None = None) -> np.ndarray:
    """Cubic Bezier from pose (p0, h0) to pose (p1, h1), sampled every ~step metres."""
    chord = float(np.hypot(*(p1 - p0)))
    turn = abs(np.angle(np.exp(1j * (h1 - h0))))
    if handle is None:
        # ~0.39 * chord reproduces a circular quarter arc; 1/3 keeps straights straight.
        handle = chord * (1.0 / 3.0 + (0.39 - 1.0 / 3.0) * min(turn / (np.pi / 2), 1.0))
    c0 = p0 + handle * np.array([np.cos(h0), np.sin(h0)])
    c1 = p1 - handle * np.array([np.cos(h1), np.sin(h1)])
    n = max(6, int(chord * (1.0 + 0.3 * turn) / step) + 1)
    t = np.linspace(0.0, 1.0, n)[:, None]
    u = 1.0 - t
    return u ** 3 * p0 + 3 * u * u * t * c0 + 3 * u * t * t * c1 + t ** 3 * p1


def integrate_curvature(kappa: np.ndarray, ds: float, heading0: float = 0.0) -> np.ndarray:
    """Polyline from a curvature profile sampled every ds metres (starts at the origin)."""
    theta = heading0 + np.concatenate([[0.0], np.cumsum(kappa[:-1] * ds)])
    steps = np.column_stack([np.cos(theta), np.sin(theta)]) * ds
    points = np.zeros((len(kappa), 2))
    np.cumsum(steps[:-1], axis=0, out=points[1:])
    return points


def downsample_boundary(points: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Pick a realistic subset of a dense (1 m) boundary: few points on straights, more on curves.

    Always keeps both end points; left and right boundaries get independent draws, so their
    point counts differ as in AV2.
    """
    n = len(points)
    if n <= 2:
        return points
    if max_chord_deviation(points) < 0.05:
        kept = _STRAIGHT_POINT_COUNTS[int(rng.integers(len(_STRAIGHT_POINT_COUNTS)))]
        if kept <= 2 or n <= 3:
            return points[[0, n - 1]]
        inner = np.unique(rng.integers(1, n - 1, size=kept - 2))
        return points[np.concatenate([[0], inner, [n - 1]])]
    spacing = rng.uniform(1.5, 4.5)
    count = max(3, int(np.ceil((n - 1) / spacing)) + 1)
    rows = np.unique(np.round(np.linspace(0, n - 1, count)).astype(np.int64))
    return points[rows]


_STRAIGHT_POINT_COUNTS = (2, 2, 2, 3, 3, 4, 5)  # how many points a straight boundary keeps (drawn)


def smoothstep(x: np.ndarray) -> np.ndarray:
    """C1 ramp from 0 (x <= 0) to 1 (x >= 1)."""
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def rotation(theta: float) -> np.ndarray:
    """2x2 rotation matrix (for row vectors: points @ rotation(theta).T)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s], [s, c]])
