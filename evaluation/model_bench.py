"""`prfusion bench model [--json]`: descriptor throughput and peak memory of every variant.

All variants are measured side by side in one run, each in a fresh child process (so its peak
memory is its own), on the same frames: a SynthTown render when one is given (``--dataset``) or
cached under var/cache, else synthetic street-like frames of the same size (320×240, ~30k points).
Frames/s counts the whole `Embedder.embed` path (preprocessing + network), at batch 1 and 16.
Weights are random: throughput does not depend on their values.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import platform
import resource
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from model.checkpoint import DEFAULT_CHECKPOINT
from model.config import VARIANTS

PAPER_A100_FPS = {"late-fusion": 95.0, "prfusion": 65.0, "prfusion++": 40.0}


def machine_line() -> str:
    """What the figures ran on, with torch's CPU capability: AVX2 and AVX-512(-BF16) hosts of the same core
    count differ by up to 10x with bf16 (docs/BENCHMARKS.md)."""
    import torch

    capability = torch.backends.cpu.get_cpu_capability()
    return f"{platform.machine()}, {mp.cpu_count()} CPU cores ({capability}), no GPU used"


def synthetic_frames(n: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    frames = []
    for _ in range(n):
        image = rng.integers(0, 256, (240, 320, 3), dtype=np.uint8)
        m = 30_000
        ang, rad = rng.uniform(-np.pi, np.pi, m), rng.uniform(2.0, 100.0, m)
        z = np.where(rng.random(m) < 0.5, -1.8, rng.uniform(-1.8, 8.0, m))
        pts = np.stack([rad * np.cos(ang), rad * np.sin(ang), z, rng.random(m)], axis=1).astype(np.float32)
        frames.append((image, pts))
    return frames


def dataset_frames(directory: Path, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    from sensordata.registry import open_dataset

    run = open_dataset(directory).database_runs[0]
    return [(run[i].image, run[i].points) for i in range(min(n, len(run)))]


def _rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _measure(variant: str, frames, threads: int, repeats: int, queue) -> None:
    import torch

    torch.set_num_threads(threads)
    from model.checkpoint import build_model, file_sha256, save_checkpoint  # noqa: F401
    from model.config import load_config
    from model.embedder import Embedder
    from sensordata.rigs import SYNTHTOWN_CALIBRATION

    config = load_config(variant)
    torch.manual_seed(0)
    embedder = Embedder(build_model(config), config, checkpoint_sha256="untrained")
    calibs = [SYNTHTOWN_CALIBRATION] * len(frames)
    images, points = [f[0] for f in frames], [f[1] for f in frames]
    embedder.embed(images[:2], points[:2], calibs[:2])  # warm-up
    baseline = _rss_mib()
    result = {
        "variant": variant,
        "descriptor_dim": embedder.descriptor_dim,
        "parameters": sum(p.numel() for p in embedder.model.parameters()),
    }
    for batch in (1, 16):
        embedder.max_batch = batch
        n = min(len(frames), batch * repeats if batch > 1 else repeats * 4)
        start = time.perf_counter()
        embedder.embed(images[:n], points[:n], calibs[:n])
        result[f"fps_b{batch}"] = round(n / (time.perf_counter() - start), 2)
    prepared = [
        embedder.prepare(i, p, c) for i, p, c in zip(images[:16], points[:16], calibs[:16], strict=True)
    ]
    start = time.perf_counter()
    for _ in range(repeats):
        embedder.embed_prepared(prepared)
    result["network_fps_b16"] = round(16 * repeats / (time.perf_counter() - start), 2)
    start = time.perf_counter()
    for i, p, c in zip(images[:16], points[:16], calibs[:16], strict=True):
        embedder.prepare(i, p, c)
    result["preprocess_ms_per_frame"] = round((time.perf_counter() - start) / 16 * 1000, 2)
    result["peak_rss_mib"] = round(_rss_mib(), 1)
    result["peak_rss_over_idle_mib"] = round(_rss_mib() - baseline, 1)
    queue.put(result)


RUNTIMES = ("torch", "torch-bf16", "onnx")  # eager fp32, eager with bf16 autocast, ONNX Runtime


def _measure_runtime(
    variant: str, checkpoint: str, onnx_dir: str, runtime: str, threads: int, frames, repeats: int, queue
):
    """One (runtime, threads) cell of ``--runtime``: frames/s at batch 1, 8, 16 with and without
    preprocessing, the checkpoint's weights (the ONNX graph is exported from them)."""
    from sensordata.rigs import SYNTHTOWN_CALIBRATION

    if runtime.startswith("torch"):
        import torch

        torch.set_num_threads(threads)
        from model.embedder import Embedder

        embedder = Embedder.load(checkpoint, precision="bf16" if runtime == "torch-bf16" else "fp32")

        def prepare(image, points):
            return embedder.prepare(image, points, SYNTHTOWN_CALIBRATION)

        def network(prepared):
            embedder.max_batch = len(prepared)
            return embedder.embed_prepared(prepared)
    else:
        from onboard import Extractor

        extractor = Extractor(onnx_dir, threads=threads)
        prepare, network = extractor.prepare, extractor.run
    n = 16 * repeats
    result: dict = {"variant": variant, "runtime": runtime, "threads": threads, "frames": n}
    network([prepare(*frames[0]), prepare(*frames[1])])  # warm-up
    for batch in (1, 8, 16):
        start = time.perf_counter()
        for first in range(0, n, batch):
            network([prepare(*f) for f in frames[first : first + batch]])
        result[f"fps_b{batch}"] = round(n / (time.perf_counter() - start), 2)
        prepared = [prepare(*f) for f in frames[:n]]
        start = time.perf_counter()
        for first in range(0, n, batch):
            network(prepared[first : first + batch])
        result[f"network_fps_b{batch}"] = round(n / (time.perf_counter() - start), 2)
    result["peak_rss_mib"] = round(_rss_mib(), 1)
    queue.put(result)


def _result_of(proc, queue) -> dict:
    """The child's result; SystemExit naming its exit code when it died without one (instead of waiting
    on the queue for ever)."""
    import queue as queues

    while True:
        try:
            return queue.get(timeout=1.0)
        except queues.Empty:
            if not proc.is_alive():
                why = f"bench child {proc.name} exited with code {proc.exitcode} and no result"
                raise SystemExit(why) from None


def run_runtime_bench(
    variants, frames, runtimes, threads_list, repeats: int, onnx_root: Path, checkpoint_dir: Path
) -> list[dict]:
    """Every (variant, runtime, threads) in its own child process, interleaved so that load changes on
    a shared machine hit every runtime alike."""
    ctx = mp.get_context("spawn")
    results = []
    for variant in variants:
        checkpoint = checkpoint_dir / f"{variant}.pt"
        if not checkpoint.is_file():
            raise SystemExit(f"{checkpoint} does not exist (--checkpoint-dir)")
        onnx_dir = onnx_root / variant
        if "onnx" in runtimes and not (onnx_dir / "preprocess.json").is_file():
            raise SystemExit(f"{onnx_dir} is missing: prfusion export onnx --checkpoint ... --out {onnx_dir}")
        for threads in threads_list:
            for runtime in runtimes:
                queue = ctx.Queue()
                args = (variant, str(checkpoint), str(onnx_dir), runtime, threads, frames, repeats, queue)
                proc = ctx.Process(target=_measure_runtime, args=args, name=f"{variant}-{runtime}-t{threads}")
                proc.start()
                results.append(_result_of(proc, queue))
                proc.join()
    return results


def run_bench(variants, frames, threads: int, repeats: int) -> list[dict]:
    ctx = mp.get_context("spawn")
    results = []
    for variant in variants:
        queue = ctx.Queue()
        proc = ctx.Process(target=_measure, args=(variant, frames, threads, repeats, queue), name=variant)
        proc.start()
        results.append(_result_of(proc, queue))
        proc.join()
    return results


def cost_ratios(results: list[dict]) -> dict:
    """fps(variant) / fps(late-fusion) at batch 16, here and on the paper's A100."""
    by = {r["variant"]: r for r in results}
    ratios = {}
    if "late-fusion" in by:
        for v in ("prfusion", "prfusion++"):
            if v in by:
                ratios[f"{v}/late-fusion"] = {
                    "here_b16": round(by[v]["fps_b16"] / by["late-fusion"]["fps_b16"], 3),
                    "paper_a100": round(PAPER_A100_FPS[v] / PAPER_A100_FPS["late-fusion"], 3),
                }
    return ratios


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of a table")
    parser.add_argument("--variants", default=",".join(VARIANTS), help="comma-separated variants")
    parser.add_argument(
        "--dataset", type=Path, help="dataset to take frames from (any layout `open_dataset` reads)"
    )
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--repeats", type=int, default=3, help="batches of 16 timed per variant")
    parser.add_argument(
        "--runtime",
        help=f"compare runtimes side by side ({','.join(RUNTIMES)}) on trained checkpoints at 1 and 2 "
        "threads and batch 1, 8, 16 instead of the per-variant table; onnx needs --onnx-root/<variant>",
    )
    parser.add_argument(
        "--checkpoint-dir",
        type=Path,
        help="with --runtime: the <variant>.pt checkpoints to measure (default: the shipped ones)",
    )
    parser.add_argument("--onnx-root", type=Path, default=Path("var/onnx"), help="prfusion export onnx dirs")


def _default_dataset() -> Path | None:
    cache = Path(__file__).resolve().parent.parent / "var" / "cache" / "synthtown"
    found = (
        sorted(p for p in cache.glob("town-*") if (p / "manifest.json").is_file()) if cache.is_dir() else []
    )
    return found[0] if found else None


def main(args: argparse.Namespace) -> int:
    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    if args.runtime and args.variants == ",".join(VARIANTS):
        variants = [DEFAULT_CHECKPOINT.stem]  # --runtime: shipped checkpoints, the served one by default
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown variants {unknown}; known: {', '.join(VARIANTS)}")
    dataset = args.dataset or _default_dataset()
    n = 16 * args.repeats
    frames = dataset_frames(dataset, n) if dataset else synthetic_frames(n)
    if len(frames) < n:
        frames = (frames * (n // len(frames) + 1))[:n]
    load_before = os.getloadavg()[0]
    if args.runtime:
        return _runtime_main(args, variants, frames, dataset, load_before)
    results = run_bench(variants, frames, args.threads, args.repeats)
    report = {
        "bench": "model",
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": machine_line(),
        "torch_threads": args.threads,
        "load_average_1m_before": round(load_before, 2),
        "load_average_1m_after": round(os.getloadavg()[0], 2),
        "frames": str(dataset) if dataset else "synthetic 320x240 + 30k points",
        "results": results,
        "ratios_vs_late_fusion": cost_ratios(results),
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    header = ("variant", "dim", "fps b1", "fps b16", "net b16", "prep ms", "peak MiB")
    print(f"{header[0]:28s} " + " ".join(f"{h:>8s}" for h in header[1:]))
    for r in results:
        print(
            f"{r['variant']:28s} {r['descriptor_dim']:8d} {r['fps_b1']:8.1f} {r['fps_b16']:8.1f} "
            f"{r['network_fps_b16']:8.1f} {r['preprocess_ms_per_frame']:8.1f} {r['peak_rss_mib']:9.0f}"
        )
    for name, ratio in report["ratios_vs_late_fusion"].items():
        here, paper = ratio["here_b16"], ratio["paper_a100"]
        print(f"{name}: {here:.2f} here (batch 16) vs {paper:.2f} on the paper's A100")
    print(
        f"model bench: {len(results)} variants, {report['machine']}, {args.threads} threads, "
        f"load average {report['load_average_1m_before']} -> {report['load_average_1m_after']} (shared)"
    )
    return 0


def _runtime_main(args: argparse.Namespace, variants, frames, dataset, load_before: float) -> int:
    runtimes = [r.strip() for r in args.runtime.split(",") if r.strip()]
    if set(runtimes) - set(RUNTIMES):
        raise SystemExit(f"unknown runtimes {runtimes}; known: {', '.join(RUNTIMES)}")
    from model.checkpoint import CHECKPOINT_DIR

    checkpoint_dir = args.checkpoint_dir or CHECKPOINT_DIR
    results = run_runtime_bench(
        variants, frames, runtimes, (1, 2), args.repeats, args.onnx_root, checkpoint_dir
    )
    report = {
        "bench": "model-runtime",
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "machine": machine_line(),
        "load_average_1m_before": round(load_before, 2),
        "load_average_1m_after": round(os.getloadavg()[0], 2),
        "frames": str(dataset) if dataset else "synthetic 320x240 + 30k points",
        "checkpoints": str(checkpoint_dir),
        "results": results,
    }
    if args.json:
        print(json.dumps(report, indent=2))
        return 0
    cols = ("fps_b1", "fps_b8", "fps_b16", "network_fps_b1", "network_fps_b8", "network_fps_b16")
    print(f"{'variant':12s} {'runtime':10s} {'thr':>3s} " + " ".join(f"{c:>15s}" for c in cols))
    for r in results:
        row = " ".join(f"{r[c]:15.1f}" for c in cols)
        print(f"{r['variant']:12s} {r['runtime']:10s} {r['threads']:3d} {row}")
    print(f"load average {report['load_average_1m_before']} -> {report['load_average_1m_after']} (shared)")
    return 0
