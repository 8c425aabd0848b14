"""Lane selection (av2's L-infinity map query) and lane features, vectorised over a batch.

`ArgoverseStaticMap.get_nearby_lane_segments(origin, r)` keeps a lane segment when, for
either boundary, the boundary resampled to 50 points by ``interp_arc`` (2-D, chordal) has a
point with max(|dx|, |dy|) < r. `boundary_in_box` does the same for every boundary of a batch
at once, quirks included: a boundary with a zero-length first or last chord (or all points
equal) gets NaN points from ``interp_arc`` and so is never in the box; and where a boundary
has one waypoint, ``interp_arc`` raises and av2 tests both boundaries of that lane by their
raw waypoints instead.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fmae_eval.constants import XY
from fmae_eval.features.constants import (
    LANE_MID_POINT,
    LANE_PREFILTER_MARGIN_M,
    LANE_SEARCH_INTERP_POINTS,
    SCENE_RADIUS_M,
)
from fmae_eval.features.fetch import LaneRows


def interp_boundaries(points: np.ndarray, lengths: np.ndarray, num_points: int) -> np.ndarray:
    """``av2.geometry.interpolate.interp_arc(num_points, polyline)`` for many 2-D polylines at once.

    Args:
        points: (sum n_i, 2) waypoints of all polylines, one after the other.
        lengths: (K,) waypoint counts n_i, each >= 1.
        num_points: points per output polyline.

    Returns:
        (K, num_points, 2). A one-waypoint polyline (where interp_arc raises) gives that
        waypoint repeated; degenerate chords give NaN exactly where interp_arc does.
    """
    lengths = np.asarray(lengths, dtype=np.int64)
    if (lengths < 1).any():
        raise ValueError("every polyline needs at least one waypoint")
    num_lines = len(lengths)
    out = np.zeros((num_lines, num_points, XY))
    if num_lines == 0:
        return out
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]])
    line_of_point = np.repeat(np.arange(num_lines), lengths)
    # chord k of a line joins its points k and k + 1; chords are stored at their first point
    is_chord = np.ones(len(points), dtype=bool)
    is_chord[starts + lengths - 1] = False  # a line's last point starts no chord
    diff = np.zeros_like(points)
    diff[:-1] = points[1:] - points[:-1]
    chord = np.where(is_chord, np.sqrt(diff[:, 0] * diff[:, 0] + diff[:, 1] * diff[:, 1]), 0.0)
    total = np.bincount(line_of_point, weights=chord, minlength=num_lines)
    with np.errstate(invalid="ignore", divide="ignore"):
        chord_norm = chord / total[line_of_point]  # NaN on a line of zero total length, as in av2
    # cumarc[i] = sum of the line's normalised chords before point i: one global running sum, with
    # the sum before the line's first point taken off. Each line's last point (which starts no chord)
    # adds minus the line's sum, so the running sum returns to ~0 and keeps its precision; NaN
    # lines add 0 so they spoil no other line.
    step = np.where(np.isnan(chord_norm), 0.0, chord_norm)
    ends = starts + lengths - 1
    step[ends] = -np.bincount(line_of_point, weights=step, minlength=num_lines)
    running = np.cumsum(step)
    cumarc = np.zeros_like(running)
    cumarc[1:] = running[:-1]
    cumarc -= cumarc[starts][line_of_point]
    after_start = np.ones(len(points), dtype=bool)
    after_start[starts] = False
    cumarc[after_start & (total[line_of_point] == 0)] = np.nan
    eq = np.linspace(0.0, 1.0, num_points)
    # np.digitize(eq, cumarc) = number of cumarc values <= eq: histogram of each value's first eq index
    first_eq = np.searchsorted(eq, cumarc, side="left")  # NaN sorts last and is never counted
    counted = first_eq < num_points
    hist = np.bincount(line_of_point[counted] * num_points + first_eq[counted], minlength=num_lines * num_points)
    bins = hist.reshape(num_lines, num_points).cumsum(axis=1)
    n = lengths[:, None]
    bins = np.where((bins <= 0) | (eq[None, :] <= 0), 1, bins)
    bins = np.where((bins >= n) | (eq[None, :] >= 1), n - 1, bins)
    regular = lengths >= 2
    index = starts[:, None] + bins - 1  # the anchor point of each output point
    index = np.where(regular[:, None], index, starts[:, None])
    with np.errstate(invalid="ignore", divide="ignore"):
        s = (eq[None, :] - cumarc[index]) / chord_norm[index]
        anchor = points[index]
        out = anchor + (points[np.minimum(index + 1, len(points) - 1)] - anchor) * s[..., None]
    out[~regular] = points[starts[~regular]][:, None, :]
    return out


def _chord_is_zero(points: np.ndarray, first: np.ndarray) -> np.ndarray:
    """Whether the 2-D chord from points[first] to points[first + 1] has length 0, computed as interp_arc does."""
    d = points[first + 1] - points[first]
    return np.sqrt(d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1]) == 0


def lanes_in_box(boundary_xy: np.ndarray, boundary_lengths: np.ndarray, centers: np.ndarray,
                 radius: float) -> np.ndarray:
    """(L,) ``LaneSegment.is_within_l_infinity_norm_radius(center, radius)`` for many lanes at once.

    Args:
        boundary_xy: (P, 2) waypoints of the 2L boundaries: all left boundaries, then all right ones.
        boundary_lengths: (2L,) waypoint counts, each >= 1.
        centers: (L, 2) query centre of each lane (its scene's origin).
        radius: half side of the box, metres.

    Only boundaries the waypoints cannot decide are resampled: interp_arc's first point *is*
    the first waypoint (so a first waypoint in the box decides "in"), every resampled point
    lies in the waypoints' bounding box (so a box apart from it decides "out"), and a zero
    first or last chord makes interp_arc return a NaN point (so "out", as av2's NaN minimum).
    """
    num_lanes = len(boundary_lengths) // 2
    if num_lanes == 0:
        return np.zeros(0, dtype=bool)
    lengths = np.asarray(boundary_lengths, dtype=np.int64)
    starts = np.concatenate([[0], np.cumsum(lengths)[:-1]]).astype(np.int64)
    box_centers = np.concatenate([centers, centers]).reshape(-1, XY)
    relative = boundary_xy - np.repeat(box_centers, lengths, axis=0)
    raw = np.abs(relative).max(axis=1)  # L-infinity distance of each waypoint

    multi = lengths >= 2
    nan_point = np.zeros(len(lengths), dtype=bool)
    nan_point[multi] = _chord_is_zero(boundary_xy, starts[multi]) | _chord_is_zero(
        boundary_xy, (starts + lengths - 2)[multi])
    first_inside = raw[starts] < radius
    low = np.minimum.reduceat(relative, starts, axis=0)
    high = np.maximum.reduceat(relative, starts, axis=0)
    reach = radius + LANE_PREFILTER_MARGIN_M
    apart = ((high < -reach) | (low > reach)).any(axis=1)
    inside = multi & ~nan_point & first_inside
    undecided = multi & ~nan_point & ~first_inside & ~apart
    if undecided.any():
        points = boundary_xy[np.repeat(undecided, lengths)]
        resampled = interp_boundaries(points, lengths[undecided], LANE_SEARCH_INTERP_POINTS)
        dist = np.abs(resampled - box_centers[undecided][:, None, :]).max(axis=2)
        inside[undecided] = dist.min(axis=1) < radius
    # interp_arc raises on a one-waypoint boundary, and av2 then tests *both* boundaries of the
    # lane by their raw waypoints instead
    fallback = (lengths[:num_lanes] == 1) | (lengths[num_lanes:] == 1)
    if fallback.any():
        raw_inside = np.minimum.reduceat(raw, starts) < radius
        inside = np.where(np.concatenate([fallback, fallback]), raw_inside, inside)
    return inside[:num_lanes] | inside[num_lanes:]


@dataclass(frozen=True)
class LaneFeatures:
    """Kept lanes of a batch, scene-major and in map order within a scene."""

    lane_starts: np.ndarray  # (S + 1,)
    positions: np.ndarray  # (M, CENTERLINE_NUM_POINTS, 2) local, (0, 0) where padded
    centers: np.ndarray  # (M, 2)
    angles: np.ndarray  # (M,)
    attr: np.ndarray  # (M, 3) [lane type, width, is_intersection]
    padding_mask: np.ndarray  # (M, CENTERLINE_NUM_POINTS)
    bad_type_scenes: np.ndarray  # scenes with a selected lane of a type outside LANE_TYPE_INDEX


def to_local(points: np.ndarray, origin: np.ndarray, theta: np.ndarray) -> np.ndarray:
    """(p - origin) @ R with R = [[cos, -sin], [sin, cos]]; origin/theta broadcast against points[..., 0]."""
    dx = points[..., 0] - origin[..., 0]
    dy = points[..., 1] - origin[..., 1]
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([dx * c + dy * s, dy * c - dx * s], axis=-1)


def lane_features(lanes: LaneRows, origin: np.ndarray, theta: np.ndarray, num_scenes: int) -> LaneFeatures:
    """Selects, orders, transforms and pads the lanes of a batch.

    origin: (S, 2) world origin per scene; theta: (S,) focal heading per scene.
    """
    selected = lanes_in_box(lanes.boundary_xy, lanes.boundary_lengths, origin[lanes.lane_scene], SCENE_RADIUS_M)
    chosen = np.flatnonzero(selected)
    chosen = chosen[np.lexsort((lanes.lane_index[chosen], lanes.lane_scene[chosen]))]
    scene = lanes.lane_scene[chosen]
    local = to_local(lanes.centerline[chosen], origin[scene][:, None, :], theta[scene][:, None])
    mid_prev, mid = local[:, LANE_MID_POINT - 1], local[:, LANE_MID_POINT]
    lane_centers = (mid_prev + mid) / 2.0
    delta = mid - mid_prev
    lane_angles = np.arctan2(delta[:, 1], delta[:, 0])
    padding = (np.abs(local[..., 0]) > SCENE_RADIUS_M) | (np.abs(local[..., 1]) > SCENE_RADIUS_M)
    keep = ~padding.all(axis=1)
    local = np.where(padding[..., None], 0.0, local)
    attr = np.stack([lanes.type_index[chosen], lanes.width[chosen], lanes.is_intersection[chosen]], axis=1)
    bad_type = np.unique(scene[lanes.type_index[chosen] < 0])
    scene = scene[keep]
    return LaneFeatures(
        lane_starts=np.searchsorted(scene, np.arange(num_scenes + 1)),
        positions=local[keep],
        centers=lane_centers[keep],
        angles=lane_angles[keep],
        attr=attr[keep].astype(np.float64),
        padding_mask=padding[keep],
        bad_type_scenes=bad_type,
    )

