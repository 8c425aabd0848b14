"""`fmae ingest ros2`: ROS 2 bags (Autoware TrackedObjects and the ego's Odometry) with a Lanelet2
map, cut into scenario windows by the log pipeline (fmae_eval/ingest/logs) exactly as MCAP logs
are, with this format's pieces: finding and counting bags, the bag reader, the Autoware decoder,
Autoware's default topics, the map required (city: the map file's stem by default)."""

from __future__ import annotations

from collections.abc import Sequence
from functools import partial

from fmae_eval.ingest.logs.decoding import Decoder
from fmae_eval.ingest.logs.source import LogSource
from fmae_eval.ingest.logs.stream import MetadataRule
from fmae_eval.sources.ros2.bags import BagReader, count_bag_frames, discover_bags
from fmae_eval.sources.ros2.decoders import AUTOWARE
from fmae_eval.sources.ros2.topics import EGO_TOPIC, OBJECTS_TOPIC

NAME = "ros2"
NO_CITY = "no city: a ROS 2 bag names none; pass --city"


def ros2_source(decoders: Sequence[Decoder] = (AUTOWARE,), metadata: MetadataRule | None = None) -> LogSource:
    """The ROS 2 source reading messages with `decoders` (tried in order) and the metadata record
    `metadata` names, if any (the registry gives it the fmae profile's too)."""
    return LogSource(NAME, discover_bags, count_bag_frames,
                     partial(BagReader, decoders=tuple(decoders), metadata=metadata),
                     objects_topic=OBJECTS_TOPIC, ego_topic=EGO_TOPIC, no_city=NO_CITY, city_from_map=True,
                     map_required=True)
