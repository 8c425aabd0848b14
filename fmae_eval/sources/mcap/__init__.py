"""MCAP drive logs: the fmae profile (`profile`), its decoder (`decoders`), the source of `fmae ingest mcap` (`source`)."""
