"""Every SQL metric agrees with the av2 API's reference functions to 1e-6."""

from __future__ import annotations

import numpy as np
import pytest
from av2.datasets.motion_forecasting.eval.metrics import (
    compute_ade,
    compute_brier_fde,
    compute_fde,
    compute_is_missed_prediction,
)

from fmae_eval.metrics import compute_metrics
from fmae_eval.predict.store import RunInfo, predictions_table, write_run
from tests.metrics.helpers import CITIES, add_scenario

TOL = 1e-6


def reference(forecasts: np.ndarray, gt: np.ndarray, probabilities: np.ndarray) -> dict[str, float]:
    """The leaderboard metrics of one scenario from av2's functions: forecasts (K, 60, 2), gt (60, 2)."""
    ade = compute_ade(forecasts, gt)
    fde = compute_fde(forecasts, gt)
    missed = compute_is_missed_prediction(forecasts, gt)
    brier = compute_brier_fde(forecasts, gt, probabilities)
    best = int(np.argmin(fde))  # first minimum: ties go to the lowest mode
    top = int(np.argmax(probabilities))  # first maximum
    return {
        "minADE1": ade[top], "minFDE1": fde[top], "MR1": float(missed[top]),
        "minADE6": ade[best], "minFDE6": fde[best], "MR6": float(missed[best]), "brier_minFDE6": brier[best],
    }


def sql_per_scenario(con, run: str) -> dict[str, dict[str, float]]:
    rows = con.sql("select * from scenario_metrics where run = $run", params={"run": run}).to_arrow_table().to_pylist()
    return {r["scenario_id"]: r for r in rows}


def write(con, run: str, ids: list[str], forecasts: np.ndarray, probabilities: np.ndarray) -> None:
    write_run(con, RunInfo(run, "submission"), predictions_table(ids, ["focal"] * len(ids), forecasts, probabilities))


def check(con, run: str, cases: dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]) -> None:
    got = sql_per_scenario(con, run)
    assert set(got) == set(cases)
    for scenario_id, (forecasts, gt, probabilities) in cases.items():
        expected = reference(forecasts, gt, probabilities)
        for name, value in expected.items():
            assert got[scenario_id][name] == pytest.approx(value, abs=TOL), (scenario_id, name)
    overall = compute_metrics(con, [run]).to_pylist()[0]
    assert overall["count"] == len(cases)
    for name in expected:
        mean = np.mean([reference(*cases[s])[name] for s in cases])
        assert overall[name] == pytest.approx(mean, abs=TOL), name


def test_random_forecasts(metrics_db) -> None:
    rng = np.random.default_rng(7)
    num, modes = 200, 6
    ids = [f"s{i:04d}" for i in range(num)]
    gts = np.cumsum(rng.normal(size=(num, 60, 2)), axis=1) + rng.uniform(-3000, 3000, size=(num, 1, 2))
    forecasts = gts[:, None] + rng.normal(scale=rng.uniform(0.1, 4.0, size=(num, modes, 1, 1)), size=(num, modes, 60, 2))
    probabilities = rng.dirichlet(np.ones(modes), size=num)
    for i, scenario_id in enumerate(ids):
        add_scenario(metrics_db, scenario_id, gts[i], city=CITIES[i % len(CITIES)])
    write(metrics_db, "random", ids, forecasts, probabilities)
    check(metrics_db, "random", {s: (forecasts[i], gts[i], probabilities[i]) for i, s in enumerate(ids)})


def test_hand_built_cases(metrics_db) -> None:
    t = np.arange(1, 61, dtype=np.float64)[:, None]
    gt = np.concatenate([t, np.zeros_like(t)], axis=1)  # straight along x, ends at (60, 0)
    shifted = lambda dx, dy: gt + np.array([dx, dy])  # noqa: E731
    cases = {}
    # a perfect forecast: zero errors, not missed; brier is (1 - p)^2 alone
    perfect = np.stack([gt, shifted(5, 0), shifted(0, 7), shifted(1, 1), shifted(3, 0), shifted(0, 9)])
    cases["perfect"] = (perfect, gt, np.array([0.5, 0.1, 0.1, 0.1, 0.1, 0.1]))
    # final error of exactly 2.0 m is not a miss; 2.0 + 1e-6 is
    boundary = np.stack([shifted(0, 2.0)] + [shifted(0, 2.0 + 1e-6)] * 5)
    cases["miss_boundary"] = (boundary, gt, np.full(6, 1 / 6))
    just_over = np.stack([shifted(0, 2.0 + 1e-6)] * 6)
    cases["just_over"] = (just_over, gt, np.full(6, 1 / 6))
    # two modes with the same final error but different paths: the lower mode index wins
    tie = np.stack([shifted(4, 4)] * 6)
    tie[1] = gt + np.array([0.0, 3.0])
    tie[1, -1] = gt[-1] + np.array([3.0, 0.0])  # FDE 3, ADE about 3
    tie[4] = gt + np.array([3.0, 0.0])  # FDE 3, ADE 3: same FDE as mode 1, later index
    tie[4, :30] = gt[:30] + np.array([10.0, 0.0])
    cases["fde_tie"] = (tie, gt, np.array([0.1, 0.2, 0.1, 0.2, 0.3, 0.1]))
    # two modes share the top probability: K=1 takes the lower index
    prob_tie = np.stack([shifted(0, k + 1.0) for k in range(6)])
    cases["probability_tie"] = (prob_tie, gt, np.array([0.1, 0.3, 0.3, 0.1, 0.1, 0.1]))
    for scenario_id, (_, g, _) in cases.items():
        add_scenario(metrics_db, scenario_id, g)
    ids = list(cases)
    write(metrics_db, "hand", ids, np.stack([cases[s][0] for s in ids]), np.stack([cases[s][2] for s in ids]))
    check(metrics_db, "hand", cases)
    got = sql_per_scenario(metrics_db, "hand")
    assert got["perfect"]["minFDE6"] == 0 and got["perfect"]["brier_minFDE6"] == pytest.approx(0.25)
    assert got["miss_boundary"]["MR6"] == 0 and got["just_over"]["MR6"] == 1
    assert got["probability_tie"]["minFDE1"] == pytest.approx(2.0)


def test_fewer_modes_and_scenarios_without_ground_truth(metrics_db) -> None:
    rng = np.random.default_rng(3)
    gts = rng.normal(size=(4, 60, 2)).cumsum(axis=1)
    for i in range(4):
        add_scenario(metrics_db, f"k{i}", gts[i])
    add_scenario(metrics_db, "test_split", None)
    forecasts = gts[:, None] + rng.normal(size=(4, 2, 60, 2))
    probabilities = np.array([[0.7, 0.3]] * 4)
    ids = ["k0", "k1", "k2", "k3"]
    rows = predictions_table(ids + ["test_split"], ["focal"] * 5,
                             np.concatenate([forecasts, forecasts[:1]]), np.concatenate([probabilities, probabilities[:1]]))
    write_run(metrics_db, RunInfo("two_modes", "submission"), rows)
    check(metrics_db, "two_modes", {s: (forecasts[i], gts[i], probabilities[i]) for i, s in enumerate(ids)})
