"""`fmae ingest mcap`: MCAP drive logs in the fmae profile, cut into scenario windows by the log
pipeline (fmae_eval/ingest/logs) with this format's pieces: finding the logs, the fmae profile's
decoder and metadata record, its default topics."""

from __future__ import annotations

import os
from collections.abc import Sequence
from functools import partial
from pathlib import Path

from fmae_eval.errors import FmaeError
from fmae_eval.files import display_path
from fmae_eval.ingest.logs.decoding import Decoder
from fmae_eval.ingest.logs.mcap_files import McapFileReader, count_mcap_frames
from fmae_eval.ingest.logs.source import LogSource
from fmae_eval.ingest.logs.stream import MetadataRule
from fmae_eval.sources.mcap import profile
from fmae_eval.sources.mcap.decoders import FMAE_PROFILE

NAME = "mcap"
FMAE_METADATA = MetadataRule(profile.METADATA_NAME, profile.PROFILE_VERSION, "fmae profile")
NO_CITY = (f"no city: the log has no {profile.METADATA_NAME} metadata record with a city (before its frames); "
           "pass --city")


def discover_logs(paths: list[Path]) -> list[Path]:
    """The .mcap files given or inside the folders given (sorted), each once; FmaeError when none."""
    logs: list[Path] = []
    for path in paths:
        if not path.exists():
            raise FmaeError(f"{display_path(path)}: no such file or folder; give MCAP logs (.mcap) or folders of them")
        found = sorted(path.rglob("*.mcap")) if path.is_dir() else [path]
        if not found:
            raise FmaeError(f"{display_path(path)}: no .mcap file in it")
        logs.extend(Path(os.path.abspath(p)) for p in found)
    return list(dict.fromkeys(logs))


def mcap_source(decoders: Sequence[Decoder] = (FMAE_PROFILE,)) -> LogSource:
    """The MCAP source reading messages with `decoders` (tried in order; the registry gives it more)."""
    return LogSource(NAME, discover_logs, count_mcap_frames,
                     partial(McapFileReader, decoders=tuple(decoders), metadata=FMAE_METADATA),
                     objects_topic=profile.OBJECTS_TOPIC, map_topic=profile.MAP_TOPIC, no_city=NO_CITY)
