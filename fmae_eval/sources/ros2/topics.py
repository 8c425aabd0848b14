"""Autoware's topic names (the defaults of `fmae ingest ros2` and `fmae import ros2-predictions`)."""

OBJECTS_TOPIC = "/perception/object_recognition/tracking/objects"  # autoware_perception_msgs/msg/TrackedObjects
EGO_TOPIC = "/localization/kinematic_state"  # nav_msgs/msg/Odometry
PREDICTIONS_TOPIC = "/perception/object_recognition/objects"  # autoware_perception_msgs/msg/PredictedObjects
