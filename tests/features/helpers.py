"""Comparing an extracted sample with the reference implementation's arrays."""

from __future__ import annotations

import numpy as np
import torch

from fmae_eval.features.sample import TENSOR_KEYS

FLOAT_ATOL = 1e-4  # float32 features against the float64 reference


def assert_matches_reference(sample: dict, expected: dict) -> None:
    name = sample["scenario_id"]
    assert sample["scenario_id"] == expected["scenario_id"]
    assert sample["track_ids"] == expected["track_ids"], name
    assert sample["city"] == expected["city"]
    for key in TENSOR_KEYS:
        got = sample[key]
        assert isinstance(got, torch.Tensor), key
        want = np.asarray(expected[key]).reshape(tuple(got.shape)) if np.asarray(expected[key]).size == 0 \
            else np.asarray(expected[key])
        assert tuple(got.shape) == want.shape, f"{name} {key}: {tuple(got.shape)} != {want.shape}"
        if got.dtype in (torch.bool, torch.uint8):
            np.testing.assert_array_equal(got.numpy(), want.astype(got.numpy().dtype), err_msg=f"{name} {key}")
        else:
            np.testing.assert_allclose(got.numpy(), want, rtol=0, atol=FLOAT_ATOL, err_msg=f"{name} {key}")
    # float32 origin: about 1e-4 m of rounding at city coordinates of a few km
    np.testing.assert_allclose(sample["origin"].double().numpy(), expected["origin"], rtol=1e-6, atol=0)
    assert abs(float(sample["theta"]) - expected["theta"]) < 1e-6


def synth_scenario_dirs(synth_dataset) -> list:
    """The synthetic dataset's scenario folders, train then val, sorted."""
    return sorted(p for split in ("train", "val") for p in (synth_dataset / split).iterdir())
