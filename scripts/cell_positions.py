#!/usr/bin/env python3
"""Where a run's predicted centres lie inside their BEV cell (docs/results.md, ninth session).

For the boxes of RUN/results_nusc.json of the given classes with a score of at least
--min-score, the centre in the ego frame of the sample's LIDAR_TOP key frame (x forward, y left,
as the BEV grid), its position inside its cell of a grid over [-51.2, 51.2) m with --cell metre
cells (0 = the cell's lower edge, 1 = its upper edge), as a 10-bin histogram per axis. A head
whose offset branch has learned nothing puts every box at the cell's centre (bins 4 and 5);
ground-truth centres are spread evenly (--gt prints theirs for comparison).

Standard library only:

    python3 scripts/cell_positions.py RUN DATAROOT [--cell 2.048] [--classes car,barrier] [--min-score 0.2] [--gt]
"""
import argparse
import collections
import json
import math
import sys

from nusc_tables import key_frame_poses, load_table, yaw_of


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("dataroot")
    ap.add_argument("--version", default="v1.0-synth")
    ap.add_argument("--cell", type=float, default=2.048, help="BEV cell size in metres (bev_h 50 over 102.4 m: 2.048)")
    ap.add_argument("--x-min", type=float, default=-51.2)
    ap.add_argument("--classes", default="car,barrier")
    ap.add_argument("--min-score", type=float, default=0.2)
    ap.add_argument("--gt", action="store_true", help="also the ground-truth centres of the evaluated samples")
    a = ap.parse_args()
    if a.cell <= 0:
        sys.exit(f"--cell {a.cell} must be positive")
    vdir = f"{a.dataroot}/{a.version}"

    def table(name):
        return load_table(vdir, name)

    pose = key_frame_poses(vdir)
    results_path = f"{a.run}/results_nusc.json"
    try:
        with open(results_path) as f:
            results = json.load(f)["results"]
    except (OSError, ValueError, KeyError) as e:
        sys.exit(f"{results_path}: {e}")
    classes = a.classes.split(",")

    def in_cell(sample, xyz):
        p = pose.get(sample)
        if p is None:
            sys.exit(f"{results_path}: sample {sample} has no LIDAR_TOP key frame in {vdir}")
        yaw = yaw_of(p["rotation"])
        c, s = math.cos(yaw), math.sin(yaw)
        gx, gy = xyz[0] - p["translation"][0], xyz[1] - p["translation"][1]
        ex, ey = c * gx + s * gy, -s * gx + c * gy
        return [((v - a.x_min) / a.cell) % 1.0 for v in (ex, ey)]

    def show(label, fracs):
        n = len(fracs)
        if n == 0:
            print(f"{label}: no boxes")
            return
        for axis, name in ((0, "x"), (1, "y")):
            h = collections.Counter(min(int(f[axis] * 10), 9) for f in fracs)
            print(f"{label:28s} {name}  n {n:6d}  " + " ".join(f"{h[k] / n:.2f}" for k in range(10)))

    for cls in classes:
        fr = [in_cell(s, d["translation"]) for s, dets in results.items() for d in dets if d["detection_name"] == cls and d["detection_score"] >= a.min_score]
        show(f"{cls} (score >= {a.min_score})", fr)
    if a.gt:
        cat = {c["token"]: c["name"] for c in table("category")}
        inst = {i["token"]: cat[i["category_token"]] for i in table("instance")}
        prefix = {"car": "vehicle.car", "barrier": "movable_object.barrier", "traffic_cone": "movable_object.trafficcone", "pedestrian": "human.pedestrian", "truck": "vehicle.truck"}
        for cls in classes:
            want = prefix.get(cls, cls)
            fr = [in_cell(x["sample_token"], x["translation"]) for x in table("sample_annotation") if x["sample_token"] in results and inst[x["instance_token"]].startswith(want)]
            show(f"{cls} (ground truth)", fr)


if __name__ == "__main__":
    main()
