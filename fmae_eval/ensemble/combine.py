"""Merging the pooled forecast modes of several runs into at most C modes, for every scenario at once.

Every function here works on whole arrays: S scenarios, N pooled modes per scenario (the modes
of all member runs side by side, padded where a run gave fewer), C output modes. The loops are
over the C output modes or the fixed number of iterations, never over scenarios.

Inputs everywhere:
    endpoints: (S, N, 2) each pooled mode's final position (step 109), metres, world frame.
    weights: (S, N) each pooled mode's share of the scenario's probability (run weight x mode
        probability, normalised so each scenario's valid weights sum to 1); 0 where padded.
    valid: (S, N) bool, False for padding.

Output (`Merged`): for each scenario and output mode, the pooled mode that represents it, the
probability it gets, and whether that output mode exists at all (a scenario with fewer than C
valid pooled modes, or clusters that came out empty, gets fewer).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final

import numpy as np

from fmae_eval.constants import AV2_MISS_THRESHOLD_M

METHODS: Final[tuple[str, ...]] = ("kmeans", "nms")
DEFAULT_RADIUS_M: Final[float] = AV2_MISS_THRESHOLD_M  # endpoints closer than a miss are one answer
DEFAULT_ITERATIONS: Final[int] = 10


@dataclass(frozen=True)
class Merged:
    """(S, C) arrays: per output mode, the pooled mode it takes, its probability and whether it exists."""
    member: np.ndarray  # (S, C) int: index into N of the pooled mode whose trajectory the output mode takes
    probability: np.ndarray  # (S, C) float64: the output mode's probability (0 where not kept)
    keep: np.ndarray  # (S, C) bool: the output mode exists

    def ordered(self) -> "Merged":
        """The same modes, each scenario's kept modes first, by falling probability (the output's mode order)."""
        key = np.where(self.keep, self.probability, -np.inf)
        order = np.argsort(-key, axis=1, kind="stable")
        take = lambda a: np.take_along_axis(a, order, axis=1)  # noqa: E731
        return Merged(take(self.member), take(self.probability), take(self.keep))


def _argmax_where(mask: np.ndarray, score: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(S,) the index of the highest `score` where `mask` holds, and whether any did."""
    masked = np.where(mask, score, -np.inf)
    return masked.argmax(axis=1), mask.any(axis=1)


def _xy(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(..., 2) -> two contiguous (...) arrays: elementwise work on them is several times faster."""
    return np.ascontiguousarray(points[..., 0]), np.ascontiguousarray(points[..., 1])


def _assign(endpoints: np.ndarray, centres: np.ndarray, used: np.ndarray) -> np.ndarray:
    """(S, N) the nearest used centre of each pooled mode (centres (S, C, 2), used (S, C)); ties to the
    first centre. A loop over the C centres on (S, N) arrays: far less memory traffic than (S, N, C)."""
    (ex, ey), (cx, cy) = _xy(endpoints), _xy(centres)
    nearest = np.full(ex.shape, np.inf)
    assigned = np.zeros(ex.shape, np.int64)
    for c in range(centres.shape[1]):
        dx = ex - cx[:, c, None]
        dy = ey - cy[:, c, None]
        dx *= dx
        dy *= dy
        dx += dy
        closer = (dx < nearest) & used[:, c, None]
        np.copyto(nearest, dx, where=closer)
        np.copyto(assigned, c, where=closer)
    return assigned


def _cluster_sums(assigned: np.ndarray, weights: np.ndarray, endpoints: np.ndarray,
                  num: int) -> tuple[np.ndarray, np.ndarray]:
    """(S, C) each cluster's weight and (S, C, 2) its weighted endpoint sum (weights are 0 where padded)."""
    num_scenarios = assigned.shape[0]
    index = (np.arange(num_scenarios)[:, None] * num + assigned).reshape(-1)
    size = num_scenarios * num
    flat = weights.reshape(-1)
    mass = np.bincount(index, weights=flat, minlength=size)
    sums = np.stack([np.bincount(index, weights=flat * endpoints[..., k].reshape(-1), minlength=size)
                     for k in range(2)], axis=-1)
    return mass.reshape(num_scenarios, num), sums.reshape(num_scenarios, num, 2)


def _summarise(assigned: np.ndarray, weights: np.ndarray, valid: np.ndarray, used: np.ndarray,
               num: int) -> Merged:
    """Each cluster's summed weight and its best-weighted member (the trajectory that stands for it)."""
    one_hot = (assigned[:, :, None] == np.arange(num)[None, None, :]) & valid[:, :, None]
    members = np.where(one_hot, weights[:, :, None], -np.inf)  # (S, N, C)
    best = members.argmax(axis=1)  # (S, C)
    probability = np.where(one_hot, weights[:, :, None], 0.0).sum(axis=1)
    keep = one_hot.any(axis=1) & used
    return Merged(best, np.where(keep, probability, 0.0), keep)


def kmeans(endpoints: np.ndarray, weights: np.ndarray, valid: np.ndarray, modes: int,
           radius_m: float = DEFAULT_RADIUS_M, iterations: int = DEFAULT_ITERATIONS) -> Merged:
    """Probability-weighted k-means of the endpoints, seeded by greedy probability-mass covering.

    Seeding: `modes` times, the pooled mode whose `radius_m` disc holds the most weight not yet
    covered becomes a centre (ties to the heavier mode), and its disc's modes count as covered.
    Then `iterations` Lloyd steps: each valid mode goes to its nearest centre, each centre moves
    to the weighted mean endpoint of its modes (an empty cluster keeps its centre). Each cluster
    is represented by its best-weighted member's trajectory and gets the cluster's summed weight.
    """
    num_scenarios, pooled, _ = endpoints.shape
    num = min(modes, pooled)
    ex, ey = (a.astype(np.float32) for a in _xy(endpoints))  # metres from the scenario's centre: float32 is ample
    d2 = np.subtract(ex[:, :, None], ex[:, None, :])
    np.multiply(d2, d2, out=d2)
    dy = np.subtract(ey[:, :, None], ey[:, None, :])
    np.multiply(dy, dy, out=dy)
    np.add(d2, dy, out=d2)
    del dy
    near = d2 <= np.float32(radius_m**2)  # (S, N, N)
    del d2
    if not valid.all():
        near &= valid[:, None, :] & valid[:, :, None]
    near_f = near.astype(np.float32)
    uncovered = valid.copy()
    chosen = np.zeros((num_scenarios, pooled), bool)
    centres = np.zeros((num_scenarios, num, 2))
    used = np.zeros((num_scenarios, num), bool)
    rows = np.arange(num_scenarios)
    tie = weights * 1e-9  # among equal masses the heavier mode; far below any real mass difference
    for c in range(num):
        mass = np.matmul(near_f, np.where(uncovered, weights, 0.0).astype(np.float32)[:, :, None])[:, :, 0]
        pick, any_left = _argmax_where(valid & ~chosen, mass + tie)
        chosen[rows, pick] |= any_left
        used[:, c] = any_left
        centres[:, c] = endpoints[rows, pick]
        uncovered &= ~(near[rows, pick] & any_left[:, None])
    weights = np.where(valid, weights, 0.0)
    assigned = _assign(endpoints, centres, used)
    for _ in range(iterations):
        mass, sums = _cluster_sums(assigned, weights, endpoints, num)
        centres = np.where((mass > 0)[..., None], sums / np.where(mass > 0, mass, 1.0)[..., None], centres)
        moved = _assign(endpoints, centres, used)
        if (moved == assigned).all():  # converged everywhere (the test is over all scenarios at once)
            break
        assigned = moved
    return _summarise(assigned, weights, valid, used, num)


def nms(endpoints: np.ndarray, weights: np.ndarray, valid: np.ndarray, modes: int,
        radius_m: float = DEFAULT_RADIUS_M) -> Merged:
    """Non-maximum suppression on the endpoints, the weight of the suppressed modes kept.

    `modes` times, the heaviest pooled mode not yet chosen nor suppressed is chosen and every
    mode whose endpoint lies within `radius_m` of it is suppressed; when every remaining mode is
    suppressed, the heaviest one not yet chosen is taken all the same. Every valid pooled mode's
    weight then goes to the nearest chosen endpoint, so the probabilities still sum to 1.
    """
    num_scenarios, pooled, _ = endpoints.shape
    num = min(modes, pooled)
    rows = np.arange(num_scenarios)
    chosen = np.zeros((num_scenarios, pooled), bool)
    suppressed = ~valid
    picks = np.zeros((num_scenarios, num), int)
    used = np.zeros((num_scenarios, num), bool)
    for c in range(num):
        free, any_free = _argmax_where(~chosen & ~suppressed, weights)
        fallback, any_left = _argmax_where(valid & ~chosen, weights)
        pick = np.where(any_free, free, fallback)
        chosen[rows, pick] |= any_left
        picks[:, c], used[:, c] = pick, any_left
        d2 = ((endpoints - endpoints[rows, pick][:, None, :]) ** 2).sum(-1)
        suppressed |= (d2 <= radius_m**2) & any_left[:, None]
    centres = endpoints[rows[:, None], picks]
    merged = _summarise(_assign(endpoints, centres, used), weights, valid, used, num)
    # the chosen mode itself stands for its cluster (its endpoint defined it)
    return Merged(np.where(merged.keep, picks, merged.member), merged.probability, merged.keep)


def merge(method: str, endpoints: np.ndarray, weights: np.ndarray, valid: np.ndarray, modes: int,
          radius_m: float = DEFAULT_RADIUS_M, iterations: int = DEFAULT_ITERATIONS) -> Merged:
    """`kmeans` or `nms` by name, each scenario's modes ordered by falling probability."""
    if method == "kmeans":
        merged = kmeans(endpoints, weights, valid, modes, radius_m, iterations)
    elif method == "nms":
        merged = nms(endpoints, weights, valid, modes, radius_m)
    else:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    return merged.ordered()
