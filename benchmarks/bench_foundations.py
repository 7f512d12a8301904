"""Speed and memory of the renderer and the Chamfer distance against their plain baselines.

    python benchmarks/bench_foundations.py                 # the whole table (a few minutes on 2 cores)
    python benchmarks/bench_foundations.py --threads 1 --only sgf   # sgf's rows only, one thread

Renderer: sgf.render_gaussians vs tests/oracles.render_dense (every Gaussian against every
pixel) on a tabletop-like scene: a table top and three boxes covered with Gaussians (scales
3-12 mm, opacities 0.5-1), seen by a 64x64 camera 0.8 m away looking down at 45 degrees.
Chamfer: sgf.chamfer_distance (its grid search) vs the chunked scan it falls back on
(sgf._nearest_scan for every point) and a torch.cdist one (the full N x M distance matrix).

Each case runs in a fresh subprocess with torch.set_num_threads(--threads, default 2). Memory
is the process's peak resident set size during one forward+backward minus its resident size just
before (Linux: the high-water mark is reset through /proc/self/clear_refs, read back as VmHWM),
so it counts everything the call allocates, torch's allocator included. Times are the median of
a few runs after one warm-up; "fwd" builds the autograd graph as training does.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import statistics
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path[:0] = [ROOT, os.path.join(ROOT, "tests")]

RENDER_SIZES = (512, 2048, 8192)
CHAMFER_SIZES = (1024, 4096, 16384)
TARGET_RENDER_SPEEDUP = 15.0  # fwd+bwd at N = 2048, sgf vs dense
TARGET_CHAMFER_MB = 100.0  # extra memory at 16384 points
TARGET_CHAMFER_MS = 150.0  # fwd+bwd at 16384 points, one thread


# ----------------------------------------------------------------------------------------------
# Inputs
# ----------------------------------------------------------------------------------------------

def tabletop_gaussians(n: int, seed: int = 0):
    """n Gaussians on a 0.6 m x 0.6 m table top and on the faces of three boxes standing on it."""
    import torch
    g = torch.Generator().manual_seed(seed)
    boxes = [((0.0, 0.0), (0.04, 0.04, 0.04), (0.9, 0.1, 0.1)),  # (centre xy, half extents, rgb)
             ((0.12, 0.06), (0.025, 0.05, 0.025), (0.1, 0.8, 0.2)),
             ((-0.1, 0.1), (0.03, 0.03, 0.06), (0.2, 0.3, 0.9))]
    # surfaces: (origin, edge a, edge b, rgb); the table first, then each box's top and 4 sides
    surfaces = [((-0.3, -0.3, 0.0), (0.6, 0, 0), (0, 0.6, 0), (0.6, 0.5, 0.35))]
    for (cx, cy), (hx, hy, hz), rgb in boxes:
        lo = (cx - hx, cy - hy, 0.0)
        surfaces += [((lo[0], lo[1], 2 * hz), (2 * hx, 0, 0), (0, 2 * hy, 0), rgb),
                     (lo, (2 * hx, 0, 0), (0, 0, 2 * hz), rgb),
                     ((lo[0], cy + hy, 0.0), (2 * hx, 0, 0), (0, 0, 2 * hz), rgb),
                     (lo, (0, 2 * hy, 0), (0, 0, 2 * hz), rgb),
                     ((cx + hx, lo[1], 0.0), (0, 2 * hy, 0), (0, 0, 2 * hz), rgb)]
    o, a, b, c = (torch.tensor([s[i] for s in surfaces], dtype=torch.float32) for i in range(4))
    area = torch.linalg.cross(a, b).norm(dim=1)
    k = torch.multinomial(area, n, replacement=True, generator=g)  # [n] surface per Gaussian
    st = torch.rand(n, 2, generator=g)
    means = o[k] + st[:, :1] * a[k] + st[:, 1:] * b[k]
    quats = torch.randn(n, 4, generator=g)
    scales = 0.003 + 0.009 * torch.rand(n, 3, generator=g)  # 3-12 mm
    opacities = 0.5 + 0.5 * torch.rand(n, generator=g)
    colors = (c[k] + 0.05 * torch.randn(n, 3, generator=g)).clamp(0, 1)
    return means, quats, scales, opacities, colors


def tabletop_camera():
    import synthetic  # tests/synthetic.py: look-at cameras
    d = 0.8 / math.sqrt(2)
    return synthetic.look_at((0.0, -d, d), (0.0, 0.0, 0.0), fov_deg=60.0, width=64, height=64)


# ----------------------------------------------------------------------------------------------
# One case, in its own process
# ----------------------------------------------------------------------------------------------

def _vm(key: str) -> float:
    """VmRSS / VmHWM of this process, in MB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024
    raise RuntimeError(key)


def run_case(kind: str, impl: str, size: int, threads: int) -> dict:
    import gc

    import torch
    torch.set_num_threads(threads)
    import oracles
    import sgf

    if kind == "render":
        means, quats, scales, opacities, colors = tabletop_gaussians(size)
        camera = tabletop_camera()
        fn = sgf.render_gaussians if impl == "sgf" else oracles.render_dense
        leaves = [t.requires_grad_(True) for t in (means, quats, scales, opacities, colors)]

        def forward():
            out = fn(*leaves, camera)
            return out["rgb"].sum() + out["coverage"].sum() + out["depth"].sum()
    else:
        g = torch.Generator().manual_seed(0)
        x = torch.randn(size, 3, generator=g).requires_grad_(True)
        y = torch.randn(size, 3, generator=g) * 0.9 + 0.05
        leaves = [x]

        def forward():
            if impl == "sgf":
                return sgf.chamfer_distance(x, y)
            if impl == "scan":
                return (((x - y[sgf._nearest_scan(x, y)]) ** 2).sum(1).mean()
                        + ((y - x[sgf._nearest_scan(y, x)]) ** 2).sum(1).mean())
            d2 = torch.cdist(x, y) ** 2  # [N,M]
            return d2.min(1).values.mean() + d2.min(0).values.mean()

    def step(backward: bool):
        for t in leaves:
            t.grad = None
        loss = forward()
        if backward:
            loss.backward()
        return loss

    gc.collect()
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # reset the peak-RSS high-water mark
    base = _vm("VmRSS")
    step(True)  # doubles as the warm-up
    peak = _vm("VmHWM") - base

    def median_time(backward: bool) -> float:
        times = []
        for _ in range(5):
            t0 = time.perf_counter()
            step(backward)
            times.append(time.perf_counter() - t0)
            if sum(times) > 20 and len(times) >= 3:
                break
        return statistics.median(times)

    return {"fwd_ms": 1e3 * median_time(False), "fwdbwd_ms": 1e3 * median_time(True), "peak_mb": peak}


# ----------------------------------------------------------------------------------------------
# The table
# ----------------------------------------------------------------------------------------------

def main(threads: int, only: str | None):
    cases = [("render", impl, n) for n in RENDER_SIZES for impl in ("sgf", "dense")]
    cases += [("chamfer", impl, n) for n in CHAMFER_SIZES for impl in ("sgf", "scan", "cdist")]
    cases = [c for c in cases if only is None or only in c]
    results = {}
    print(f"{'case':8} {'impl':6} {'size':>6} {'fwd ms':>10} {'fwd+bwd ms':>11} {'peak extra MB':>14}")
    for kind, impl, size in cases:
        proc = subprocess.run([sys.executable, __file__, "--threads", str(threads), "--case", kind, impl,
                               str(size)],
                              capture_output=True, text=True)
        if proc.returncode != 0:
            print(f"{kind:8} {impl:6} {size:>6} failed: {proc.stderr.strip().splitlines()[-1:]}")
            continue
        r = json.loads(proc.stdout.strip().splitlines()[-1])
        results[kind, impl, size] = r
        print(f"{kind:8} {impl:6} {size:>6} {r['fwd_ms']:10.1f} {r['fwdbwd_ms']:11.1f} {r['peak_mb']:14.1f}",
              flush=True)
    print()
    print("memory: peak RSS during one fwd+bwd minus RSS just before, fresh process per case "
          f"(/proc/self/clear_refs + VmHWM); times: median after a warm-up, {threads} thread(s)")
    for n in RENDER_SIZES:
        if ("render", "sgf", n) in results and ("render", "dense", n) in results:
            s = results["render", "dense", n]["fwdbwd_ms"] / results["render", "sgf", n]["fwdbwd_ms"]
            note = ""
            if n == 2048:
                note = f"  (target >= {TARGET_RENDER_SPEEDUP:.0f}x: {'met' if s >= TARGET_RENDER_SPEEDUP else 'NOT met'})"
            print(f"render fwd+bwd speed-up over dense at N={n}: {s:.1f}x{note}")
    r = results.get(("chamfer", "sgf", 16384))
    if r:
        ok = "met" if r["peak_mb"] < TARGET_CHAMFER_MB else "NOT met"
        print(f"chamfer extra memory at 16384 points: {r['peak_mb']:.0f} MB "
              f"(target < {TARGET_CHAMFER_MB:.0f} MB: {ok})")
        ok = "met" if r["fwdbwd_ms"] <= TARGET_CHAMFER_MS else "NOT met"
        note = f" (target <= {TARGET_CHAMFER_MS:.0f} ms at 1 thread: {ok})" if threads == 1 else ""
        print(f"chamfer fwd+bwd at 16384 points: {r['fwdbwd_ms']:.0f} ms{note}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description="Speed and memory of sgf's renderer and Chamfer "
                                     "distance against their dense baselines.")
    parser.add_argument("--threads", type=int, default=2, help="torch threads per case (default 2)")
    parser.add_argument("--only", choices=["render", "chamfer", "sgf", "dense", "scan", "cdist"],
                        help="run only the cases of one kind or one implementation")
    parser.add_argument("--case", nargs=3, metavar=("KIND", "IMPL", "SIZE"),
                        help="run one case in this process and print it as JSON (used internally)")
    args = parser.parse_args()
    if args.case:
        kind, impl, size = args.case
        print(json.dumps(run_case(kind, impl, int(size), args.threads)))
    else:
        main(args.threads, args.only)
