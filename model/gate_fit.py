"""`python -m model.gate_fit`: refit a trained checkpoint's block gate for retrieval, the network frozen.

Why: trained inside the network, the gate learnt either a near-constant re-weighting (through the triplet
loss) or a binary "this sensor is faulty" switch (fault targets), which treats eight beams like no LiDAR at
all (docs/experiments/2026-12-15-issue-20-gate.md). Re-weighting the frozen blocks per cell by hand shows
what the blocks can do when weighed well (docs/experiments/2026-12-24-issue-20-gate-refit.md); this module
learns that weighting per frame instead.

How: every frame of the training towns is embedded once: the map (each town's database run) clean, the
query runs ``copies`` times under the training recipe's own augmentation (``model.train.make_batch``:
modality dropout, model.augment's degradations, night darkening; never the evaluation's degradations).
Each frame keeps its unit descriptor blocks and its ``quality_features``. The gate MLP alone is then fitted
on those tensors by a listwise loss: per query, the softmax over its town's whole map of the gated
descriptor similarities, maximising the mass on map frames within ``positive_m``. A fit takes seconds per
step because the network never runs again. The validation town, embedded the same way, picks the step.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import hashlib
import json
import logging
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from tqdm import tqdm

from model.batch import collate, presence
from model.checkpoint import build_model, file_sha256, read_checkpoint, save_checkpoint
from model.config import ModelConfig, TrainingConfig, load_config
from model.data import TownFrames
from model.gate import FEATURE_SETS, QUALITY_FEATURES, BlockGate, quality_features
from model.network import block_columns
from model.preprocess import prepare_frame
from model.recall import recall_at_n
from model.train import FAULT_TARGETS, fault_gate_loss, load_towns, make_batch, warm_start

log = logging.getLogger("prfusion.model")
CHUNK = 8  # frames per forward pass
AUGMENT_VERSION = "a3"  # part of the cache key: bump when model.augment changes what a query is


@dataclass
class GateSet:
    """One town's frames as the gate sees them: unit blocks N×K×C, quality features N×F, presence, place."""

    name: str
    blocks: torch.Tensor
    feats: torch.Tensor
    has_image: torch.Tensor
    has_points: torch.Tensor
    xy: torch.Tensor
    is_map: torch.Tensor
    faults: torch.Tensor  # N×2 (LiDAR, camera) degraded or removed, as make_batch labels them


def _unit_blocks(descriptors: torch.Tensor, columns: dict[str, slice]) -> torch.Tensor:
    """The descriptor's blocks, each unit length again (a block the gate dropped stays zero)."""
    return torch.stack([F.normalize(descriptors[:, cols], dim=1) for cols in columns.values()], dim=1)


@torch.no_grad()
def _embed_batch(model, batch) -> tuple[torch.Tensor, ...]:
    pre = model.preprocess_config
    feats = quality_features(batch, pre.max_range_m, pre.max_tokens_3d)
    has_image, has_points = presence(batch)
    return _unit_blocks(model(batch), block_columns(model.config)), feats, has_image, has_points


def with_stale_images(town: TownFrames, idx: np.ndarray, share: float, rng: np.random.Generator):
    """``town`` with a ``share`` of the frames ``idx`` showing the image of a frame at least 100 m away (a
    stuck or swapped camera: wrong, with nothing in the image's statistics to say so), and which they are."""
    stale = rng.random(len(idx)) < share
    if not stale.any():
        return town, stale
    images = list(town.images)
    for i in idx[stale]:
        far = np.flatnonzero(np.linalg.norm(town.xy - town.xy[i], axis=1) > 100.0)
        if len(far):
            images[i] = town.images[int(rng.choice(far))]
    return dataclasses.replace(town, images=images), stale


def embed_town(
    model,
    town: TownFrames,
    copies: int,
    rng: np.random.Generator,
    stale_camera: float = 0.0,
    jitter: bool = True,
) -> GateSet:
    """The map frames clean, every query-run frame ``copies`` times through ``make_batch``'s augmentation;
    with ``stale_camera``, that share of the queries also shows another place's image (``with_stale_images``):
    without it the fit learns to trust any camera its statistics call sound, and an unseen camera fault then
    misleads it. ``jitter`` False: the queries carry the recipe's sensor faults only, not its regularising
    jitter (``make_batch``), so the gate learns what each block is worth on frames as a sensor delivers them;
    the photometric jitter otherwise hides how differently the camera blocks hold up at night."""
    settings = model.config.training
    pre = model.preprocess_config
    calibrated = model.config.uses_calibration
    map_idx = np.flatnonzero(
        np.isin(town.run_id, [i for i, r in enumerate(town.run_roles) if r == "database"])
    )
    query_idx = np.setdiff1d(np.arange(len(town)), map_idx)
    parts, xy, is_map, faults = [], [], [], []
    todo = [(map_idx[i : i + CHUNK], True) for i in range(0, len(map_idx), CHUNK)]
    for _ in range(copies):
        todo += [(query_idx[i : i + CHUNK], False) for i in range(0, len(query_idx), CHUNK)]
    for idx, clean in tqdm(todo, desc=f"gate set {town.name}", leave=False):
        if clean:
            calib = town.calib if calibrated else None
            frames = [prepare_frame(town.images[i], town.points[i], calib, pre) for i in idx]
            batch, fault = collate(frames), torch.zeros(len(idx), 2, dtype=torch.bool)
        else:
            view, stale = with_stale_images(town, idx, stale_camera, rng) if stale_camera else (town, None)
            batch, _, fault = make_batch(view, idx, pre, calibrated, settings, rng, jitter)
            if stale is not None:
                fault[:, 1] |= torch.from_numpy(stale)
        parts.append(_embed_batch(model, batch))
        xy.append(torch.from_numpy(town.xy[idx]))
        is_map.append(torch.full((len(idx),), clean))
        faults.append(fault)
    blocks, feats, has_image, has_points = (torch.cat(p) for p in zip(*parts, strict=True))
    return GateSet(
        town.name,
        blocks,
        feats,
        has_image,
        has_points,
        torch.cat(xy).float(),
        torch.cat(is_map),
        torch.cat(faults),
    )


def gated_descriptors(
    gate: BlockGate,
    weights: torch.Tensor,
    s: GateSet,
    g: torch.Tensor | None = None,
    queries_only: bool = False,
) -> torch.Tensor:
    """The descriptors PlaceNet would output with ``gate``: weighted, gated unit blocks, normalised (``g``:
    the gate's multipliers of ``s`` when already computed; ``queries_only``: config gate_queries_only, the
    map frames ungated)."""
    g = gate.weigh(s.feats, s.has_image, s.has_points) if g is None else g
    if queries_only:
        g = torch.where(s.is_map[:, None], gate.fixed(s.has_image, s.has_points), g)
    return F.normalize((s.blocks * (weights[None, :] * g)[..., None]).flatten(1), dim=1)


def listwise_loss(
    desc: torch.Tensor, s: GateSet, positive_m: float, temperature: float, standardise: bool = False
) -> torch.Tensor:
    """Mean over queries with a map frame within ``positive_m`` of -log(softmax mass on those frames).

    ``standardise``: each query's similarities become z-scores over its map before the softmax (the
    temperature is then in standard deviations). A ranking does not change with the scale of a query's
    similarities, but the raw softmax does: under gate_queries_only a gate that spreads a query's weight
    over the blocks the map weighs most raises that scale and lowers the loss whatever it does to the
    ranking, which held a degraded query's weight away from its one strong block."""
    maps, queries = desc[s.is_map], desc[~s.is_map]
    sim = queries @ maps.T
    if standardise:
        sim = (sim - sim.mean(dim=1, keepdim=True)) / (sim.std(dim=1, keepdim=True) + 1e-6)
    logits = sim / temperature
    positive = torch.cdist(s.xy[~s.is_map], s.xy[s.is_map]) <= positive_m
    keep = positive.any(dim=1)
    positive_mass = torch.logsumexp(logits.masked_fill(~positive, float("-inf")), dim=1)
    return (torch.logsumexp(logits, dim=1) - positive_mass)[keep].mean()


def anchor_loss(gate: BlockGate, g: torch.Tensor, s: GateSet, queries_only: bool) -> torch.Tensor:
    """Mean squared log multiplier over the gated frames' blocks they have. Why: the standardised loss does
    not see the multipliers' common scale, nor a block whose map weight is too small to move a ranking, so
    without an anchor the fit may leave a query's norm on such a block and the served distances shrink to
    a sliver (every map frame ~1.3 away, top-1 and top-2 apart by ~6e-4: below bf16's resolution)."""
    keep = ~gate.dropped(s.has_image, s.has_points)
    if queries_only:
        keep &= ~s.is_map[:, None]
    return torch.log(g[keep].clamp_min(1e-6)).pow(2).mean()


def median_top1_distance(desc: torch.Tensor, s: GateSet) -> float:
    """Median distance from a query to its nearest map frame: what the service reports for its best match."""
    return float(torch.cdist(desc[~s.is_map], desc[s.is_map]).amin(dim=1).median())


def recall_at_1(desc: torch.Tensor, s: GateSet, threshold_m: float = 25.0) -> float:
    """R@1 (percent) of the set's queries against its map, as the evaluation scores it."""
    d, xy = desc.numpy(), s.xy.numpy()
    m = s.is_map.numpy()
    return float(recall_at_n(d[m], xy[m], d[~m], xy[~m], threshold_m, 1)[0][0])


@dataclass(frozen=True)
class FitSettings:
    """What `fit` optimises and how (the command's options; docs/MODEL.md § "Block gate")."""

    steps: int = 400
    lr: float = 3e-3
    positive_m: float = 10.0
    temperature: float = 0.05
    fault_weight: float = 0.0
    fault_targets: tuple[float, float, float] = FAULT_TARGETS
    queries_only: bool = False  # config gate_queries_only: the map frames stay ungated
    standardise: bool = False  # see listwise_loss
    anchor_weight: float = 0.0  # see anchor_loss
    fit_weights: bool = False  # fit the block weights too


def fit(
    gate: BlockGate,
    weights: torch.Tensor,
    train: list[GateSet],
    val: GateSet,
    settings: FitSettings,
    blocks: tuple[str, ...] = (),
) -> tuple[BlockGate, torch.Tensor, list[dict]]:
    """Full-batch Adam on the listwise loss over every training town, plus ``fault_weight`` times the
    training's fault-target loss (``model.train.fault_gate_loss``, over the named ``blocks``) as a prior and
    ``anchor_weight`` times ``anchor_loss``; returns the gate and block weights of the step with the best
    validation R@1 (ties: the later step) and the history. ``fit_weights``: the block weights (the map's,
    under gate_queries_only) are fitted too, at the same L2 norm, a block weighted 0 staying 0: the anchor
    then holds the multipliers near 1 on average while the weights take the blocks' average worth."""
    gate = copy.deepcopy(gate)
    present = weights > 0
    log_weights = torch.nn.Parameter(weights.clamp_min(1e-6).log())

    def current_weights() -> torch.Tensor:
        if not settings.fit_weights:
            return weights
        w = log_weights.exp() * present
        return w * (weights.norm() / w.norm())

    params = [*gate.parameters(), log_weights] if settings.fit_weights else list(gate.parameters())
    optimizer = torch.optim.Adam(params, lr=settings.lr)
    best, history = -1.0, []
    best_state, best_weights = copy.deepcopy(gate.state_dict()), weights.clone()
    for step in tqdm(range(settings.steps + 1), desc="gate fit", leave=False):
        if step:
            optimizer.zero_grad()
            terms = []
            weights_now = current_weights()
            for s in train:
                g = gate.weigh(s.feats, s.has_image, s.has_points)
                desc = gated_descriptors(gate, weights_now, s, g, settings.queries_only)
                term = listwise_loss(desc, s, settings.positive_m, settings.temperature, settings.standardise)
                if settings.fault_weight:
                    term = term + settings.fault_weight * fault_gate_loss(
                        g, blocks, s.faults, settings.fault_targets
                    )
                if settings.anchor_weight:
                    term = term + settings.anchor_weight * anchor_loss(gate, g, s, settings.queries_only)
                terms.append(term)
            loss = torch.stack(terms).mean()
            loss.backward()
            optimizer.step()
        if step % 25 == 0:
            with torch.no_grad():
                weights_now = current_weights()
                val_desc = gated_descriptors(gate, weights_now, val, queries_only=settings.queries_only)
                val_r1 = recall_at_1(val_desc, val)
                val_loss = float(
                    listwise_loss(
                        val_desc, val, settings.positive_m, settings.temperature, settings.standardise
                    )
                )
                top1 = median_top1_distance(val_desc, val)
            history.append(
                {
                    "step": step,
                    "val_r1": round(val_r1, 2),
                    "val_loss": round(val_loss, 4),
                    "val_top1": round(top1, 4),
                }
            )
            log.info(
                "gate fit step %d: validation R@1 %.2f, loss %.4f, median top-1 distance %.3f",
                step,
                val_r1,
                val_loss,
                top1,
            )
            if val_r1 >= best:
                best, best_state, best_weights = val_r1, copy.deepcopy(gate.state_dict()), weights_now.clone()
    gate.load_state_dict(best_state)
    return gate, best_weights, history


def _three_floats(text: str) -> tuple[float, float, float]:
    values = tuple(float(v) for v in text.split(","))
    if len(values) != 3 or not all(0.0 <= v <= 2.0 for v in values):
        raise argparse.ArgumentTypeError(f"need three multipliers in [0, 2], got {text!r}")
    return values  # type: ignore[return-value]


def fit_towns(settings: TrainingConfig, towns: str | None, val_town: int | None) -> TrainingConfig:
    """The towns to fit on: the checkpoint's own training and validation towns, or the SynthTown seeds
    given. Fitting on the training towns teaches the gate how the blocks behave on places the network
    memorised; towns it never saw show how they behave on new ones (docs/MODEL.md § "Block gate")."""
    changes: dict = {}
    if towns:
        changes.update(train_seeds=tuple(int(seed) for seed in towns.split(",")), train_data=())
    if val_town is not None:
        changes.update(val_seed=val_town, val_data=None)
    return dataclasses.replace(settings, **changes) if changes else settings


def _towns_digest(settings: TrainingConfig) -> str:
    seeds = ",".join(str(s) for s in (*settings.train_seeds, "v", settings.val_seed))
    return hashlib.sha256(f"{seeds}-f{settings.frames}-{settings.val_frames}".encode()).hexdigest()[:8]


def _source_model(args, parser) -> tuple[torch.nn.Module, ModelConfig, dict, list[tuple[str, str]]]:
    """The frozen network (eval mode), its config, the meta to build on and its (path, sha256) sources."""
    if args.checkpoint is not None:
        payload = read_checkpoint(args.checkpoint)
        config, meta = payload["config"], dict(payload.get("meta") or {})
        meta.pop("train_state", None)
        sources = [(str(args.checkpoint), file_sha256(args.checkpoint))]
    else:
        config = load_config(args.config)
        sources = [(entry, file_sha256(entry.split("|")[0])) for entry in config.training.init_from]
        if not sources:
            parser.error(
                f"{args.config}: training.init_from names no checkpoints to compose the network from"
            )
    if not config.block_gate:
        parser.error(f"{args.checkpoint or args.config} has no block gate (config block_gate is false)")
    model = build_model(config)
    if args.checkpoint is not None:
        model.load_state_dict(payload["state_dict"])
    else:
        warm = warm_start(model, config.training.init_from)
        fresh = [k for k in warm["fresh"] if not k.startswith("block_gate.")]
        if fresh:
            parser.error(f"{args.config}: init_from leaves {fresh[:5]} untrained; only the gate may be fresh")
        meta = {"trained": True, "composed_from": list(config.training.init_from), "warm_start": warm}
    return model.eval(), config, meta, sources


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m model.gate_fit", description=__doc__.split("\n\n")[0])
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--checkpoint", type=Path, help="a trained checkpoint with block_gate")
    source.add_argument(
        "--config",
        help="a variant or config JSON with block_gate whose training.init_from composes the network from "
        "trained checkpoints (what they do not give starts fresh)",
    )
    parser.add_argument("--out", type=Path, required=True, help="where the refitted checkpoint goes")
    parser.add_argument(
        "--copies", type=int, default=3, help="augmented draws of every query frame (default 3)"
    )
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--lr", type=float, default=3e-3)
    parser.add_argument(
        "--temperature", type=float, default=0.05, help="of the listwise softmax (default 0.05)"
    )
    parser.add_argument(
        "--standardise",
        action="store_true",
        help="z-score each query's similarities before the softmax (--temperature then in standard "
        "deviations; 0.25 is a good start); see listwise_loss",
    )
    parser.add_argument(
        "--anchor-weight",
        type=float,
        default=0.0,
        help="weight of the mean squared log multiplier, keeping multipliers near 1 where the ranking does "
        "not need them moved (default 0); use it with --standardise, see anchor_loss",
    )
    parser.add_argument(
        "--fit-block-weights",
        action="store_true",
        help="fit the config's block_weights (the map's weights under gate_queries_only) with the gate",
    )
    parser.add_argument(
        "--fresh", action="store_true", help="start from an untrained gate, not the stored one"
    )
    parser.add_argument(
        "--fault-weight", type=float, default=0.0, help="weight of the fault-target prior (default 0: none)"
    )
    parser.add_argument(
        "--fault-targets",
        type=_three_floats,
        default=FAULT_TARGETS,
        help="the fault prior's multipliers (0..2) for a faulty sensor's own blocks, blocks fusing it and "
        f"the other sensor's blocks, comma-separated (default {','.join(f'{t:g}' for t in FAULT_TARGETS)})",
    )
    parser.add_argument(
        "--stale-camera",
        type=float,
        default=0.0,
        help="share of queries shown another place's image (default 0)",
    )
    parser.add_argument(
        "--no-jitter",
        action="store_true",
        help="queries with the recipe's sensor faults only, without its photometric and point jitter",
    )
    parser.add_argument(
        "--gate-features",
        type=int,
        choices=sorted(FEATURE_SETS),
        help="the quality statistics the gate reads (config gate_features); a change starts a fresh gate",
    )
    parser.add_argument(
        "--towns",
        help="SynthTown seeds (comma-separated) to fit on instead of the network's own training towns: towns "
        "the network never saw, so the gate learns how its blocks behave on new places",
    )
    parser.add_argument(
        "--val-town", type=int, help="the SynthTown seed that picks the step (default: the training's)"
    )
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--cache", type=Path, help="keep the embedded frames here, keyed by checkpoint, copies and seed"
    )
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    started = time.time()
    model, config, meta, sources = _source_model(args, parser)
    settings = fit_towns(config.training, args.towns, args.val_town)
    source_sha = hashlib.sha256("".join(sha for _, sha in sources).encode()).hexdigest()
    towns_key = "" if settings == config.training else "-t" + _towns_digest(settings)
    cached = (
        args.cache
        / (
            f"{source_sha[:16]}-{AUGMENT_VERSION}-q{QUALITY_FEATURES}-c{args.copies}-s{args.seed}"
            f"-st{args.stale_camera:g}{'-j0' if args.no_jitter else ''}{towns_key}.pt"
        )
        if args.cache
        else None
    )
    if cached is not None and cached.is_file():
        sets = [GateSet(**d) for d in torch.load(cached, weights_only=True)]
    else:
        rng = np.random.default_rng([args.seed, 20])
        towns, val_town = load_towns(settings)
        sets = [
            embed_town(model, town, args.copies, rng, args.stale_camera, not args.no_jitter)
            for town in [*towns, val_town]
        ]
        if cached is not None:
            cached.parent.mkdir(parents=True, exist_ok=True)
            torch.save([vars(s) for s in sets], cached)
    train, val = sets[:-1], sets[-1]
    embedded_s = time.time() - started
    gate = model.block_gate
    if args.gate_features is not None and args.gate_features != config.gate_features:
        config = dataclasses.replace(config, gate_features=args.gate_features)
        args.fresh = True  # the stored gate reads other statistics
    if args.fresh:
        torch.manual_seed(args.seed)
        gate = BlockGate(
            config.descriptor_blocks,
            gate.max_range_m,
            gate.max_tokens,
            gate_features=config.gate_features,
        )
    weights = torch.tensor([config.block_weights.get(name, 0.0) for name in config.descriptor_blocks])
    with torch.no_grad():
        before = recall_at_1(
            gated_descriptors(model.block_gate, weights, val, queries_only=config.gate_queries_only), val
        )
    fitted, fitted_weights, history = fit(
        gate,
        weights,
        train,
        val,
        FitSettings(
            steps=args.steps,
            lr=args.lr,
            positive_m=settings.positive_m,
            temperature=args.temperature,
            fault_weight=args.fault_weight,
            fault_targets=args.fault_targets,
            queries_only=config.gate_queries_only,
            standardise=args.standardise,
            anchor_weight=args.anchor_weight,
            fit_weights=args.fit_block_weights,
        ),
        config.descriptor_blocks,
    )
    model.block_gate = fitted
    if args.fit_block_weights:
        fitted_map = {
            name: round(float(w), 4) for name, w in zip(config.descriptor_blocks, fitted_weights, strict=True)
        }
        meta["block_weights_before"] = dict(config.block_weights or {})
        config = dataclasses.replace(config, block_weights=fitted_map)
        model.config = config
    meta["gate_fit"] = {
        "from": [path for path, _ in sources],
        "from_sha256": [sha for _, sha in sources],
        "command": "python -m model.gate_fit " + " ".join(argv if argv is not None else sys.argv[1:]),
        "copies": args.copies,
        "steps": args.steps,
        "lr": args.lr,
        "temperature": args.temperature,
        "standardise": args.standardise,
        "anchor_weight": args.anchor_weight,
        "fit_block_weights": args.fit_block_weights,
        "fault_weight": args.fault_weight,
        "fault_targets": list(args.fault_targets),
        "stale_camera": args.stale_camera,
        "jitter": not args.no_jitter,
        "fresh": args.fresh,
        "gate_features": config.gate_features,
        "towns": list(settings.train_seeds),
        "val_town": settings.val_seed,
        "val_r1_before": round(before, 2),
        "history": history,
        "embed_wall_s": round(embedded_s, 1),
        "wall_s": round(time.time() - started, 1),
    }
    sha = save_checkpoint(args.out, model, config, meta)
    sidecar = {"variant": config.variant, "checkpoint_sha256": sha, "config": config.to_dict(), **meta}
    args.out.with_suffix(".json").write_text(json.dumps(sidecar, indent=2) + "\n")
    log.info(
        "validation R@1 of the degraded-query set: %.2f with the stored gate, %.2f refitted; %s (sha256 %s)",
        before,
        max(h["val_r1"] for h in history),
        args.out,
        sha[:12],
    )
    return 0


if __name__ == "__main__":
    logging.basicConfig(format="%(message)s")
    logging.getLogger("prfusion").setLevel(logging.INFO)
    raise SystemExit(main())
