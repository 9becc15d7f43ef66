#!/usr/bin/env python3
"""An image-blind detector: what "a trivial score" is on a dataset (docs/results.md, tenth session).

The detector never looks at the images. From the training split of TRAIN_ROOT it counts, per
detection class, how often a ground-truth centre falls in each cell of a BEV grid in the ego
frame (x forward, y left, over [-range, range) m with --cell metre cells), with the mean size,
height and most common ego-frame heading (8 bins) and attribute of the class in that cell. For
every sample of the evaluated split of EVAL_ROOT it then emits, per class, the --per-class
most frequent cells as boxes (score = the expected number of centres of the class in that cell
per sample, velocity 0), placed with the sample's LIDAR_TOP key-frame ego pose. This is the
best a detector can do from where objects usually are, with no evidence from the sample: a
trained detector's mAP is non-trivial to the extent it exceeds this one's on the same split.

Standard library only; writes a nuScenes results JSON for `bevcon eval --results` (or the devkit):

    python3 scripts/blind_baseline.py TRAIN_ROOT EVAL_ROOT OUT.json [--train-split synth_train]
        [--split synth_val] [--version v1.0-synth] [--cell 2.048] [--per-class 50]
    bevcon eval --results OUT.json --dataroot EVAL_ROOT --version v1.0-synth --split synth_val --out DIR
"""
import argparse
import collections
import json
import math
import sys

from nusc_tables import key_frame_poses, load_table, yaw_of

# The devkit's category -> detection-class mapping (nuscenes.eval.detection.utils.category_to_detection_name).
DETECTION_NAME = {
    "movable_object.barrier": "barrier",
    "vehicle.bicycle": "bicycle",
    "vehicle.bus.bendy": "bus",
    "vehicle.bus.rigid": "bus",
    "vehicle.car": "car",
    "vehicle.construction": "construction_vehicle",
    "vehicle.motorcycle": "motorcycle",
    "human.pedestrian.adult": "pedestrian",
    "human.pedestrian.child": "pedestrian",
    "human.pedestrian.construction_worker": "pedestrian",
    "human.pedestrian.police_officer": "pedestrian",
    "movable_object.trafficcone": "traffic_cone",
    "vehicle.trailer": "trailer",
    "vehicle.truck": "truck",
}

# The devkit's class order (DETECTION_NAMES of nuscenes.eval.detection.constants).
CLASSES = ["car", "truck", "bus", "trailer", "construction_vehicle", "pedestrian", "motorcycle", "bicycle", "traffic_cone", "barrier"]


def qmul(a, b):
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return [
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    ]


def rot(q):
    """Rotation matrix (rows) of a unit quaternion [w, x, y, z]."""
    w, x, y, z = q
    return [
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ]


class Tables:
    def __init__(self, root, version):
        self.vdir = f"{root}/{version}"
        self.pose = key_frame_poses(self.vdir)
        scene_name = {s["token"]: s["name"] for s in self.load("scene")}
        self.scene_of = {s["token"]: scene_name[s["scene_token"]] for s in self.load("sample")}
        splits = self.load("splits")
        if not isinstance(splits, dict):
            sys.exit(f"{self.vdir}/splits.json: expected an object of split name -> scene names")
        self.splits = splits

    def load(self, name):
        return load_table(self.vdir, name)

    def samples(self, split):
        if split not in self.splits:
            sys.exit(f"{self.vdir}/splits.json: no split {split!r} (has {sorted(self.splits)})")
        scenes = set(self.splits[split])
        return [s for s, sc in self.scene_of.items() if sc in scenes]

    def ego_pose(self, sample):
        p = self.pose.get(sample)
        if p is None:
            sys.exit(f"{self.vdir}: sample {sample} has no LIDAR_TOP key frame")
        return p


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("train_root")
    ap.add_argument("eval_root")
    ap.add_argument("out")
    ap.add_argument("--version", default="v1.0-synth")
    ap.add_argument("--train-split", default="synth_train")
    ap.add_argument("--split", default="synth_val")
    ap.add_argument("--cell", type=float, default=2.048, help="grid cell in metres (the main job's BEV cell)")
    ap.add_argument("--range", type=float, default=51.2, help="half-width of the grid in metres")
    ap.add_argument("--per-class", type=int, default=50, help="boxes per class and sample (10 classes x 50 = the devkit's 500)")
    a = ap.parse_args()
    if a.cell <= 0 or a.range <= 0 or not 1 <= a.per_class <= 50:
        sys.exit("--cell and --range must be positive and --per-class in 1..=50 (at most 500 boxes per sample)")
    n_cells = int(math.ceil(2 * a.range / a.cell))

    train = Tables(a.train_root, a.version)
    train_samples = set(train.samples(a.train_split))
    if not train_samples:
        sys.exit(f"{train.vdir}: split {a.train_split!r} has no samples")
    cat = {c["token"]: c["name"] for c in train.load("category")}
    inst = {i["token"]: cat[i["category_token"]] for i in train.load("instance")}
    attr = {t["token"]: t["name"] for t in train.load("attribute")}

    # per (class, cell): count, sum of size (w, l, h), sum of z, heading-bin and attribute counters
    stats = {}
    for x in train.load("sample_annotation"):
        if x["sample_token"] not in train_samples:
            continue
        name = DETECTION_NAME.get(inst[x["instance_token"]])
        if name is None:
            continue
        p = train.ego_pose(x["sample_token"])
        r = rot(p["rotation"])
        d = [x["translation"][k] - p["translation"][k] for k in range(3)]
        e = [sum(r[k][i] * d[k] for k in range(3)) for i in range(3)]  # R^T d
        i, j = int(math.floor((e[0] + a.range) / a.cell)), int(math.floor((e[1] + a.range) / a.cell))
        if not (0 <= i < n_cells and 0 <= j < n_cells):
            continue
        s = stats.setdefault((name, i, j), {"n": 0, "size": [0.0, 0.0, 0.0], "z": 0.0, "yaw": collections.Counter(), "attr": collections.Counter()})
        s["n"] += 1
        s["size"] = [s["size"][k] + x["size"][k] for k in range(3)]
        s["z"] += e[2]
        yaw = yaw_of(x["rotation"]) - yaw_of(p["rotation"])
        s["yaw"][int(math.floor((yaw % (2 * math.pi)) / (math.pi / 4))) % 8] += 1
        names = [attr[t] for t in x["attribute_tokens"]]
        s["attr"][names[0] if names else ""] += 1

    per_class = collections.defaultdict(list)
    for (name, i, j), s in stats.items():
        n = s["n"]
        per_class[name].append(
            {
                "xyz": [(i + 0.5) * a.cell - a.range, (j + 0.5) * a.cell - a.range, s["z"] / n],
                "size": [v / n for v in s["size"]],
                "yaw": (s["yaw"].most_common(1)[0][0] + 0.5) * math.pi / 4,
                "attr": s["attr"].most_common(1)[0][0],
                "score": n / len(train_samples),
            }
        )
    prior = {name: sorted(c, key=lambda b: -b["score"])[: a.per_class] for name, c in per_class.items()}
    # the class mean sizes over the whole grid, in the devkit's class order (a `center_head.size_prior`)
    sizes = []
    for name in CLASSES:
        cells = [s for (n, _, _), s in stats.items() if n == name]
        total = sum(s["n"] for s in cells)
        sizes.append([round(sum(s["size"][k] for s in cells) / total, 2) if total else 1.0 for k in range(3)])
    print(f"class mean sizes [w, l, h] of {a.train_split!r} (devkit class order): {json.dumps(sizes)}")

    ev = Tables(a.eval_root, a.version)
    results = {}
    for sample in ev.samples(a.split):
        p = ev.ego_pose(sample)
        r = rot(p["rotation"])
        boxes = []
        for name, cands in sorted(prior.items()):
            for b in cands:
                g = [sum(r[i][k] * b["xyz"][k] for k in range(3)) + p["translation"][i] for i in range(3)]
                h = b["yaw"] / 2
                q = qmul(p["rotation"], [math.cos(h), 0.0, 0.0, math.sin(h)])
                boxes.append(
                    {
                        "sample_token": sample,
                        "translation": g,
                        "size": b["size"],
                        "rotation": q,
                        "velocity": [0.0, 0.0],
                        "detection_name": name,
                        "detection_score": b["score"],
                        "attribute_name": b["attr"],
                    }
                )
        results[sample] = boxes
    meta = {"use_camera": False, "use_lidar": False, "use_radar": False, "use_map": False, "use_external": False}
    with open(a.out, "w") as f:
        json.dump({"meta": meta, "results": results}, f)
    n = sum(len(v) for v in results.values())
    print(f"{a.out}: {n} boxes for {len(results)} samples of {a.split!r} from the {len(train_samples)} samples of {a.train_split!r}; classes {sorted(prior)}")


if __name__ == "__main__":
    main()
