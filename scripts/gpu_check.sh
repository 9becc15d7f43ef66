#!/usr/bin/env bash
# One-command GPU check for a machine with a GPU and no network. It carries nothing but a
# `bevcon` binary built elsewhere with `--features cuda` (scripts/cuda_build.sh) and this
# repository's configs/.
#
#   bash scripts/gpu_check.sh --bin target/cuda/bevcon-cuda.xz [--out DIR] [--device cuda:0]
#        [--steps 20] [--timing-steps 4] [--timing-configs "configs/a.yaml configs/b.yaml"]
#        [--synth-size 1600x900] [--loss-rtol 2e-2] [--first-step-rtol 1e-3]
#   bash scripts/gpu_check.sh --cpu-only [--bin target/debug/bevcon] ...   (what CI's test runs)
#
# 1. Loss agreement: the tiny test config (configs/test/bevformer_e2e.yaml, BEVCon on, its
#    synthetic dataset made on first use) trained --steps steps from one seed on the CPU and on
#    --device; the losses of every step compared. Tolerance: step 1 (same initial weights, one
#    forward) |dev - cpu| <= first-step-rtol * max(1, |cpu|) for every term; steps 2.. the
#    total within loss-rtol * max(1, |cpu|) (float reduction order differs between the
#    backends, and training amplifies it step by step). With --cpu-only the second run is
#    on the CPU too and must equal the first bit for bit (the check of the check).
# 2. Step time and peak GPU memory: each --timing-configs config (default: the three families'
#    reference configs, bevformer_tiny, bevdet_r50, sparse4d_r101) at full size, batch as in
#    the config, on a synthetic dataset this script generates (`bevcon data synth`, 2 scenes x
#    4 samples at --synth-size), --timing-steps steps; the mean step time excludes step 1
#    (warm-up: kernel loading, allocator growth). Peak memory: nvidia-smi's memory.used polled
#    every 100 ms, minus its value before the run (null when nvidia-smi is absent; --cpu-only
#    records the process's peak RSS instead, from /usr/bin/time when present).
# 3. One JSON report: DIR/gpu_check.json (and each run's train.jsonl and log under DIR/runs).
# Exit status: 0 when every run finished and the losses agree, 1 otherwise (the report is
# written either way).
set -uo pipefail

ROOT_DIR="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
BIN=""
OUT="gpu_check_out"
DEVICE="cuda:0"
STEPS=20
TIMING_STEPS=4
TIMING_CONFIGS="configs/bevformer_tiny.yaml configs/bevdet_r50.yaml configs/sparse4d_r101.yaml"
TIMING_SET=0
SYNTH_SIZE="1600x900"
LOSS_RTOL="2e-2"
FIRST_RTOL="1e-3"
CPU_ONLY=0
TINY_CONFIG="configs/test/bevformer_e2e.yaml"

while [[ $# -gt 0 ]]; do
    case "$1" in
        --bin) BIN="$2"; shift 2 ;;
        --out) OUT="$2"; shift 2 ;;
        --device) DEVICE="$2"; shift 2 ;;
        --steps) STEPS="$2"; shift 2 ;;
        --timing-steps) TIMING_STEPS="$2"; shift 2 ;;
        --timing-configs) TIMING_CONFIGS="$2"; TIMING_SET=1; shift 2 ;;
        --synth-size) SYNTH_SIZE="$2"; shift 2 ;;
        --loss-rtol) LOSS_RTOL="$2"; shift 2 ;;
        --first-step-rtol) FIRST_RTOL="$2"; shift 2 ;;
        --tiny-config) TINY_CONFIG="$2"; shift 2 ;;
        --cpu-only) CPU_ONLY=1; shift ;;
        -h|--help) sed -n 2,32p "$0"; exit 0 ;;
        *) echo "gpu_check.sh: unknown argument '$1' (see --help)" >&2; exit 2 ;;
    esac
done

if [[ $CPU_ONLY == 1 ]]; then
    DEVICE=cpu
    # Full-size CPU steps take minutes: in CPU mode only the configs asked for are timed.
    [[ $TIMING_SET == 1 ]] || TIMING_CONFIGS=""
fi
if [[ -z "$BIN" ]]; then
    for b in "$ROOT_DIR/target/cuda/release/bevcon" "$ROOT_DIR/target/release/bevcon" "$ROOT_DIR/target/debug/bevcon"; do
        [[ -x "$b" ]] && { BIN="$b"; break; }
    done
fi
if [[ "$BIN" == *.xz && -f "$BIN" ]]; then
    # cuda_build.sh's carried form: stripped and xz-compressed.
    mkdir -p "${TMPDIR:-/tmp}/bevcon-gpu-check"
    xz -dc "$BIN" > "${TMPDIR:-/tmp}/bevcon-gpu-check/bevcon" && chmod +x "${TMPDIR:-/tmp}/bevcon-gpu-check/bevcon"
    BIN="${TMPDIR:-/tmp}/bevcon-gpu-check/bevcon"
fi
[[ -n "$BIN" && -x "$BIN" ]] || { echo "gpu_check.sh: no bevcon binary (give --bin)" >&2; exit 2; }
command -v python3 >/dev/null || { echo "gpu_check.sh: python3 is needed for the report" >&2; exit 2; }
cd "$ROOT_DIR"
mkdir -p "$OUT/runs"
OUT="$(cd "$OUT" && pwd)"
WORK="$OUT/work"
mkdir -p "$WORK"
# The binary links the CUDA libraries dynamically: next to it (cuda_build.sh's cuda-root/lib
# carried along) or PyTorch's wheels on the GPU machine.
for d in "$(dirname "$BIN")/cuda-lib" "$ROOT_DIR"/target/cuda-venv-cu13/cuda-root/lib; do
    [[ -d "$d" ]] && export LD_LIBRARY_PATH="$d${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
done
if [[ $CPU_ONLY == 0 ]]; then
    for site in $(python3 -c 'import site,sys; print(" ".join(site.getsitepackages()))' 2>/dev/null); do
        for d in "$site"/nvidia/cu13/lib "$site"/nvidia/*/lib; do
            [[ -d "$d" ]] && export LD_LIBRARY_PATH="${LD_LIBRARY_PATH:+$LD_LIBRARY_PATH:}$d"
        done
    done
fi

HAVE_SMI=0
command -v nvidia-smi >/dev/null && nvidia-smi -L >/dev/null 2>&1 && HAVE_SMI=1

# Runs `bevcon train` with the given overrides into $OUT/runs/NAME; records rc, wall time,
# peak memory (GPU: nvidia-smi, else RSS) in $OUT/runs/NAME/check.json.
train_run() {
    local name="$1" config="$2" device="$3"; shift 3
    local dir="$OUT/runs/$name"
    rm -rf "$dir"; mkdir -p "$dir"
    local sets=(--set "train.device=$device" --set "train.final_eval=false"
                --set "train.validation.every_n_steps=0" --set "train.validation.every_epoch=false"
                --set "train.checkpoint.every_n_steps=0" --set "train.checkpoint.at_end=false"
                --set "train.log_every=1")
    local base=0 smi_pid=""
    if [[ $HAVE_SMI == 1 && "$device" != cpu ]]; then
        base=$(nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -i 0 | head -n 1)
        nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -i 0 -lms 100 > "$dir/gpu_mem.log" 2>/dev/null &
        smi_pid=$!
    fi
    local t0 t1 rc timer=()
    [[ -x /usr/bin/time ]] && timer=(/usr/bin/time -f "%M" -o "$dir/rss_kb")
    t0=$(date +%s.%N)
    "${timer[@]}" "$BIN" train --quiet --config "$config" "${sets[@]}" "$@" --out "$dir/out" > "$dir/log" 2>&1
    rc=$?
    t1=$(date +%s.%N)
    [[ -n "$smi_pid" ]] && { kill "$smi_pid" 2>/dev/null; wait "$smi_pid" 2>/dev/null; }
    python3 - "$dir" "$name" "$config" "$device" "$rc" "$t0" "$t1" "$base" <<'EOF'
import json, os, sys
d, name, config, device, rc, t0, t1, base = sys.argv[1:]
out = {"name": name, "config": config, "device": device, "rc": int(rc), "wall_s": float(t1) - float(t0)}
log = os.path.join(d, "out", "train.jsonl")
recs = []
if os.path.exists(log):
    for line in open(log):
        try:
            r = json.loads(line)
        except ValueError:
            continue
        if r.get("kind") == "train":
            recs.append(r)
out["steps"] = len(recs)
out["losses"] = [r["loss"] for r in recs]
times = [r["step_time_s"] for r in recs]
out["step_time_s"] = times
out["mean_step_time_s_after_first"] = (sum(times[1:]) / len(times[1:])) if len(times) > 1 else None
mem = os.path.join(d, "gpu_mem.log")
if os.path.exists(mem):
    vals = [float(x) for x in open(mem).read().split() if x.replace(".", "").isdigit()]
    out["gpu_mem_peak_mib"] = (max(vals) - float(base)) if vals else None
    out["gpu_mem_samples"] = len(vals)
else:
    out["gpu_mem_peak_mib"] = None
rss = os.path.join(d, "rss_kb")
out["peak_rss_mib"] = None
if os.path.exists(rss):
    try:
        out["peak_rss_mib"] = int(open(rss).read().split()[-1]) / 1024.0
    except (ValueError, IndexError):
        pass
if int(rc) != 0:
    out["log_tail"] = open(os.path.join(d, "log"), errors="replace").read()[-3000:]
json.dump(out, open(os.path.join(d, "check.json"), "w"), indent=1)
EOF
    echo "[gpu_check] $name ($device): rc=$rc" >&2
}

# 1. Loss agreement on the tiny config (the dataset is synthesised on first use).
TINY_SETS=(--set "data.dataroot=$WORK/tiny_data" --set "train.max_steps=$STEPS")
train_run tiny_cpu "$TINY_CONFIG" cpu "${TINY_SETS[@]}"
if [[ $CPU_ONLY == 1 ]]; then
    train_run tiny_dev "$TINY_CONFIG" cpu "${TINY_SETS[@]}"
else
    train_run tiny_dev "$TINY_CONFIG" "$DEVICE" "${TINY_SETS[@]}"
fi

# 2. Full-size step time and memory.
TIMED=()
if [[ -n "$TIMING_CONFIGS" ]]; then
    SYN="$WORK/synth_full"
    if [[ ! -f "$SYN/v1.0-synth/sample.json" ]]; then
        "$BIN" data synth --out "$SYN" --scenes 2 --samples-per-scene 4 --image-size "$SYNTH_SIZE" \
            --val-fraction 0.5 --seed 1 --quiet --no-stats > "$WORK/synth.log" 2>&1 \
            || echo "[gpu_check] bevcon data synth failed: $(tail -n 3 "$WORK/synth.log")" >&2
    fi
    for c in $TIMING_CONFIGS; do
        n="time_$(basename "$c" .yaml)"
        train_run "$n" "$c" "$DEVICE" --set "data.dataroot=$SYN" --set "data.version=v1.0-synth" \
            --set "data.train_split=synth_train" --set "data.val_split=synth_val" \
            --set "data.synth=null" --set "train.max_steps=$TIMING_STEPS" --set "train.pretrained=[]" \
            --set "data.loader.threads=4"
        TIMED+=("$n")
    done
fi

# 3. The report.
python3 - "$OUT" "$BIN" "$DEVICE" "$CPU_ONLY" "$STEPS" "$LOSS_RTOL" "$FIRST_RTOL" "$HAVE_SMI" "${TIMED[@]}" <<'EOF'
import json, os, platform, subprocess, sys, time
out, binary, device, cpu_only, steps, rtol, first_rtol, have_smi = sys.argv[1:9]
timed = sys.argv[9:]
cpu_only, steps, rtol, first_rtol = cpu_only == "1", int(steps), float(rtol), float(first_rtol)
load = lambda n: json.load(open(os.path.join(out, "runs", n, "check.json")))
a, b = load("tiny_cpu"), load("tiny_dev")
rows, ok, worst = [], a["rc"] == 0 and b["rc"] == 0 and a["steps"] == steps and b["steps"] == steps, 0.0
for i, (la, lb) in enumerate(zip(a["losses"], b["losses"])):
    terms = sorted(set(la) | set(lb)) if i == 0 else ["total"]
    for t in terms:
        x, y = la.get(t), lb.get(t)
        if x is None or y is None:
            ok = False
            rows.append({"step": i + 1, "term": t, "cpu": x, "device": y, "ok": False})
            continue
        tol = 0.0 if cpu_only else (first_rtol if i == 0 else rtol) * max(1.0, abs(x))
        d = abs(x - y)
        worst = max(worst, d / max(1.0, abs(x)))
        good = d <= tol
        ok &= good
        if t == "total" or not good:
            rows.append({"step": i + 1, "term": t, "cpu": x, "device": y, "abs_diff": d, "tol": tol, "ok": good})
gpu = None
if have_smi == "1":
    try:
        gpu = subprocess.run(["nvidia-smi", "--query-gpu=name,memory.total,driver_version", "--format=csv,noheader"],
                             capture_output=True, text=True, timeout=30).stdout.strip()
    except Exception as e:  # noqa: BLE001 (the report says what happened)
        gpu = f"nvidia-smi failed: {e}"
timing = []
for n in timed:
    r = load(n)
    timing.append({k: r.get(k) for k in ["config", "device", "rc", "steps", "mean_step_time_s_after_first", "step_time_s",
                                         "gpu_mem_peak_mib", "peak_rss_mib", "wall_s", "log_tail"] if k in r})
    ok &= r["rc"] == 0
report = {
    "kind": "bevcon gpu_check",
    "time": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    "mode": "cpu-only" if cpu_only else "gpu",
    "binary": binary,
    "device": device,
    "gpu": gpu,
    "host": platform.node(),
    "cpu_count": os.cpu_count(),
    "loss_agreement": {
        "config": a["config"], "steps": steps,
        "tolerance": "bit-identical (cpu vs cpu)" if cpu_only else
            f"step 1 every term |d| <= {first_rtol} * max(1, |cpu|); steps 2.. total |d| <= {rtol} * max(1, |cpu|)",
        "max_rel_diff": worst, "ok": ok if not timed else None,
        "cpu": {k: a.get(k) for k in ["rc", "steps", "wall_s", "mean_step_time_s_after_first", "log_tail"] if k in a},
        "device_run": {k: b.get(k) for k in ["rc", "steps", "wall_s", "mean_step_time_s_after_first", "gpu_mem_peak_mib", "log_tail"] if k in b},
        "rows": rows,
    },
    "timing": timing,
    "ok": ok,
}
report["loss_agreement"]["ok"] = all(r["ok"] for r in rows) and a["rc"] == 0 and b["rc"] == 0 and a["steps"] == steps == b["steps"]
json.dump(report, open(os.path.join(out, "gpu_check.json"), "w"), indent=1)
print(json.dumps({"ok": ok, "loss_agreement_ok": report["loss_agreement"]["ok"], "max_rel_diff": worst,
                  "timing": [(t["config"], t["rc"], t.get("mean_step_time_s_after_first"), t.get("gpu_mem_peak_mib")) for t in timing]}))
sys.exit(0 if ok else 1)
EOF
