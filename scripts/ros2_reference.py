#!/usr/bin/env python3
"""Reference CDR bytes of the agent's ROS 2 outputs, written by rosbags (the ROS 2 Humble
type store), for client/src/ros2_out.rs's tests: client/tests/data/ros2-reference.json.

    python3 -m venv /tmp/rb && /tmp/rb/bin/pip install rosbags
    /tmp/rb/bin/python scripts/ros2_reference.py > client/tests/data/ros2-reference.json

The inputs are the tests' (a pose, a grid, a path, two clusters, a mount); positions are
placed with the same formulas as the Rust code, so the bytes match exactly.
"""
import json
import math

import numpy as np
from rosbags.typesys import Stores, get_typestore

ts = get_typestore(Stores.ROS2_HUMBLE)
T = ts.types
STAMP = T["builtin_interfaces/msg/Time"](sec=12, nanosec=500_000_000)
ZERO = T["builtin_interfaces/msg/Time"](sec=0, nanosec=0)
POSE = (1.0, 2.0, 0.5)  # x, y, theta


def apply(p):
    x, y, th = POSE
    s, c = math.sin(th), math.cos(th)
    return (x + c * p[0] - s * p[1], y + s * p[0] + c * p[1])


def quat(roll, pitch, yaw):
    sr, cr = math.sin(roll / 2), math.cos(roll / 2)
    sp, cp = math.sin(pitch / 2), math.cos(pitch / 2)
    sy, cy = math.sin(yaw / 2), math.cos(yaw / 2)
    q = (sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
         cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy)
    return T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])


def header(frame, stamp=STAMP):
    return T["std_msgs/msg/Header"](stamp=stamp, frame_id=frame)


def pose(x, y, z, q):
    return T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=x, y=y, z=z), orientation=q)


def grid():
    ox, oy = apply((0.0, -1.0))
    info = T["nav_msgs/msg/MapMetaData"](map_load_time=STAMP, resolution=np.float32(0.05), width=4, height=3,
                                         origin=pose(ox, oy, 0.0, quat(0, 0, POSE[2])))
    data = np.array([-1, 0, 100, 50, 0, 0, -1, 100, 7, 0, 0, 1], dtype=np.int8)
    return T["nav_msgs/msg/OccupancyGrid"](header=header("odom"), info=info, data=data)


def path():
    pts = [apply(p) for p in [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0)]]
    poses = []
    for i, p in enumerate(pts):
        n = pts[i + 1] if i + 1 < len(pts) else None
        h = math.atan2(n[1] - p[1], n[0] - p[0]) if n else math.atan2(p[1] - pts[i - 1][1], p[0] - pts[i - 1][0])
        poses.append(T["geometry_msgs/msg/PoseStamped"](header=header("odom"), pose=pose(p[0], p[1], 0.0, quat(0, 0, h))))
    return T["nav_msgs/msg/Path"](header=header("odom"), poses=poses)


def marker(ns, mid, action, center, yaw, size, rgba):
    return T["visualization_msgs/msg/Marker"](
        header=header("odom"), ns=ns, id=mid, type=1, action=action,
        pose=pose(center[0], center[1], center[2], quat(0, 0, yaw)),
        scale=T["geometry_msgs/msg/Vector3"](x=size[0], y=size[1], z=size[2]),
        color=T["std_msgs/msg/ColorRGBA"](r=np.float32(rgba[0]), g=np.float32(rgba[1]), b=np.float32(rgba[2]), a=np.float32(rgba[3])),
        lifetime=T["builtin_interfaces/msg/Duration"](sec=0, nanosec=0), frame_locked=False,
        points=[], colors=[], texture_resource="",
        texture=T["sensor_msgs/msg/CompressedImage"](header=header("", ZERO), format="", data=np.array([], dtype=np.uint8)),
        uv_coordinates=[], text="", mesh_resource="",
        mesh_file=T["visualization_msgs/msg/MeshFile"](filename="", data=np.array([], dtype=np.uint8)),
        mesh_use_embedded_materials=False)


def obstacles():
    markers = [marker("obstacles", 0, 3, (0.0, 0.0, 0.0), 0.0, (0.01, 0.01, 0.01), (0, 0, 0, 0))]
    for ns, mid, lo, hi, rgba in [("obstacles", 3, (1.0, -0.2, 0.0), (1.4, 0.2, 0.3), (0.9, 0.2, 0.2, 0.8)),
                                  ("drops", 4, (2.0, -0.5, -0.2), (2.5, 0.5, 0.0), (0.2, 0.4, 1.0, 0.8))]:
        mid_xy = apply(((lo[0] + hi[0]) / 2, (lo[1] + hi[1]) / 2))
        size = [max(abs(hi[i] - lo[i]), 0.01) for i in range(3)]
        markers.append(marker(ns, mid, 0, (mid_xy[0], mid_xy[1], (lo[2] + hi[2]) / 2), POSE[2], size, rgba))
    return T["visualization_msgs/msg/MarkerArray"](markers=markers)


def tf():
    v3 = T["geometry_msgs/msg/Vector3"]
    tr = T["geometry_msgs/msg/Transform"]
    base = T["geometry_msgs/msg/TransformStamped"](
        header=header("odom"), child_frame_id="base_link",
        transform=tr(translation=v3(x=POSE[0], y=POSE[1], z=0.0), rotation=quat(0, 0, POSE[2])))
    cam = T["geometry_msgs/msg/TransformStamped"](
        header=header("base_link"), child_frame_id="camera_link",
        transform=tr(translation=v3(x=0.0, y=0.0, z=0.45), rotation=quat(math.radians(-3.0), math.radians(20.0), 0.0)))
    return T["tf2_msgs/msg/TFMessage"](transforms=[base, cam])


out = {}
for name, msg, typ in [("map", grid(), "nav_msgs/msg/OccupancyGrid"), ("plan", path(), "nav_msgs/msg/Path"),
                       ("obstacles", obstacles(), "visualization_msgs/msg/MarkerArray"), ("tf", tf(), "tf2_msgs/msg/TFMessage")]:
    out[name] = {"type": typ, "cdr_hex": ts.serialize_cdr(msg, typ).hex()}
print(json.dumps(out, indent=2))
