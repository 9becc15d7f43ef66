"""Per-run rows of a `bevcon ablate` folder: synth_val and fresh-set NDS / mAP (car AP), the mean
of a loss term over the last 40 steps, minutes from config.yaml to metrics.json, median step time.
Usage: python3 scripts/run_table.py OUT VARIANT,... SEED,... [LOSS_TERM]   (docs/results.md)"""
import json, os, statistics, sys
root = sys.argv[1]; variants = sys.argv[2].split(','); seeds = [int(s) for s in sys.argv[3].split(',')]
hmkeys = sys.argv[4] if len(sys.argv) > 4 else 'center.hm.t0'
for s in seeds:
    for v in variants:
        d = f'{root}/runs/{v}/seed{s}'
        if not os.path.exists(f'{d}/metrics.json'):
            print(s, v, 'not done'); continue
        m = json.load(open(f'{d}/eval/metrics_summary.json'))
        car = m['mean_dist_aps']['car']
        fr = json.load(open(f'{d}/eval_fresh/metrics_summary.json')) if os.path.exists(f'{d}/eval_fresh/metrics_summary.json') else None
        rows = [json.loads(l) for l in open(f'{d}/train.jsonl') if l.startswith('{')]
        rows = [r for r in rows if r.get('kind') == 'train']
        hm = statistics.mean(r['loss'][hmkeys] for r in rows[-40:])
        med = statistics.median(r['step_time_s'] for r in rows[5:])
        t = (os.stat(f'{d}/metrics.json').st_mtime - os.stat(f'{d}/config.yaml').st_mtime) / 60
        fs = f"{fr['nd_score']:.4f} / {fr['mean_ap']:.4f} ({fr['mean_dist_aps']['car']:.4f})" if fr else '-'
        print(f"| {s} | {v} | {m['nd_score']:.4f} / {m['mean_ap']:.4f} ({car:.4f}) | {fs} | {hm:.2f} | {t:.1f} min ({med:.3f} s) |")
