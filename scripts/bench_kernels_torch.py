#!/usr/bin/env python3
"""PyTorch side of the issue-6 kernel benchmark (crates/bevcon-layers/benches/train_step.rs).

Same nets, same step: the reference net (4 stages of conv3x3 s2 + BN + ReLU and a residual block
of two conv3x3 + BN, channels 32/64/128/256, 1x1 head, MSE loss, AdamW, BN in training mode,
batch 6x3x128x352 fp32) and torchvision's ResNet-50 trunk (to layer4, loss mean(y^2), AdamW) at
6x3x256x704. Prints forward / backward / optimizer / total ms per step (mean over the timed
steps) and the peak RSS, with the RSS right after `import torch` for reference.

    /work/venvs/torch/bin/python scripts/bench_kernels_torch.py [--nets ref,resnet50] [--steps 3] [--warmup 1] [--threads 2]
Each net runs in its own subprocess so each peak RSS is its own; the subprocesses get the same
glibc malloc settings as the Rust bench's (MALLOC_MMAP_THRESHOLD_ etc.).
"""
import argparse
import os
import resource
import subprocess
import sys
import time


def rss_now_mb():
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def peak_rss_mb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def child(net, steps, warmup, threads):
    import torch
    import torch.nn as nn

    import_rss = rss_now_mb()
    torch.set_num_threads(threads)
    torch.manual_seed(0)

    class RefNet(nn.Module):
        def __init__(self):
            super().__init__()
            layers = []
            cin = 3
            for c in (32, 64, 128, 256):
                layers.append(nn.ModuleList([
                    nn.Conv2d(cin, c, 3, 2, 1, bias=False), nn.BatchNorm2d(c),
                    nn.Conv2d(c, c, 3, 1, 1, bias=False), nn.BatchNorm2d(c),
                    nn.Conv2d(c, c, 3, 1, 1, bias=False), nn.BatchNorm2d(c),
                ]))
                cin = c
            self.stages = nn.ModuleList(layers)
            self.head = nn.Conv2d(256, 16, 1)

        def forward(self, x):
            h = x
            for c0, b0, c1, b1, c2, b2 in self.stages:
                h = torch.relu(b0(c0(h)))
                r = torch.relu(b1(c1(h)))
                r = b2(c2(r))
                h = torch.relu(r + h)
            return self.head(h)

    if net == "ref":
        model = RefNet()
        x = torch.randn(6, 3, 128, 352)
        target = torch.randn(6, 16, 8, 22)
        loss_fn = lambda y: ((y - target) ** 2).mean()
    elif net == "resnet50":
        import torchvision
        r = torchvision.models.resnet50(weights=None)
        model = nn.Sequential(r.conv1, r.bn1, r.relu, r.maxpool, r.layer1, r.layer2, r.layer3, r.layer4)
        x = torch.randn(6, 3, 256, 704)
        loss_fn = lambda y: (y ** 2).mean()
    else:
        raise SystemExit(f"unknown net {net}")
    model.train()
    opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.01)
    acc = [0.0] * 4
    cpu = 0.0
    for step in range(warmup + steps):
        c0 = time.process_time()
        t0 = time.perf_counter()
        y = model(x)
        loss = loss_fn(y)
        loss.item()
        t1 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        t2 = time.perf_counter()
        opt.step()
        t3 = time.perf_counter()
        f, b, o, tot = (t1 - t0) * 1e3, (t2 - t1) * 1e3, (t3 - t2) * 1e3, (t3 - t0) * 1e3
        print(f"  {net} torch step {step}: fwd {f:.1f} bwd {b:.1f} opt {o:.1f} total {tot:.1f} ms", file=sys.stderr)
        if step >= warmup:
            cpu += (time.process_time() - c0) * 1e3 / steps
            for i, v in enumerate((f, b, o, tot)):
                acc[i] += v / steps
    print(f"RESULT {net} torch {acc[0]:.1f} {acc[1]:.1f} {acc[2]:.1f} {acc[3]:.1f} {peak_rss_mb():.0f} import_rss {import_rss:.0f} cpu_ms {cpu:.1f}")


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--nets", default="ref,resnet50")
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--child", default=None)
    a = ap.parse_args()
    if a.child:
        child(a.child, a.steps, a.warmup, a.threads)
        return
    rows = []
    for net in a.nets.split(","):
        env = dict(os.environ, MALLOC_MMAP_THRESHOLD_="33554432", MALLOC_TRIM_THRESHOLD_="4294967296", MALLOC_TOP_PAD_="67108864")
        out = subprocess.run([sys.executable, __file__, "--child", net, "--steps", str(a.steps), "--warmup", str(a.warmup), "--threads", str(a.threads)], stdout=subprocess.PIPE, text=True, env=env)
        line = next((l for l in out.stdout.splitlines() if l.startswith("RESULT")), f"RESULT {net} torch failed rc={out.returncode}")
        print(line, flush=True)
        rows.append(line.split())
    print("\n| net | impl | fwd ms | bwd ms | opt ms | total ms/step | peak RSS MB | RSS after import MB | CPU ms/step |\n|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        if len(r) >= 11:
            print(f"| {r[1]} | torch | {r[3]} | {r[4]} | {r[5]} | {r[6]} | {r[7]} | {r[9]} | {r[11]} |")


if __name__ == "__main__":
    main()
