"""The one `prfusion` console script; each subcommand lives beside what it runs.

Two kinds: modules exposing ``add_arguments(parser)`` + ``main(args)`` (SUBCOMMANDS), and the
``python -m`` tools, which parse their own argv (ARGV_SUBCOMMANDS: ``prfusion evaluate ...`` is
``python -m model.evaluate ...``, flag for flag).
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

# subcommand -> module exposing `add_arguments(parser)` and `main(args) -> int`.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "synth": ("synth.cli", "render a SynthTown benchmark to disk"),
    "train": ("model.train", "train a descriptor model from a config"),
    "serve": ("tools.serve", "run the HTTP place-recognition service (--demo: the dev mode of make serve)"),
    "eval": ("evaluation.cli", "evaluate a running service on a dataset over HTTP"),
    "degrade": ("evaluation.degrade_cli", "write a copy of a dataset with degraded query sensors"),
    "bench": ("evaluation.bench", "benchmarks: model | index | http; report rewrites docs/BENCHMARKS.md"),
    "export": ("tools.export", "export a checkpoint for vehicles: onnx -> model.onnx + preprocess.json"),
    "soak": ("tools.soak", "long load + crash run against a real server; prints figures, writes JSON"),
    "fuzz": ("tools.fuzz", "generated inputs over every route and upload format against a real server"),
}
# subcommand -> (module, function taking argv, help): the `python -m` tools.
ARGV_SUBCOMMANDS: dict[str, tuple[str, str, str]] = {
    "evaluate": ("model.evaluate", "main", "score checkpoints in-process (python -m model.evaluate)"),
    "gfm-stats": ("model.gfm_stats", "main", "GFM gate and token statistics (python -m model.gfm_stats)"),
    "report": ("evaluation.report", "compare_main", "compare eval reports (python -m evaluation.report)"),
    "paired": ("evaluation.paired", "main", "paired test of two checkpoints (python -m evaluation.paired)"),
    "figures": ("synth.figures", "main", "SynthTown figures (python -m synth.figures)"),
    "baselines": ("synth.baselines", "main", "SynthTown baselines (python -m synth.baselines)"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="prfusion", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        sub_parser = sub.add_parser(name, help=help_text)
        sub_parser.set_defaults(_module=module_name)
        module = importlib.import_module(module_name)
        module.add_arguments(sub_parser)
    for name, (_module, _function, help_text) in ARGV_SUBCOMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False).add_argument("argv", nargs=argparse.REMAINDER)
    return parser


def configure_command_logging() -> None:
    """The layers' loggers (prfusion.model, prfusion.evaluation, ...) say progress on stderr, plain, as
    the commands' prints did; other libraries' loggers stay at WARNING (httpx logs every request at
    INFO). Not for `prfusion serve`, which configures the service's JSON logging itself."""
    logging.basicConfig(level=logging.WARNING, format="%(message)s", stream=sys.stderr)
    logging.getLogger("prfusion").setLevel(logging.INFO)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] != ["serve"]:
        configure_command_logging()
    # Build only the chosen subcommand's parser so `prfusion synth` does not import torch/FastAPI.
    if argv and argv[0] in SUBCOMMANDS:
        module_name, help_text = SUBCOMMANDS[argv[0]]
        parser = argparse.ArgumentParser(prog=f"prfusion {argv[0]}", description=help_text)
        module = importlib.import_module(module_name)
        module.add_arguments(parser)
        return int(module.main(parser.parse_args(argv[1:])) or 0)
    if argv and argv[0] in ARGV_SUBCOMMANDS:
        module_name, function, _help = ARGV_SUBCOMMANDS[argv[0]]
        return int(getattr(importlib.import_module(module_name), function)(argv[1:]) or 0)
    build_parser().parse_args(argv)
    return 2


if __name__ == "__main__":
    raise SystemExit(main())
