-- The metrics of sweep_results take the names of fmae_eval/vocabulary.py METRICS (the columns of
-- `fmae metrics`, the scenario_metrics view and train_epochs, migration 12), so one spelling serves
-- every table; the sweep writes and reads them under these names.
alter table sweep_results rename column min_ade_6 to minADE6;
alter table sweep_results rename column min_fde_6 to minFDE6;
alter table sweep_results rename column mr_6 to MR6;
alter table sweep_results rename column brier_min_fde_6 to brier_minFDE6;
