"""`prfusion eval --server URL --dataset DIR --token TOKEN --out REPORT_DIR`: evaluate a running service."""

from __future__ import annotations

import argparse
import shlex
import sys
from pathlib import Path

import httpx

from client import APIError
from evaluation.harness import EXTRINSIC_GRID, NOISE_ALPHAS, EvalOptions, run_evaluation


def _floats(text: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError as exc:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from exc


def _grid(text: str) -> tuple[tuple[float, float], ...]:
    try:
        pairs = [item.split(":") for item in text.split(",") if item.strip()]
        return tuple((float(t), float(r)) for t, r in pairs)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(
            f"expected t_e:r_e_deg pairs like 0.1:1,0.2:2, got {text!r}"
        ) from exc


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--server", required=True, help="base URL of the service, e.g. http://127.0.0.1:8000")
    parser.add_argument("--dataset", required=True, type=Path, help="dataset directory (SynthTown layout, …)")
    parser.add_argument("--token", required=True, help="an operator (or admin) token: the harness enrolls")
    parser.add_argument("--out", required=True, type=Path, help="report directory (report.json, .md, PNGs)")
    parser.add_argument("--k", type=int, default=25, help="results per query (default 25)")
    parser.add_argument("--batch-size", type=int, default=32, help="frames per batch request (≤ 64)")
    parser.add_argument(
        "--max-batch-mib", type=float, default=24.0, help="upload size of one batch request (default 24 MiB)"
    )
    parser.add_argument("--section", help="map section to enroll into (default: the dataset's name)")
    parser.add_argument("--robustness", action="store_true", help="also run the noise / extrinsic sweeps")
    parser.add_argument(
        "--noise-alphas",
        type=_floats,
        default=NOISE_ALPHAS,
        help="image noise intensities α, comma-separated",
    )
    parser.add_argument(
        "--extrinsic-grid",
        type=_grid,
        default=EXTRINSIC_GRID,
        help="extrinsic errors as t_e_m:r_e_deg pairs, comma-separated (PRFusion++ only)",
    )
    parser.add_argument("--robustness-stride", type=int, default=1, help="use every n-th query in the sweeps")
    parser.add_argument("--seed", type=int, default=0, help="seed of the perturbations, --degrade too")
    parser.add_argument(
        "--degrade",
        default="",
        metavar="SPEC",
        help="degrade the query runs' sensors, e.g. lidar-beams=8,cam-jpeg=20 (keys: prfusion degrade -h; "
        "seeded by --seed); the database run stays clean",
    )
    parser.add_argument("--timeout", type=float, default=300.0, help="seconds to wait for the server")
    parser.add_argument("--no-progress", action="store_true", help="no tqdm progress bars")


# The EvalOptions that are the flag of the same name as given.
_SAME_NAMED_OPTIONS = (
    "server",
    "dataset",
    "token",
    "out",
    "k",
    "batch_size",
    "section",
    "robustness",
    "noise_alphas",
    "extrinsic_grid",
    "robustness_stride",
    "seed",
    "degrade",
)


def main(args: argparse.Namespace) -> int:
    options = EvalOptions(
        **{name: getattr(args, name) for name in _SAME_NAMED_OPTIONS},
        max_batch_bytes=int(args.max_batch_mib * 2**20),
        timeout_s=args.timeout,
        progress=not args.no_progress,
        command=_command_line(args),
    )
    try:
        report = run_evaluation(options)
    except APIError as err:
        print(f"prfusion eval: the server refused a request: {err}", file=sys.stderr)
        return 1
    except (httpx.TransportError, TimeoutError) as err:
        print(f"prfusion eval: cannot reach {args.server}: {err}", file=sys.stderr)
        return 1
    except (FileNotFoundError, ValueError) as err:
        print(f"prfusion eval: {err}", file=sys.stderr)
        return 2
    print(
        f"eval: AR@1 {_pct(report['AR@1'])}, AR@1% {_pct(report['AR@1%'])} over {report['query_count']} "
        f"queries ({report['skipped_queries']} skipped) against {report['database_size']} places "
        f"→ {args.out / 'report.json'}"
    )
    return 0


def _pct(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.1f}%"


def _command_line(args: argparse.Namespace) -> str:
    """The command that reproduces this run, token masked (it is written into the report)."""
    defaults = vars(_defaults())
    words = ["prfusion", "eval", "--server", args.server, "--dataset", str(args.dataset), "--token", "$TOKEN"]
    words += ["--out", str(args.out)]
    for name, value in vars(args).items():
        if name in {"server", "dataset", "token", "out", "_module"} or value == defaults.get(name):
            continue
        flag = "--" + name.replace("_", "-")
        if value is True:
            words.append(flag)
        elif name == "noise_alphas":
            words += [flag, ",".join(f"{v:g}" for v in value)]
        elif name == "extrinsic_grid":
            words += [flag, ",".join(f"{t:g}:{r:g}" for t, r in value)]
        elif value is not None and value is not False:
            words += [flag, str(value)]
    return shlex.join(words).replace("'$TOKEN'", "$TOKEN")


def _defaults() -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(["--server", "", "--dataset", "", "--token", "", "--out", ""])
