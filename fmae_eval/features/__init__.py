"""Forecast-MAE model inputs computed from the raw DuckDB tables, and their versioned cache.

- `extract_features(con, scenario_ids)` -> samples computed now, not cached
  (`extract_batch` gives `ScenarioFeatures` and `FeatureFailure`s instead of raising);
- `build_features(con, scenario_ids, on_progress, config)`: fill the `scenario_features` cache
  (the one writer);
- `load_features(db, scenario_ids)`, `read_cached`, `FeatureDataset`: read cached samples
  through read-only connections, from any number of processes.

A sample is the dict of ``fmae_eval.models.batch`` (its ``collate`` pads samples into batches),
plus ``track_ids`` and ``city``.
"""

from __future__ import annotations

import importlib
from typing import Any

# Imported on first use (PEP 562): `fmae_eval.features.constants` and the command line must not
# pull in torch and the extractor just to read FEATURE_VERSION.
_HOMES = {
    "FeatureBuildConfig": "cache", "FeatureBuildSummary": "cache", "FeatureStatus": "cache",
    "build_features": "cache", "feature_status": "cache",
    "FEATURE_VERSION": "constants",
    "CachedFeatures": "dataset", "FeatureDataset": "dataset", "load_features": "dataset", "read_cached": "dataset",
    "ScenarioFeatures": "extract", "extract_batch": "extract", "extract_features": "extract",
    "StorageRanges": "fetch", "storage_ranges": "fetch",
    "FeatureError": "sample", "FeatureFailure": "sample",
}


def __getattr__(name: str) -> Any:
    if name in _HOMES:
        return getattr(importlib.import_module(f"fmae_eval.features.{_HOMES[name]}"), name)
    raise AttributeError(f"module 'fmae_eval.features' has no attribute {name!r}")


__all__ = [
    "FEATURE_VERSION",
    "CachedFeatures",
    "FeatureBuildConfig",
    "FeatureBuildSummary",
    "FeatureDataset",
    "FeatureError",
    "FeatureFailure",
    "FeatureStatus",
    "ScenarioFeatures",
    "StorageRanges",
    "build_features",
    "extract_batch",
    "extract_features",
    "feature_status",
    "load_features",
    "read_cached",
    "storage_ranges",
]
