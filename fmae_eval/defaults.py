"""The defaults of options that a command shows in its `--help` and a lower layer applies, each defined
once here, at the bottom, so that the commands read them without importing the code that uses them.

The module that owns each meaning re-exports it under its own name (`sources/mcap/profile.py`'s
topics).
"""

from typing import Final

MCAP_OBJECTS_TOPIC: Final[str] = "/fmae/objects"
"""The fmae MCAP profile's tracked-objects topic (`fmae export mcap` writes it, `fmae ingest mcap` reads it)."""
MCAP_MAP_TOPIC: Final[str] = "/fmae/map"
"""The fmae MCAP profile's latched lane-map topic."""
