-- The process that runs (or last ran) a training: a run marked running whose process is gone
-- was killed and continues with --resume (`fmae check` lists such runs).
alter table train_runs add column holder_pid integer;
alter table train_runs add column holder_host varchar;
