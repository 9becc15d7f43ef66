"""Paired differences over seeds with a 95 % Student-t interval, as `bevcon ablate` reports them
(crates/bevcon-cli/src/cmd/ablate.rs: mean of variant - baseline per seed, half width
t(0.975, n-1) * sd / sqrt(n)), for tables whose runs are not all in one ablate folder (e.g.
Table I's rows measured in different sessions; docs/results.md names each value's run).

Usage: python3 scripts/paired_t.py BASELINE VARIANT [VARIANT ...]
  each argument NAME=v_seed0,v_seed1,...  (the same seeds, in the same order, for every argument)
Prints one row per variant: the per-seed differences, their mean and the interval."""
import math
import statistics
import sys

# t(0.975, df) for df = 1..30 (the table ablate uses).
T975 = [12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228, 2.201, 2.179, 2.160, 2.145, 2.131,
        2.120, 2.110, 2.101, 2.093, 2.086, 2.080, 2.074, 2.069, 2.064, 2.060, 2.056, 2.052, 2.048, 2.045, 2.042]


def parse(arg):
    name, _, vals = arg.partition('=')
    if not vals:
        sys.exit(f'paired_t.py: `{arg}` is not NAME=v0,v1,...')
    return name, [float(v) for v in vals.split(',')]


def main():
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    base_name, base = parse(sys.argv[1])
    for arg in sys.argv[2:]:
        name, vals = parse(arg)
        if len(vals) != len(base):
            sys.exit(f'paired_t.py: {name} has {len(vals)} seeds, {base_name} {len(base)}')
        d = [v - b for v, b in zip(vals, base)]
        mean = statistics.mean(d)
        per = ' / '.join(f'{x:+.4f}' for x in d)
        if len(d) < 2:
            print(f'{name} - {base_name}: {per}; mean {mean:+.4f} (one seed: no interval)')
            continue
        hw = T975[min(len(d) - 1, len(T975)) - 1] * statistics.stdev(d) / math.sqrt(len(d))
        print(f'{name} - {base_name}: {per}; mean {mean:+.4f} [{mean - hw:+.4f}, {mean + hw:+.4f}]'
              f'  (means {statistics.mean(vals):.4f} vs {statistics.mean(base):.4f})')


if __name__ == '__main__':
    main()
