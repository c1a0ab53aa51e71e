import pytest

from model.checkpoint import init_checkpoint
from model.embedder import Embedder
from model.gfm_stats import gfm_stats, main
from tests.helpers.frames import synthetic_frame
from tests.helpers.model import TINY


def _frames(embedder: Embedder, n: int = 3) -> list:
    return [embedder.prepare(*synthetic_frame(seed), None) for seed in range(n)]


def test_a_closed_gate_adds_nothing_and_an_open_gfm_adds_f_gfm(tmp_path):
    """Zero-initialised gates: no bias reaches the tokens, so their LayerNorm is as alike as without it.
    The paper's add: the bias is f_GFM itself, the same for 2D and 3D."""
    init_checkpoint(tmp_path / "gate.pt", "prfusion++", {**TINY, "gfm_gate": True})
    init_checkpoint(tmp_path / "open.pt", "prfusion++", {**TINY, "gfm_gate": False})
    gated = Embedder.load(tmp_path / "gate.pt")
    stats = gfm_stats(gated, _frames(gated))
    assert set(stats) == {"gfm_in", "gfm_out"}
    for s in stats.values():
        assert s["gate_2d"] == s["gate_3d"] == 0.0 and s["bias_2d"] == s["bias_3d"] == 0.0
        assert s["alike_2d_with_bias"] == pytest.approx(s["alike_2d"])
        assert s["tokens_2d"] > 0 and s["tokens_3d"] > 0
    open_ = Embedder.load(tmp_path / "open.pt")
    for s in gfm_stats(open_, _frames(open_)).values():
        assert s["gate_2d"] is None and s["bias_2d"] == pytest.approx(s["bias_3d"]) and s["bias_2d"] > 0


def test_command_prints_a_row_per_gfm_and_none_for_a_baseline(tmp_path, capsys):
    from tests.helpers.datasets import write_tiny_dataset

    init_checkpoint(tmp_path / "full.pt", "prfusion++", TINY)
    init_checkpoint(tmp_path / "late.pt", "late-fusion", TINY)
    town = write_tiny_dataset(tmp_path / "town")
    args = ["--dataset", str(town), "--checkpoints", str(tmp_path / "full.pt"), str(tmp_path / "late.pt")]
    assert main([*args, "--frames-per-run", "2"]) == 0
    out = capsys.readouterr().out
    assert "| full | gfm_in | 0.000 / 0.000 |" in out and "| full | gfm_out | 0.000 / 0.000 |" in out
    assert "| late | none |" in out
