"""`python -m model.gfm_stats`: how loud is each GFM's global vector next to the tokens it is added to?

The GFM broadcasts f_GFM (optionally through a learned gate) into every 2D and 3D token before their
MLPs. When that bias outweighs the tokens, LayerNorm(F + f_GFM) makes the tokens alike and the MLP
branch adds nearly the same vector to all of them. This command embeds frames of a town with each
checkpoint and prints, per GFM, the mean norms of the broadcast bias and of the incoming tokens, the
learned gates, and how alike the 2D tokens are after that LayerNorm (mean cosine to their frame mean)
with and without the bias.

    python -m model.gfm_stats --dataset var/cache/synthtown/town-2002-f120-synthtown-2 \\
        --checkpoints model/checkpoints/prfusion++.pt var/gfm7/prfusion++-gate.pt
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from model.embedder import Embedder
from model.fusion import GlobalFusion
from sensordata.registry import open_dataset

STATS = ("bias_2d", "bias_3d", "tokens_2d", "tokens_3d", "alike_2d", "alike_2d_with_bias")


def _alike(x: torch.Tensor) -> float:
    """Mean cosine of each token to its frame's mean token (1: all tokens point the same way)."""
    return float(F.cosine_similarity(x, x.mean(dim=1, keepdim=True).expand_as(x), dim=-1).mean())


def _gate(gfm: GlobalFusion, which: str) -> float | None:
    gate = getattr(gfm, f"gate_{which}")
    return None if gate is None else float(gate.detach())


def gfm_stats(embedder: Embedder, frames: list) -> dict[str, dict]:
    """Per GFM ("gfm_in", "gfm_out"): the STATS averaged over ``frames`` (prepared) and its two gates."""
    model = embedder.model
    modules = {name: m for name in ("gfm_in", "gfm_out") if (m := getattr(model, name, None)) is not None}
    records: dict[str, list[list[float]]] = {name: [] for name in modules}

    def recorder(name: str):
        def hook(module: GlobalFusion, inputs, output) -> None:
            f2d, f3d, mask = inputs
            bias_2d, bias_3d = module.broadcast_bias(output[2])
            norm = module.mlp_2d.norm
            records[name].append(
                [
                    float(bias_2d.norm(dim=-1).mean()),
                    float(bias_3d.norm(dim=-1).mean()),
                    float(f2d.norm(dim=-1).mean()),
                    float(f3d.norm(dim=-1)[mask].mean()),
                    _alike(norm(f2d)),
                    _alike(norm(f2d + bias_2d[:, None, :])),
                ]
            )

        return hook

    handles = [m.register_forward_hook(recorder(name)) for name, m in modules.items()]
    try:
        embedder.embed_prepared(frames)
    finally:
        for handle in handles:
            handle.remove()
    return {
        name: {
            **dict(zip(STATS, np.mean(records[name], axis=0).tolist(), strict=True)),
            "gate_2d": _gate(m, "2d"),
            "gate_3d": _gate(m, "3d"),
        }
        for name, m in modules.items()
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m model.gfm_stats", description=__doc__)
    parser.add_argument(
        "--dataset", type=Path, required=True, help="a dataset (any layout `open_dataset` reads)"
    )
    parser.add_argument("--checkpoints", type=Path, nargs="+", required=True)
    parser.add_argument("--frames-per-run", type=int, default=20, help="frames taken from each run")
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    dataset = open_dataset(args.dataset)
    print(
        "| checkpoint | GFM | gate 2D / 3D | bias 2D | bias 3D | F2D | F3D | 2D tokens alike | with bias |\n"
        "|---|---|---|---|---|---|---|---|---|"
    )
    stems = [path.stem for path in args.checkpoints]
    for path in args.checkpoints:
        label = path.stem if stems.count(path.stem) == 1 else str(path)  # two prfusion++.pt: say which
        embedder = Embedder.load(path)
        frames = [
            embedder.prepare(run[i].image, run[i].points, dataset.calib)
            for run in dataset.runs
            for i in range(min(len(run), args.frames_per_run))
        ]
        stats = gfm_stats(embedder, frames)
        if not stats:
            print(f"| {label} | none | | | | | | | |")
        for name, s in stats.items():
            gates = "-" if s["gate_2d"] is None else f"{s['gate_2d']:.3f} / {s['gate_3d']:.3f}"
            print(
                f"| {label} | {name} | {gates} | {s['bias_2d']:.2f} | {s['bias_3d']:.2f} "
                f"| {s['tokens_2d']:.2f} | {s['tokens_3d']:.2f} | {s['alike_2d']:.2f} "
                f"| {s['alike_2d_with_bias']:.2f} |"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
