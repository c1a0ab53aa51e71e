"""Building blocks: GeM pooling, the neural-ODE manifold metric, and manifold metric attention.

Attention follows the paper: a_ij = softmax_j(<q_i, k_j>_diag(G_i)) = softmax_j(sum_d q_id G_id k_jd),
per head, where G_i is the metric at token i. With G_i = 1 it is ordinary dot-product attention.
Unlike the authors' code we scale scores by 1/sqrt(head_dim) (for both), which keeps softmax
well-conditioned from a random initialisation.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import torch
from torch import nn
from torchdiffeq import odeint

if TYPE_CHECKING:
    from model.config import AttentionConfig

_ONE_THIRD = 1 / 3  # torchdiffeq's constant (rk_common.py)


def rk4_unit_step(dynamics, y0: torch.Tensor) -> torch.Tensor:
    """y(1) of dy/dt = dynamics(y) from y(0) = y0 by one 3/8-rule RK4 step: ``odeint(..., t=[0, 1],
    method="rk4", step_size=1)`` written out, bit for bit (dt = 1 multiplies exactly, so it is left out).

    torchdiffeq's fixed-grid loop calls ``.item()`` and asserts on its time tensor, which neither
    torch.export nor TorchScript can trace; this has only tensor arithmetic.
    """
    k1 = dynamics(y0)
    k2 = dynamics(y0 + k1 * _ONE_THIRD)
    k3 = dynamics(y0 + (k2 - k1 * _ONE_THIRD))
    k4 = dynamics(y0 + (k1 - k2 + k3))
    return y0 + (k1 + 3 * (k2 + k3) + k4) * 0.125


def gem(x: torch.Tensor, p: torch.Tensor | float, mask: torch.Tensor | None = None, eps: float = 1e-6):
    """Generalised mean over dim -2: (mean_i clamp(x_i, eps)^p)^(1/p); ``mask`` (…×N) drops tokens."""
    powered = x.clamp(min=eps).pow(p)
    if mask is None:
        mean = powered.mean(dim=-2)
    else:
        m = mask.unsqueeze(-1).to(x.dtype)
        mean = (powered * m).sum(dim=-2) / m.sum(dim=-2).clamp(min=1.0)
    return mean.clamp(min=eps).pow(1.0 / p)


def gather_rows(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """B×M×C rows of B×N×C ``x`` picked per frame by B×M ``idx``: the same values as
    ``torch.gather(x, 1, idx[..., None].expand(..., C))``, as one row copy (index_select), which on a
    CPU is several times faster than gather's per-element indexing (NDM and the KNN spent a third of
    the forward pass there)."""
    b, n, c = x.shape
    offsets = torch.arange(b, device=idx.device).mul_(n).view(b, *([1] * (idx.dim() - 1)))
    return x.reshape(b * n, c).index_select(0, (idx + offsets).reshape(-1)).view(*idx.shape, c)


class GeM(nn.Module):
    """GeM pooling with a learnable exponent p (Radenović et al.), as the paper's eq. (gem)."""

    def __init__(self, p: float = 3.0):
        super().__init__()
        self.p = nn.Parameter(torch.tensor(float(p)))

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        return gem(x, self.p.clamp(min=1.0), mask)


def masked_mean(x: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    if mask is None:
        return x.mean(dim=-2)
    m = mask.unsqueeze(-1).to(x.dtype)
    return (x * m).sum(dim=-2) / m.sum(dim=-2).clamp(min=1.0)


class MLP(nn.Module):
    """Residual pre-norm MLP: x + W2 relu(W1 LN(x))."""

    def __init__(self, channels: int, hidden: int | None = None):
        super().__init__()
        hidden = hidden or 2 * channels
        self.norm = nn.LayerNorm(channels)
        self.fc1 = nn.Linear(channels, hidden)
        self.fc2 = nn.Linear(hidden, channels)

    def delta(self, x: torch.Tensor) -> torch.Tensor:
        """The residual branch alone: W2 relu(W1 LN(x))."""
        return self.fc2(torch.relu(self.fc1(self.norm(x))))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.delta(x)


class _MetricDynamics(nn.Module):
    """dg/dt = act(g W_g): the right-hand side handed to torchdiffeq."""

    def __init__(self, channels: int, activation: str):
        super().__init__()
        self.w_g = nn.Linear(channels, channels, bias=False)
        nn.init.normal_(self.w_g.weight, std=0.5 / math.sqrt(channels))
        self.activation = torch.relu if activation == "relu" else (lambda t: t)

    def forward(self, t: torch.Tensor | None, g: torch.Tensor) -> torch.Tensor:
        return self.activation(self.w_g(g))


class ManifoldMetric(nn.Module):
    """The per-token diagonal metric G_i.

    ``ode``: solve dg/dt = act(g W_g) from g(0) = F_i over t in [0, 1] with a fixed-step solver
    (bounded cost); ``direct``: G_i = F_i W_g (the "without ODE" ablation); ``ones``: G_i = 1.
    """

    def __init__(
        self, channels: int, kind: str = "ode", activation: str = "relu", solver: str = "rk4", steps=2
    ):
        super().__init__()
        self.kind = kind
        self.solver = solver
        self.steps = steps
        self.step_size = 1.0 / steps
        if kind in ("ode", "direct"):
            self.dynamics = _MetricDynamics(channels, activation)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.kind == "ones":
            return torch.ones_like(x)
        if self.kind == "direct":
            return self.dynamics.w_g(x)
        if self.solver == "rk4" and self.steps == 1:
            return rk4_unit_step(lambda g: self.dynamics(None, g), x)
        t = torch.tensor([0.0, 1.0], dtype=x.dtype, device=x.device)
        return odeint(self.dynamics, x, t, method=self.solver, options={"step_size": self.step_size})[-1]


class MetricAttention(nn.Module):
    """Multi-head manifold metric attention over groups of tokens (…×L×c) with a key mask (…×L).

    Everything per token (q ⊙ G, k, v, output projection) is split from the grouped part
    (``attend``) so that windowed callers project each token once, before padding into windows.
    """

    def __init__(self, channels: int, heads: int, metric: ManifoldMetric):
        super().__init__()
        self.heads = heads
        self.head_dim = channels // heads
        self.q = nn.Linear(channels, channels, bias=False)
        self.k = nn.Linear(channels, channels, bias=False)
        self.v = nn.Linear(channels, channels, bias=False)
        self.out = nn.Linear(channels, channels)
        self.metric = metric

    def project(self, x: torch.Tensor) -> torch.Tensor:
        """Per-token [q ⊙ G | k | v], …×3c."""
        return torch.cat([self.q(x) * self.metric(x), self.k(x), self.v(x)], dim=-1)

    def attention_weights(self, projected: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """a_ij per head (…×heads×L×L) from projected tokens."""
        qg, k, _ = projected.chunk(3, dim=-1)
        shape = (*qg.shape[:-1], self.heads, self.head_dim)
        scores = torch.einsum("...ihd,...jhd->...hij", qg.reshape(shape), k.reshape(shape))
        scores = scores / math.sqrt(self.head_dim)
        if mask is not None:
            scores = scores.masked_fill(~mask[..., None, None, :], float("-inf"))
        return torch.softmax(scores, dim=-1)

    def attend(self, projected: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """Mixed values (…×L×c), before the output projection."""
        weights = self.attention_weights(projected, mask)
        v = projected.chunk(3, dim=-1)[2]
        v = v.reshape(*v.shape[:-1], self.heads, self.head_dim)
        return torch.einsum("...hij,...jhd->...ihd", weights, v).reshape(*v.shape[:-2], -1)

    def forward(self, x: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        return self.out(self.attend(self.project(x), mask))


def build_attention(channels: int, cfg: AttentionConfig) -> MetricAttention:
    metric = ManifoldMetric(channels, cfg.metric, cfg.activation, cfg.solver, cfg.steps)
    return MetricAttention(channels, cfg.heads, metric)
