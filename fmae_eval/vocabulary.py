"""The vocabularies fmae speaks, each defined once: the metrics, the slices metrics are cut by, and
the training settings of the paper's variants.

Everything else reads these tables: the CLI enums and table headings, the report's section titles,
the chart labels, the sweep's columns and `--vary` help, and the SQL aggregates and slice
expressions of ``queries/metrics.sql`` and ``queries/multiagent_metrics.sql`` (generated at load time
into their ``-- @generated ...`` lines, ``fmae_eval/sql/generated.py``).

A new metric: one ``Metric`` here, and its per-scenario column in the task's view
(``schemas/views/scenario_metrics.sql`` or ``joint_scenario_metrics.sql``); with ``training``, its
torch computation in ``trainers/`` too. Its ``train_epochs`` (``training``, single-agent) and
``sweep_results`` (``sweep``) columns are added from this table as the schema is applied
(``fmae_eval/database/schema.py`` ``metric_columns``). A new slice: one ``Slice`` here, and its
column in ``schemas/views/scenario_slices.sql`` (a slice derived from other relations than that
view, as city_group and difficulty are, gets its input in the rows both metric queries read
instead: the ``metric_rows`` macro, ``schemas/macros/metric_rows.sql``). A new training setting: one
``TrainingSetting`` here, what it changes in ``trainers/variants.py``, and its flag in the
``fmae train`` commands that take it (``fmae_eval/commands/train.py``). ``tests/test_vocabulary.py``
checks that the rest follows.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

from fmae_eval.constants import (
    AV2_FUTURE_NUM_TIMESTEPS,
    AV2_MAP_HORIZONS_S,
    AV2_MAP_LATERAL_THRESHOLDS_M,
    AV2_MAP_LONGITUDINAL_THRESHOLDS_M,
    AV2_MAX_SCORED_MODES,
    AV2_MISS_THRESHOLD_M,
    AV2_SAMPLING_HZ,
    DIFFICULTY_FOCAL_CV_FDE_BOUNDS_M,
    DIFFICULTY_NAMES,
    DIFFICULTY_SCORED_CV_FDE_BOUNDS_M,
)
from fmae_eval.errors import FmaeError
from fmae_eval.tasks import MULTI_AGENT, SINGLE_AGENT, WOMD


@dataclass(frozen=True)
class Metric:
    """One leaderboard metric of a task.

    name: its column everywhere (the task's per-scenario view, ``fmae metrics`` output, ``train_epochs``,
    ``sweep_results``); short: its ``fmae metrics`` table heading; caption: what it is, with its unit
    (chart axes); task: the task name it belongs to; aggregate: the SQL that takes a slice's scenario rows
    to its value (default: the mean over the scenarios); training: whether training validation computes it
    (``train_epochs`` stores the single-agent ones); sweep: its heading in the sweep table (None: not there);
    better: which way is better, "lower" (errors, miss and overlap rates, ECE), "higher" (mAP) or "" (neither: a
    share of coverage such as drivable_known), which the report's bold best value and coloured differences read.
    """

    name: str
    short: str
    caption: str
    task: str
    aggregate: str = ""
    training: bool = False
    sweep: str | None = None
    better: str = "lower"

    @property
    def sql(self) -> str:
        """The SQL aggregate of the metric over a slice's rows."""
        return self.aggregate or f"avg({self.name})"


METRICS: tuple[Metric, ...] = (
    Metric("minADE1", "ADE1", "minADE1 (m)", SINGLE_AGENT, training=True),
    Metric("minFDE1", "FDE1", "minFDE1 (m)", SINGLE_AGENT, training=True),
    Metric("MR1", "MR1", "MR1 (share of FDE > 2 m)", SINGLE_AGENT, training=True),
    Metric("minADE6", "ADE6", "minADE6 (m)", SINGLE_AGENT, training=True, sweep="minADE6"),
    Metric("minFDE6", "FDE6", "minFDE6 (m)", SINGLE_AGENT, training=True, sweep="minFDE6"),
    Metric("MR6", "MR6", "MR6 (share of FDE > 2 m)", SINGLE_AGENT, training=True, sweep="MR6"),
    Metric("brier_minFDE6", "bFDE6", "brier-minFDE6 (m)", SINGLE_AGENT, sweep="b-minFDE6"),
    Metric("AvgMinADE6", "avgADE6", "AvgMinADE6 (m)", MULTI_AGENT, training=True),
    Metric("AvgMinFDE6", "avgFDE6", "AvgMinFDE6 (m)", MULTI_AGENT, training=True),
    # missed actors over actors, all the slice's scored tracks counted together (the leaderboard's actorMR)
    Metric("ActorMR6", "actorMR6", "ActorMR6 (share of actors with FDE > 2 m)", MULTI_AGENT,
           aggregate="sum(missed_actors) / sum(num_tracks)", training=True),
    Metric("AvgBrierMinFDE6", "bFDE6", "AvgBrierMinFDE6 (m)", MULTI_AGENT),
    *(metric for h in ("3s", "5s", "8s") for metric in (  # WOMD's, at each of its horizons (docs/womd-task.md)
        # training validation computes the three at the last horizon (trainers/womd.py)
        Metric(f"minADE_{h}", f"ADE@{h}", f"minADE6 at {h} (m)", WOMD, training=h == "8s"),
        Metric(f"minFDE_{h}", f"FDE@{h}", f"minFDE6 at {h} (m)", WOMD, training=h == "8s"),
        Metric(f"MR_{h}", f"MR@{h}", f"miss rate at {h} (share of tracks without a mode within WOMD's "
               "speed-scaled thresholds)", WOMD, training=h == "8s"),
        # one value per slice value, from the query's per-group average precision (no interval)
        Metric(f"mAP_{h}", f"mAP@{h}", f"mAP at {h} (WOMD's, over trajectory-type buckets)", WOMD,
               aggregate=f"any_value(ap_{h})", better="higher"),
        Metric(f"soft_mAP_{h}", f"sAP@{h}", f"soft mAP at {h} (duplicate matches ignored)", WOMD,
               aggregate=f"any_value(soft_ap_{h})", better="higher"),
    )),
)

METRIC_BY_NAME: dict[str, Metric] = {m.name: m for m in METRICS}

TABLE_CAPTIONS: dict[str, str] = {
    SINGLE_AGENT: "ADE/FDE = minADE/minFDE in metres at K=1 or 6; bFDE6 = brier-minFDE6",
    MULTI_AGENT: "best of (up to) 6 joint worlds by average FDE over the scored actors; avgADE6/avgFDE6 = AvgMinADE6/"
                 "AvgMinFDE6 in metres; actorMR6 = missed actors / actors; bFDE6 = AvgBrierMinFDE6",
    WOMD: "WOMD's metrics of each track to predict at 3, 5 and 8 s over its first 6 modes: ADE/FDE = minADE/minFDE "
          "in metres, MR = miss rate (speed-scaled lateral/longitudinal thresholds), mAP / sAP = mAP / soft mAP",
}
"""The caption of each task's `fmae metrics` table."""


def task_metrics(task: str) -> tuple[Metric, ...]:
    """The metrics of a task, in table order."""
    return tuple(m for m in METRICS if m.task == task)


def metric_names(task: str, *, training: bool = False) -> tuple[str, ...]:
    """The metric names of a task (training: only those training validation computes)."""
    return tuple(m.name for m in task_metrics(task) if m.training or not training)



@dataclass(frozen=True)
class MetricFamily:
    """A set of metrics `fmae metrics --metrics NAME` computes; `leaderboard` (the task's METRICS) is the default.

    name: the --metrics value; help: what it adds; tasks: the tasks it scores (empty: every task).
    """

    name: str
    help: str
    tasks: tuple[str, ...] = ()


LEADERBOARD = "leaderboard"
METRIC_FAMILIES: tuple[MetricFamily, ...] = (
    MetricFamily(LEADERBOARD, "the task's AV2 leaderboard metrics (METRICS), the default"),
    MetricFamily("horizons", "minADE/minFDE/MR of each --k at each --horizons, e.g. minFDE6@3s, MR1@1s "
                 "(MR over --miss-threshold)", (SINGLE_AGENT,)),
    MetricFamily("brier", "brier-minADE and brier-minFDE of each --k at the full future (av2's compute_brier_ade "
                 "/ compute_brier_fde at the best mode), e.g. brier_minADE6", (SINGLE_AGENT,)),
    MetricFamily("drivable", "drivable-area compliance of vehicle-like focal tracks: offroad1, the share of scenarios "
                 "whose most likely forecast leaves the drivable area; of each other --k offroadK (any of the K "
                 "most likely modes leaves) and offroad_modesK (the mean share of those modes that leave); "
                 "drivable_known, the share of scenarios with a drivable area (the others are unknown, never "
                 "compliant; docs/drivable-area.md)", (SINGLE_AGENT,)),
    MetricFamily("calibration", "expected calibration error of the mode (multi-agent: joint world) probabilities, "
                 "10 equal-width bins: ECE_best (right = the best mode) and ECE_hit (right = FDE within "
                 "--miss-threshold)", (SINGLE_AGENT, MULTI_AGENT)),
    MetricFamily("overlap", "OverlapRate1: the share of scenarios whose most likely forecast overlaps another "
                 "agent's ground truth at any step (nominal disc footprints by object type, FOOTPRINT_RADII_M)",
                 (SINGLE_AGENT,)),
    MetricFamily("collisions", "ActorCR6: the share of scored actors that collide with another in the best world "
                 "(av2's compute_world_collisions, closer than 1.0 m at any step)", (MULTI_AGENT,)),
    MetricFamily("map", "Waymo-style mAP@3s, soft_mAP@3s, mAP@6s, soft_mAP@6s of the focal track's 6 most likely "
                 "modes (WOMD's definition: trajectory-type buckets, speed-scaled lateral/longitudinal "
                 "thresholds, 6 s thresholds interpolated from WOMD's 5 and 8 s; docs/av2-map.md); one value per "
                 "slice value, no interval", (SINGLE_AGENT,)),
)
METRIC_FAMILY_BY_NAME: dict[str, MetricFamily] = {f.name: f for f in METRIC_FAMILIES}
DEFAULT_KS: tuple[int, ...] = (1, AV2_MAX_SCORED_MODES)
"""The K values of the horizons and brier families when --k is not given (the leaderboard's)."""
DEFAULT_HORIZONS_S: tuple[float, ...] = (1.0, 3.0, AV2_FUTURE_NUM_TIMESTEPS / AV2_SAMPLING_HZ)
"""The horizons (seconds of the future) of the horizons family when --horizons is not given."""


CALIBRATION_BINS = 10
"""The calibration family's bins: equal-width bins of the probability, [0, 0.1), [0.1, 0.2), ..., [0.9, 1.0]."""


def calibration_metrics(choice: MetricChoice, task: str) -> tuple[Metric, ...]:
    """The calibration family's metrics of `choice` for `task` (none when it is not chosen).

    ECE = sum over bins of (modes in the bin / modes) * |share right - mean probability|, over the slice's
    scored modes (`mode_outcomes` macro, schemas/macros/mode_calibration.sql), written as a sum over bins of
    |sum over the bin's modes of (right - probability)| / modes, so that each scenario row carries its bins'
    sums (columns ``ece_<variant>_gap_<bin>``) and its modes (``calibration_modes``)."""
    if "calibration" not in choice.families:
        return ()
    threshold = choice.miss_threshold_m
    at = "" if threshold == AV2_MISS_THRESHOLD_M else f"_{threshold:g}m"
    found = []
    for variant, suffix, right in (("best", "", "the best mode"), ("hit", at, f"FDE within {threshold:g} m")):
        gaps = " + ".join(f"abs(sum(ece_{variant}_gap_{b}))" for b in range(CALIBRATION_BINS))
        found.append(Metric(f"ECE_{variant}{suffix}", f"ECE{variant}{suffix}",
                            f"ECE of the mode probabilities, right = {right}", task,
                            aggregate=f"({gaps}) / sum(calibration_modes)"))
    return tuple(found)


FOOTPRINT_RADII_M: dict[str, float] = {
    "vehicle": 1.0, "bus": 1.4, "motorcyclist": 0.5, "cyclist": 0.5, "riderless_bicycle": 0.4,
    "pedestrian": 0.35,
}
"""The overlap family's nominal footprints: a disc of this radius (metres) by object type, about half the
type's usual width (a car 1.8-2.0 m, a bus 2.5-2.9 m, a bicycle or motorcycle with its rider 0.8-1.0 m, a
walking person 0.6-0.7 m); DEFAULT_FOOTPRINT_RADIUS_M for any other type (static, background,
construction, unknown). Two footprints overlap when their centres are closer than the sum of the radii."""
DEFAULT_FOOTPRINT_RADIUS_M = 0.5


def overlap_metrics(choice: MetricChoice) -> tuple[Metric, ...]:
    """The overlap family's metric (none when it is not chosen): OverlapRate1, the share of scenarios whose
    most likely forecast overlaps another agent's ground truth (schemas/macros/focal_overlaps.sql)."""
    if "overlap" not in choice.families:
        return ()
    return (Metric("OverlapRate1", "overlap1", "OverlapRate1 (share of scenarios whose most likely forecast "
                   "overlaps another agent)", SINGLE_AGENT, aggregate="avg(overlapped)"),)


AV2_COLLISION_THRESHOLD_M = 1.0
"""av2's compute_world_collisions default: actors closer than this (metres) at any step collide."""


def collision_metrics(choice: MetricChoice) -> tuple[Metric, ...]:
    """The collisions family's metric (none when it is not chosen): ActorCR6, collided actors over actors at
    the best world, all the slice's scored actors counted together (as ActorMR6)."""
    if "collisions" not in choice.families:
        return ()
    return (Metric("ActorCR6", "actorCR6", f"ActorCR6 (share of actors closer than {AV2_COLLISION_THRESHOLD_M:g} m "
                   "to another at the best world)", MULTI_AGENT, aggregate="sum(collided_actors) / sum(num_tracks)"),)


def map_horizons() -> tuple[tuple[int, str], ...]:
    """The map family's horizons as (future step, label): (30, '3s'), (60, '6s') (AV2_MAP_HORIZONS_S)."""
    return tuple((int(round(s * AV2_SAMPLING_HZ)), f"{s:g}s") for s in AV2_MAP_HORIZONS_S)


def map_metrics(choice: MetricChoice) -> tuple[Metric, ...]:
    """The map family's metrics (none when it is not chosen): at each of AV2_MAP_HORIZONS_S, mAP and soft mAP.
    Each is one value per slice value (the per-slice columns map_ap_<h> / map_soft_ap_<h> of
    sql/internal/family_map_sliced.sql, the same on every row of the value), so its aggregate is any_value
    and it has no bootstrap interval (intervals.has_interval)."""
    if "map" not in choice.families:
        return ()
    found = []
    for (_, h), lateral, longitudinal in zip(map_horizons(), AV2_MAP_LATERAL_THRESHOLDS_M,
                                             AV2_MAP_LONGITUDINAL_THRESHOLDS_M):
        found.append(Metric(f"mAP@{h}", f"mAP@{h}", f"mAP at {h} (WOMD's definition, lateral {lateral:g} m / "
                            f"longitudinal {longitudinal:g} m before the speed scale)", SINGLE_AGENT,
                            aggregate=f"any_value(map_ap_{h})", better="higher"))
        found.append(Metric(f"soft_mAP@{h}", f"sAP@{h}", f"soft mAP at {h} (duplicate matches ignored)",
                            SINGLE_AGENT, aggregate=f"any_value(map_soft_ap_{h})", better="higher"))
    return tuple(found)


@dataclass(frozen=True)
class AtHorizon:
    """One metric of the horizons or brier families, read from the rows of the ``scenario_errors_at`` macro
    (``schemas/macros/scenario_errors_at.sql``): its `value` column (ade, fde, missed, brier_ade or
    brier_fde) at best-of-`k` and `step` (future steps). metric.aggregate names its per-scenario column
    (an identifier: the interval engine reads it), metric.name the result's column."""

    metric: Metric
    column: str
    k: int
    step: int
    value: str


def _seconds(step: int) -> str:
    """A horizon in words for names: 30 steps -> '3s', 5 -> '0.5s'."""
    return f"{step / AV2_SAMPLING_HZ:g}s"


@dataclass(frozen=True)
class MetricChoice:
    """Which metrics `fmae metrics` computes: `families` (METRIC_FAMILIES names), the K values `ks`
    (1 to AV2_MAX_SCORED_MODES), the horizons `horizons_s` (seconds of the future, multiples of a step, up
    to the full future) and the miss threshold of the horizons family's MR (`miss_threshold_m`; the
    leaderboard's MR stays at AV2's 2.0 m). The default is the leaderboard alone, as without options."""

    families: tuple[str, ...] = (LEADERBOARD,)
    ks: tuple[int, ...] = DEFAULT_KS
    horizons_s: tuple[float, ...] = DEFAULT_HORIZONS_S
    miss_threshold_m: float = AV2_MISS_THRESHOLD_M

    @classmethod
    def from_options(cls, families: Sequence[str] | None = None, ks: Sequence[int] | None = None,
                     horizons_s: Sequence[float] | None = None,
                     miss_threshold_m: float | None = None) -> MetricChoice | None:
        """The choice of `fmae metrics --metrics/--k/--horizons/--miss-threshold` (and the API's keywords of
        the same names); None when none is given (the leaderboard alone, as without options). --k, --horizons
        or --miss-threshold without --metrics choose the leaderboard and the horizons family."""
        if families is None and ks is None and horizons_s is None and miss_threshold_m is None:
            return None
        return cls(
            families=tuple(families) if families is not None else (LEADERBOARD, "horizons"),
            ks=tuple(int(k) for k in ks) if ks is not None else DEFAULT_KS,
            horizons_s=tuple(float(s) for s in horizons_s) if horizons_s is not None else DEFAULT_HORIZONS_S,
            miss_threshold_m=float(miss_threshold_m) if miss_threshold_m is not None else AV2_MISS_THRESHOLD_M)

    @property
    def leaderboard(self) -> bool:
        """Whether the leaderboard metrics are among the chosen."""
        return LEADERBOARD in self.families

    @property
    def only_leaderboard(self) -> bool:
        """Whether this is the leaderboard alone (what `fmae metrics` computes without options)."""
        return self.families == (LEADERBOARD,)

    @property
    def horizon_steps(self) -> tuple[int, ...]:
        """The horizons as future steps (1 s = 10 steps), in the order given."""
        return tuple(int(round(s * AV2_SAMPLING_HZ)) for s in self.horizons_s)

    def check(self, task: str) -> None:
        """FmaeError (one line, naming the option) for a family, K, horizon or threshold fmae cannot score."""
        if not self.families:
            raise FmaeError(f"--metrics: name at least one of {', '.join(METRIC_FAMILY_BY_NAME)}")
        for name in self.families:
            family = METRIC_FAMILY_BY_NAME.get(name)
            if family is None:
                raise FmaeError(f"--metrics {name!r}: choose from {', '.join(METRIC_FAMILY_BY_NAME)} (comma-separated)")
            if family.tasks and task not in family.tasks:
                raise FmaeError(f"--metrics {name}: the {name} family is of the {' and '.join(family.tasks)} "
                                f"task{'s' if len(family.tasks) > 1 else ''}, not {task}; "
                                f"leave it out for --task {task}")
        if len(set(self.families)) != len(self.families):
            raise FmaeError(f"--metrics {','.join(self.families)}: a family is named twice; name each once")
        if not self.ks or any(not 1 <= k <= AV2_MAX_SCORED_MODES for k in self.ks) or len(set(self.ks)) != len(self.ks):
            raise FmaeError(f"--k {','.join(map(str, self.ks))}: give distinct K values from 1 to {AV2_MAX_SCORED_MODES} "
                            "(the modes AV2 scores), e.g. 1,3,6")
        full = AV2_FUTURE_NUM_TIMESTEPS / AV2_SAMPLING_HZ
        for s in self.horizons_s:
            step = s * AV2_SAMPLING_HZ
            if not (0 < s <= full) or abs(step - round(step)) > 1e-9:
                raise FmaeError(f"--horizons {s:g}: give seconds of the future from {1 / AV2_SAMPLING_HZ:g} to "
                                f"{full:g} in steps of {1 / AV2_SAMPLING_HZ:g} s, e.g. 1,3,6")
        if not self.horizons_s or len(set(self.horizon_steps)) != len(self.horizon_steps):
            raise FmaeError(f"--horizons {','.join(f'{s:g}' for s in self.horizons_s)}: give distinct horizons, e.g. 1,3,6")
        if not (0 < self.miss_threshold_m < float("inf")):
            raise FmaeError(f"--miss-threshold {self.miss_threshold_m:g}: give a distance in metres over 0, e.g. 2.0")

    def at_horizons(self) -> tuple[AtHorizon, ...]:
        """The chosen metrics of the horizons and brier families, in table order (by family, K, horizon)."""
        found: list[AtHorizon] = []
        if "horizons" in self.families:
            threshold = self.miss_threshold_m
            at = "" if threshold == AV2_MISS_THRESHOLD_M else f"_{threshold:g}m"
            for k in self.ks:
                for step in self.horizon_steps:
                    h = _seconds(step)
                    for base, short, caption, value, suffix in (
                            ("minADE", "ADE", f"minADE{k} at {h} (m)", "ade", ""),
                            ("minFDE", "FDE", f"minFDE{k} at {h} (m)", "fde", ""),
                            ("MR", "MR", f"MR{k} at {h} (share of FDE > {threshold:g} m)", "missed", at)):
                        name = f"{base}{k}@{h}{suffix}"
                        column = f"{base}{k}_at_{h}{suffix}".replace(".", "_")
                        metric = Metric(name, f"{short}{k}@{h}{suffix}", caption, SINGLE_AGENT,
                                        aggregate=f"avg({column})")
                        found.append(AtHorizon(metric, column, k, step, value))
        if "brier" in self.families:
            taken = set(metric_names(SINGLE_AGENT)) if self.leaderboard else set()
            for k in self.ks:
                for base, short, value in (("brier_minADE", "bADE", "brier_ade"), ("brier_minFDE", "bFDE", "brier_fde")):
                    name = f"{base}{k}"
                    if name in taken:  # the leaderboard's brier_minFDE6: the same number, shown once
                        continue
                    column = f"{name}_at_full"
                    metric = Metric(name, f"{short}{k}", f"{base.replace('_', '-')}{k} (m)", SINGLE_AGENT,
                                    aggregate=f"avg({column})")
                    found.append(AtHorizon(metric, column, k, AV2_FUTURE_NUM_TIMESTEPS, value))
        return tuple(found)

    def drivable(self) -> tuple[DrivableMetric, ...]:
        """The chosen metrics of the drivable family, in table order (drivable_known, offroad1, then by K)."""
        if "drivable" not in self.families:
            return ()
        found = [DrivableMetric(Metric("drivable_known", "DAknown", "share of scenarios with a known drivable area "
                                       "and a vehicle-like focal track", SINGLE_AGENT,
                                       aggregate="avg(drivable_known_1)", better=""), "drivable_known_1", 1, "known")]
        for k in sorted(set(self.ks) | {1}):
            found.append(DrivableMetric(Metric(f"offroad{k}", f"off{k}", f"offroad{k} (share of scenarios: any of "
                                               f"the {k} most likely modes leaves the drivable area)" if k > 1 else
                                               "offroad1 (share of scenarios: the most likely forecast leaves the "
                                               "drivable area)", SINGLE_AGENT,
                                               aggregate=f"sum(offroad_any_{k}) / sum(drivable_known_1)"),
                                        f"offroad_any_{k}", k, "leaves_any"))
            if k > 1:
                found.append(DrivableMetric(Metric(f"offroad_modes{k}", f"offM{k}", f"offroad_modes{k} (mean share "
                                                   f"of the {k} most likely modes that leave the drivable area)",
                                                   SINGLE_AGENT,
                                                   aggregate=f"sum(offroad_share_{k}) / sum(drivable_known_1)"),
                                            f"offroad_share_{k}", k, "leaves_share"))
        return tuple(found)

    def metrics(self, task: str) -> tuple[Metric, ...]:
        """Every chosen metric of `task`, in table order: the leaderboard's first (when chosen), then the others."""
        return ((task_metrics(task) if self.leaderboard else ()) + tuple(a.metric for a in self.at_horizons())
                + tuple(d.metric for d in self.drivable()) + calibration_metrics(self, task) + overlap_metrics(self)
                + collision_metrics(self) + map_metrics(self))


@dataclass(frozen=True)
class DrivableMetric:
    """One per-scenario column of the drivable family, read from the rows of the ``scenario_drivable`` macro
    (``schemas/macros/scenario_drivable.sql``): its `value` column (known, leaves_any or leaves_share) at
    the `k` most likely modes, as `column` (the shares divide by drivable_known_1: whether the scenario is
    scored at all, the same at every K)."""

    metric: Metric
    column: str
    k: int
    value: str


@dataclass(frozen=True)
class Slice:
    """One way to cut the scored scenarios for ``fmae metrics --by NAME``.

    name: the --by value and the result's column; value: SQL giving a scenario's slice value, over
    the columns of the rows the metric queries read (the ``metric_rows`` macro: every
    ``scenario_slices`` column, plus city_group, group_order and difficulty_bin); order: SQL sorting the slice values (ties: by value);
    title: the report's section heading; note: the report's note under it (empty: none; ``{groups}``
    stands for the city groups); per_actor: a value of each scored actor, not of the scenario: a task with
    per-actor rows (Task.actor_metrics) is aggregated over its actors' rows for this slice (actor-level
    averages; count is then the actors), the others over their scenarios' rows, whose one actor is the focal
    track (the rows carry ``actor_type``: the actor's own object type, or the focal track's).
    """

    name: str
    title: str
    value: str = ""
    order: str = "0"
    note: str = ""
    per_actor: bool = False

    @property
    def sql(self) -> str:
        """The SQL of a scenario's value of the slice (default: the column named as the slice)."""
        return self.value or self.name


def _difficulty_note() -> str:
    """The difficulty slice's note: its fixed bounds (fmae_eval/constants.py), both tasks'."""
    def bands(bounds: tuple[float, float]) -> str:
        low, high = (f"{b:g} m" for b in bounds)
        return f"{DIFFICULTY_NAMES[0]} under {low}, {DIFFICULTY_NAMES[1]} {low} to under {high}, " \
               f"{DIFFICULTY_NAMES[2]} {high} or more"

    return (f"Fixed bands of the constant-velocity baseline's FDE, the same in every run: {bands(DIFFICULTY_FOCAL_CV_FDE_BOUNDS_M)}"
            f" (the focal track's; multi-agent: the average over the scored tracks, "
            f"{bands(DIFFICULTY_SCORED_CV_FDE_BOUNDS_M)}).")


SLICES: tuple[Slice, ...] = (
    Slice("overall", "Overall", value="'all'"),
    Slice("city", "By city"),
    Slice("city_group", "By city group", order="group_order",
          note="City groups: {groups}; cities in no group count as 'other'."),
    Slice("object_type", "By object type"),
    Slice("actor_type", "By actor type", per_actor=True,
          note="Each scored actor under its own object type (multi-agent: every scored track, actor-level "
               "averages at the scenario's best world, count = actors; single-agent: the focal track, as by "
               "object type)."),
    Slice("trajectory_type", "By trajectory type",
          note="The focal track's ground-truth motion (thresholds in schemas/views/scenario_slices.sql)."),
    Slice("difficulty", "By difficulty", value=f"{list(DIFFICULTY_NAMES)}[difficulty_bin]", order="difficulty_bin",
          note=_difficulty_note()),
    Slice("source", "By source",
          note="Where the scenarios came from: Argoverse 2 files (av2) or windows cut from drive logs (mcap)."),
)

SLICE_NAMES: tuple[str, ...] = tuple(s.name for s in SLICES)
SLICE_BY_NAME: dict[str, Slice] = {s.name: s for s in SLICES}


@dataclass(frozen=True)
class TrainingSetting:
    """One of the paper's variant settings, a flag of ``fmae train`` and a NAME of ``--vary``.

    name: the flag without its dashes; type: the Python type of its value (str: text the setting
    parses itself); bounds: (min, max) of its value, None for no bound; help: what it changes, and in
    which phase (``--vary`` messages); flag_help: the ``fmae train`` flag's help; vary_separator: what
    separates its ``--vary`` values; vary_note: said about it in the ``--vary`` help.
    """

    name: str
    type: type
    bounds: tuple[float | int | None, float | int | None]
    help: str
    flag_help: str
    vary_separator: str = ","
    vary_note: str = ""

    @property
    def min(self) -> float | int | None:
        """The smallest value allowed (None: no bound)."""
        return self.bounds[0]

    @property
    def max(self) -> float | int | None:
        """The largest value allowed (None: no bound)."""
        return self.bounds[1]


TRAINING_SETTINGS: tuple[TrainingSetting, ...] = (
    TrainingSetting(
        "history-mask-ratio", float, (0.0, 1.0), "alpha: the share of agents whose history is hidden (pre-training)",
        "alpha: share of the agents whose history is hidden (complementary: of those with a future, which show "
        "it instead), and of the futures hidden by a random future mask."),
    TrainingSetting(
        "lane-mask-ratio", float, (0.0, 1.0), "beta: the share of lane segments hidden (pre-training)",
        "beta: share of the lane segments hidden."),
    TrainingSetting(
        "masking", str, (None, None), "the masking strategy (pre-training)",
        "Masking strategy: a row of the paper's masking table, named after its columns; complementary is "
        "the paper's method (README \"Variants and ablations\")."),
    TrainingSetting(
        "depth", int, (1, None), "Transformer blocks of the encoder (pre-training or scratch; fine-tuning inherits it)",
        "Transformer blocks of the encoder (default: the --size's; the paper's is 4)."),
    TrainingSetting(
        "decoder-depth", int, (1, None), "Transformer blocks of the MAE decoder (pre-training)",
        "Transformer blocks of the MAE decoder (default: the --size's; the paper's is 4)."),
    TrainingSetting(
        "loss-weights", str, (None, None),
        "weights of the future, history and lane reconstruction terms (pre-training)",
        "Weights of the reconstruction terms: future,history,lane (the paper code's order) or named, e.g. "
        "history=1,future=1,lane=0.35.",
        vary_separator=";", vary_note="values separated by ';', e.g. 'loss-weights=1,1,0.35;1,1,0'"),
    TrainingSetting(
        "num-modes", int, (1, AV2_MAX_SCORED_MODES),
        f"forecast modes of the focal agent, 1 to {AV2_MAX_SCORED_MODES} (fine-tuning or scratch)",
        f"Forecast modes of the focal agent, 1 to {AV2_MAX_SCORED_MODES} (the AV2 metrics and challenge score at "
        f"most {AV2_MAX_SCORED_MODES}; with fewer, K=6 metrics take the best of them)."),
)

TRAINING_SETTING_BY_NAME: dict[str, TrainingSetting] = {s.name: s for s in TRAINING_SETTINGS}


def vary_help() -> str:
    """The help of ``fmae experiment sweep --vary``, naming every setting."""
    names = ", ".join(s.name + (f" ({s.vary_note})" if s.vary_note else "") for s in TRAINING_SETTINGS)
    return f"NAME=V1,V2,...: a setting and its values; several --vary make the cartesian product. Names: {names}."
