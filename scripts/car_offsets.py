#!/usr/bin/env python3
"""Localisation offsets of a run's car detections (docs/results.md, fifth session).

For every sample, the top-30 car boxes of RUN/results_nusc.json within 4 m of a ground-truth car
of DATAROOT (v1.0-synth), in the ego frame at the LIDAR_TOP key frame: mean / median / std of
(dx, dy, dz, radial, tangential) and mean |radial|, |tangential| per range band.

    .venv-devkit/bin/python scripts/car_offsets.py RUN DATAROOT
"""
import json
import sys

import numpy as np
from pyquaternion import Quaternion

if len(sys.argv) != 3:
    sys.exit("usage: car_offsets.py RUN DATAROOT")
run, root = sys.argv[1], sys.argv[2]
V = f'{root}/v1.0-synth'
res = json.load(open(f'{run}/results_nusc.json'))['results']
ann = json.load(open(f'{V}/sample_annotation.json'))
inst = {i['token']: i for i in json.load(open(f'{V}/instance.json'))}
cat = {c['token']: c['name'] for c in json.load(open(f'{V}/category.json'))}
sd = json.load(open(f'{V}/sample_data.json'))
ep = {e['token']: e for e in json.load(open(f'{V}/ego_pose.json'))}
pose = {}
for s in sd:
    if s['is_key_frame'] and 'LIDAR' in s['filename']:
        pose[s['sample_token']] = ep[s['ego_pose_token']]
gt = {}
for a in ann:
    c = cat[inst[a['instance_token']]['category_token']]
    if c.startswith('vehicle.car'):
        gt.setdefault(a['sample_token'], []).append(np.array(a['translation']))
errs = []; dist = []
for tok, dets in res.items():
    if tok not in gt: continue
    p = pose[tok]; Rm = Quaternion(p['rotation']).rotation_matrix; t0 = np.array(p['translation'])
    g = [Rm.T @ (x - t0) for x in gt[tok]]
    dets = sorted([d for d in dets if d['detection_name']=='car'], key=lambda d: -d['detection_score'])[:30]
    for d in dets:
        e = Rm.T @ (np.array(d['translation']) - t0)
        k = min(range(len(g)), key=lambda i: np.hypot(*(e-g[i])[:2]))
        dd = e - g[k]
        if np.hypot(*dd[:2]) < 4:
            r = np.hypot(*g[k][:2])
            # radial / tangential decomposition
            u = g[k][:2] / r
            errs.append([dd[0], dd[1], dd[2], dd[:2] @ u, u[0]*dd[1]-u[1]*dd[0], r])
errs = np.array(errs)
print('n', len(errs))
print('mean dx dy dz radial tangential', errs[:,:5].mean(0).round(3))
print('median', np.median(errs[:,:5],0).round(3))
print('std', errs[:,:5].std(0).round(3))
for lo,hi in [(0,10),(10,20),(20,30),(30,50)]:
    m = (errs[:,5]>=lo)&(errs[:,5]<hi)
    if m.sum(): print(f'range {lo}-{hi}: n {m.sum()} mean radial {errs[m,3].mean():.2f} |radial| {np.abs(errs[m,3]).mean():.2f} |tang| {np.abs(errs[m,4]).mean():.2f}')
