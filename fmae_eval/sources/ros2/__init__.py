"""ROS 2 drive logs: Autoware perception bags (decoders, bag readers, the source of `fmae ingest ros2`), recorded predictions' messages."""
