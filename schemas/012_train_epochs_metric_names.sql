-- The validation metrics of train_epochs take the names of the scenario_metrics view
-- (fmae_eval.metrics.METRIC_COLUMNS), so one spelling serves both tables; a forecasting
-- run's train_runs.best_metric_name becomes minFDE6 accordingly.
alter table train_epochs rename column min_ade_1 to minADE1;
alter table train_epochs rename column min_fde_1 to minFDE1;
alter table train_epochs rename column mr_1 to MR1;
alter table train_epochs rename column min_ade_6 to minADE6;
alter table train_epochs rename column min_fde_6 to minFDE6;
alter table train_epochs rename column mr_6 to MR6;
update train_runs set best_metric_name = 'minFDE6' where best_metric_name = 'min_fde_6';
