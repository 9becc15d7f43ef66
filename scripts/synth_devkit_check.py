#!/usr/bin/env python3
"""Checks a dataset written by `bevcon data synth` with the official nuScenes devkit.

    python3 scripts/synth_devkit_check.py --dataroot DIR [--version v1.0-synth]
        [--dump annotations.json] [--python PY] [--venv .venv-devkit] [--render-dir docs/images]

Checks (exit status 1 on any mismatch):
  * the devkit loads every table (NuScenes(...)), every sample has a LIDAR_TOP key frame, every
    sensor file exists;
  * the custom splits synth_train / synth_val (splits.json) are disjoint, cover every scene and
    load through the devkit's own custom-split GT loader (load_gt_of_sample_tokens with DetectionBox: category mapping,
    one attribute at most per box);
  * velocity: the devkit's box_velocity equals the dump's for every annotation;
  * projection: for every sample and camera, the devkit's "box in image" set
    (get_sample_data, BoxVisibility.ANY) equals the dump's in_image flags, and the devkit's 2D
    box (export_2d_annotations_as_json.post_process_coords, with the image's real size) equals
    the dump's box_2d;
  * num_lidar_pts equals the devkit's points_in_box count on the written LIDAR_TOP cloud;
  * with --eval, the devkit's DetectionEval runs on synth_val with the ground truth (boxes
    with points) as predictions, and every class with ground truth must get AP 1;
  * with --render-dir, render_sample_data draws CAM_FRONT and LIDAR_TOP of the first sample with
    their boxes (synth_devkit_cam_front.png, synth_devkit_lidar_top.png).

The dump is `bevcon data dump-annotations --dataroot D --version V --out F.json` (or the
generator's own values: `bevcon data synth ... --dump-annotations F.json`). Without --dump only
the devkit-internal checks run.

Python: the script re-executes itself with --python, or with VENV/bin/python when the current
interpreter has no nuscenes-devkit; with --venv and no such venv it creates one
(python3 -m venv VENV && VENV/bin/pip install nuscenes-devkit "opencv-python-headless<4.12").
"""
import argparse
import json
import math
import os
import subprocess
import sys
import time


def ensure_python(args):
    if args.python and os.path.realpath(args.python) != os.path.realpath(sys.executable):
        os.execv(args.python, [args.python] + sys.argv)
    try:
        import nuscenes  # noqa: F401
        return
    except ImportError:
        pass
    venv = args.venv
    py = os.path.join(venv, "bin", "python")
    if not os.path.exists(py):
        print(f"creating {venv} with nuscenes-devkit ...", flush=True)
        subprocess.check_call([sys.executable, "-m", "venv", venv])
        subprocess.check_call([os.path.join(venv, "bin", "pip"), "install", "-q", "nuscenes-devkit",
                               "opencv-python-headless<4.12"])
    os.execv(py, [py] + sys.argv)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataroot", required=True)
    ap.add_argument("--version", default="v1.0-synth")
    ap.add_argument("--dump", help="annotation dump JSON (velocity, per-camera in_image / box_2d)")
    ap.add_argument("--python", help="python interpreter with nuscenes-devkit")
    ap.add_argument("--venv", default=".venv-devkit", help="venv to use / create when nuscenes is missing")
    ap.add_argument("--render-dir", help="write devkit renders of the first sample here")
    ap.add_argument("--tol", type=float, default=1e-6)
    ap.add_argument("--eval", action="store_true",
                    help="also run the devkit's DetectionEval on synth_val with the ground truth as predictions "
                         "(every class with boxes must get AP 1)")
    args = ap.parse_args()
    ensure_python(args)

    import numpy as np
    from pyquaternion import Quaternion
    from nuscenes.nuscenes import NuScenes
    from nuscenes.utils.data_classes import LidarPointCloud
    from nuscenes.utils.geometry_utils import BoxVisibility, points_in_box, view_points
    from nuscenes.scripts.export_2d_annotations_as_json import post_process_coords
    from nuscenes.eval.common.loaders import get_samples_of_custom_split, load_gt_of_sample_tokens
    from nuscenes.eval.detection.data_classes import DetectionBox

    t0 = time.time()
    problems = []

    def problem(msg):
        if len(problems) < 50:
            print("MISMATCH:", msg, flush=True)
        problems.append(msg)

    nusc = NuScenes(version=args.version, dataroot=args.dataroot, verbose=False)
    print(f"loaded {args.version}: {len(nusc.scene)} scenes, {len(nusc.sample)} samples, "
          f"{len(nusc.sample_annotation)} annotations ({time.time() - t0:.1f} s)", flush=True)
    cams = [s["channel"] for s in nusc.sensor if s["modality"] == "camera"]

    # Structure: key frames and files.
    for s in nusc.sample:
        if "LIDAR_TOP" not in s["data"]:
            problem(f"sample {s['token']} has no LIDAR_TOP key frame")
        for ch in cams:
            if ch not in s["data"]:
                problem(f"sample {s['token']} has no {ch} key frame")
    for sd in nusc.sample_data:
        if not os.path.exists(os.path.join(nusc.dataroot, sd["filename"])):
            problem(f"missing file {sd['filename']}")
    for m in nusc.map:
        if not os.path.exists(os.path.join(nusc.dataroot, m["filename"])):
            problem(f"missing map {m['filename']}")

    # Splits.
    with open(os.path.join(args.dataroot, args.version, "splits.json")) as f:
        splits = json.load(f)
    names = {s["name"] for s in nusc.scene}
    tr, va = set(splits.get("synth_train", [])), set(splits.get("synth_val", []))
    if tr & va:
        problem(f"splits overlap: {sorted(tr & va)}")
    if (tr | va) != names:
        problem(f"splits do not cover the scenes: {sorted(names - (tr | va))}")
    n_gt = 0
    for split in ("synth_train", "synth_val"):
        if splits.get(split):
            tokens = get_samples_of_custom_split(split_name=split, nusc=nusc)
            gt = load_gt_of_sample_tokens(nusc, tokens, DetectionBox, verbose=False)
            n_gt += sum(len(gt[t]) for t in gt.sample_tokens)
    print(f"splits: {len(tr)} train / {len(va)} val scenes; the devkit's custom-split GT loader read {n_gt} detection boxes", flush=True)

    # Velocity and projection against the dump.
    dump = None
    if args.dump:
        with open(args.dump) as f:
            raw = json.load(f)
        rows = raw["annotations"] if isinstance(raw, dict) else raw
        dump = {d["token"]: d for d in rows}
        if set(dump) != {a["token"] for a in nusc.sample_annotation}:
            problem("the dump's annotation tokens differ from sample_annotation.json")
        n_vel = 0
        for a in nusc.sample_annotation:
            d = dump.get(a["token"])
            if d is None:
                continue
            v = nusc.box_velocity(a["token"])
            for x, y in zip(v, d["velocity"]):
                if (y is None) != bool(np.isnan(x)) or (y is not None and abs(x - y) > args.tol * max(1.0, abs(x))):
                    problem(f"velocity of {a['token']}: devkit {list(v)} dump {d['velocity']}")
                    break
            n_vel += 1
        print(f"velocity: {n_vel} annotations compared", flush=True)
        n_in, n_2d = 0, 0
        for s in nusc.sample:
            for ch in cams:
                sd_token = s["data"][ch]
                sd = nusc.get("sample_data", sd_token)
                _, boxes, _ = nusc.get_sample_data(sd_token, box_vis_level=BoxVisibility.ANY)
                devkit_in = {b.token for b in boxes}
                cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
                pose = nusc.get("ego_pose", sd["ego_pose_token"])
                K = np.array(cs["camera_intrinsic"])
                for at in s["anns"]:
                    d = dump.get(at)
                    if d is None:
                        continue
                    c = d["cameras"][ch]
                    if c["in_image"] != (at in devkit_in):
                        problem(f"in_image of {at} in {ch}: devkit {at in devkit_in} dump {c['in_image']}")
                    n_in += 1
                    box = nusc.get_box(at)
                    box.translate(-np.array(pose["translation"]))
                    box.rotate(Quaternion(pose["rotation"]).inverse)
                    box.translate(-np.array(cs["translation"]))
                    box.rotate(Quaternion(cs["rotation"]).inverse)
                    corners = box.corners()
                    front = np.argwhere(corners[2, :] > 0).flatten()
                    b2 = None
                    if len(front) > 0:
                        pts = view_points(corners[:, front], K, True).T[:, :2].tolist()
                        b2 = post_process_coords(pts, imsize=(sd["width"], sd["height"]))
                    ours = c["box_2d"]
                    if (b2 is None) != (ours is None):
                        problem(f"box_2d of {at} in {ch}: devkit {b2} dump {ours}")
                    elif b2 is not None and max(abs(x - y) for x, y in zip(b2, ours)) > 1e-6 * max(1.0, sd["width"]):
                        problem(f"box_2d of {at} in {ch}: devkit {b2} dump {ours}")
                    n_2d += 1
        print(f"projection: {n_in} (annotation, camera) pairs, in_image and box_2d compared", flush=True)

    # num_lidar_pts against the written clouds.
    n_pts, n_zero, n_ann = 0, 0, 0
    for s in nusc.sample:
        sd_token = s["data"]["LIDAR_TOP"]
        path = os.path.join(nusc.dataroot, nusc.get("sample_data", sd_token)["filename"])
        if not os.path.exists(path):
            continue
        pc = LidarPointCloud.from_file(path)
        n_pts += pc.points.shape[1]
        _, boxes, _ = nusc.get_sample_data(sd_token, box_vis_level=BoxVisibility.ANY)
        by_token = {b.token: b for b in boxes}
        for at in s["anns"]:
            a = nusc.get("sample_annotation", at)
            b = by_token.get(at)
            if b is None:
                # Outside the lidar "image" test; count in the sensor frame directly.
                sd = nusc.get("sample_data", sd_token)
                cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
                pose = nusc.get("ego_pose", sd["ego_pose_token"])
                b = nusc.get_box(at)
                b.translate(-np.array(pose["translation"]))
                b.rotate(Quaternion(pose["rotation"]).inverse)
                b.translate(-np.array(cs["translation"]))
                b.rotate(Quaternion(cs["rotation"]).inverse)
            count = int(points_in_box(b, pc.points[:3, :]).sum())
            n_ann += 1
            n_zero += count == 0
            if count != a["num_lidar_pts"]:
                problem(f"num_lidar_pts of {at}: devkit points_in_box {count}, table {a['num_lidar_pts']}")
    if n_ann:
        print(f"lidar: {n_pts} points in {len(nusc.sample)} clouds; {n_ann} boxes compared, "
              f"{100.0 * n_zero / n_ann:.1f}% with zero points", flush=True)

    if args.eval and splits.get("synth_val"):
        import tempfile
        from nuscenes.eval.detection.config import config_factory
        from nuscenes.eval.detection.evaluate import DetectionEval
        from nuscenes.eval.detection.utils import category_to_detection_name
        results = {}
        for tok in get_samples_of_custom_split(split_name="synth_val", nusc=nusc):
            boxes = []
            for at in nusc.get("sample", tok)["anns"]:
                a = nusc.get("sample_annotation", at)
                name = category_to_detection_name(a["category_name"])
                # The devkit drops GT boxes without points but keeps predictions: leave them out.
                if name is None or a["num_lidar_pts"] + a["num_radar_pts"] == 0:
                    continue
                attr = nusc.get("attribute", a["attribute_tokens"][0])["name"] if a["attribute_tokens"] else ""
                v = nusc.box_velocity(at)[:2]
                boxes.append({"sample_token": tok, "translation": a["translation"], "size": a["size"],
                              "rotation": a["rotation"], "velocity": [float(x) for x in v],
                              "detection_name": name, "detection_score": 1.0, "attribute_name": attr})
            results[tok] = boxes
        with tempfile.TemporaryDirectory() as td:
            rp = os.path.join(td, "results.json")
            with open(rp, "w") as f:
                json.dump({"meta": {"use_camera": True, "use_lidar": False, "use_radar": False,
                                    "use_map": False, "use_external": False}, "results": results}, f)
            ev = DetectionEval(nusc, config_factory("detection_cvpr_2019"), rp, "synth_val", td, verbose=False)
            metrics, _ = ev.evaluate()
        aps_by_class = metrics.serialize()["label_aps"]
        npos = {c: 0 for c in aps_by_class}
        for tok in ev.gt_boxes.sample_tokens:
            for b in ev.gt_boxes[tok]:
                npos[b.detection_name] += 1
        for c, aps in aps_by_class.items():
            if npos[c] > 0 and min(aps.values()) < 1.0 - 1e-9:
                problem(f"eval: class {c} with {npos[c]} GT boxes has AP {aps} for perfect predictions")
        print(f"eval (GT as predictions, synth_val): mAP {metrics.mean_ap:.4f}, NDS {metrics.nd_score:.4f}; "
              f"classes with GT: {sorted(c for c in npos if npos[c])}", flush=True)

    if args.render_dir:
        import matplotlib
        matplotlib.use("Agg")
        os.makedirs(args.render_dir, exist_ok=True)
        s = nusc.sample[min(len(nusc.sample) - 1, 2)]
        nusc.render_sample_data(s["data"]["CAM_FRONT"], out_path=os.path.join(args.render_dir, "synth_devkit_cam_front.png"), verbose=False)
        nusc.render_sample_data(s["data"]["LIDAR_TOP"], axes_limit=50, out_path=os.path.join(args.render_dir, "synth_devkit_lidar_top.png"), verbose=False)
        print(f"renders written to {args.render_dir}", flush=True)

    dt = time.time() - t0
    if problems:
        print(f"FAILED: {len(problems)} mismatch(es) in {dt:.1f} s")
        sys.exit(1)
    print(f"OK: the devkit agrees with the dataset ({dt:.1f} s)")


if __name__ == "__main__":
    main()
