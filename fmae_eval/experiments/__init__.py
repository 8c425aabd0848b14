"""Experiments over the API: pre-training vs scratch, sweeps of one training setting."""
