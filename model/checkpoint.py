"""Checkpoint files: a plain dict (tensors, str, numbers, lists, dicts) loadable with weights_only=True.

Layout: {"format", "variant", "config", "state_dict", "meta"}; "meta" carries provenance (training
command, data seeds, git revision, metrics, wall time) and, for training checkpoints, "train_state"
holds what ``--resume`` needs. Files are written atomically so a crash never leaves half a file.
"""

from __future__ import annotations

import dataclasses
import hashlib
import os
from pathlib import Path

import torch
from torch import nn

from model.config import ModelConfig, TrainingConfig, load_config

FORMAT = "prfusion-checkpoint/1"
CHECKPOINT_DIR = Path(__file__).resolve().parent / "checkpoints"
# The served model: the fused network with both single-sensor experts, the one that holds when a sensor is
# degraded or missing (docs/MODEL.md § "The shipped checkpoints").
DEFAULT_CHECKPOINT = CHECKPOINT_DIR / "prfusion++-robust-experts.pt"


def file_sha256(path: str | Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            digest.update(chunk)
    return digest.hexdigest()


def save_checkpoint(
    path: str | Path, model: nn.Module, config: ModelConfig, meta: dict, extra: dict | None = None
) -> str:
    """Write ``model``'s weights with its config and provenance; returns the file's sha256."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FORMAT,
        "variant": config.variant,
        "config": config.to_dict(),
        "state_dict": {k: v.detach().cpu().clone() for k, v in model.state_dict().items()},
        "meta": meta,
    }
    if extra:
        payload.update(extra)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return file_sha256(path)


def read_checkpoint(path: str | Path) -> dict:
    """The checkpoint dict, its "config" a checked ``ModelConfig``; FileNotFoundError / ValueError say
    what is wrong with the file."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(
            f"model checkpoint {path} does not exist; train one with `prfusion train` or point "
            f"PRFUSION_CHECKPOINT at a file in {CHECKPOINT_DIR}"
        )
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises several types for corrupt / foreign files
        raise ValueError(f"{path} is not a readable PRFusion checkpoint: {exc}") from exc
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise ValueError(f"{path} is not a PRFusion checkpoint (expected format {FORMAT!r})")
    try:
        payload["config"] = stored_config(payload)
    except ValueError as exc:
        raise ValueError(f"{path}: its stored config is not valid: {exc}") from exc
    return payload


def stored_config(payload: dict) -> ModelConfig:
    """A checkpoint's config; one saved before configs carried "training" gets its meta["settings"]."""
    stored = dict(payload["config"])
    settings = (payload.get("meta") or {}).get("settings")
    if "training" not in stored and isinstance(settings, dict):
        known = {f.name for f in dataclasses.fields(TrainingConfig)}
        stored["training"] = {k: v for k, v in settings.items() if k in known}
    return ModelConfig.from_stored(stored)


def build_model(config: ModelConfig) -> nn.Module:
    from model.network import PlaceNet  # local: keeps `import model.checkpoint` light

    return PlaceNet(config)


def init_checkpoint(path: str | Path, variant: str, overrides: dict | None = None, seed: int = 0) -> str:
    """Write an UNTRAINED checkpoint of ``variant`` (random weights from ``seed``); returns sha256.

    Tests use this with a tiny ``overrides`` config so they never need a trained model.
    """
    config = load_config(variant, overrides)
    torch.manual_seed(seed)
    model = build_model(config)
    meta = {"trained": False, "init_seed": seed, "note": "untrained weights from init_checkpoint"}
    return save_checkpoint(path, model, config, meta)
