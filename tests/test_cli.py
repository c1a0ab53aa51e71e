"""The `prfusion` console script: every `python -m` tool is also a sub-command with the same argv."""

from __future__ import annotations

import importlib

import pytest

import prfusion_cli


@pytest.mark.parametrize("name", sorted(prfusion_cli.ARGV_SUBCOMMANDS))
def test_python_m_tools_are_subcommands_with_their_own_parser(name, capsys):
    module_name, function, _ = prfusion_cli.ARGV_SUBCOMMANDS[name]
    assert callable(getattr(importlib.import_module(module_name), function))
    with pytest.raises(SystemExit) as done:
        prfusion_cli.main([name, "--help"])
    assert done.value.code == 0
    assert f"python -m {module_name}" in capsys.readouterr().out  # the tool's own usage line


def test_every_subcommand_is_listed_in_the_help(capsys):
    with pytest.raises(SystemExit):
        prfusion_cli.main(["--help"])
    listed = capsys.readouterr().out
    for name in [*prfusion_cli.SUBCOMMANDS, *prfusion_cli.ARGV_SUBCOMMANDS]:
        assert name in listed
