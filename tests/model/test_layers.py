import math

import pytest
import torch

from model.config import AttentionConfig
from model.layers import GeM, ManifoldMetric, MetricAttention, build_attention, gather_rows, gem


def test_gem_matches_hand_computed_value():
    x = torch.tensor([[[1.0, 2.0], [3.0, 4.0]]])  # 1 frame, 2 tokens, 2 channels
    expected = torch.tensor([[((1 + 27) / 2) ** (1 / 3), ((8 + 64) / 2) ** (1 / 3)]])
    assert torch.allclose(gem(x, 3.0), expected)
    assert torch.allclose(GeM(3.0)(x), expected)


def test_gem_mask_ignores_padding():
    x = torch.tensor([[[2.0], [100.0]]])
    assert torch.allclose(gem(x, 2.0, torch.tensor([[True, False]])), torch.tensor([[2.0]]))


def test_gem_p1_is_mean_and_large_p_tends_to_max():
    x = torch.tensor([[[1.0], [5.0]]])
    assert math.isclose(float(gem(x, 1.0)), 3.0, rel_tol=1e-6)
    assert float(gem(x, 60.0)) > 4.9


def _vanilla(x, att: MetricAttention, mask=None):
    b, length, c = x.shape
    h, d = att.heads, att.head_dim
    q = att.q(x).view(b, length, h, d).transpose(1, 2)
    k = att.k(x).view(b, length, h, d).transpose(1, 2)
    v = att.v(x).view(b, length, h, d).transpose(1, 2)
    scores = q @ k.transpose(-1, -2) / math.sqrt(d)
    if mask is not None:
        scores = scores.masked_fill(~mask[:, None, None, :], float("-inf"))
    return att.out((scores.softmax(-1) @ v).transpose(1, 2).reshape(b, length, c))


def test_metric_attention_with_unit_metric_is_vanilla_attention():
    torch.manual_seed(0)
    att = build_attention(16, AttentionConfig(heads=4, metric="ones"))
    x = torch.randn(2, 7, 16)
    mask = torch.tensor([[True] * 7, [True] * 4 + [False] * 3])
    assert torch.allclose(att(x, mask), _vanilla(x, att, mask), atol=1e-6)


def test_ode_metric_attention_differs_from_vanilla():
    torch.manual_seed(0)
    att = build_attention(16, AttentionConfig(heads=4))
    x = torch.randn(1, 5, 16)
    assert not torch.allclose(att(x), _vanilla(x, att), atol=1e-4)


def test_ode_metric_changes_with_w_g_and_solves_the_ode():
    torch.manual_seed(0)
    metric = ManifoldMetric(8, "ode", "identity", "rk4", steps=8)
    x = torch.randn(3, 8)
    with torch.no_grad():
        metric.dynamics.w_g.weight.zero_()
        assert torch.allclose(metric(x), x)  # dg/dt = 0 keeps g(1) = g(0)
        w = 0.3 * torch.randn(8, 8)
        metric.dynamics.w_g.weight.copy_(w)
        g1 = metric(x)
        # Linear ODE dg/dt = g W^T has the closed form g(1) = g(0) expm(W^T).
        assert torch.allclose(g1, x @ torch.linalg.matrix_exp(w.T), atol=1e-4)
        metric.dynamics.w_g.weight.mul_(2.0)
        assert not torch.allclose(metric(x), g1, atol=1e-3)


def test_relu_metric_never_decreases_along_the_flow():
    torch.manual_seed(1)
    metric = ManifoldMetric(8, "ode", "relu", "rk4", steps=2)
    x = torch.randn(4, 8)
    with torch.no_grad():
        assert torch.all(metric(x) >= x - 1e-6)  # dg/dt = relu(.) >= 0


def test_unknown_solver_rejected():
    from model.config import load_config

    with pytest.raises(ValueError, match="fixed-step"):
        load_config("prfusion++", {"attention": {"solver": "dopri5"}})


def test_gather_rows_equals_torch_gather_bit_for_bit():
    torch.manual_seed(0)
    x = torch.randn(3, 50, 16).transpose(1, 2).contiguous().transpose(1, 2)  # non-contiguous too
    for idx in (torch.randint(0, 50, (3, 7)), torch.randint(0, 50, (3, 50, 5))):
        flat = idx.reshape(3, -1, 1).expand(-1, -1, 16)
        expected = torch.gather(x, 1, flat).view(*idx.shape, 16)
        assert torch.equal(gather_rows(x, idx), expected)
