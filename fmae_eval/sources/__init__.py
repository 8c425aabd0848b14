"""Input formats, one folder each (av2, mcap, ros2); a source never imports another source."""
