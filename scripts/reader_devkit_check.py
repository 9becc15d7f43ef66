#!/usr/bin/env python3
"""Reader parity with the official nuScenes devkit.

For every annotation of a dataset, compares what bevcon's reader computes with what the devkit
computes on the same files:
  * velocity: `NuScenes.box_velocity` (bit-exact: no tolerance),
  * per camera, the devkit's `box_in_image(..., BoxVisibility.ANY)`,
  * per camera, the devkit's 2D re-projection (corners in front, convex hull clipped to the
    canvas, bounds; as in its export_2d_annotations_as_json script, with the real image size).
bevcon's side comes from `bevcon data dump-annotations`.

Usage:
  python scripts/reader_devkit_check.py --python PY --bevcon BIN                # a TinyWorld
  python scripts/reader_devkit_check.py --bevcon BIN --dataroot D --version V   # any dataset
Run it with the devkit's python (the venv of scripts/test.sh). Exit status 1 on any mismatch.
"""
import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.geometry_utils import BoxVisibility, box_in_image, view_points
from pyquaternion import Quaternion
from shapely.geometry import MultiPoint
from shapely.geometry import box as shapely_box


def devkit_box_2d(box, K, width, height):
    corners = box.corners()
    corners = corners[:, corners[2] > 0]
    if corners.shape[1] == 0:
        return None
    pts = view_points(corners, K, True).T[:, :2]
    hull = MultiPoint([tuple(p) for p in pts]).convex_hull
    canvas = shapely_box(0, 0, width, height)
    if not hull.intersects(canvas):
        return None
    return list(hull.intersection(canvas).bounds)


def compare(dataroot, version, dump_path):
    nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
    with open(dump_path) as f:
        dump = json.load(f)
    mismatches, boxes_2d, checked = 0, 0, 0
    for a in dump["annotations"]:
        ours_v = np.array([np.nan if x is None else x for x in a["velocity"]])
        ref_v = nusc.box_velocity(a["token"])
        if not np.array_equal(ours_v, ref_v, equal_nan=True):
            mismatches += 1
            print(f"velocity {a['token']}: devkit {ref_v} bevcon {ours_v}")
        sample = nusc.get("sample", a["sample_token"])
        for cam, rec in a["cameras"].items():
            sd = nusc.get("sample_data", sample["data"][cam])
            cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            pose = nusc.get("ego_pose", sd["ego_pose_token"])
            box = nusc.get_box(a["token"])
            box.translate(-np.array(pose["translation"]))
            box.rotate(Quaternion(pose["rotation"]).inverse)
            box.translate(-np.array(cs["translation"]))
            box.rotate(Quaternion(cs["rotation"]).inverse)
            K = np.array(cs["camera_intrinsic"])
            checked += 1
            ref_in = bool(box_in_image(box, K, (sd["width"], sd["height"]), vis_level=BoxVisibility.ANY))
            if ref_in != rec["in_image"]:
                mismatches += 1
                print(f"in_image {a['token']} {cam}: devkit {ref_in} bevcon {rec['in_image']}")
            ref_2d = devkit_box_2d(box, K, sd["width"], sd["height"])
            ours_2d = rec["box_2d"]
            if (ref_2d is None) != (ours_2d is None) or (
                ref_2d is not None and not np.allclose(ref_2d, ours_2d, rtol=0, atol=1e-6)
            ):
                mismatches += 1
                print(f"box_2d {a['token']} {cam}: devkit {ref_2d} bevcon {ours_2d}")
            boxes_2d += ref_2d is not None
    print(f"reader vs devkit: {len(dump['annotations'])} annotations, {checked} (annotation, camera) "
          f"pairs, {boxes_2d} 2D boxes, {mismatches} mismatches")
    return mismatches == 0


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bevcon", required=True, help="path to the bevcon binary")
    ap.add_argument("--python", help="unused; accepted for symmetry with the other scripts")
    ap.add_argument("--dataroot")
    ap.add_argument("--version", default="v1.0-tiny")
    ap.add_argument("--write-tiny", help="the built write_tiny example (cargo test builds it at "
                    "target/debug/examples/write_tiny); default: cargo run it")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        dataroot = args.dataroot
        if dataroot is None:
            dataroot = os.path.join(tmp, "tiny")
            if args.write_tiny:
                cmd = [args.write_tiny, dataroot, args.version]
            else:
                cmd = ["cargo", "run", "-q", "-p", "bevcon-data", "--example", "write_tiny", "--",
                       dataroot, args.version]
            subprocess.run(cmd, check=True)
        dump = os.path.join(tmp, "dump.json")
        subprocess.run([args.bevcon, "data", "dump-annotations", "--dataroot", dataroot,
                        "--version", args.version, "--out", dump], check=True)
        ok = compare(dataroot, args.version, dump)
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
