"""Input formats, one folder each (av2, mcap, ros2); a source never imports another source.

Each is a `Source` (fmae_eval/ingest/source.py: discover, count, read chunks) in its `source.py`;
`registry.SOURCES` names them, the one place they are registered and composed (the log formats
share the message decoders there). The registry is a module of its own, not this package's
`__init__`, so that importing one format (the MCAP profile, for an export) loads no other.
"""
