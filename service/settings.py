"""Service settings: one pydantic-settings object read from ``PRFUSION_*`` variables and CLI flags.

Flags win over the environment, the environment wins over the defaults. Keys are parsed here so a
typo in ``PRFUSION_API_KEYS`` stops the server at start instead of locking everyone out later.
"""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Literal

from pydantic import Field, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from sensordata.rigs import SYNTHTOWN_RIG_FILE

ROLES = ("reader", "operator", "admin")
MiB = 1024 * 1024


class Settings(BaseSettings):
    """Everything the service can be configured with (env ``PRFUSION_<NAME>``)."""

    model_config = SettingsConfigDict(env_prefix="PRFUSION_", extra="ignore")

    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    data_dir: Path = Path("var")
    checkpoint: Path | None = None  # None: model.checkpoint.DEFAULT_CHECKPOINT (prfusion++-robust-experts)
    device: str = "cpu"
    api_keys: str = Field("", repr=False)  # "reader:TOKEN,operator:TOKEN,admin:TOKEN"
    keys_file: Path | None = None  # same format, one or more per line, '#' comments
    # The rig of rig_id "default" (and of frames sent without one) until a client PUTs /v1/rigs/default:
    # a calib.json-format file (sensordata.rigs); shipped default: the SynthTown rig.
    rig: Path = SYNTHTOWN_RIG_FILE

    # Limits (API v1, docs/ARCHITECTURE.md § Contracts).
    max_body_bytes: int = Field(32 * MiB, ge=1024)
    max_image_side: int = Field(4096, ge=16)  # each of width and height: 4096 x 4096 px at most
    min_image_side: int = Field(16, ge=1)
    max_points: int = Field(500_000, ge=1)
    min_points: int = Field(64, ge=1)
    max_batch: int = Field(64, ge=1, le=1024)  # frames per batch request
    max_k: int = Field(100, ge=1)
    # Hardening (issue 18): what one request may cost before it is refused.
    max_json_bytes: int = Field(2 * MiB, ge=1024)  # JSON bodies (descriptor query, rigs): 65536 floats fit
    # Decoded pixels per request, summed over its images from their headers: 8 frames of 4096 x 4096,
    # or 64 of 1920 x 1080.
    max_request_pixels: int = Field(2**27, ge=256)
    body_timeout_s: float = Field(60.0, gt=0)  # the whole body must arrive within this (slow clients: 408)
    max_connections: int = Field(256, ge=1)  # uvicorn limit_concurrency: 503 beyond it
    keep_alive_s: float = Field(5.0, gt=0)  # idle keep-alive connections are closed after this
    # A checkpoint or store that cannot be loaded ends the process (one line on stderr, exit 3);
    # False: keep serving 503 (the behaviour before issue 18).
    exit_on_load_failure: bool = True

    # Inference: a micro-batching queue in front of the model.
    micro_batch_size: int = Field(8, ge=1)
    micro_batch_wait_ms: float = Field(4.0, ge=0.0)
    # Two inference workers of one torch thread each, each a process with its own copy of the model:
    # on the 2-core reference box two forward passes run side by side under load, while a lone client
    # keeps the one-thread latency (docs/BENCHMARKS.md, HTTP). Threads of one process (processes
    # off) share a GIL with each other and the HTTP side and serve fewer queries/s at many clients.
    # 0 torch threads: all cores, shared among the workers.
    workers: int = Field(2, ge=1, le=8)  # inference workers (micro-batching threads, one process each)
    inference_processes: bool = True  # False: the workers are threads sharing this process's model
    preprocess_workers: int = Field(2, ge=1, le=64)  # threads decoding uploads and preprocessing frames
    torch_threads: int = Field(1, ge=0)
    # Forward-pass arithmetic (model/embedder.py PRECISIONS): "bf16" autocast is faster on CPUs with AMX,
    # its descriptors drift from fp32 by ~1e-3 (docs/BENCHMARKS.md); a map and its queries may mix them.
    precision: Literal["fp32", "bf16"] = "fp32"
    # A `prfusion export onnx` directory of the served checkpoint: queries with both sensors then run on
    # onnxruntime (model/graph.py), the rest in torch; fp32 only. None: everything in torch.
    onnx_dir: Path | None = None
    faiss_threads: int = Field(1, ge=0)

    # Place index (index/ann.py): exact flat search up to index_flat_max places, then index_ann.
    index_ann: Literal["ivf", "hnsw", "flat"] = "ivf"
    index_flat_max: int = Field(50_000, ge=0)

    # A 160x120 JPEG of each enrolled place's image for the console (service/thumbnails.py).
    thumbnails: bool = True
    # Where places live (index/base.py STORES): "embedded" (SQLite + FAISS under data_dir, one process)
    # or "milvus" (a Milvus server or cluster shared by any number of replicas; index/milvus.py).
    store: Literal["embedded", "milvus"] = "embedded"
    milvus_uri: str = "http://127.0.0.1:19530"
    milvus_token: str = Field("", repr=False)  # "user:password" or an API key; empty without auth
    milvus_db: str = ""  # empty: Milvus's "default" database
    milvus_collection_prefix: str = Field("prfusion_", pattern=r"^[A-Za-z_][A-Za-z0-9_]*$")
    # CommitWait: reads at Milvus Bounded, writes acknowledged milvus_commit_wait_ms after Milvus took them,
    # which must be >= Milvus's common.gracefulTime (index/milvus.py, docs/DEPLOY.md)
    milvus_consistency: Literal["CommitWait", "Strong", "Bounded", "Session", "Eventually"] = "CommitWait"
    milvus_commit_wait_ms: int = Field(100, ge=0)
    # HNSW: the one approximate index with recall@1 >= 0.98 at 100k (docs/BENCHMARKS.md, "Place stores")
    milvus_index: Literal["FLAT", "IVF_FLAT", "HNSW"] = "HNSW"
    milvus_timeout_s: float = Field(5.0, gt=0)  # per Milvus call: a dead server is a quick 503, not a hang

    log_level: str = "info"
    demo: bool = False

    @field_validator("checkpoint", "keys_file", "onnx_dir", mode="before")
    @classmethod
    def _empty_is_unset(cls, value: object) -> object:
        """``PRFUSION_ONNX_DIR=`` (empty) unsets a path, e.g. one a container image sets, instead of naming
        the working directory."""
        return None if isinstance(value, str) and not value.strip() else value

    @field_validator("log_level")
    @classmethod
    def _known_level(cls, value: str) -> str:
        if value.lower() not in {"debug", "info", "warning", "error"}:
            raise ValueError("log_level must be debug, info, warning or error")
        return value.lower()

    def key_table(self) -> dict[str, str]:
        """token -> role from ``api_keys`` and ``keys_file``; raises ValueError naming the bad entry."""
        table: dict[str, str] = {}
        sources = [("PRFUSION_API_KEYS", self.api_keys)]
        if self.keys_file is not None:
            try:
                sources.append((str(self.keys_file), self.keys_file.read_text()))
            except OSError as err:
                raise ValueError(f"cannot read keys file {self.keys_file}: {err.strerror}") from err
        for origin, text in sources:
            table.update(parse_keys(text, origin))
        return table

    def is_loopback(self) -> bool:
        return is_loopback_host(self.host)


def parse_keys(text: str, origin: str = "keys") -> dict[str, str]:
    """Parse ``role:TOKEN`` entries separated by commas or newlines (``#`` starts a comment)."""
    table: dict[str, str] = {}
    for line in text.splitlines():
        line = line.split("#", 1)[0]
        for entry in line.split(","):
            entry = entry.strip()
            if not entry:
                continue
            role, sep, token = entry.partition(":")
            role, token = role.strip().lower(), token.strip()
            if not sep or role not in ROLES or not token:
                raise ValueError(
                    f"{origin}: bad key entry {role + ':' if sep else '(no role)'}...; "
                    f"expected role:TOKEN with role one of {', '.join(ROLES)}"
                )
            table[token] = role
    return table


def is_loopback_host(host: str) -> bool:
    if host in {"localhost", "localhost.localdomain"}:
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False
