import pytest
import torch

from model.config import AttentionConfig
from model.fusion import GlobalFusion, LocalFusion, NeuralDiffusion, strided_indices

ATT = AttentionConfig(heads=2)


class _IdentityDiffusion(NeuralDiffusion):
    def diffuse(self, x):  # A = I
        return x


def test_ndm_with_identity_adjacency_leaves_features_unchanged():
    torch.manual_seed(0)
    ndm = _IdentityDiffusion(16, k=5, key_dim=8, solver="rk4", steps=2)
    x = torch.randn(2, 30, 16)
    assert torch.equal(ndm(x), x)
    real = NeuralDiffusion(16, k=5, key_dim=8, solver="rk4", steps=2)
    assert not torch.allclose(real(x), x, atol=1e-4)


def test_ndm_adjacency_is_row_stochastic_top_k():
    torch.manual_seed(0)
    ndm = NeuralDiffusion(16, k=5, key_dim=8, solver="rk4", steps=1)
    a = ndm.adjacency(torch.randn(1, 30, 16))
    assert torch.allclose(a.sum(-1), torch.ones(1, 30))
    assert torch.all((a > 0).sum(-1) == 5)


def test_ndm_sparse_diffusion_equals_dense_product():
    torch.manual_seed(0)
    ndm = NeuralDiffusion(16, k=5, key_dim=8, solver="rk4", steps=1)
    x = torch.randn(2, 30, 16)
    assert torch.allclose(ndm.diffuse(x), ndm.adjacency(x) @ x, atol=1e-5)


def test_strided_indices_spread_and_stay_in_range():
    idx = strided_indices(torch.tensor([100, 3]), 4, torch.full((2,), 0.5))
    assert idx[0].tolist() == [12, 37, 62, 87]
    assert idx[1].max() <= 2 and idx[1].min() >= 0


def test_gfm_is_deterministic_in_eval_and_random_in_training():
    torch.manual_seed(0)
    gfm = GlobalFusion(16, ATT, tokens_2d=4, tokens_3d=4)
    f2d, f3d = torch.randn(1, 40, 16), torch.randn(1, 50, 16)
    mask = torch.ones(1, 50, dtype=torch.bool)
    gfm.eval()
    assert torch.equal(gfm(f2d, f3d, mask)[2], gfm(f2d, f3d, mask)[2])
    gfm.train()
    outs = {tuple(gfm(f2d, f3d, mask)[2][0, :3].tolist()) for _ in range(4)}
    assert len(outs) > 1


def test_gfm_merge_add_puts_f_gfm_on_the_skip_path_and_context_does_not():
    torch.manual_seed(0)
    f2d, f3d = torch.randn(1, 40, 16), torch.randn(1, 50, 16)
    mask = torch.ones(1, 50, dtype=torch.bool)
    for merge in ("add", "context"):
        gfm = GlobalFusion(16, ATT, tokens_2d=4, tokens_3d=4, merge=merge).eval()
        for mlp in (gfm.mlp_2d, gfm.mlp_3d):  # silence the MLP branch: only the skip path remains
            torch.nn.init.zeros_(mlp.fc2.weight)
            torch.nn.init.zeros_(mlp.fc2.bias)
        out2, out3, f_gfm = gfm(f2d, f3d, mask)
        if merge == "add":  # F' = F + f_GFM: the global vector is added raw to every token
            assert torch.allclose(out2, f2d + f_gfm[:, None]) and torch.allclose(out3, f3d + f_gfm[:, None])
        else:  # F' = F: context reaches tokens only through the (here silent) MLP
            assert torch.equal(out2, f2d) and torch.equal(out3, f3d)
        assert f_gfm.abs().sum() > 0


def test_gfm_unit_tokens_make_f_gfm_blind_to_the_tokens_scale():
    """With gfm_unit_tokens the attention sees L2-normalised tokens: scaling every token leaves f_GFM as it
    was (and near unit size); on raw tokens f_GFM grows with them."""
    torch.manual_seed(0)
    f2d, f3d = torch.randn(2, 40, 16), torch.randn(2, 50, 16)
    mask = torch.ones(2, 50, dtype=torch.bool)
    for unit in (False, True):
        gfm = GlobalFusion(16, ATT, tokens_2d=4, tokens_3d=4, merge="context", unit_tokens=unit).eval()
        small, large = gfm(f2d, f3d, mask)[2], gfm(10 * f2d, 10 * f3d, mask)[2]
        if unit:
            assert torch.allclose(small, large, atol=1e-5) and small.norm(dim=-1).max() < 4
        else:
            assert large.norm(dim=-1).mean() > 5 * small.norm(dim=-1).mean()


def _lfm_inputs():
    torch.manual_seed(0)
    rows, cols = 3, 4
    f2d = torch.randn(1, rows * cols, 16)
    f3d = torch.randn(1, 5, 16)
    cells = torch.tensor([[0, 0, 5, 11, -1]])  # two tokens in cell 0, one in 5, one in 11, one unseen
    mask = torch.ones(1, 5, dtype=torch.bool)
    return LocalFusion(16, ATT, (rows, cols), (1, 1)).eval(), f2d, f3d, cells, mask


def test_lfm_only_mixes_tokens_within_a_window():
    lfm, f2d, f3d, cells, mask = _lfm_inputs()
    calib = torch.tensor([True])
    out2, out3 = lfm(f2d, f3d, cells, mask, calib)
    f3d_b = f3d.clone()
    f3d_b[0, 2] += 3.0 * torch.randn(
        16
    )  # token in window 5 (not a constant shift: LayerNorm would remove it)
    out2_b, out3_b = lfm(f2d, f3d_b, cells, mask, calib)
    assert torch.allclose(out2_b[0, 0], out2[0, 0]) and torch.allclose(out3_b[0, :2], out3[0, :2])
    assert not torch.allclose(out2_b[0, 5], out2[0, 5], atol=1e-4)  # its own window's pixel changes
    f3d_c = f3d.clone()
    f3d_c[0, 1] += 3.0 * torch.randn(16)  # token sharing window 0 with token 0
    _, out3_c = lfm(f2d, f3d_c, cells, mask, calib)
    assert not torch.allclose(out3_c[0, 0], out3[0, 0], atol=1e-4)


def test_lfm_larger_windows_group_neighbouring_cells():
    torch.manual_seed(0)
    lfm = LocalFusion(16, ATT, (3, 4), (2, 2)).eval()
    # cells 0, 1, 4, 5 form window 0; cells 2, 3, 6, 7 window 1; the last row windows 2 and 3.
    assert lfm.cell_window.view(3, 4).tolist() == [[0, 0, 1, 1], [0, 0, 1, 1], [2, 2, 3, 3]]
    assert lfm.pixel_valid.sum().item() == 12


def test_lfm_is_skipped_without_calibration():
    lfm, f2d, f3d, cells, mask = _lfm_inputs()
    out2, out3 = lfm(f2d, f3d, cells, mask, torch.tensor([False]))
    assert torch.equal(out2, f2d) and torch.equal(out3, f3d)


@pytest.mark.parametrize("window", [(1, 1), (2, 2)])
def test_lfm_compact_windows_match_the_padded_ones(window):
    """The eager path (only windows holding points attend over them) and the exported one (every window
    padded alike) give the same values, with crowded, empty and uncalibrated frames in one batch."""
    torch.manual_seed(0)
    rows, cols, n = 3, 4, 9
    lfm = LocalFusion(16, ATT, (rows, cols), window).eval()
    for module in (lfm.attention.out, lfm.mlp_2d.fc2, lfm.mlp_3d.fc2):
        torch.nn.init.normal_(module.weight, std=0.3)
    f2d, f3d = torch.randn(3, rows * cols, 16), torch.randn(3, n, 16)
    cells = torch.tensor(
        [
            [0, 0, 0, 5, 11, -1, 3, 3, 7],  # a crowded cell, singles, one token outside the image
            [-1] * n,  # no token in the image
            [1, 2, 4, 4, 4, 4, 6, 8, 10],
        ]
    )
    mask = torch.ones(3, n, dtype=torch.bool)
    mask[2, -2:] = False  # padding
    calib = torch.tensor([True, True, False])
    with torch.no_grad():
        compact = lfm(f2d, f3d, cells, mask, calib)
        lfm.compact_windows = False
        padded = lfm(f2d, f3d, cells, mask, calib)
    for a, b in zip(compact, padded, strict=True):
        assert torch.allclose(a, b, atol=1e-6)
    assert not torch.allclose(compact[0][0, 0], f2d[0, 0])  # the crowded window did fuse
    assert torch.equal(compact[0][2], f2d[2])  # the uncalibrated frame passes through


def test_lfm_compact_windows_without_any_point_in_view():
    lfm, f2d, f3d, cells, mask = _lfm_inputs()
    with torch.no_grad():
        compact = lfm(f2d, f3d, torch.full_like(cells, -1), mask, torch.tensor([True]))
        lfm.compact_windows = False
        padded = lfm(f2d, f3d, torch.full_like(cells, -1), mask, torch.tensor([True]))
    assert all(torch.allclose(a, b, atol=1e-6) for a, b in zip(compact, padded, strict=True))
