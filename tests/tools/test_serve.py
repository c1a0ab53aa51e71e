"""`prfusion serve` is `tools.serve`: the service's flags, plus --demo (dev keys, the demo map hook)."""

from __future__ import annotations

import argparse

from service import cli
from tools import serve
from tools.demo import enroll_demo_section


def _parse(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    serve.add_arguments(parser)
    return parser.parse_args(list(argv))


def _record_serve(monkeypatch) -> list:
    """Replace uvicorn's run by a record of what `service.cli.serve` was given."""
    served: list = []

    def record(settings, on_ready=None) -> int:
        served.append((settings, on_ready))
        return 0

    monkeypatch.setattr(cli, "serve", record)
    return served


def test_without_demo_the_service_runs_as_configured(tmp_path, monkeypatch):
    served = _record_serve(monkeypatch)
    assert serve.main(_parse("--data-dir", str(tmp_path), "--port", "0")) == 0
    ((settings, on_ready),) = served
    assert settings.data_dir == tmp_path and not settings.demo and on_ready is None


def test_demo_makes_private_dev_keys_and_enrolls_the_demo_map(tmp_path, monkeypatch, capsys):
    served = _record_serve(monkeypatch)
    assert serve.main(_parse("--data-dir", str(tmp_path), "--demo")) == 0
    ((settings, on_ready),) = served
    keys = tmp_path / "keys"
    assert settings.keys_file == keys and keys.stat().st_mode & 0o077 == 0
    assert on_ready is enroll_demo_section
    assert "curl" in capsys.readouterr().out  # the banner with a ready query
