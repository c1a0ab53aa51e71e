"""Where the served model's time goes, and what bf16 autocast would give: the figures of
docs/BENCHMARKS.md § "Profile".

    python -m evaluation.profile_model [--checkpoint CKPT] [--town 3003] [--frames 24] [--batch 8]
        [--threads 2] [--json]

On a held-out SynthTown town (``--frames`` database and as many query frames, the default rig):
per-operator self CPU time of the forward pass (torch.profiler, batch ``--batch``), the stages of
the whole path (preprocessing, collate, forward), matmul/convolution FLOPs per frame
(FlopCounterMode), and bf16 autocast against fp32: ms per frame, descriptor drift, top-1 agreement.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch
from torch.profiler import ProfilerActivity, profile

from evaluation.onboard_check import top1, town_frames
from model.batch import collate
from model.checkpoint import DEFAULT_CHECKPOINT
from model.embedder import Embedder
from sensordata.rigs import SYNTHTOWN_CALIBRATION


def _timed(fn, repeats: int) -> float:
    """Best of ``repeats`` wall times (s): the least disturbed by other jobs on a shared machine."""
    best = float("inf")
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - start)
    return best


def profile_model(checkpoint, town: int, frames: int, batch: int, threads: int) -> dict:
    torch.set_num_threads(threads)
    embedder = Embedder.load(checkpoint)
    database, queries = town_frames(town, frames)
    pairs = database + queries
    start = time.perf_counter()
    prepared = [embedder.prepare(i, p, SYNTHTOWN_CALIBRATION) for i, p in pairs]
    preprocess_ms = (time.perf_counter() - start) / len(pairs) * 1000
    batches = [prepared[i : i + batch] for i in range(0, len(prepared), batch)]
    start = time.perf_counter()
    collated = [collate(b) for b in batches]
    collate_ms = (time.perf_counter() - start) / len(pairs) * 1000
    model = embedder.model

    def forward_all(autocast: bool = False):
        with torch.inference_mode(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=autocast):
            return torch.cat([model(b).float() for b in collated]).numpy()

    fp32 = forward_all()
    forward_ms = _timed(forward_all, 3) / len(pairs) * 1000
    bf16 = forward_all(True)
    bf16_ms = _timed(lambda: forward_all(True), 3) / len(pairs) * 1000
    n_db = len(database)
    agree = int((top1(fp32[:n_db], fp32[n_db:]) == top1(bf16[:n_db], bf16[n_db:])).sum())
    cosine = (fp32 * bf16).sum(1) / np.linalg.norm(fp32, axis=1) / np.linalg.norm(bf16, axis=1)

    with torch.inference_mode(), profile(activities=[ProfilerActivity.CPU]) as prof:
        for b in collated:
            model(b)
    total_us = sum(e.self_cpu_time_total for e in prof.key_averages())
    operators = [
        {
            "op": e.key,
            "self_ms_per_frame": round(e.self_cpu_time_total / 1000 / len(pairs), 3),
            "share": round(e.self_cpu_time_total / total_us, 3),
            "calls": e.count,
        }
        for e in sorted(prof.key_averages(), key=lambda e: -e.self_cpu_time_total)[:15]
    ]
    from torch.utils.flop_counter import FlopCounterMode

    with torch.inference_mode(), FlopCounterMode(display=False) as counter:
        model(collated[0])
    gflop = counter.get_total_flops() / 1e9 / len(batches[0])
    return {
        "checkpoint": str(checkpoint),
        "town": town,
        "frames": len(pairs),
        "batch": batch,
        "torch_threads": threads,
        "load_average_1m": round(os.getloadavg()[0], 2),
        "stages_ms_per_frame": {
            "preprocess": round(preprocess_ms, 2),
            "collate": round(collate_ms, 3),
            "forward_fp32": round(forward_ms, 2),
            "forward_bf16_autocast": round(bf16_ms, 2),
        },
        "gflop_per_frame_matmul_conv": round(gflop, 3),
        "gflops_achieved_fp32": round(gflop / (forward_ms / 1000), 1),
        "bf16_vs_fp32": {
            "max_abs_diff": float(np.abs(bf16 - fp32).max()),
            "min_cosine": float(cosine.min()),
            "top1_agreement": f"{agree}/{len(queries)}",
        },
        "operators": operators,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m evaluation.profile_model", description=__doc__)
    parser.add_argument("--checkpoint", default=DEFAULT_CHECKPOINT)
    parser.add_argument("--town", type=int, default=3003)
    parser.add_argument("--frames", type=int, default=24)
    parser.add_argument("--batch", type=int, default=8)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    report = profile_model(args.checkpoint, args.town, args.frames, args.batch, args.threads)
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    print(json.dumps({k: v for k, v in report.items() if k != "operators"}, indent=2))
    print(f"{'operator':40s} {'ms/frame':>9s} {'share':>6s} {'calls':>6s}")
    for op in report["operators"]:
        print(f"{op['op'][:40]:40s} {op['self_ms_per_frame']:9.3f} {op['share']:6.1%} {op['calls']:6d}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
