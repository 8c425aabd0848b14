#!/usr/bin/env bash
# Regenerates docs/scenario.png, the README's first picture, with fmae's own commands only:
# synthetic AV2 scenarios (the generator `make demo` uses) -> ingest -> features -> a small model
# trained from scratch -> forecasts of it and of constant velocity -> `fmae viz scenario` of one
# validation scenario in which the focal vehicle turns (docs/figures.md). It prints the training's wall
# time, the chosen scenario and both runs' minFDE6 / minADE6 on it.
#
#   docs/scripts/scenario_png.sh          # everything: data, train, picture
#   docs/scripts/scenario_png.sh data     # only the synthetic scenarios, their ingest and features
#   docs/scripts/scenario_png.sh train    # only the training and the forecasts (after data)
#   docs/scripts/scenario_png.sh picture  # only the figure, from the forecasts already in out/scenario-png
#
# Run from anywhere; it works in the repository root. FMAE (default: .venv/bin/fmae) is the command,
# e.g. FMAE="python -m fmae_eval" with the repository on PYTHONPATH.
# Every step runs at the lowest priority on one thread per process (a shared machine).
set -euo pipefail
cd "$(dirname "$0")/../.."

FMAE=${FMAE:-.venv/bin/fmae}
OUT=out/scenario-png
DB=$OUT/fmae.duckdb
TRAIN_SCENARIOS=4000   # synthetic training scenarios (seed 11)
VAL_SCENARIOS=400      # synthetic validation scenarios (seed 12); the picture is one of them
# each setting below may be given in the environment instead (EPOCHS=3 docs/scripts/scenario_png.sh train)
TRAIN_WHERE=${TRAIN_WHERE:-"true"}             # every training scenario
VAL_WHERE=${VAL_WHERE:-"scenario_id < '4'"}    # a quarter of the validation scenarios (random hexadecimal ids) choose the best epoch
SIZE=${SIZE:-small}
EPOCHS=${EPOCHS:-10}                           # 3 epochs on half the data left jagged modes (val minFDE6 12.4 m)
WARMUP_EPOCHS=${WARMUP_EPOCHS:-1}
BATCH_SIZE=${BATCH_SIZE:-16}                   # more optimiser steps for the same samples
SEED=${SEED:-0}
# the picture's scenario: a validation scenario whose focal track turns (by 30 degrees or more), which the
# model forecasts within 2 m (minFDE6) and constant velocity misses by the most; SCENARIO=ID overrides it
PICK="select m.scenario_id from scenario_metrics m join scenario_metrics c using (scenario_id)
      join scenario_slices s using (scenario_id)
      where m.run = 'scratch' and c.run = 'cv' and s.trajectory_type in ('left_turn', 'right_turn')
        and m.minFDE6 < 2.0
      order by c.minFDE6 - m.minFDE6 desc, m.scenario_id limit 1"

export OMP_NUM_THREADS=1
run() {
    echo "+ fmae $*" >&2
    # shellcheck disable=SC2086  # FMAE may be a command with arguments (python -m fmae_eval)
    nice -n 19 $FMAE "$@"
}

data() {
    rm -rf "$OUT"
    mkdir -p "$OUT"
    run synth --out "$OUT/av2/train" --num "$TRAIN_SCENARIOS" --seed 11
    run synth --out "$OUT/av2/val" --num "$VAL_SCENARIOS" --seed 12
    run ingest av2 "$OUT/av2" --db "$DB" --workers 1
    run features build --db "$DB"
}

train() {
    rm -rf "$OUT/scratch"
    local began=$SECONDS
    # a training run's name is recorded in the database once: each training gets its own
    run train scratch --db "$DB" --out "$OUT/scratch" --name "scratch-$(date -u +%Y%m%dT%H%M%S)" --where "$TRAIN_WHERE" --val-where "$VAL_WHERE" \
        --size "$SIZE" --epochs "$EPOCHS" --warmup-epochs "$WARMUP_EPOCHS" --batch-size "$BATCH_SIZE" \
        --seed "$SEED" --device cpu
    echo "training took $((SECONDS - began)) s" >&2
    run predict --db "$DB" --model cv --run cv --split val
    run predict --db "$DB" --checkpoint "$OUT/scratch/best.ckpt" --run scratch --split val --device cpu
    run metrics --db "$DB" --run cv --run scratch
}

picture() {
    local scenario=${SCENARIO:-}
    if [ -z "$scenario" ]; then
        scenario=$(run sql "$PICK" --db "$DB" --format csv | tail -n +2 | tr -d '"')
    fi
    if [ -z "$scenario" ]; then
        echo "no validation scenario with a turn that scratch forecasts within 2 m; give one: SCENARIO=ID $0 picture" >&2
        exit 1
    fi
    echo "scenario $scenario" >&2
    run sql "select run, round(minFDE6, 2) as minFDE6, round(minADE6, 2) as minADE6 from scenario_metrics
             where scenario_id = '$scenario' order by run" --db "$DB"
    run viz scenario --db "$DB" --scenario "$scenario" --run scratch --run cv --out docs/scenario.png
}

case "${1:-all}" in
    all) data; train; picture ;;
    data) data ;;
    train) train ;;
    picture) picture ;;
    *) echo "usage: $0 [all|data|train|picture]" >&2; exit 2 ;;
esac
