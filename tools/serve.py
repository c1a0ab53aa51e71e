"""`prfusion serve [--demo]`: the service (`service.cli`), plus the dev mode of `make serve`.

``--demo`` generates dev keys into ``<data-dir>/keys``, enrolls a rendered SynthTown run as map
section ``demo`` once the model is loaded, and prints a ready curl line (`tools.demo`). It lives here,
not in `service/`, because rendering a town needs the generator, which the runtime does not import.
"""

from __future__ import annotations

import argparse
import sys

from service import cli


def add_arguments(parser: argparse.ArgumentParser) -> None:
    cli.add_arguments(parser)
    parser.add_argument(
        "--demo",
        action="store_true",
        help="dev mode of `make serve`: keys in <data-dir>/keys, a demo map section, a curl example",
    )


def main(args: argparse.Namespace) -> int:
    try:
        settings = cli.settings_from_args(args)
    except ValueError as err:
        print(f"prfusion serve: invalid settings: {err}", file=sys.stderr)
        return 2
    if not settings.demo:
        return cli.serve(settings)
    from tools.demo import banner, enroll_demo_section, ensure_dev_keys

    keys_path = settings.keys_file or settings.data_dir / "keys"
    tokens, created = ensure_dev_keys(keys_path)
    settings = settings.model_copy(update={"keys_file": keys_path})
    print(banner(tokens, keys_path, created, settings.host, settings.port), flush=True)
    return cli.serve(settings, on_ready=enroll_demo_section)
