"""ROS 2 drive logs: Autoware perception bags (decoders, bag readers), Lanelet2 maps, recorded predictions."""
