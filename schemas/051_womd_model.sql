-- The WOMD task's model (fmae_eval/tasks.py WOMD; docs/womd-task.md "The model"): its cached model
-- inputs, one row per scenario, the columns of scenario_features kept apart so no task's features mix.
-- feature_version counts the WOMD extractor's versions (WOMD_FEATURE_VERSION): the multi-agent
-- extractor's rules on WOMD's 11 + 80 steps (the scene centred on the SDC, track AV, at step 10;
-- every track to predict, x_attr category 2 or 3, kept), so the tensors have 11 history and 80 future steps.
create table if not exists scenario_features_womd (
    scenario_id         varchar primary key,
    feature_version     integer not null,
    city                varchar not null,
    focal_track_id      varchar not null,
    num_agents          integer not null,
    num_lanes           integer not null,
    origin_x            double not null,
    origin_y            double not null,
    theta               double not null,
    track_ids           varchar[] not null,
    tensors             blob not null,
    source_ingested_at  timestamp not null,
    built_at            timestamp not null
);

-- The ego track's id in its source file, where the source renames the track AV (WOMD's SDC: its
-- `tracks[sdc_track_index].id`), so a forecast of the SDC can be exported to and imported from WOMD's
-- submission layout (fmae_eval/exports/womd_submission.py). NULL for the other sources, and for a
-- scenario ingested before this migration (no backfill is possible: the id is in the source file
-- only; `fmae ingest womd --replace` the file to fill it in).
alter table scenarios add column if not exists ego_source_id varchar;
