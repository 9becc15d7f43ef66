#!/usr/bin/env python3
"""Evaluation speed: bevcon vs the official devkit on the same files (issue 4).

Generates a dataset of 1,000 samples (25 scenes x 40, ~40 annotations per sample, tables only)
and a results file of 300 predictions per sample (300,000 boxes, ~120 MB of JSON), then times,
end to end as a user runs them (process start, parsing, ground-truth loading, evaluation,
writing metrics_summary.json / metrics_details.json; no plots on either side):
  * devkit:  python -c "NuScenes(...); DetectionEval(...).main(plot_examples=0, render_curves=False)"
  * bevcon:  bevcon eval --no-plots (cold: without bevcon's index cache; warm: with it)
and checks that both wrote the same numbers (the parity script's comparison).

Usage: python3 scripts/eval_bench.py --python-devkit PY --bevcon BIN [--work DIR] [--runs N]
"""
import argparse
import json
import math
import os
import random
import resource
import shutil
import subprocess
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import eval_parity as ep  # noqa: E402  (the dataset writer and the comparison)

N_SCENES, N_PER_SCENE, N_PRED = 25, 40, 300

DEVKIT = r'''
import sys, time
t0 = time.time()
from nuscenes import NuScenes
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.detection.evaluate import DetectionEval
dataroot, version, results, out = sys.argv[1:5]
nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
t1 = time.time()
ev = DetectionEval(nusc, config_factory('detection_cvpr_2019'), results, 'bench', out, verbose=False)
t2 = time.time()
ev.main(plot_examples=0, render_curves=False)
t3 = time.time()
print('devkit breakdown: import+tables %.1fs, results+GT load+filter %.1fs, evaluate+write %.1fs' % (t1 - t0, t2 - t1, t3 - t2))
'''


def build(work):
    rng = random.Random(4)
    ds = ep.Dataset('bench')
    classes = list(ep.DETECTION_CATEGORIES)
    for k in range(N_SCENES):
        ep.random_scene(rng, ds, 'scene-%04d' % (7000 + k), N_PER_SCENE, classes=classes, racks=True)
        # More objects per sample: random_scene adds ~20 tracks; add static ones.
        name, samples = ds.scenes[-1]
        for j in range(25):
            cls = rng.choice(classes)
            cat = rng.choice(ep.DETECTION_CATEGORIES[cls])
            r, th = rng.uniform(2, 60), rng.uniform(-math.pi, math.pi)
            pos = [samples[0]['ego'][0] + r * math.cos(th), samples[0]['ego'][1] + r * math.sin(th), 1.0]
            attrs = ep.attrs_of(cls)
            a = [rng.choice(attrs)] if attrs else []
            for i, s in enumerate(samples):
                s['anns'].append({'inst': 'static%d' % j, 'cat': cat, 'attrs': a, 'translation': pos,
                                  'size': list(ep.SIZES[cls]), 'rotation': ep.yaw_quat(th),
                                  'lidar': rng.randint(0, 30), 'radar': 0})
    ds.write(work, 'v1.0-bench', splits={'bench': [s for s, _ in ds.scenes]})
    n_ann = sum(len(s['anns']) for _, ss in ds.scenes for s in ss)
    det_of_cat = {c: k for k, cs in ep.DETECTION_CATEGORIES.items() for c in cs}
    results = {}
    for name, samples in ds.scenes:
        for st, s in zip(ds.sample_tokens(name), samples):
            boxes = []
            for a in s['anns']:
                cls = det_of_cat.get(a['cat'])
                if cls is None or len(boxes) >= N_PRED:
                    continue
                t = a['translation']
                attrs = ep.attrs_of(cls)
                boxes.append({'sample_token': st,
                              'translation': [t[0] + rng.gauss(0, 0.5), t[1] + rng.gauss(0, 0.5), t[2]],
                              'size': [x * rng.uniform(0.9, 1.1) for x in a['size']],
                              'rotation': ep.yaw_quat(rng.uniform(-3, 3)),
                              'velocity': [rng.gauss(0, 1), rng.gauss(0, 1)], 'detection_name': cls,
                              'detection_score': rng.random(),
                              'attribute_name': rng.choice(attrs) if attrs else ''})
            while len(boxes) < N_PRED:
                cls = rng.choice(classes)
                attrs = ep.attrs_of(cls)
                r, th = rng.uniform(1, 60), rng.uniform(-math.pi, math.pi)
                boxes.append({'sample_token': st,
                              'translation': [s['ego'][0] + r * math.cos(th), s['ego'][1] + r * math.sin(th),
                                              rng.uniform(0, 2)],
                              'size': [x * rng.uniform(0.8, 1.2) for x in ep.SIZES[cls]],
                              'rotation': ep.yaw_quat(rng.uniform(-3, 3)),
                              'velocity': [rng.gauss(0, 2), rng.gauss(0, 2)], 'detection_name': cls,
                              'detection_score': rng.random() * 0.5,
                              'attribute_name': rng.choice(attrs) if attrs else ''})
            results[st] = boxes
    path = os.path.join(work, 'bench_results.json')
    ep.write_json(path, ep.submission(results))
    return path, len(results), n_ann, os.path.getsize(path)


CPU = []  # CPU seconds (user + sys) of each timed command, in order


def timed(cmd):
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t = time.time()
    r = subprocess.run(cmd, capture_output=True, text=True)
    dt = time.time() - t
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    CPU.append(after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime)
    if r.returncode != 0:
        sys.exit('failed: %s\n%s%s' % (' '.join(cmd), r.stdout[-3000:], r.stderr[-3000:]))
    return dt, r.stdout


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--python-devkit', default=sys.executable)
    ap.add_argument('--bevcon', default=None)
    ap.add_argument('--work', default='/tmp/bevcon-eval-bench')
    ap.add_argument('--runs', type=int, default=1, help='bevcon runs (best is reported); the devkit runs once')
    args = ap.parse_args()
    bevcon = args.bevcon or ep.default_bevcon()
    results = os.path.join(args.work, 'bench_results.json')
    if not os.path.exists(results):
        shutil.rmtree(args.work, ignore_errors=True)
        os.makedirs(args.work)
        t = time.time()
        results, n_samples, n_ann, size = build(args.work)
        print('generated %d samples, %d annotations, results %.1f MB in %.0fs'
              % (n_samples, n_ann, size / 1e6, time.time() - t))
    print('results file: %s (%.1f MB)' % (results, os.path.getsize(results) / 1e6))
    print('load average before timing: %s' % open('/proc/loadavg').read().strip())
    out_dev = os.path.join(args.work, 'out_devkit')
    t_dev, log = timed([args.python_devkit, '-c', DEVKIT, args.work, 'v1.0-bench', results, out_dev])
    print(log.strip().splitlines()[-1])
    cpu_dev = CPU[-1]
    print('devkit: %.2fs wall, %.2fs CPU' % (t_dev, cpu_dev))
    cache = os.path.join(args.work, 'v1.0-bench', '.bevcon-index.bin')
    out_bev = os.path.join(args.work, 'out_bevcon')
    cmd = [bevcon, 'eval', '--results', results, '--dataroot', args.work, '--version', 'v1.0-bench',
           '--split', 'bench', '--out', out_bev, '--no-plots']
    cold, warm, cpu_cold, cpu_warm = [], [], [], []
    for _ in range(args.runs):
        if os.path.exists(cache):
            os.remove(cache)
        cold.append(timed(cmd)[0])
        cpu_cold.append(CPU[-1])
        warm.append(timed(cmd)[0])
        cpu_warm.append(CPU[-1])
    t_plots, _ = timed(cmd[:-1])
    print('bevcon cold (no index cache): %.2fs   warm (index cached): %.2fs   warm with PNG plots: %.2fs'
          % (min(cold), min(warm), t_plots))
    print('bevcon CPU (user + sys): cold %.2fs, warm %.2fs' % (min(cpu_cold), min(cpu_warm)))
    print('ratio devkit / bevcon, wall: cold %.0fx, warm %.0fx; CPU: cold %.0fx, warm %.0fx'
          % (t_dev / min(cold), t_dev / min(warm), cpu_dev / min(cpu_cold), cpu_dev / min(cpu_warm)))
    diffs = []
    for fname in ['metrics_summary.json', 'metrics_details.json']:
        with open(os.path.join(out_dev, fname)) as f:
            ref = json.load(f)
        with open(os.path.join(out_bev, fname)) as f:
            got = json.load(f)
        ep.compare(fname, ref, got, diffs)
    with open(os.path.join(out_dev, 'metrics_summary.json')) as f:
        s = json.load(f)
    print('mAP %.4f NDS %.4f; outputs equal to the devkit: %s' % (s['mean_ap'], s['nd_score'],
                                                                   'yes' if not diffs else diffs[:10]))
    print('load average after timing: %s' % open('/proc/loadavg').read().strip())
    sys.exit(1 if diffs else 0)


if __name__ == '__main__':
    main()
