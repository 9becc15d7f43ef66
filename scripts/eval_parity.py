#!/usr/bin/env python3
"""Evaluation parity with the official nuScenes devkit (issue 4's acceptance test).

Builds several small nuScenes datasets (tables only, written directly as JSON with the full
schema, a `maps/` placeholder and a map record covering every log) and results files, evaluates
each case with the devkit's DetectionEval (through --python-devkit) and with `bevcon eval`, and
compares every number of metrics_summary.json and metrics_details.json (|a - b| <= 1e-9, NaN
exactly where the devkit has NaN; keys and their order must match; eval_time is skipped).
Exit status 1 on any mismatch, each printed with its JSON path.

Cases (all deterministic):
  * v1.0-parity, custom split `parity_val` (splits.json) — noisy true positives, false
    positives, class confusion, duplicates, equal scores (scores on a 0.1 grid), boxes beyond
    the class range, GT with zero lidar+radar points, bicycles/motorcycles in bike racks,
    classes without GT (trailer: nothing; construction_vehicle: predictions only), GT without
    attributes, annotations without prev/next and a scene with 2 s gaps (NaN velocity), NaN
    predicted velocities, barriers predicted with yaw + pi, a scene of one sample, extra samples
    in the results (ignored for custom splits), shuffled sample order; also with a custom
    devkit config (integer thresholds, other ranges and weights).
  * v1.0-boundary, custom split `boundary` — matching distances exactly 0.5 / 1 / 2 / 4 m
    and ego distances exactly at the class range (GT and predictions).
  * v1.0-mini, predefined split `mini_val` (real scene names scene-0103 and scene-0916, plus a
    mini_train scene that must be ignored) — results in shuffled key order with tied scores
    across samples (the devkit keeps the file's order for predefined splits).

Usage: python3 scripts/eval_parity.py [--python-devkit PY] [--bevcon BIN] [--keep DIR]
"""
import argparse
import hashlib
import json
import math
import os
import random
import shutil
import subprocess
import sys
import tempfile
import time

TOL = 1e-9

DETECTION_CATEGORIES = {
    'car': ['vehicle.car'],
    'truck': ['vehicle.truck'],
    'bus': ['vehicle.bus.bendy', 'vehicle.bus.rigid'],
    'trailer': ['vehicle.trailer'],
    'construction_vehicle': ['vehicle.construction'],
    'pedestrian': ['human.pedestrian.adult', 'human.pedestrian.child', 'human.pedestrian.construction_worker',
                   'human.pedestrian.police_officer'],
    'motorcycle': ['vehicle.motorcycle'],
    'bicycle': ['vehicle.bicycle'],
    'traffic_cone': ['movable_object.trafficcone'],
    'barrier': ['movable_object.barrier'],
}
OTHER_CATEGORIES = ['static_object.bicycle_rack', 'animal', 'human.pedestrian.personal_mobility',
                    'vehicle.emergency.police', 'movable_object.debris']
CLASS_ATTRS = {
    'pedestrian': ['pedestrian.moving', 'pedestrian.sitting_lying_down', 'pedestrian.standing'],
    'bicycle': ['cycle.with_rider', 'cycle.without_rider'],
    'motorcycle': ['cycle.with_rider', 'cycle.without_rider'],
    'traffic_cone': [], 'barrier': [],
}
VEHICLE_ATTRS = ['vehicle.moving', 'vehicle.parked', 'vehicle.stopped']
ATTRIBUTES = ['vehicle.moving', 'vehicle.stopped', 'vehicle.parked', 'cycle.with_rider', 'cycle.without_rider',
              'pedestrian.sitting_lying_down', 'pedestrian.standing', 'pedestrian.moving']
SIZES = {'car': (1.9, 4.6, 1.7), 'truck': (2.5, 7.0, 3.0), 'bus': (2.9, 11.0, 3.5), 'trailer': (2.9, 12.0, 3.9),
         'construction_vehicle': (2.8, 6.5, 3.2), 'pedestrian': (0.67, 0.73, 1.77), 'motorcycle': (0.77, 2.1, 1.5),
         'bicycle': (0.6, 1.7, 1.3), 'traffic_cone': (0.41, 0.41, 1.07), 'barrier': (2.5, 0.5, 0.98)}


def attrs_of(cls):
    return CLASS_ATTRS.get(cls, VEHICLE_ATTRS)


def tok(*parts):
    return hashlib.md5('/'.join(str(p) for p in parts).encode()).hexdigest()


def yaw_quat(yaw):
    return [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]


# --------------------------------------------------------------------------------------------
# Dataset writer


class Dataset:
    """Collects scenes/samples/annotations and writes the 13 tables of a version folder."""

    def __init__(self, name):
        self.name = name
        self.scenes = []  # (scene name, [sample dicts])

    def add_scene(self, scene_name, samples):
        """samples: list of {'ts': int us, 'ego': [x, y, z], 'anns': [ann dict]}; ann dict has
        'inst' (instance key, unique within the scene), 'cat', 'attrs' (names), 'translation',
        'size', 'rotation', 'lidar', 'radar'."""
        self.scenes.append((scene_name, samples))

    def sample_tokens(self, scene_name):
        return [tok(self.name, scene_name, 'sample', i) for i, _ in enumerate(dict(self.scenes)[scene_name])]

    def write(self, dataroot, version, splits=None):
        d = os.path.join(dataroot, version)
        os.makedirs(d, exist_ok=True)
        os.makedirs(os.path.join(dataroot, 'maps'), exist_ok=True)
        n = self.name
        cat_names = [c for cs in DETECTION_CATEGORIES.values() for c in cs] + OTHER_CATEGORIES
        category = [{'token': tok(n, 'cat', c), 'name': c, 'description': c} for c in cat_names]
        attribute = [{'token': tok(n, 'attr', a), 'name': a, 'description': a} for a in ATTRIBUTES]
        visibility = [{'token': str(i), 'level': lv, 'description': lv}
                      for i, lv in [(1, 'v0-40'), (2, 'v40-60'), (3, 'v60-80'), (4, 'v80-100')]]
        sensor = [{'token': tok(n, 'sensor', 'LIDAR_TOP'), 'channel': 'LIDAR_TOP', 'modality': 'lidar'}]
        tables = {k: [] for k in ['calibrated_sensor', 'log', 'scene', 'sample', 'sample_data', 'ego_pose',
                                  'instance', 'sample_annotation', 'map']}
        for scene_name, samples in self.scenes:
            log_tok = tok(n, scene_name, 'log')
            tables['log'].append({'token': log_tok, 'logfile': 'log-' + scene_name, 'vehicle': 'n015',
                                  'date_captured': '2018-07-24', 'location': 'singapore-onenorth'})
            cs_tok = tok(n, scene_name, 'cs')
            tables['calibrated_sensor'].append({'token': cs_tok, 'sensor_token': sensor[0]['token'],
                                                'translation': [0.94, 0.0, 1.84],
                                                'rotation': [0.7071, 0.0, 0.0, -0.7071], 'camera_intrinsic': []})
            st = self.sample_tokens(scene_name)
            tables['scene'].append({'token': tok(n, scene_name, 'scene'), 'log_token': log_tok,
                                    'nbr_samples': len(samples), 'first_sample_token': st[0],
                                    'last_sample_token': st[-1], 'name': scene_name,
                                    'description': 'parity ' + scene_name})
            sd_toks = [tok(n, scene_name, 'sd', i) for i in range(len(samples))]
            inst_anns = {}
            for i, s in enumerate(samples):
                tables['sample'].append({'token': st[i], 'timestamp': s['ts'],
                                         'prev': st[i - 1] if i > 0 else '',
                                         'next': st[i + 1] if i + 1 < len(samples) else '',
                                         'scene_token': tok(n, scene_name, 'scene')})
                ep = tok(n, scene_name, 'ego', i)
                tables['ego_pose'].append({'token': ep, 'timestamp': s['ts'], 'rotation': yaw_quat(0.1),
                                           'translation': s['ego']})
                tables['sample_data'].append({
                    'token': sd_toks[i], 'sample_token': st[i], 'ego_pose_token': ep,
                    'calibrated_sensor_token': cs_tok, 'timestamp': s['ts'], 'fileformat': 'pcd',
                    'is_key_frame': True, 'height': 0, 'width': 0,
                    'filename': 'samples/LIDAR_TOP/%s__LIDAR_TOP__%d.pcd.bin' % (scene_name, s['ts']),
                    'prev': sd_toks[i - 1] if i > 0 else '', 'next': sd_toks[i + 1] if i + 1 < len(samples) else ''})
                for a in s['anns']:
                    inst_anns.setdefault(a['inst'], []).append((i, a))
            for key, lst in inst_anns.items():
                inst_tok = tok(n, scene_name, 'inst', key)
                ann_toks = [tok(n, scene_name, 'ann', key, i) for i, _ in lst]
                tables['instance'].append({'token': inst_tok, 'category_token': tok(n, 'cat', lst[0][1]['cat']),
                                           'nbr_annotations': len(lst), 'first_annotation_token': ann_toks[0],
                                           'last_annotation_token': ann_toks[-1]})
                for k, (i, a) in enumerate(lst):
                    tables['sample_annotation'].append({
                        'token': ann_toks[k], 'sample_token': st[i], 'instance_token': inst_tok,
                        'visibility_token': '4', 'attribute_tokens': [tok(n, 'attr', x) for x in a['attrs']],
                        'translation': a['translation'], 'size': a['size'], 'rotation': a['rotation'],
                        'prev': ann_toks[k - 1] if k > 0 else '', 'next': ann_toks[k + 1] if k + 1 < len(lst) else '',
                        'num_lidar_pts': a['lidar'], 'num_radar_pts': a['radar']})
        # The devkit indexes sample_annotation in table order; shuffle it deterministically so the
        # order differs from the instance order (both readers must keep the table order).
        random.Random(7).shuffle(tables['sample_annotation'])
        map_tok = tok(n, 'map')
        map_file = 'maps/%s.png' % map_tok
        open(os.path.join(dataroot, map_file), 'wb').close()
        tables['map'].append({'token': map_tok, 'log_tokens': [r['token'] for r in tables['log']],
                              'category': 'semantic_prior', 'filename': map_file})
        tables.update({'category': category, 'attribute': attribute, 'visibility': visibility, 'sensor': sensor})
        for name, rows in tables.items():
            with open(os.path.join(d, name + '.json'), 'w') as f:
                json.dump(rows, f, indent=0)
        if splits is not None:
            with open(os.path.join(d, 'splits.json'), 'w') as f:
                json.dump(splits, f)


# --------------------------------------------------------------------------------------------
# Random scenes and predictions


def random_scene(rng, ds, scene_name, n_samples, dt_us=500000, classes=None, racks=True):
    classes = classes or ['car', 'truck', 'bus', 'pedestrian', 'motorcycle', 'bicycle', 'traffic_cone', 'barrier']
    t0 = 1532402927000000 + len(ds.scenes) * 100000000
    ego0 = [600.0 + 37.0 * len(ds.scenes), 1600.0 - 11.0 * len(ds.scenes), 0.0]
    samples = [{'ts': t0 + i * dt_us, 'ego': [ego0[0] + 2.5 * i, ego0[1] + 0.3 * i, 0.0], 'anns': []}
               for i in range(n_samples)]
    n_inst = rng.randint(12, 22)
    for k in range(n_inst):
        cls = rng.choice(classes)
        cat = rng.choice(DETECTION_CATEGORIES[cls])
        start = rng.randrange(n_samples)
        end = min(n_samples, start + rng.choice([1, 1, 2, 4, 8, 20]))
        r, th = rng.uniform(2, 62), rng.uniform(-math.pi, math.pi)
        pos = [ego0[0] + r * math.cos(th), ego0[1] + r * math.sin(th), rng.uniform(0.3, 1.5)]
        v = [0.0, 0.0] if rng.random() < 0.4 else [rng.uniform(-8, 8), rng.uniform(-8, 8)]
        w, l, h = (s * rng.uniform(0.85, 1.15) for s in SIZES[cls])
        yaw = rng.uniform(-math.pi, math.pi)
        allowed = attrs_of(cls)
        attrs = [] if (not allowed or rng.random() < 0.1) else [rng.choice(allowed)]
        for i in range(start, end):
            dt = (samples[i]['ts'] - samples[start]['ts']) / 1e6
            lidar = 0 if rng.random() < 0.1 else rng.randint(1, 60)
            radar = 0 if rng.random() < 0.6 else rng.randint(1, 4)
            samples[i]['anns'].append({
                'inst': k, 'cat': cat, 'attrs': attrs, 'size': [w, l, h],
                'translation': [pos[0] + v[0] * dt, pos[1] + v[1] * dt, pos[2]],
                'rotation': yaw_quat(yaw + 0.01 * (i - start)), 'lidar': lidar, 'radar': radar})
    # Objects of ignored categories.
    for i, s in enumerate(samples):
        if rng.random() < 0.5:
            s['anns'].append({'inst': 'other%d' % i, 'cat': rng.choice(OTHER_CATEGORIES[1:]), 'attrs': [],
                              'translation': [s['ego'][0] + 5, s['ego'][1] - 7, 0.5], 'size': [1, 1, 1],
                              'rotation': yaw_quat(0.3), 'lidar': 3, 'radar': 0})
    # Bike racks with cycles inside (filtered) and next to them (kept).
    if racks:
        for i, s in enumerate(samples):
            c = [s['ego'][0] - 9.0, s['ego'][1] + 6.0, 0.6]
            s['anns'].append({'inst': 'rack', 'cat': 'static_object.bicycle_rack', 'attrs': [], 'translation': c,
                              'size': [2.0, 6.0, 1.6], 'rotation': yaw_quat(0.4), 'lidar': 10, 'radar': 0})
            for j, (dx, cat) in enumerate([(0.5, 'vehicle.bicycle'), (-1.0, 'vehicle.motorcycle'),
                                           (5.0, 'vehicle.bicycle')]):
                s['anns'].append({'inst': 'racked%d' % j, 'cat': cat, 'attrs': ['cycle.without_rider'],
                                  'translation': [c[0] + dx * math.cos(0.4), c[1] + dx * math.sin(0.4), 0.6],
                                  'size': [0.6, 1.7, 1.2], 'rotation': yaw_quat(0.4 + math.pi / 2),
                                  'lidar': 5, 'radar': 0})
    ds.add_scene(scene_name, samples)


def gt_velocity(samples, i, a):
    """Rough GT velocity for predictions (exactness is not needed: it is only a prediction)."""
    for j in (i + 1, i - 1):
        if 0 <= j < len(samples):
            for b in samples[j]['anns']:
                if b['inst'] == a['inst']:
                    dt = (samples[j]['ts'] - samples[i]['ts']) / 1e6
                    return [(b['translation'][0] - a['translation'][0]) / dt,
                            (b['translation'][1] - a['translation'][1]) / dt]
    return [0.0, 0.0]


def noisy_predictions(rng, ds, p_detect=0.8):
    """results dict (sample token -> boxes) over every sample of the dataset."""
    results = {}
    det_of_cat = {c: k for k, cs in DETECTION_CATEGORIES.items() for c in cs}
    for scene_name, samples in ds.scenes:
        for i, (st, s) in enumerate(zip(ds.sample_tokens(scene_name), samples)):
            boxes = []

            def add(cls, t, size, rot, vel, score, attr):
                boxes.append({'sample_token': st, 'translation': t, 'size': size, 'rotation': rot, 'velocity': vel,
                              'detection_name': cls, 'detection_score': score, 'attribute_name': attr})

            for a in s['anns']:
                cls = det_of_cat.get(a['cat'])
                if cls is None or rng.random() > p_detect:
                    continue
                sigma = rng.choice([0.05, 0.2, 0.4, 0.8, 1.5])
                t = [a['translation'][0] + rng.gauss(0, sigma), a['translation'][1] + rng.gauss(0, sigma),
                     a['translation'][2] + rng.gauss(0, 0.2)]
                size = [max(0.1, x * (1 + rng.gauss(0, 0.15))) for x in a['size']]
                yaw = 2 * math.atan2(a['rotation'][3], a['rotation'][0]) + rng.gauss(0, 0.3)
                if cls == 'barrier' and rng.random() < 0.5:
                    yaw += math.pi  # barrier orientation symmetry
                vel = gt_velocity(samples, i, a)
                vel = [vel[0] + rng.gauss(0, 0.7), vel[1] + rng.gauss(0, 0.7)]
                if rng.random() < 0.1:
                    vel = [float('nan'), float('nan')]
                pcls = cls
                if rng.random() < 0.06:
                    pcls = rng.choice(list(DETECTION_CATEGORIES))  # class confusion
                attrs = attrs_of(pcls)
                if not attrs:
                    attr = ''
                elif a['attrs'] and rng.random() < 0.7 and a['attrs'][0] in attrs:
                    attr = a['attrs'][0]
                else:
                    attr = rng.choice(attrs)
                score = rng.randint(1, 10) / 10  # a 0.1 grid: many equal scores
                add(pcls, t, size, yaw_quat(yaw), vel, score, attr)
                if rng.random() < 0.12:  # duplicate detection
                    add(pcls, [t[0] + rng.gauss(0, 0.3), t[1] + rng.gauss(0, 0.3), t[2]], size, yaw_quat(yaw), vel,
                        max(0.1, score - 0.1), attr)
            for _ in range(rng.randint(1, 5)):  # false positives
                cls = rng.choice(list(DETECTION_CATEGORIES))
                r, th = rng.uniform(1, 70), rng.uniform(-math.pi, math.pi)
                attrs = attrs_of(cls)
                add(cls, [s['ego'][0] + r * math.cos(th), s['ego'][1] + r * math.sin(th), 1.0],
                    [x * rng.uniform(0.8, 1.2) for x in SIZES[cls]], yaw_quat(rng.uniform(-3, 3)),
                    [rng.uniform(-3, 3), rng.uniform(-3, 3)], rng.randint(1, 10) / 10,
                    rng.choice(attrs) if attrs else '')
            # A bicycle prediction inside the rack (filtered like the GT).
            if rng.random() < 0.5:
                c = [s['ego'][0] - 9.0, s['ego'][1] + 6.0, 0.6]
                add('bicycle', c, [0.6, 1.7, 1.2], yaw_quat(0.4), [0.0, 0.0], 0.9, 'cycle.without_rider')
            rng.shuffle(boxes)
            results[st] = boxes
    return results


def submission(results):
    return {'meta': {'use_camera': True, 'use_lidar': False, 'use_radar': False, 'use_map': False,
                     'use_external': False}, 'results': results}


def write_json(path, obj):
    with open(path, 'w') as f:
        json.dump(obj, f)  # Python writes bare NaN, as real submissions do


# --------------------------------------------------------------------------------------------
# Cases


def build_parity(root, rng):
    ds = Dataset('parity')
    for k in range(5):
        random_scene(rng, ds, 'scene-%04d' % (9000 + k), rng.randint(6, 10))
    random_scene(rng, ds, 'scene-9005', 1)  # a scene of one sample
    random_scene(rng, ds, 'scene-9006', 4, dt_us=2000000)  # 2 s gaps: every velocity NaN
    random_scene(rng, ds, 'scene-9007', 5, classes=['car', 'pedestrian'])  # not in the split
    names = [s for s, _ in ds.scenes]
    val = names[:7]
    ds.write(root, 'v1.0-parity', splits={'parity_val': val, 'parity_all': names})
    cases = []
    for variant in range(3):
        res = noisy_predictions(rng, ds, p_detect=[0.8, 0.6, 0.95][variant])
        # construction_vehicle: predictions only (no GT). trailer: nothing at all.
        for st in list(res)[:6]:
            res[st].append({'sample_token': st, 'translation': [0.0, 0.0, 0.0], 'size': [2.8, 6.5, 3.2],
                            'rotation': [1.0, 0.0, 0.0, 0.0], 'velocity': [0.0, 0.0],
                            'detection_name': 'construction_vehicle', 'detection_score': 0.5,
                            'attribute_name': 'vehicle.parked'})
        res = {k: [b for b in v if b['detection_name'] != 'trailer'] for k, v in res.items()}
        keys = list(res)
        if variant == 1:
            rng.shuffle(keys)  # custom split: the devkit re-orders to the split's order
        path = os.path.join(root, 'parity_results_%d.json' % variant)
        write_json(path, submission({k: res[k] for k in keys}))
        cases.append(('parity/noisy_%d' % variant, 'v1.0-parity', 'parity_val', path, None))
    cfg = {'class_range': {'barrier': 25, 'car': 40, 'truck': 45, 'bus': 50, 'trailer': 50,
                           'construction_vehicle': 50, 'pedestrian': 35, 'motorcycle': 30, 'bicycle': 30,
                           'traffic_cone': 20},
           'dist_fcn': 'center_distance', 'dist_ths': [0.5, 1, 2, 4], 'dist_th_tp': 2, 'min_recall': 0.2,
           'min_precision': 0.05, 'max_boxes_per_sample': 500, 'mean_ap_weight': 3}
    cfg_path = os.path.join(root, 'custom_config.json')
    write_json(cfg_path, cfg)
    cases.append(('parity/custom_config', 'v1.0-parity', 'parity_all', cases[0][3], cfg_path))
    return cases


def build_boundary(root):
    """Exact distances: every value below is exactly representable, so both sides compute
    the same distances (0.5, 1, 2, 4 and the class ranges) exactly."""
    ds = Dataset('boundary')
    ego = [1000.0, 2000.0, 0.0]
    samples = []
    preds = []
    t0 = 1533000000000000
    for i in range(3):
        e = [ego[0] + 8.0 * i, ego[1], 0.0]
        anns, pr = [], []

        def gt(key, cat, dx, dy, attrs, lidar=4):
            anns.append({'inst': key, 'cat': cat, 'attrs': attrs, 'translation': [e[0] + dx, e[1] + dy, 1.0],
                         'size': [2.0, 4.0, 1.5], 'rotation': yaw_quat(0.25), 'lidar': lidar, 'radar': 0})

        def pred(cls, dx, dy, score, attr='', yaw=0.25):
            pr.append({'translation': [e[0] + dx, e[1] + dy, 1.0], 'size': [2.0, 4.0, 1.5],
                       'rotation': yaw_quat(yaw), 'velocity': [0.0, 0.0], 'detection_name': cls,
                       'detection_score': score, 'attribute_name': attr})

        # Four cars, each predicted at exactly 0.5, 1, 2, 4 m along x.
        for k, d in enumerate([0.5, 1.0, 2.0, 4.0]):
            gt('car%d' % k, 'vehicle.car', 10.0, 8.0 * k - 12.0, ['vehicle.parked'])
            pred('car', 10.0 + d, 8.0 * k - 12.0, 0.5 + 0.1 * k, 'vehicle.parked')
        # Ego distance exactly at the class range: dropped (strict <); just inside: kept.
        gt('car_at_range', 'vehicle.car', 50.0, 0.0, ['vehicle.moving'])
        gt('car_inside', 'vehicle.car', 49.75, 0.0, ['vehicle.moving'])
        pred('car', 50.0, 0.0, 0.9, 'vehicle.moving')
        pred('car', 49.75, 0.0, 0.9, 'vehicle.moving')
        gt('ped_at_range', 'human.pedestrian.adult', 0.0, -40.0, ['pedestrian.standing'])
        pred('pedestrian', 0.0, -40.0, 0.8, 'pedestrian.standing')
        pred('pedestrian', 0.0, -39.5, 0.8, 'pedestrian.standing')
        gt('barrier_at_range', 'movable_object.barrier', 30.0, 0.0, [])
        gt('barrier', 'movable_object.barrier', -20.0, 0.0, [])
        pred('barrier', 30.0, 0.0, 0.7)
        pred('barrier', -20.0, 0.5, 0.7, yaw=0.25 + math.pi)  # flipped barrier: no orientation error
        gt('cone', 'movable_object.trafficcone', 0.0, 29.5, [])
        pred('traffic_cone', 0.0, 30.0, 0.6)  # the prediction is at the range: dropped
        gt('cone_zero_pts', 'movable_object.trafficcone', 0.0, 20.0, [], lidar=0)
        pred('traffic_cone', 0.0, 20.0, 0.6)
        samples.append({'ts': t0 + i * 500000, 'ego': e, 'anns': anns})
        preds.append(pr)
    ds.add_scene('scene-8000', samples)
    ds.write(root, 'v1.0-boundary', splits={'boundary': ['scene-8000']})
    res = {}
    for st, pr in zip(ds.sample_tokens('scene-8000'), preds):
        res[st] = [dict(b, sample_token=st) for b in pr]
    path = os.path.join(root, 'boundary_results.json')
    write_json(path, submission(res))
    return [('boundary/exact_thresholds', 'v1.0-boundary', 'boundary', path, None)]


def build_mini(root, rng):
    ds = Dataset('mini')
    random_scene(rng, ds, 'scene-0103', 8)
    random_scene(rng, ds, 'scene-0061', 5)  # mini_train: not evaluated
    random_scene(rng, ds, 'scene-0916', 7)
    ds.write(root, 'v1.0-mini')
    res = noisy_predictions(rng, ds)
    val = set(ds.sample_tokens('scene-0103') + ds.sample_tokens('scene-0916'))
    keys = [k for k in res if k in val]
    rng.shuffle(keys)  # predefined split: the devkit keeps this order (ties across samples)
    path = os.path.join(root, 'mini_results.json')
    write_json(path, submission({k: res[k] for k in keys}))
    return [('mini/mini_val_predefined', 'v1.0-mini', 'mini_val', path, None)]


# --------------------------------------------------------------------------------------------
# Running and comparing

DEVKIT_RUNNER = r'''
import contextlib, io, json, sys
from nuscenes import NuScenes
from nuscenes.eval.common.config import config_factory
from nuscenes.eval.detection.data_classes import DetectionConfig
from nuscenes.eval.detection.evaluate import DetectionEval
dataroot, version, jobs = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
nusc = NuScenes(version=version, dataroot=dataroot, verbose=False)
for job in jobs:
    if job['config'] is None:
        cfg = config_factory('detection_cvpr_2019')
    else:
        with open(job['config']) as f:
            cfg = DetectionConfig.deserialize(json.load(f))
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        DetectionEval(nusc, cfg, job['results'], job['split'], job['out'], verbose=True).main(
            plot_examples=0, render_curves=False)
    counts = [int(l.rsplit(':', 1)[1]) for l in buf.getvalue().splitlines() if l.startswith('=> ')]
    with open(job['out'] + '/filter_counts.json', 'w') as f:
        json.dump(counts, f)
'''


# Cases whose ground truth must lose boxes at these filter stages (0: class range, 1: zero
# points, 2: bike racks), so the comparison covers the filters.
REQUIRED_FILTERING = {'parity/noisy_0': [0, 1, 2], 'boundary/exact_thresholds': [0, 1],
                      'mini/mini_val_predefined': [0, 1, 2]}


MAX_DIFF = [0.0]  # the largest |devkit - bevcon| seen over all compared numbers


def compare(path, a, b, out):
    """Appends a line to `out` for every difference between devkit value `a` and ours `b`."""
    if isinstance(a, dict):
        if not isinstance(b, dict):
            out.append('%s: devkit has an object, bevcon %r' % (path, type(b).__name__))
            return
        if list(a) != list(b):
            out.append('%s: keys differ: devkit %s, bevcon %s' % (path, list(a), list(b)))
        for k in a:
            if k in b and not (path.count('/') == 0 and k == 'eval_time'):
                compare('%s/%s' % (path, k), a[k], b[k], out)
    elif isinstance(a, list):
        if not isinstance(b, list) or len(a) != len(b):
            out.append('%s: devkit list of %d, bevcon %r' % (path, len(a), b if not isinstance(b, list) else len(b)))
            return
        for i, (x, y) in enumerate(zip(a, b)):
            compare('%s[%d]' % (path, i), x, y, out)
    elif isinstance(a, bool) or isinstance(a, str) or a is None:
        if a != b:
            out.append('%s: devkit %r, bevcon %r' % (path, a, b))
    elif isinstance(a, (int, float)):
        if isinstance(b, bool) or not isinstance(b, (int, float)):
            out.append('%s: devkit %r, bevcon %r' % (path, a, b))
        elif math.isnan(a) or math.isnan(b):
            if not (math.isnan(a) and math.isnan(b)):
                out.append('%s: devkit %r, bevcon %r' % (path, a, b))
        elif a != b:
            MAX_DIFF[0] = max(MAX_DIFF[0], abs(a - b))
            if not abs(a - b) <= TOL:
                out.append('%s: devkit %r, bevcon %r (diff %.3g)' % (path, a, b, abs(a - b)))
    else:
        out.append('%s: unexpected type %r' % (path, type(a).__name__))


def self_test():
    """The comparison itself must catch differences (so a pass means something)."""
    out = []
    compare('m.json', {'eval_time': 1.0, 'a': {'eval_time': 2.0}}, {'eval_time': 3.0, 'a': {'eval_time': 4.0}}, out)
    assert len(out) == 1, out
    base = {'mean_ap': 0.5, 'x': [1.0, float('nan')], 'eval_time': 1.0, 'k': {'a': 1, 'b': 2}}
    for bad in [{'mean_ap': 0.5 + 2e-9, 'x': [1.0, float('nan')], 'eval_time': 1.0, 'k': {'a': 1, 'b': 2}},
                {'mean_ap': 0.5, 'x': [1.0, 0.0], 'eval_time': 1.0, 'k': {'a': 1, 'b': 2}},
                {'mean_ap': 0.5, 'x': [1.0, float('nan')], 'eval_time': 1.0, 'k': {'b': 2, 'a': 1}}]:
        out = []
        compare('m.json', base, bad, out)
        assert out, bad
    out = []
    compare('m.json', base, dict(base, eval_time=9.0), out)
    assert not out


def default_bevcon():
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    for p in ['target/release/bevcon', 'target/debug/bevcon']:
        if os.path.exists(os.path.join(here, p)):
            return os.path.join(here, p)
    return 'bevcon'


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--python-devkit', default=sys.executable, help='python with nuscenes-devkit installed')
    ap.add_argument('--bevcon', default=None, help='the bevcon binary (default: target/release or target/debug)')
    ap.add_argument('--keep', help='write everything under this folder and keep it')
    args = ap.parse_args()
    bevcon = args.bevcon or default_bevcon()
    self_test()
    MAX_DIFF[0] = 0.0
    t_start = time.time()
    root = args.keep or tempfile.mkdtemp(prefix='bevcon-eval-parity-')
    if args.keep:
        shutil.rmtree(root, ignore_errors=True)
    os.makedirs(root, exist_ok=True)
    rng = random.Random(20260414)
    cases = build_parity(root, rng) + build_boundary(root) + build_mini(root, rng)
    by_version = {}
    for name, version, split, results, cfg in cases:
        by_version.setdefault(version, []).append((name, split, results, cfg))
    failures = 0
    t_devkit = t_bevcon = 0.0
    for version, jobs in by_version.items():
        devkit_jobs = []
        for name, split, results, cfg in jobs:
            devkit_jobs.append({'results': results, 'split': split, 'config': cfg,
                                'out': os.path.join(root, 'out', name.replace('/', '_'), 'devkit')})
        t = time.time()
        r = subprocess.run([args.python_devkit, '-c', DEVKIT_RUNNER, root, version, json.dumps(devkit_jobs)],
                           capture_output=True, text=True)
        t_devkit += time.time() - t
        if r.returncode != 0:
            print('devkit failed on %s:\n%s' % (version, r.stderr[-3000:]))
            failures += 1
            continue
        for (name, split, results, cfg), dj in zip(jobs, devkit_jobs):
            ours = os.path.join(os.path.dirname(dj['out']), 'bevcon')
            cmd = [bevcon, 'eval', '--results', results, '--dataroot', root, '--version', version, '--split', split,
                   '--out', ours, '--no-plots']
            if cfg:
                cmd += ['--config', cfg]
            t = time.time()
            r = subprocess.run(cmd, capture_output=True, text=True)
            t_bevcon += time.time() - t
            if r.returncode != 0:
                print('FAIL %s: bevcon eval failed:\n%s%s' % (name, r.stdout[-2000:], r.stderr[-2000:]))
                failures += 1
                continue
            diffs = []
            # Filter stages (predictions then GT: total, class range, points, bike racks), as the
            # devkit prints them and bevcon reports them.
            with open(os.path.join(dj['out'], 'filter_counts.json')) as f:
                ref_counts = json.load(f)
            got_counts = [int(x) for l in r.stdout.splitlines() if l.startswith('Filter ')
                          for x in l.split(':', 1)[1].split('->')]
            if ref_counts != got_counts:
                diffs.append('filter counts: devkit %s, bevcon %s' % (ref_counts, got_counts))
            need = REQUIRED_FILTERING.get(name)
            if need and not all(ref_counts[4 + i] > ref_counts[5 + i] for i in need):
                diffs.append('case does not exercise its GT filters %s: %s' % (need, ref_counts))
            for fname in ['metrics_summary.json', 'metrics_details.json']:
                with open(os.path.join(dj['out'], fname)) as f:
                    ref = json.load(f)
                with open(os.path.join(ours, fname)) as f:
                    got = json.load(f)
                compare(fname, ref, got, diffs)
            with open(os.path.join(dj['out'], 'metrics_summary.json')) as f:
                s = json.load(f)
            if diffs:
                failures += 1
                print('FAIL %-28s %d differences:' % (name, len(diffs)))
                for d in diffs[:40]:
                    print('   ', d)
            else:
                print('ok   %-28s mAP %.4f  NDS %.4f  (%s; every value equal within %g)'
                      % (name, s['mean_ap'], s['nd_score'], split, TOL))
    print('largest |devkit - bevcon| over all numbers: %.3g' % MAX_DIFF[0])
    print('devkit %.1fs, bevcon %.1fs, total %.1fs; data in %s' % (t_devkit, t_bevcon, time.time() - t_start, root))
    if not args.keep and failures == 0:
        shutil.rmtree(root, ignore_errors=True)
    if failures:
        print('%d case(s) FAILED' % failures)
        sys.exit(1)
    print('all %d cases match the devkit' % len(cases))


if __name__ == '__main__':
    main()
