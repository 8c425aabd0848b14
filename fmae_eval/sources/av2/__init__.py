"""Argoverse 2 scenario folders: discovery, the scenario parquet and map JSON readers."""
