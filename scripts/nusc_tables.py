"""Shared helpers of the standard-library scripts that read a nuScenes-format dataset
(scripts/cell_positions.py, scripts/blind_baseline.py): table loading with an error naming the
file, the LIDAR_TOP key-frame ego pose of every sample, the yaw of a quaternion."""
import json
import math
import sys


def load_table(vdir, name):
    """VDIR/NAME.json, or exit with a message naming the file."""
    path = f"{vdir}/{name}.json"
    try:
        with open(path) as f:
            return json.load(f)
    except (OSError, ValueError) as e:
        sys.exit(f"{path}: {e}")


def key_frame_poses(vdir):
    """sample token -> the ego pose record of the sample's LIDAR_TOP key frame."""
    ego = {e["token"]: e for e in load_table(vdir, "ego_pose")}
    return {sd["sample_token"]: ego[sd["ego_pose_token"]] for sd in load_table(vdir, "sample_data") if sd["is_key_frame"] and "LIDAR_TOP" in sd["filename"]}


def yaw_of(q):
    """Rotation about z of a unit quaternion [w, x, y, z]."""
    w, x, y, z = q
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
