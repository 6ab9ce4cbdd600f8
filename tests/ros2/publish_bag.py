#!/usr/bin/env python3
"""Plays a ROS 2 bag (MCAP) onto Zenoh the way rmw_zenoh publishes ROS 2 topics, and listens to
the edge's ROS 2 output: an independent stand-in for the ZED ROS 2 wrapper and a ROS 2 crane
controller, with no ROS installed.

    python3 tests/ros2/publish_bag.py BAG.mcap --connect tcp/127.0.0.1:7447 \
        [--rate-hz 10] [--domain 0] [--listen-machine edge_1] [--duration-s 30]

Each message goes to `<domain>/<topic without its leading slash>/<DDS type>/<type hash>` with
rmw_zenoh's attachment (sequence number and timestamp, little endian, then a 16-byte GID). The
messages are played in file order, one frame's messages at a time (the bag's colour image
stamps pace it). With --listen-machine, the script subscribes to
`/loggrip/<machine>/candidates` (geometry_msgs/PoseArray) and `/loggrip/<machine>/grip`
(geometry_msgs/PoseStamped), decodes them with mcap-ros2-support's CDR decoder and prints one
JSON line each: {"key", "frame_id", "stamp_ns", "poses": [[x, y, z, qx, qy, qz, qw], ...],
"attachment_len", "sequence"}; the first line is {"hashes": {type: RIHS01 hash}} (rosbags).
Multicast scouting is off; it connects only to --connect.
"""

import argparse
import json
import os
import struct
import sys
import threading
import time

import zenoh
from mcap.reader import make_reader
from mcap_ros2._dynamic import generate_dynamic
from rosbags.typesys import Stores, get_typestore

DDS_TYPES = {
    "sensor_msgs/msg/Image": "sensor_msgs::msg::dds_::Image_",
    "sensor_msgs/msg/CameraInfo": "sensor_msgs::msg::dds_::CameraInfo_",
    "geometry_msgs/msg/PoseStamped": "geometry_msgs::msg::dds_::PoseStamped_",
    "nav_msgs/msg/Odometry": "nav_msgs::msg::dds_::Odometry_",
}
# The REP-2016 type hashes, from rosbags' Jazzy type store (the edge matches any hash on input;
# on output a ROS 2 subscriber needs the right one, which the test checks against these).
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)
HASHES = {name: TYPESTORE.hash_rihs01(name) for name in [*DDS_TYPES, "geometry_msgs/msg/PoseArray"]}
POSE_ARRAY = (
    "std_msgs/Header header\ngeometry_msgs/Pose[] poses\n"
    + "=" * 80 + "\nMSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
    + "=" * 80 + "\nMSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
    + "=" * 80 + "\nMSG: geometry_msgs/Pose\ngeometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n"
    + "=" * 80 + "\nMSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n"
    + "=" * 80 + "\nMSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"
)
POSE_STAMPED = POSE_ARRAY.replace("geometry_msgs/Pose[] poses", "geometry_msgs/Pose pose", 1)


def pose_list(p):
    o, q = p.position, p.orientation
    return [o.x, o.y, o.z, q.x, q.y, q.z, q.w]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bag")
    ap.add_argument("--connect", required=True)
    ap.add_argument("--domain", type=int, default=int(os.environ.get("ROS_DOMAIN_ID", "0")))
    ap.add_argument("--rate-hz", type=float, default=10.0)
    ap.add_argument("--listen-machine", default=None)
    ap.add_argument("--duration-s", type=float, default=30.0)
    ap.add_argument(
        "--loop", action="store_true", help="play the bag again and again (stamps moved on) until --duration-s"
    )
    args = ap.parse_args()

    config = zenoh.Config()
    config.insert_json5("mode", '"client"')
    config.insert_json5("connect/endpoints", json.dumps([args.connect]))
    config.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(config)
    gid = os.urandom(16)
    print(json.dumps({"hashes": HASHES}), flush=True)

    subscribers = []
    if args.listen_machine:
        array_decoder = generate_dynamic("geometry_msgs/msg/PoseArray", POSE_ARRAY)["geometry_msgs/msg/PoseArray"]
        stamped_decoder = generate_dynamic("geometry_msgs/msg/PoseStamped", POSE_STAMPED)[
            "geometry_msgs/msg/PoseStamped"
        ]

        out_lock = threading.Lock()

        def on_sample(sample):
            key = str(sample.key_expr)
            data = bytes(sample.payload.to_bytes())
            try:
                if "PoseArray_" in key:
                    m = array_decoder(data)
                    poses = [pose_list(p) for p in m.poses]
                else:
                    m = stamped_decoder(data)
                    poses = [pose_list(m.pose)]
                att = sample.attachment
                att = bytes(att.to_bytes()) if att is not None else b""
                line = {
                    "key": key,
                    "frame_id": m.header.frame_id,
                    "stamp_ns": m.header.stamp.sec * 1_000_000_000 + m.header.stamp.nanosec,
                    "poses": poses,
                    "attachment_len": len(att),
                    "sequence": struct.unpack("<q", att[:8])[0] if len(att) >= 8 else None,
                }
            except Exception as e:  # a malformed message is a test failure, reported as such
                line = {"key": key, "error": repr(e)}
            # Zenoh calls the two subscribers' callbacks on its own threads, and print() writes
            # the text and its newline apart: one write per line, under a lock, keeps lines whole.
            with out_lock:
                sys.stdout.write(json.dumps(line) + "\n")
                sys.stdout.flush()

        for topic in ["candidates", "grip"]:
            key = f"{args.domain}/loggrip/{args.listen_machine}/{topic}/**"
            subscribers.append(session.declare_subscriber(key, on_sample))

    start = time.time()
    sequence = 0
    published = 0
    shift_s = 0
    while time.time() - start < args.duration_s:
        last_sec = 0
        with open(args.bag, "rb") as f:
            reader = make_reader(f)
            for schema, channel, message in reader.iter_messages():
                if time.time() - start >= args.duration_s:
                    break
                name = schema.name if schema else ""
                if name not in DDS_TYPES:
                    continue
                if channel.topic.endswith("image_rect_color"):
                    time.sleep(1.0 / args.rate_hz)
                key = f"{args.domain}/{channel.topic.lstrip('/')}/{DDS_TYPES[name]}/{HASHES[name]}"
                sequence += 1
                attachment = struct.pack("<qq", sequence, time.time_ns()) + bytes([16]) + gid
                data = bytearray(message.data)
                # Every message here starts with a std_msgs/Header: its stamp's seconds sit at
                # bytes 4..8, after the CDR encapsulation. A replay moves them past the last
                # round, so stamps keep increasing as a live camera's do.
                sec = struct.unpack_from("<i", data, 4)[0]
                last_sec = max(last_sec, sec)
                struct.pack_into("<i", data, 4, sec + shift_s)
                session.put(key, bytes(data), attachment=attachment)
                published += 1
        if not args.loop:
            break
        shift_s += last_sec + 2
    print(json.dumps({"published": published}), file=sys.stderr, flush=True)
    # Give the edge's last outputs time to arrive.
    time.sleep(1.0 if args.listen_machine else 0.0)
    for s in subscribers:
        s.undeclare()
    session.close()


if __name__ == "__main__":
    main()
