"""MCAP drive logs: the fmae profile (`profile`), ingest of logs cut into scenario windows, export."""
