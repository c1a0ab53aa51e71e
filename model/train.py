"""`prfusion train --config CONFIG --out CHECKPOINT [--resume]`: train a descriptor variant.

Data: SynthTown training towns (seeds disjoint from the validation and evaluation towns, all
recorded in the checkpoint), rendered once into var/cache. Each step draws anchor/positive pairs
from one town across its runs (database + query conditions), augments them, and minimises the
batch-hard triplet loss. After every epoch: R@1 (25 m) of the validation town's query runs
against its database run, and two files: CHECKPOINT (weights, config, provenance; what ships)
and var/train/<name>-<path hash>.resume.pt (optimizer state too; what --resume reads).
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import math
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from model.augment import augment_image, augment_points, darken_image, degrade_image, degrade_points
from model.batch import collate
from model.checkpoint import read_checkpoint, save_checkpoint
from model.config import ModelConfig, TrainingConfig, load_config
from model.data import REPO_ROOT, PairSampler, TownFrames, ensure_town
from model.efficientnet import PretrainedImageBackbone
from model.embedder import Embedder
from model.gate import block_sensors
from model.losses import batch_hard_triplet_loss, hardest_distances, pairwise_distances
from model.network import PlaceNet, block_columns
from model.preprocess import PreprocessConfig, prepare_frame
from model.recall import recall_at_n
from sensordata.registry import open_dataset

log = logging.getLogger("prfusion.model")
DAYLIGHT = ("sun", "overcast", "clouds")


# The settings a `prfusion train` flag of the same name overrides (train_seeds is parsed on its own).
CLI_SETTINGS = (
    "epochs",
    "steps_per_epoch",
    "pairs",
    "frames",
    "val_frames",
    "val_seed",
    "seed",
    "daylight_epochs",
    "block_loss_weight",
    "fusion_lr_scale",
    "modality_dropout",
    "sensor_degradation",
    "image_lr_scale",
    "checkpoint_every",
    "night_augment",
    "image_bn_adapt",
    "gate_lr_scale",
    "gate_loss_weight",
    "gate_target",
)


def git_revision() -> str:
    try:
        out = subprocess.run(["git", "rev-parse", "HEAD"], cwd=REPO_ROOT, capture_output=True, text=True)
        return out.stdout.strip() or "unknown"
    except OSError:
        return "unknown"


def resume_path(out: Path) -> Path:
    """Where --resume finds the optimizer state of the run writing ``out``: keyed by the checkpoint's full
    path, so two runs writing the same file name in different folders (a shipped checkpoint and a second
    seed) do not continue each other's state."""
    key = hashlib.sha1(str(out.resolve()).encode()).hexdigest()[:10]
    return REPO_ROOT / "var" / "train" / f"{out.stem}-{key}.resume.pt"


DATA_PATHS = ("train_data", "val_data")  # datasets given by path instead of by SynthTown seed


def training_settings(config: ModelConfig, args: argparse.Namespace) -> TrainingConfig:
    """The config's recipe with the flags given on the command line; checked (e.g. no evaluation town, no
    modality dropout for a model that needs both sensors)."""
    changes = {key: value for key in CLI_SETTINGS if (value := getattr(args, key, None)) is not None}
    if getattr(args, "train_data", None):
        changes["train_data"] = tuple(str(path) for path in args.train_data)
    if getattr(args, "val_data", None):
        changes["val_data"] = str(args.val_data)
    if getattr(args, "init_from", None):
        changes["init_from"] = tuple(args.init_from)
    if getattr(args, "train_seeds", None):
        changes["train_seeds"] = tuple(int(s) for s in args.train_seeds.split(","))
    settings = dataclasses.replace(config.training, **changes)
    dataclasses.replace(config, training=settings)  # the checks that need the model too
    return settings


def make_batch(
    town: TownFrames,
    idx: np.ndarray,
    pre: PreprocessConfig,
    calibrated: bool,
    s: TrainingConfig,
    rng,
    jitter: bool = True,
):
    """One augmented training batch, its positions and B×2 sensor-fault labels (LiDAR, camera: degraded or
    removed). Modality dropout and degradations draw from ``rng`` only when their setting is on, so a run
    without them samples exactly as before they existed. ``jitter`` False keeps the sensor faults (dropout,
    degradations, calibration dropout) but leaves out the regularising jitter (photometric, night
    darkening, point dropout / noise / yaw): frames as a sensor with those faults would deliver them."""
    frames, faults = [], []
    for i in idx:
        calib = town.calib if calibrated and rng.random() >= s.calib_dropout else None
        image, points = town.images[i], town.points[i]
        drop_camera = drop_lidar = lidar_degraded = camera_degraded = False
        if s.modality_dropout > 0 and rng.random() < s.modality_dropout:
            drop_camera = bool(rng.random() < 0.5)
            drop_lidar = not drop_camera
        elif s.sensor_degradation > 0 and rng.random() < s.sensor_degradation:
            if rng.random() < 0.5:
                points, lidar_degraded = degrade_points(points, rng), True
            else:
                image, camera_degraded = degrade_image(image, rng), True
        if jitter:
            if s.night_augment > 0 and not drop_camera and rng.random() < s.night_augment:
                image = darken_image(image, rng)
            points, calib = augment_points(points, calib, rng)
            image = image if drop_camera else augment_image(image, rng)
        image = None if drop_camera else image
        frames.append(prepare_frame(image, None if drop_lidar else points, calib, pre))
        faults.append((drop_lidar or lidar_degraded, drop_camera or camera_degraded))
    return collate(frames), torch.from_numpy(town.xy[idx]), torch.tensor(faults, dtype=torch.bool)


def town_recall(model: PlaceNet, town: TownFrames, calibrated: bool) -> dict:
    """R@1 per query run against the database run (25 m), and their mean (AR@1). The frames are embedded
    the way the service and `model.evaluate` embed them (`Embedder`, which puts the model in eval mode)."""
    embedder = Embedder(model, model.config, checkpoint_sha256="in-training")
    db = next(r for r, role in enumerate(town.run_roles) if role == "database")
    db_idx = town.frames_of_run(db)
    is_map = np.zeros(len(town), dtype=bool)
    is_map[db_idx] = True
    calibs = [town.calib if calibrated else None] * len(town)
    desc = embedder.embed(town.images, town.points, calibs, is_map=is_map.tolist())
    per_run = {}
    for r, role in enumerate(town.run_roles):
        if role != "query":
            continue
        q_idx = town.frames_of_run(r)
        curve, n = recall_at_n(desc[db_idx], town.xy[db_idx], desc[q_idx], town.xy[q_idx], 25.0, 1)
        if n:
            per_run[town.run_conditions[r]] = float(curve[0])
    return {"r1": per_run, "ar1": float(np.mean(list(per_run.values()))) if per_run else float("nan")}


def block_losses(
    descriptors: torch.Tensor,
    xy: torch.Tensor,
    blocks: list[slice],
    s: TrainingConfig,
    present: list[torch.Tensor] | None = None,
) -> torch.Tensor:
    """``block_loss_weight`` x the batch-hard triplet loss of each modality block on its own (none for a
    one-block descriptor, whose block loss is the main loss). ``present``: per block, the frames that have
    its sensor; a frame without it (modality dropout) is left out of that block's loss."""
    if s.block_loss_weight == 0.0 or len(blocks) < 2:
        return descriptors.new_zeros(())
    total = descriptors.new_zeros(())
    for b, cols in enumerate(blocks):
        block, block_xy = torch.nn.functional.normalize(descriptors[:, cols], dim=1), xy
        if present is not None and not bool(present[b].all()):
            block, block_xy = block[present[b]], xy[present[b]]
        total = total + batch_hard_triplet_loss(block, block_xy, s.margin, s.positive_m, s.negative_m).loss
    return s.block_loss_weight * total


GATE_TARGET_TEMPERATURE = 0.05  # margin difference (unit-block distance) that moves a target by e^1


# Gate targets (gate units, 0..2) of `gate_target: faults` for a frame with one faulty sensor: a block
# built from the faulty sensor alone, from both sensors, and from the other sensor alone. A clean frame: 1.
FAULT_TARGETS = (0.2, 0.5, 1.8)


def fault_targets(
    blocks: tuple[str, ...], faults: torch.Tensor, targets: tuple[float, float, float] = FAULT_TARGETS
) -> torch.Tensor:
    """B×blocks gate targets from the sensor-fault labels (LiDAR, camera) of ``make_batch``; ``targets``:
    (the faulty sensor's own blocks, blocks fusing it, the other sensor's blocks)."""
    faulty_only = {"lidar": faults[:, 0] & ~faults[:, 1], "camera": faults[:, 1] & ~faults[:, 0]}
    target = torch.ones(faults.shape[0], len(blocks))
    for b, name in enumerate(blocks):
        uses = block_sensors(name)
        for sensor, frames in faulty_only.items():
            own, fused, other = targets
            target[frames, b] = own if uses == (sensor,) else fused if sensor in uses else other
    return target


def fault_gate_loss(
    gate: torch.Tensor,
    blocks: tuple[str, ...],
    faults: torch.Tensor,
    targets: tuple[float, float, float] = FAULT_TARGETS,
) -> torch.Tensor:
    """Binary cross-entropy of B×blocks gate multipliers (0..2) against ``fault_targets``; a block dropped
    for an absent sensor (multiplier 0) has no target."""
    present = gate.detach() > 0
    target = fault_targets(blocks, faults, targets)
    return torch.nn.functional.binary_cross_entropy(gate[present] / 2, target[present] / 2)


def gate_loss(
    model: PlaceNet,
    batch,
    descriptors: torch.Tensor,
    xy: torch.Tensor,
    s: TrainingConfig,
    faults: torch.Tensor | None = None,
):
    """The block gate's own target, per anchor and block: sigmoid((m_b - mean_b m) / T), where m_b is how far
    block b alone puts the anchor's hardest negative beyond its hardest positive. A block that separates this
    frame's places better than its other blocks is pulled towards 2 (the gate's top), a worse one towards 0;
    blocks alike stay at 1. Binary cross-entropy against gate / 2; the descriptors are detached, so only the
    gate learns from it. Why: the triplet loss alone hardly taught the gate to tell a degraded frame from a
    clean one (docs/experiments/2026-12-15-issue-20-gate.md)."""
    gate = model.block_gate(batch)
    present = gate.detach() > 0  # a block dropped for an absent sensor has no target
    if s.gate_target == "faults" and faults is not None:
        return fault_gate_loss(gate, model.config.descriptor_blocks, faults)
    columns = block_columns(model.config)
    margins = []
    for name in model.config.descriptor_blocks:
        block = torch.nn.functional.normalize(descriptors[:, columns[name]].detach(), dim=1)
        hardest_pos, hardest_neg, valid = hardest_distances(
            pairwise_distances(block), xy, s.positive_m, s.negative_m
        )
        margins.append(torch.where(valid, hardest_neg - hardest_pos, torch.zeros_like(hardest_pos)))
    margin = torch.stack(margins, dim=1)
    mean = (margin * present).sum(dim=1, keepdim=True) / present.sum(dim=1, keepdim=True).clamp(min=1)
    target = torch.sigmoid((margin - mean) / GATE_TARGET_TEMPERATURE)
    keep = valid[:, None] & present
    if not bool(keep.any()):
        return gate.sum() * 0.0
    return torch.nn.functional.binary_cross_entropy(gate[keep] / 2, target[keep])


def load_town(seed: int, frames: int) -> TownFrames:
    return TownFrames.load(open_dataset(ensure_town(seed, frames)))


def load_towns(settings: TrainingConfig) -> tuple[list[TownFrames], TownFrames]:
    """The training towns and the validation town: the datasets given by path (any layout
    `open_dataset` reads) where given, else the SynthTown towns of the seeds, rendered on first use."""
    if settings.train_data:
        towns = [TownFrames.load(open_dataset(path)) for path in settings.train_data]
    else:
        towns = [load_town(seed, settings.frames) for seed in settings.train_seeds]
    if settings.val_data:
        return towns, TownFrames.load(open_dataset(settings.val_data))
    return towns, load_town(settings.val_seed, settings.val_frames)


def parameter_groups(model: PlaceNet, settings: TrainingConfig) -> list[dict]:
    """Optimizer groups: the fusion modules at ``lr x fusion_lr_scale``, a pretrained image body at ``lr x
    image_lr_scale``, the rest at ``lr`` (one group when both scales are 1, so optimizer states saved before
    the settings existed still resume)."""
    scaled = []
    fusion = [p for module in model.fusion_modules() for p in module.parameters()]
    if settings.fusion_lr_scale != 1.0 and fusion:
        scaled.append((fusion, settings.fusion_lr_scale))
    image_backbone = getattr(model, "image_backbone", None)
    if settings.image_lr_scale != 1.0 and isinstance(image_backbone, PretrainedImageBackbone):
        scaled.append((list(image_backbone.body.parameters()), settings.image_lr_scale))
    if settings.gate_lr_scale != 1.0 and model.block_gate is not None:
        scaled.append((list(model.block_gate.parameters()), settings.gate_lr_scale))
    if not scaled:
        return [{"params": list(model.parameters())}]
    scaled_ids = {id(p) for params, _ in scaled for p in params}
    rest = [p for p in model.parameters() if id(p) not in scaled_ids]
    return [{"params": rest}] + [{"params": params, "lr": settings.lr * scale} for params, scale in scaled]


def _warm_source(entry: str) -> tuple[str, dict[str, str] | None]:
    """``"PATH"`` or ``"PATH|src.=dst.,..."``: the checkpoint and its prefix renames (None: every tensor)."""
    path, _, renames = entry.partition("|")
    if not renames:
        return path, None
    return path, dict(rule.split("=", 1) for rule in renames.split(","))


def warm_start(model: PlaceNet, entries: tuple[str, ...]) -> dict[str, list[str]]:
    """Load the tensors of ``entries`` (``TrainingConfig.init_from``) that fit ``model``; the names loaded,
    and the model's tensors left at their initialisation."""
    own = model.state_dict()
    loaded: dict[str, torch.Tensor] = {}
    for entry in entries:
        path, renames = _warm_source(entry)
        for name, tensor in read_checkpoint(path)["state_dict"].items():
            target = name
            if renames is not None:
                prefix = next((p for p in renames if name.startswith(p)), None)
                if prefix is None:
                    continue
                target = renames[prefix] + name[len(prefix) :]
            if target in own and own[target].shape == tensor.shape:
                loaded[target] = tensor
    model.load_state_dict(loaded, strict=False)
    fresh = sorted(k for k in own if k not in loaded)
    log.info("warm start from %s: %d tensors loaded, %d fresh %s", entries, len(loaded), len(fresh), fresh)
    return {"loaded": sorted(loaded), "fresh": fresh}


def set_train_mode(model: PlaceNet, settings: TrainingConfig) -> None:
    """Training mode; with ``image_bn_adapt`` a pretrained image body's BatchNorm layers too (the backbone
    otherwise keeps them in eval mode)."""
    model.train()
    image_backbone = getattr(model, "image_backbone", None)
    frozen = model.config.expert_backbones
    if settings.image_bn_adapt and not frozen and isinstance(image_backbone, PretrainedImageBackbone):
        for module in image_backbone.body.modules():
            if isinstance(module, torch.nn.BatchNorm2d):
                module.train()


def train(config: ModelConfig, out: Path, settings: TrainingConfig, resume: bool, command: str) -> dict:
    torch.manual_seed(settings.seed)
    model = PlaceNet(config)
    warm = warm_start(model, settings.init_from) if settings.init_from and not resume else None
    optimizer = torch.optim.Adam(
        parameter_groups(model, settings), lr=settings.lr, weight_decay=settings.weight_decay
    )
    total_steps = settings.epochs * settings.steps_per_epoch
    schedule = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: 0.5 * (1 + math.cos(math.pi * min(step, total_steps) / total_steps))
    )
    history: list[dict] = []
    start_epoch, wall_before = 0, 0.0
    partial: dict | None = None  # the epoch in progress when a mid-epoch state was saved
    state_file = resume_path(out)
    if resume:
        if not state_file.is_file():
            raise FileNotFoundError(f"--resume: no training state at {state_file}")
        state = torch.load(state_file, map_location="cpu", weights_only=True)
        model.load_state_dict(state["state_dict"])
        optimizer.load_state_dict(state["optimizer"])
        schedule.load_state_dict(state["schedule"])
        history, start_epoch, wall_before = state["history"], state["epoch"] + 1, state["wall_s"]
        partial = state.get("partial")
        where = (
            f"step {partial['step']} of epoch {partial['epoch'] + 1}" if partial else f"epoch {start_epoch}"
        )
        log.info("resuming %s after %s", out, where)

    def save_state(finished_epoch: int, wall: float, in_progress: dict | None) -> None:
        """The resume state: weights, optimizer and schedule after ``finished_epoch`` (-1: none) and, saved
        mid-epoch, the epoch in progress (its step, losses so far and both random generators' states)."""
        state_file.parent.mkdir(parents=True, exist_ok=True)
        payload = {
            "state_dict": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "schedule": schedule.state_dict(),
            "history": history,
            "epoch": finished_epoch,
            "wall_s": wall,
        }
        if in_progress is not None:
            payload["partial"] = in_progress
        tmp = state_file.with_name(state_file.name + ".tmp")
        torch.save(payload, tmp)
        tmp.replace(state_file)

    towns, val_town = load_towns(settings)
    samplers = [PairSampler(t, settings.positive_m, settings.negative_m) for t in towns]
    daylight_samplers = (
        [PairSampler(t, settings.positive_m, settings.negative_m, DAYLIGHT) for t in towns]
        if settings.daylight_epochs
        else samplers
    )
    calibrated = config.uses_calibration
    modality_names = [name for name in block_columns(config) if name in ("2d", "3d", "cam")]
    modality_blocks = [block_columns(config)[name] for name in modality_names]
    pre = model.preprocess_config
    # The checkpoint's config records the recipe it was trained with (flags included).
    trained_config = dataclasses.replace(config, training=settings)
    recipe = settings.to_dict()
    started = time.time()
    meta: dict = {}
    for epoch in range(start_epoch, settings.epochs):
        set_train_mode(model, settings)
        rng = np.random.default_rng([settings.seed, epoch])
        torch.manual_seed(settings.seed * 1000 + epoch)
        epoch_samplers = daylight_samplers if epoch < settings.daylight_epochs else samplers
        losses, active, first_step = [], [], 0
        if partial is not None and partial["epoch"] == epoch:
            rng.bit_generator.state = json.loads(partial["numpy_rng"])
            torch.set_rng_state(partial["torch_rng"])
            losses, active, first_step = list(partial["losses"]), list(partial["active"]), partial["step"]
        partial = None
        steps = range(first_step, settings.steps_per_epoch)
        bar = tqdm(steps, desc=f"{config.variant} epoch {epoch + 1}", initial=first_step)
        for step in bar:
            t = int(rng.integers(len(towns)))
            batch, xy, faults = make_batch(
                towns[t], epoch_samplers[t].sample(settings.pairs, rng), pre, calibrated, settings, rng
            )
            descriptors = model(batch)
            stats = batch_hard_triplet_loss(
                descriptors, xy, settings.margin, settings.positive_m, settings.negative_m
            )
            present = [batch.has_points if name == "3d" else batch.has_image for name in modality_names]
            loss = stats.loss + block_losses(descriptors, xy, modality_blocks, settings, present)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if settings.gate_loss_weight and model.block_gate is not None:
                # With its own loss the gate learns from that alone: through the triplet loss it drifted to
                # one global re-weighting that the weaker per-frame signal could not undo.
                for parameter in model.block_gate.parameters():
                    parameter.grad = None
                gate_terms = gate_loss(model, batch, descriptors.detach(), xy, settings, faults)
                (settings.gate_loss_weight * gate_terms).backward()
            torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
            optimizer.step()
            schedule.step()
            losses.append(stats.loss.item())
            active.append(stats.active_fraction)
            bar.set_postfix(loss=f"{np.mean(losses[-10:]):.3f}", active=f"{np.mean(active[-10:]):.2f}")
            every = settings.checkpoint_every
            if every and (step + 1) % every == 0 and step + 1 < settings.steps_per_epoch:
                in_progress = {
                    "epoch": epoch,
                    "step": step + 1,
                    "losses": losses,
                    "active": active,
                    "numpy_rng": json.dumps(rng.bit_generator.state),
                    "torch_rng": torch.get_rng_state(),
                }
                save_state(epoch - 1, wall_before + time.time() - started, in_progress)
        val = town_recall(model, val_town, calibrated)
        wall = wall_before + time.time() - started
        history.append(
            {
                "epoch": epoch + 1,
                "loss": float(np.mean(losses)),
                "active": float(np.mean(active)),
                "val_ar1": val["ar1"],
                "val_r1": val["r1"],
                "wall_s": round(wall, 1),
            }
        )
        log.info("epoch %d: loss %.4f  val AR@1 %.1f  %s", epoch + 1, np.mean(losses), val["ar1"], val["r1"])
        meta = {
            "trained": True,
            "command": command,
            "git_revision": git_revision(),
            "data": {
                k: recipe[k]
                for k in ("train_seeds", "val_seed", "eval_seeds", "frames", "val_frames", *DATA_PATHS)
                if recipe.get(k) not in (None, (), [])
            },
            "settings": recipe,
            "epochs_done": epoch + 1,
            "history": history,
            "val_ar1": val["ar1"],
            "val_r1": val["r1"],
            "wall_s": round(wall, 1),
            "torch_threads": torch.get_num_threads(),
        }
        if warm is not None:
            meta["warm_start"] = {"checkpoints": list(settings.init_from), "fresh": warm["fresh"]}
        sha = save_checkpoint(out, model, trained_config, meta)
        save_state(epoch, wall, None)
        sidecar = {
            "variant": config.variant,
            "checkpoint_sha256": sha,
            "config": trained_config.to_dict(),
            **meta,
        }
        out.with_suffix(".json").write_text(json.dumps(sidecar, indent=2) + "\n")
    return meta


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="variant name (e.g. prfusion++) or config JSON path")
    parser.add_argument(
        "--out", required=True, type=Path, help="checkpoint to write (e.g. model/checkpoints/x.pt)"
    )
    parser.add_argument("--resume", action="store_true", help="continue from the last finished epoch")
    parser.add_argument("--epochs", type=int)
    parser.add_argument("--steps-per-epoch", dest="steps_per_epoch", type=int)
    parser.add_argument("--pairs", type=int, help="anchor/positive pairs per batch (batch = 2 × pairs)")
    parser.add_argument("--frames", type=int, help="database frames per training town")
    parser.add_argument("--train-seeds", dest="train_seeds", help="comma-separated SynthTown seeds")
    parser.add_argument("--val-seed", dest="val_seed", type=int)
    parser.add_argument(
        "--train-data",
        dest="train_data",
        type=Path,
        nargs="+",
        help="training datasets by path, any layout `open_dataset` reads (instead of --train-seeds)",
    )
    parser.add_argument(
        "--val-data", dest="val_data", type=Path, help="validation dataset by path (instead of --val-seed)"
    )
    parser.add_argument(
        "--val-frames", dest="val_frames", type=int, help="database frames of the validation town"
    )
    parser.add_argument("--seed", type=int, help="initialisation / sampling seed")
    parser.add_argument(
        "--daylight-epochs",
        dest="daylight_epochs",
        type=int,
        help="first N epochs pair daylight runs only (default 3; 0 = no curriculum)",
    )
    parser.add_argument(
        "--block-loss-weight",
        dest="block_loss_weight",
        type=float,
        help="weight of the per-modality block losses (default 0.5; 0 = the fused loss only)",
    )
    parser.add_argument(
        "--fusion-lr-scale",
        dest="fusion_lr_scale",
        type=float,
        help="learning rate of GFM / LFM / NDM as a fraction of the others' (default 1; the authors' 0.1)",
    )
    parser.add_argument(
        "--modality-dropout",
        dest="modality_dropout",
        type=float,
        help="fraction of frames with the camera or the LiDAR removed (default 0; needs a model that answers "
        "either sensor alone)",
    )
    parser.add_argument(
        "--sensor-degradation",
        dest="sensor_degradation",
        type=float,
        help="fraction of frames with one sensor degraded by model.augment (default 0)",
    )
    parser.add_argument(
        "--image-lr-scale",
        dest="image_lr_scale",
        type=float,
        help="learning rate of a pretrained image body as a fraction of the others' (default 1; 0 = frozen)",
    )
    parser.add_argument(
        "--checkpoint-every",
        dest="checkpoint_every",
        type=int,
        help="also save the resume state every N steps within an epoch (default 0: epoch ends only)",
    )
    parser.add_argument(
        "--night-augment",
        dest="night_augment",
        type=float,
        help="fraction of training images darkened as at dusk or night (default 0)",
    )
    parser.add_argument(
        "--image-bn-adapt",
        dest="image_bn_adapt",
        action="store_true",
        default=None,
        help="re-estimate a pretrained image body's BatchNorm statistics on the training images",
    )
    parser.add_argument(
        "--init-from",
        dest="init_from",
        nargs="+",
        help="warm start: load the tensors of these checkpoints whose name and shape the model has (later "
        "over earlier; PATH|src.=dst.,... takes only those prefixes, renamed)",
    )
    parser.add_argument(
        "--gate-loss-weight",
        dest="gate_loss_weight",
        type=float,
        help="weight of the block gate's own loss (default 0: the gate learns through the triplet loss only)",
    )
    parser.add_argument(
        "--gate-target",
        dest="gate_target",
        choices=["margin", "faults"],
        help="what the gate's own loss pulls it towards: each block's margin on the batch, or the sensor "
        "faults the augmentation put into the frame",
    )
    parser.add_argument(
        "--gate-lr-scale",
        dest="gate_lr_scale",
        type=float,
        help="learning rate of the block gate as a fraction of the others' (default 1)",
    )
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch CPU threads (1: on a shared 2-core machine more threads ran slower; docs/MODEL.md)",
    )


def check_paths(config_arg: str, out: Path) -> None:
    """Refuse an --out whose JSON sidecar would overwrite the --config file it was trained from."""
    config_path = Path(config_arg)
    sidecar = out.with_suffix(".json")
    if config_path.suffix == ".json" and config_path.resolve() == sidecar.resolve():
        raise ValueError(
            f"--out {out} would write its sidecar over the config {config_path}; "
            f"name the config differently (e.g. {config_path.with_suffix('.config.json')})"
        )


def main(args: argparse.Namespace) -> int:
    torch.set_num_threads(args.threads)
    check_paths(args.config, args.out)
    config = load_config(args.config)
    settings = training_settings(config, args)
    command = "prfusion train " + " ".join(sys.argv[2:]) if sys.argv[1:2] == ["train"] else " ".join(sys.argv)
    meta = train(config, args.out, settings, args.resume, command)
    ar1 = meta.get("val_ar1", float("nan"))
    print(
        f"trained {config.variant}: {meta.get('epochs_done', 0)} epochs, val AR@1 {ar1:.1f}, "
        f"{meta.get('wall_s', 0):.0f} s -> {args.out}"
    )
    return 0
