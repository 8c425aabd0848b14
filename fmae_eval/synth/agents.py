"""Agents that follow lanes (or sidewalks / crosswalks) with plausible 10 Hz kinematics.

Each agent is simulated for all 110 steps in the map's local frame; fragments are cut from
full trajectories later. Positions come from an arc-length profile s(t) along a route (plus a
constant sideways offset for sidewalks / kerbs; lane changes blend the current and the target
lane's routes). `finish_all` then adds smooth measurement noise to all agents at once and
derives velocities (finite differences of the noisy positions) and headings (velocity direction
when moving, lane / body direction when nearly stationary).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .geometry import DT, smoothstep
from .lanes import (
    Lane,
    MapData,
    PackedRoutes,
    Route,
    lane_route,
    pack_routes,
    polyline_route,
)

NUM_STEPS = 110
TIMES_S = np.arange(NUM_STEPS) * DT
MAX_SPEED_MPS = {"vehicle": 15.0, "bus": 11.0, "motorcyclist": 17.0, "cyclist": 6.5}
STATIONARY = ("stopped", "parked", "static", "stand")


def _noise_basis() -> np.ndarray:
    """(K, 110) smooth Gaussian bumps (one per 0.8 s) mapping coarse noise to a jitter track."""
    knots = np.arange(-1.6, TIMES_S[-1] + 1.6, 0.8)
    bumps = np.exp(-0.5 * ((TIMES_S[None, :] - knots[:, None]) / 0.7) ** 2)
    return bumps / np.sqrt((bumps ** 2).sum(axis=0, keepdims=True))


_NOISE_BASIS = _noise_basis()


@dataclass(eq=False)
class Agent:
    """One synthetic agent: type, behaviour, its (110, 2) positions and headings, and the route it follows if any."""
    object_type: str
    behaviour: str
    positions: np.ndarray | None  # (110, 2): clean after realise_all, noisy after finish_all
    heading: np.ndarray | None  # (110,) body heading used when (nearly) stationary
    noise: float  # metres of smooth position jitter
    velocities: np.ndarray | None = None  # (110, 2), after finish_all
    route: Route | None = None  # lane followers / walkers: the path, arc length and speed along it
    arc_length: np.ndarray | None = None  # (110,) position s on the route (m)
    speed: np.ndarray | None = None  # (110,) m/s along the route
    lateral_offset: float = 0.0  # constant offset to the left of the route (m)
    heading_override: np.ndarray | None = None
    anchor: tuple[float, int] = (0.0, 0)  # (arc length, step): the route position at that step
    target_route: Route | None = None  # lane changes: the target lane's route, at arc length
    target_arc_shift: float = 0.0  # + target_arc_shift, blended in with weight `blend` (0 -> 1)
    blend: np.ndarray | None = None


def speed_profile(rng: np.random.Generator, kind: str, max_speed: float) -> np.ndarray:
    """Speed (m/s) at each of the 110 steps for a longitudinal behaviour."""
    if kind in STATIONARY:
        return np.zeros(NUM_STEPS)
    draws = rng.random(4).tolist()
    if kind == "accelerate":
        start_speed = 0.4 * draws[0] * max_speed
        end_speed = min(max_speed * 1.2, start_speed + (0.45 + 0.45 * draws[1]) * max_speed)
        start_s = 0.3 + 4.7 * draws[2]
        speed = np.minimum(end_speed, start_speed + (1.0 + 1.5 * draws[3]) * np.maximum(0.0, TIMES_S - start_s))
    elif kind == "brake_stop":
        initial_speed = (0.45 + 0.55 * draws[0]) * max_speed
        start_s = 0.5 + 6.0 * draws[1]
        deceleration = max(1.5 + 2.0 * draws[2], initial_speed / (10.2 - start_s))
        speed = np.maximum(0.0, initial_speed - deceleration * np.maximum(0.0, TIMES_S - start_s))
    else:  # cruise / turns / lane changes / walking: already smooth
        initial_speed = 3.5 + 4.0 * draws[0] if kind.startswith("turn") else (0.5 + 0.5 * draws[0]) * max_speed
        amplitude = 0.08 * draws[1] * initial_speed
        return initial_speed + amplitude * np.sin(TIMES_S * (2 * np.pi / (4.0 + 8.0 * draws[2])) + 6.3 * draws[3])
    # 7-tap moving average (edge padded) to round off the corners of the profile
    cumulative = np.cumsum(np.concatenate([np.full(4, speed[0]), speed, np.full(3, speed[-1])]))
    return (cumulative[7:] - cumulative[:-7]) / 7.0


def distance_travelled(speed: np.ndarray) -> np.ndarray:
    """Distance travelled since step 0 (trapezoidal integration of speed)."""
    out = np.zeros(NUM_STEPS)
    np.cumsum((speed[1:] + speed[:-1]) * (0.5 * DT), out=out[1:])
    return out


def finish_all(rng: np.random.Generator, agents: list[Agent]) -> None:
    """Add measurement noise; set velocity and heading for every agent (vectorised)."""
    realise_all(agents)
    count = len(agents)
    clean = np.stack([a.positions for a in agents])
    body_headings = np.stack([a.heading for a in agents])
    noise_m = np.array([a.noise for a in agents])[:, None, None]
    coarse = rng.standard_normal((count, 2, _NOISE_BASIS.shape[0]))
    wave = np.matmul(coarse, _NOISE_BASIS).transpose(0, 2, 1)  # (count, 110, 2), unit-ish std
    positions = clean + noise_m * wave
    velocities = np.empty_like(positions)
    velocities[:, 1:-1] = (positions[:, 2:] - positions[:, :-2]) / (2 * DT)
    velocities[:, 0] = (positions[:, 1] - positions[:, 0]) / DT
    velocities[:, -1] = (positions[:, -1] - positions[:, -2]) / DT
    velocities += rng.normal(0.0, 0.02, size=velocities.shape)
    speed = np.hypot(velocities[..., 0], velocities[..., 1])
    travel_headings = np.arctan2(velocities[..., 1], velocities[..., 0])
    weight = np.clip((speed - 0.6) / 1.0, 0.0, 1.0)
    difference = (travel_headings - body_headings + np.pi) % (2 * np.pi) - np.pi
    headings = body_headings + weight * difference + rng.normal(0.0, 0.004, size=body_headings.shape)
    for k, agent in enumerate(agents):
        agent.positions, agent.velocities, agent.heading = positions[k], velocities[k], headings[k]


def follow(route: Route, speed: np.ndarray, anchor_arc_length: float, anchor_step: int, lateral: float,
           object_type: str, behaviour: str, noise: float = 0.04,
           travelled: np.ndarray | None = None) -> Agent:
    """Agent moving along `route` at `speed`, at anchor_arc_length at step anchor_step, `lateral`
    metres to the left of the route (travelled: distance_travelled(speed) if already computed)."""
    if travelled is None:
        travelled = distance_travelled(speed)
    arc_length = anchor_arc_length + travelled - travelled[anchor_step]
    moving = np.abs(speed).max() > 0.05
    return Agent(object_type, behaviour, None, None, noise if moving else noise * 0.2, route=route,
                 arc_length=arc_length, speed=speed, lateral_offset=float(lateral),
                 anchor=(anchor_arc_length, anchor_step))


MAX_LATERAL_ACCELERATION_MPS2 = 3.0  # vehicles slow down in curves to stay below this
BRAKING_MPS2, SPEEDUP_MPS2 = 2.5, 2.0  # used to brake before / speed up after a curve


def _speed_envelope(packed: PackedRoutes) -> np.ndarray:
    """Highest comfortable speed at each packed row: curvature limit, reached by braking at
    BRAKING_MPS2 before and speeding up at SPEEDUP_MPS2 after each curve (cumulative-min trick along s)."""
    s = packed.arc_lengths
    kappa = np.abs(np.gradient(packed.headings, s))
    speed_squared = np.minimum(MAX_LATERAL_ACCELERATION_MPS2 / np.maximum(kappa, 1e-6), 40.0 ** 2)
    # routes are 1e5 m apart in s, so these running minima never mix two routes
    after_braking = np.minimum.accumulate((speed_squared + 2 * BRAKING_MPS2 * s)[::-1])[::-1] - 2 * BRAKING_MPS2 * s
    after_speeding_up = np.minimum.accumulate(after_braking - 2 * SPEEDUP_MPS2 * s) + 2 * SPEEDUP_MPS2 * s
    return np.sqrt(np.maximum(after_speeding_up, 0.0))


def realise_all(agents: list[Agent]) -> None:
    """Clean positions and path headings of all route-following agents (one vectorised pass).

    Vehicle-like agents are slowed where their path curves too sharply for their speed
    (keeping their anchor point), then evaluated.
    """
    pending = [a for a in agents if a.positions is None]
    if not pending:
        return
    changing = [k for k, a in enumerate(pending) if a.target_route is not None]  # lane changes
    packed = pack_routes([a.route for a in pending] + [pending[k].target_route for k in changing])
    wanted_speeds = np.stack([a.speed for a in pending])
    capped = np.flatnonzero((wanted_speeds.min(axis=1) >= 0) & (wanted_speeds.max(axis=1) > 2.5))
    if len(capped):
        envelope = _speed_envelope(packed)
        anchor_arc_lengths = np.array([pending[k].anchor[0] for k in capped])[:, None]
        anchor_steps = np.array([pending[k].anchor[1] for k in capped])
        rows = np.arange(len(capped))
        arc_lengths = np.stack([pending[k].arc_length for k in capped])
        own_routes = PackedRoutes(packed.arc_lengths, packed.xs, packed.ys, packed.headings,
                                  packed.s_min[capped], packed.s_max[capped], packed.arc_offsets[capped])
        speeds = wanted_speeds[capped]
        for _ in range(3):  # only ever slows down, so this settles without oscillating
            speeds = np.minimum(speeds, own_routes.sample(arc_lengths, envelope))
            travelled = np.zeros_like(speeds)
            np.cumsum((speeds[:, 1:] + speeds[:, :-1]) * (0.5 * DT), axis=1, out=travelled[:, 1:])
            arc_lengths = anchor_arc_lengths + travelled - travelled[rows, anchor_steps][:, None]
        for j, k in enumerate(capped):
            pending[k].speed, pending[k].arc_length = speeds[j], arc_lengths[j]
    all_arc_lengths = np.stack([a.arc_length for a in pending] +
                               [pending[k].arc_length + pending[k].target_arc_shift for k in changing])
    positions, headings = packed.at(all_arc_lengths)
    if changing:
        count = len(pending)
        weights = np.stack([pending[k].blend for k in changing])
        heading_change = (headings[count:] - headings[changing] + np.pi) % (2 * np.pi) - np.pi
        positions[changing] = positions[changing] * (1 - weights[..., None]) + positions[count:] * weights[..., None]
        headings[changing] = headings[changing] + weights * heading_change  # (moving agents' headings then follow their velocity)
        positions, headings = positions[:count], headings[:count]
    offset_rows = [k for k, a in enumerate(pending) if a.lateral_offset]
    if offset_rows:  # constant sideways offsets (sidewalks, cyclists at the kerb)
        offsets = np.array([pending[k].lateral_offset for k in offset_rows])[:, None, None]
        offset_headings = headings[offset_rows]
        positions[offset_rows] += np.stack([-np.sin(offset_headings), np.cos(offset_headings)], axis=-1) * offsets
    for k, agent in enumerate(pending):
        agent.positions = positions[k]
        agent.heading = headings[k] if agent.heading_override is None else agent.heading_override


def _choice(rng: np.random.Generator, items: list):
    return items[int(rng.integers(len(items)))] if items else None


def lane_follower(map_data: MapData, rng: np.random.Generator, behaviour: str, object_type: str,
                  reference: np.ndarray, radius: float, anchor_steps: tuple[int, int] = (15, 70),
                  lanes: list[Lane] | None = None, lateral: float = 0.0,
                  tries: int = 4) -> Agent | None:
    """A vehicle-like agent doing `behaviour` on a lane within `radius` of `reference` (None: no lane).

    `anchor_steps` is the range of steps at which turns and lane changes are anchored."""
    max_speed = MAX_SPEED_MPS.get(object_type, 15.0) * rng.uniform(0.8, 1.1)
    flags = map_data.flags
    side = behaviour[12:] if behaviour.startswith("lane_change") else None
    if lanes is None:
        if behaviour in ("turn_left", "turn_right"):
            lanes = map_data.near(reference, radius, "inter", behaviour[5:], "vehicle")
        elif side is not None:
            lanes = map_data.near(reference, radius, "vehicle", "lc_" + side)
        elif behaviour in ("brake_stop", "stopped") and rng.random() < 0.6 and flags["to_inter"].any():
            lanes = map_data.near(reference, radius, "vehicle", "to_inter")
        else:
            lanes = map_data.near(reference, radius, "vehicle", "!inter")
    if not lanes:
        return None
    best, best_coverage = None, -1
    for _ in range(tries):
        lane = _choice(rng, lanes)
        speed = speed_profile(rng, behaviour, max_speed)
        if behaviour in ("turn_left", "turn_right"):
            anchor_arc_length, anchor_step = 0.0, int(rng.integers(*anchor_steps))
        elif side is not None:
            anchor_step = int(rng.integers(*anchor_steps))
            duration_s = rng.uniform(3.0, 5.0)
            blend = smoothstep((TIMES_S - anchor_step * DT) / duration_s + 0.5)
            anchor_arc_length = rng.uniform(0.0, lane.length)
        elif behaviour in ("brake_stop", "stopped") and flags["to_inter"][map_data.index[lane.id]]:
            stop_step = int(np.argmax(speed < 0.05)) if (speed < 0.05).any() else NUM_STEPS - 1
            queue_m = 0.0 if behaviour == "brake_stop" else 7.5 * int(rng.integers(0, 4))
            anchor_arc_length = max(0.5, lane.length - rng.uniform(1.0, 4.0) - queue_m)
            anchor_step = stop_step
        else:
            anchor_arc_length, anchor_step = rng.uniform(0.0, lane.length), 49
        travelled = distance_travelled(speed)
        back_m = travelled[anchor_step] - anchor_arc_length + 5.0
        forward_m = anchor_arc_length + travelled[-1] - travelled[anchor_step] + 5.0
        route = lane_route(map_data, lane.id, rng, back_m=back_m, forward_m=forward_m)
        agent = follow(route, speed, anchor_arc_length, anchor_step, lateral, object_type, behaviour,
                       travelled=travelled)
        if side is not None:
            # the target lane's own route, aligned in arc length with the current one
            neighbour = map_data.lanes[lane.left_neighbor if side == "left" else lane.right_neighbor]
            i = min(int(np.searchsorted(lane.arc_length, anchor_arc_length)), len(lane.arc_length) - 1)
            j = int(np.argmin(np.hypot(*(neighbour.center - lane.center[i]).T)))
            shift = float(neighbour.arc_length[j] - lane.arc_length[i])
            target_route = lane_route(map_data, neighbour.id, rng, back_m=back_m + shift + 10,
                                      forward_m=forward_m + 10)
            first_arc, last_arc = float(agent.arc_length[0]), float(agent.arc_length[-1])
            if any(turn != "straight" for turn in route.lane_turns(map_data, first_arc, last_arc) +
                   target_route.lane_turns(map_data, first_arc + shift, last_arc + shift)):
                continue  # no lane changes through turns
            agent.target_route, agent.target_arc_shift, agent.blend = target_route, shift, blend
        covered = coverage(agent)
        if best is None or covered > best_coverage:
            best, best_coverage = agent, covered
        if covered == NUM_STEPS:
            break
    return best


def coverage(agent: Agent) -> int:
    """Number of steps at which a lane-following agent is on its route's lanes."""
    if agent.route is None or agent.route.lanes == []:
        return NUM_STEPS
    return int(_on_lanes(agent).sum())


def _on_lanes(agent: Agent) -> np.ndarray:
    route = agent.route
    on = (agent.arc_length >= route.s_min - 0.5) & (agent.arc_length <= route.s_max + 0.5)
    if agent.target_route is not None:
        target, target_arc_length = agent.target_route, agent.arc_length + agent.target_arc_shift
        on &= (target_arc_length >= target.s_min - 0.5) & (target_arc_length <= target.s_max + 0.5)
    return on


def covered_run(agent: Agent) -> tuple[int, int]:
    """Longest run of steps (first, last) at which the agent is on its route's lanes."""
    if coverage(agent) == NUM_STEPS:
        return 0, NUM_STEPS - 1
    on = _on_lanes(agent)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], on.astype(np.int8), [0]])))
    starts, ends = edges[::2], edges[1::2]
    if len(starts) == 0:
        return 0, -1
    j = int(np.argmax(ends - starts))
    return int(starts[j]), int(ends[j]) - 1


def parked(map_data: MapData, rng: np.random.Generator, object_type: str, behaviour: str, reference: np.ndarray,
           radius: float, min_offset_m: float, max_offset_m: float) -> Agent | None:
    """Stationary object offset to the right of an outer lane (parked car, cone, bin...)."""
    lane = _choice(rng, map_data.near(reference, radius, "outer", "long"))
    if lane is None:
        return None
    i = int(rng.integers(2, len(lane.center) - 2)) if len(lane.center) > 4 else 0
    position = lane.center[i]
    tangent = lane.center[min(i + 1, len(lane.center) - 1)] - lane.center[max(i - 1, 0)]
    heading = float(np.arctan2(tangent[1], tangent[0]))
    offset = rng.uniform(min_offset_m, max_offset_m) + (lane.width / 2 - 1.75)
    position = position + offset * np.array([np.sin(heading), -np.cos(heading)])
    if behaviour != "parked":
        heading = rng.uniform(-np.pi, np.pi)
    heading = heading + rng.normal(0.0, 0.03)
    return Agent(object_type, behaviour, np.repeat(position[None, :], NUM_STEPS, axis=0),
                 np.full(NUM_STEPS, heading), 0.008)


def pedestrian(map_data: MapData, rng: np.random.Generator, behaviour: str, reference: np.ndarray,
               radius: float) -> Agent | None:
    """Pedestrian walking along a sidewalk, crossing at a crosswalk, or standing."""
    if behaviour == "cross":
        nearby = [(edge1, edge2) for _, edge1, edge2 in map_data.crossings
                  if np.hypot(*(edge1[0, :2] - reference)) < radius + 20]
        picked = _choice(rng, nearby)
        if picked is not None:
            edge1, edge2 = picked
            start = 0.5 * (edge1[0, :2] + edge2[0, :2])
            end = 0.5 * (edge1[1, :2] + edge2[1, :2])
            if rng.random() < 0.5:
                start, end = end, start
            length = float(np.hypot(*(end - start)))
            route = polyline_route(np.array([start, end]))
            speed = speed_profile(rng, "cruise", rng.uniform(1.1, 1.7))
            return follow(route, speed, rng.uniform(-1.0, length + 1.0),
                          int(rng.integers(0, NUM_STEPS)), 0.0, "pedestrian", "cross", 0.06)
        behaviour = "walk"
    lane = _choice(rng, map_data.near(reference, radius, "outer"))
    if lane is None:
        return None
    sidewalk_offset = rng.uniform(1.5, 3.5) + lane.width / 2
    route = lane_route(map_data, lane.id, rng, back_m=40.0, forward_m=40.0, same_type=False)
    if behaviour == "walk":
        speed = speed_profile(rng, "cruise", rng.uniform(1.0, 1.7)) * (1 if rng.random() < .5 else -1)
    else:
        speed = np.zeros(NUM_STEPS)
    agent = follow(route, speed, rng.uniform(0.0, lane.length), 49, -sidewalk_offset, "pedestrian", behaviour, 0.05)
    if behaviour == "stand":
        agent.heading_override = rng.uniform(-np.pi, np.pi) + np.cumsum(rng.normal(0, 0.01, NUM_STEPS))
    return agent


def cyclist(map_data: MapData, rng: np.random.Generator, behaviour: str, reference: np.ndarray,
            radius: float) -> Agent | None:
    """A cyclist in a bike lane near `reference`, else at the kerb of an outer vehicle lane; None if neither is near."""
    bike_lanes = map_data.near(reference, radius, "bike", "!inter")
    if bike_lanes:
        return lane_follower(map_data, rng, behaviour, "cyclist", reference, radius, lanes=bike_lanes)
    lane = _choice(rng, map_data.near(reference, radius, "outer", "vehicle"))
    if lane is None:
        return None
    return lane_follower(map_data, rng, behaviour, "cyclist", reference, radius, lanes=[lane],
                         lateral=-(lane.width / 2 - 0.8))
