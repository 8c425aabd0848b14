"""Experiments made of several training runs, which the API runs: pre-training vs scratch, sweeps of
the training settings."""
