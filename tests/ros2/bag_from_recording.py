#!/usr/bin/env python3
"""Writes a loggrip recording directory as a ROS 2 bag (MCAP, CDR), the way the ZED ROS 2
wrapper publishes a camera, so the edge's `--source mcap:FILE` can be checked against the
recording it came from. The CDR comes from the independent `mcap-ros2-support` package.

    python3 tests/ros2/bag_from_recording.py RECORDING_DIR OUT.mcap

Topics (the ZED wrapper's defaults):
- /zed/zed_node/rgb/image_rect_color       sensor_msgs/msg/Image, bgra8 (as the ZED publishes)
- /zed/zed_node/depth/depth_registered     sensor_msgs/msg/Image, 32FC1 metres
- /zed/zed_node/rgb/camera_info            sensor_msgs/msg/CameraInfo, once a frame
- /zed/zed_node/pose                       geometry_msgs/msg/PoseStamped, the camera's body frame
                                           (REP 103: x forward, y left, z up) in the map frame

The recording's poses are optical-frame poses (x right, y down, z forward); they are turned into
body-frame poses here, and the edge turns them back. The truth files (mask.txt and its masks,
truth_poses.txt, logs.json) are copied into OUT.truth/ beside the bag, where the edge finds
them for `eval`. Needs numpy, pillow, mcap, mcap-ros2-support (pinned in requirements.txt).
"""

import argparse
import json
import pathlib
import shutil

import numpy as np
from mcap_ros2.writer import Writer
from PIL import Image

SEP = "=" * 80 + "\n"
HEADER = "MSG: std_msgs/Header\nbuiltin_interfaces/Time stamp\nstring frame_id\n"
TIME = "MSG: builtin_interfaces/Time\nint32 sec\nuint32 nanosec\n"
IMAGE = (
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\n"
    "uint32 step\nuint8[] data\n" + SEP + HEADER + SEP + TIME
)
CAMERA_INFO = (
    "std_msgs/Header header\nuint32 height\nuint32 width\nstring distortion_model\nfloat64[] d\n"
    "float64[9] k\nfloat64[9] r\nfloat64[12] p\nuint32 binning_x\nuint32 binning_y\n"
    "sensor_msgs/RegionOfInterest roi\n" + SEP + HEADER + SEP + TIME + SEP
    + "MSG: sensor_msgs/RegionOfInterest\nuint32 x_offset\nuint32 y_offset\nuint32 height\n"
    "uint32 width\nbool do_rectify\n"
)
POSE_STAMPED = (
    "std_msgs/Header header\ngeometry_msgs/Pose pose\n" + SEP + HEADER + SEP + TIME + SEP
    + "MSG: geometry_msgs/Pose\ngeometry_msgs/Point position\ngeometry_msgs/Quaternion orientation\n"
    + SEP + "MSG: geometry_msgs/Point\nfloat64 x\nfloat64 y\nfloat64 z\n" + SEP
    + "MSG: geometry_msgs/Quaternion\nfloat64 x\nfloat64 y\nfloat64 z\nfloat64 w\n"
)

# Columns: the optical frame's x, y, z axes in the body frame.
BODY_FROM_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def entries(path):
    out = []
    for line in path.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            out.append(line.split())
    return out


def quat_to_matrix(x, y, z, w):
    n = np.sqrt(x * x + y * y + z * z + w * w)
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def matrix_to_quat(m):
    t = np.trace(m)
    if t > 0:
        s = np.sqrt(t + 1.0) * 2
        return ((m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s, 0.25 * s)
    i = int(np.argmax(np.diag(m)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k]) * 2
    q = [0.0, 0.0, 0.0, 0.0]
    q[i] = 0.25 * s
    q[j] = (m[j, i] + m[i, j]) / s
    q[k] = (m[k, i] + m[i, k]) / s
    q[3] = (m[k, j] - m[j, k]) / s
    return tuple(q)


def header(stamp_s, frame_id):
    ns = round(stamp_s * 1e9)
    return {"stamp": {"sec": ns // 1_000_000_000, "nanosec": ns % 1_000_000_000}, "frame_id": frame_id}, ns


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("recording", type=pathlib.Path)
    ap.add_argument("out", type=pathlib.Path)
    args = ap.parse_args()
    rec = args.recording
    camera = json.loads((rec / "camera.json").read_text())
    w, h = camera["width"], camera["height"]
    scale = float(camera["depth_scale"])
    rgb = entries(rec / "rgb.txt")
    depth = {float(t): f for t, f in entries(rec / "depth.txt")}
    poses = {float(e[0]): [float(v) for v in e[1:]] for e in entries(rec / "groundtruth.txt")}
    with open(args.out, "wb") as f:
        writer = Writer(f)
        s_image = writer.register_msgdef("sensor_msgs/msg/Image", IMAGE)
        s_info = writer.register_msgdef("sensor_msgs/msg/CameraInfo", CAMERA_INFO)
        s_pose = writer.register_msgdef("geometry_msgs/msg/PoseStamped", POSE_STAMPED)
        k = [camera["fx"], 0.0, camera["cx"], 0.0, camera["fy"], camera["cy"], 0.0, 0.0, 1.0]
        p = [camera["fx"], 0.0, camera["cx"], 0.0, 0.0, camera["fy"], camera["cy"], 0.0, 0.0, 0.0, 1.0, 0.0]
        for n, (stamp, rgb_file) in enumerate(rgb):
            t = float(stamp)
            hdr, ns = header(t, "zed_left_camera_frame_optical")
            info = {
                "header": hdr, "height": h, "width": w, "distortion_model": "plumb_bob",
                "d": [0.0] * 5, "k": k, "r": [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0], "p": p,
                "binning_x": 0, "binning_y": 0,
                "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
            }
            writer.write_message("/zed/zed_node/rgb/camera_info", s_info, info, ns, ns, n)
            colour = np.asarray(Image.open(rec / rgb_file).convert("RGB"), dtype=np.uint8)
            bgra = np.concatenate([colour[:, :, ::-1], np.full((h, w, 1), 255, np.uint8)], axis=2)
            image = {
                "header": hdr, "height": h, "width": w, "encoding": "bgra8", "is_bigendian": 0,
                "step": 4 * w, "data": bgra.tobytes(),
            }
            writer.write_message("/zed/zed_node/rgb/image_rect_color", s_image, image, ns, ns, n)
            raw = np.asarray(Image.open(rec / depth[t]), dtype=np.float64)
            metres = np.where(raw > 0, raw / scale, np.nan).astype("<f4")
            dimg = {
                "header": hdr, "height": h, "width": w, "encoding": "32FC1", "is_bigendian": 0,
                "step": 4 * w, "data": metres.tobytes(),
            }
            writer.write_message("/zed/zed_node/depth/depth_registered", s_image, dimg, ns, ns, n)
            tx, ty, tz, qx, qy, qz, qw = poses[t]
            map_from_body = quat_to_matrix(qx, qy, qz, qw) @ BODY_FROM_OPTICAL.T
            bx, by, bz, bw = matrix_to_quat(map_from_body)
            phdr, _ = header(t, "map")
            pose = {
                "header": phdr,
                "pose": {
                    "position": {"x": tx, "y": ty, "z": tz},
                    "orientation": {"x": bx, "y": by, "z": bz, "w": bw},
                },
            }
            writer.write_message("/zed/zed_node/pose", s_pose, pose, ns, ns, n)
        writer.finish()
    truth = args.out.with_suffix(".truth")
    if truth.exists():
        shutil.rmtree(truth)
    truth.mkdir()
    for name in ["mask.txt", "truth_poses.txt", "logs.json"]:
        if (rec / name).exists():
            shutil.copy(rec / name, truth / name)
    if (rec / "mask").is_dir():
        shutil.copytree(rec / "mask", truth / "mask")
    print(f"{args.out}: {len(rgb)} frames; truth in {truth}")


if __name__ == "__main__":
    main()
