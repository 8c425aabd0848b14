"""The Autoware message definitions fmae ships, for bags that store none (rosbag2 `.db3` before Iron).

Written from the published .msg field lists of autoware_msgs' `autoware_perception_msgs` (1.x,
the package Autoware Universe uses since 2024) and, in IDL, of autoware_auto_msgs'
`autoware_auto_perception_msgs` (1.0, Humble-era logs), whose TrackedObjectKinematics puts
`orientation_availability` before the twist and TrackedObject's `shape` is a bounded sequence.
The ROS 2 base types (std_msgs, geometry_msgs, nav_msgs, builtin_interfaces,
unique_identifier_msgs) are rosbags' Humble store. A bag's own stored definitions always win.
"""

from __future__ import annotations

from functools import cache

PERCEPTION = "autoware_perception_msgs/msg"
AUTO_PERCEPTION = "autoware_auto_perception_msgs/msg"

TRACKED_OBJECTS = f"{PERCEPTION}/TrackedObjects"
PREDICTED_OBJECTS = f"{PERCEPTION}/PredictedObjects"
AUTO_TRACKED_OBJECTS = f"{AUTO_PERCEPTION}/TrackedObjects"
AUTO_PREDICTED_OBJECTS = f"{AUTO_PERCEPTION}/PredictedObjects"
ODOMETRY = "nav_msgs/msg/Odometry"

OBJECTS_TYPES = (TRACKED_OBJECTS, AUTO_TRACKED_OBJECTS)
PREDICTED_TYPES = (PREDICTED_OBJECTS, AUTO_PREDICTED_OBJECTS)
EGO_TYPES = (ODOMETRY,)

_MSG = {
    "ObjectClassification": """\
uint8 UNKNOWN=0
uint8 CAR=1
uint8 TRUCK=2
uint8 BUS=3
uint8 TRAILER=4
uint8 MOTORCYCLE=5
uint8 BICYCLE=6
uint8 PEDESTRIAN=7
uint8 label
float32 probability
""",
    "Shape": """\
uint8 BOUNDING_BOX=0
uint8 CYLINDER=1
uint8 POLYGON=2
uint8 type
geometry_msgs/Polygon footprint
geometry_msgs/Vector3 dimensions
""",
    "TrackedObjectKinematics": """\
uint8 UNAVAILABLE=0
uint8 SIGN_UNKNOWN=1
uint8 AVAILABLE=2
geometry_msgs/PoseWithCovariance pose_with_covariance
geometry_msgs/TwistWithCovariance twist_with_covariance
geometry_msgs/AccelWithCovariance acceleration_with_covariance
uint8 orientation_availability
bool is_stationary
""",
    "TrackedObject": """\
unique_identifier_msgs/UUID object_id
float32 existence_probability
autoware_perception_msgs/ObjectClassification[] classification
autoware_perception_msgs/TrackedObjectKinematics kinematics
autoware_perception_msgs/Shape shape
""",
    "TrackedObjects": """\
std_msgs/Header header
autoware_perception_msgs/TrackedObject[] objects
""",
    "PredictedPath": """\
geometry_msgs/Pose[<=100] path
builtin_interfaces/Duration time_step
float32 confidence
""",
    "PredictedObjectKinematics": """\
geometry_msgs/PoseWithCovariance initial_pose_with_covariance
geometry_msgs/TwistWithCovariance initial_twist_with_covariance
geometry_msgs/AccelWithCovariance initial_acceleration_with_covariance
autoware_perception_msgs/PredictedPath[<=10] predicted_paths
""",
    "PredictedObject": """\
unique_identifier_msgs/UUID object_id
float32 existence_probability
autoware_perception_msgs/ObjectClassification[] classification
autoware_perception_msgs/PredictedObjectKinematics kinematics
autoware_perception_msgs/Shape shape
""",
    "PredictedObjects": """\
std_msgs/Header header
autoware_perception_msgs/PredictedObject[] objects
""",
}

# autoware_auto_perception_msgs as its .idl files have it (TrackedObjects only: what old logs need)
AUTO_IDL = {
    "ObjectClassification": """\
module autoware_auto_perception_msgs {
  module msg {
    module ObjectClassification_Constants {
      const uint8 UNKNOWN = 0;
      const uint8 CAR = 1;
      const uint8 TRUCK = 2;
      const uint8 BUS = 3;
      const uint8 TRAILER = 4;
      const uint8 MOTORCYCLE = 5;
      const uint8 BICYCLE = 6;
      const uint8 PEDESTRIAN = 7;
    };
    struct ObjectClassification {
      uint8 label;
      float probability;
    };
  };
};
""",
    "Shape": """\
#include "geometry_msgs/msg/Polygon.idl"
#include "geometry_msgs/msg/Vector3.idl"
module autoware_auto_perception_msgs {
  module msg {
    module Shape_Constants {
      const uint8 BOUNDING_BOX = 0;
      const uint8 CYLINDER = 1;
      const uint8 POLYGON = 2;
    };
    struct Shape {
      uint8 type;
      geometry_msgs::msg::Polygon footprint;
      geometry_msgs::msg::Vector3 dimensions;
    };
  };
};
""",
    "TrackedObjectKinematics": """\
#include "geometry_msgs/msg/PoseWithCovariance.idl"
#include "geometry_msgs/msg/TwistWithCovariance.idl"
#include "geometry_msgs/msg/AccelWithCovariance.idl"
module autoware_auto_perception_msgs {
  module msg {
    module TrackedObjectKinematics_Constants {
      const uint8 UNAVAILABLE = 0;
      const uint8 SIGN_UNKNOWN = 1;
      const uint8 AVAILABLE = 2;
    };
    struct TrackedObjectKinematics {
      geometry_msgs::msg::PoseWithCovariance pose_with_covariance;
      uint8 orientation_availability;
      geometry_msgs::msg::TwistWithCovariance twist_with_covariance;
      geometry_msgs::msg::AccelWithCovariance acceleration_with_covariance;
      boolean is_stationary;
    };
  };
};
""",
    "TrackedObject": """\
#include "unique_identifier_msgs/msg/UUID.idl"
#include "autoware_auto_perception_msgs/msg/ObjectClassification.idl"
#include "autoware_auto_perception_msgs/msg/TrackedObjectKinematics.idl"
#include "autoware_auto_perception_msgs/msg/Shape.idl"
module autoware_auto_perception_msgs {
  module msg {
    struct TrackedObject {
      unique_identifier_msgs::msg::UUID object_id;
      float existence_probability;
      sequence<autoware_auto_perception_msgs::msg::ObjectClassification> classification;
      autoware_auto_perception_msgs::msg::TrackedObjectKinematics kinematics;
      sequence<autoware_auto_perception_msgs::msg::Shape, 5> shape;
    };
  };
};
""",
    "TrackedObjects": """\
#include "std_msgs/msg/Header.idl"
#include "autoware_auto_perception_msgs/msg/TrackedObject.idl"
module autoware_auto_perception_msgs {
  module msg {
    struct TrackedObjects {
      std_msgs::msg::Header header;
      sequence<autoware_auto_perception_msgs::msg::TrackedObject> objects;
    };
  };
};
""",
}

IDL_SEPARATOR = "=" * 80 + "\n"


def auto_idl_schema() -> str:
    """autoware_auto TrackedObjects as one `ros2idl` schema (sections `IDL: pkg/msg/Type`, as rosbag2 writes
    them), the base types included from rosbags' store."""
    from rosbags.typesys import Stores, get_typestore  # lazy: rosbags loads only when a schema is needed

    base = get_typestore(Stores.ROS2_HUMBLE)
    parts = [f"IDL: {AUTO_PERCEPTION}/{name}\n{text}" for name, text in AUTO_IDL.items()]
    for name in ("std_msgs/msg/Header", "builtin_interfaces/msg/Time", "unique_identifier_msgs/msg/UUID",
                 "geometry_msgs/msg/PoseWithCovariance", "geometry_msgs/msg/Pose", "geometry_msgs/msg/Point",
                 "geometry_msgs/msg/Quaternion", "geometry_msgs/msg/TwistWithCovariance", "geometry_msgs/msg/Twist",
                 "geometry_msgs/msg/Vector3", "geometry_msgs/msg/AccelWithCovariance", "geometry_msgs/msg/Accel",
                 "geometry_msgs/msg/Polygon", "geometry_msgs/msg/Point32"):
        parts.append(f"IDL: {name}\n{_idl_of(base, name)}")
    return "".join(IDL_SEPARATOR + p for p in parts)


def _idl_of(store, name: str) -> str:
    """A base type of rosbags' store as IDL (plain structs of the types IDL names)."""
    consts, fields = store.fielddefs[name]
    pkg, _, typ = name.split("/")
    idl_types = {"float64": "double", "float32": "float", "uint8": "uint8", "int32": "int32", "uint32": "uint32",
                 "string": "string", "bool": "boolean", "int8": "int8", "int64": "int64", "uint64": "uint64"}
    body = []
    for fname, (kind, detail) in fields:
        def one(d) -> str:
            if d[0] == 1:  # Nodetype.BASE
                return idl_types[d[1][0]]
            return d[1].replace("/", "::")
        if kind == 1:
            body.append(f"      {idl_types[detail[0]]} {fname};")
        elif kind == 2:
            body.append(f"      {detail.replace('/', '::')} {fname};")
        elif kind == 3:  # array
            body.append(f"      {one(detail[0])} {fname}[{detail[1]}];")
        else:  # sequence
            body.append(f"      sequence<{one(detail[0])}> {fname};")
    return f"module {pkg} {{\n  module msg {{\n    struct {typ} {{\n" + "\n".join(body) + "\n    };\n  };\n};\n"


@cache
def typestore():
    """rosbags' Humble store with the autoware_perception_msgs definitions above registered."""
    from rosbags.typesys import (  # lazy: rosbags loads only when a store is needed
        Stores,
        get_types_from_msg,
        get_typestore,
    )

    store = get_typestore(Stores.ROS2_HUMBLE)
    types = {}
    for name, text in _MSG.items():
        types.update(get_types_from_msg(text, f"{PERCEPTION}/{name}"))
    store.register(types)
    return store


def msg_schema(typename: str) -> str:
    """The `ros2msg` schema text of a shipped type (the type, then its dependencies after `MSG:` lines)."""
    return typestore().generate_msgdef(typename, ros_version=2)[0]
