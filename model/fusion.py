"""The three fusion modules of PRFusion / PRFusion++: GFM, LFM and NDM (paper sections 3-4)."""

from __future__ import annotations

import torch
from torch import nn
from torchdiffeq import odeint

from model.config import AttentionConfig
from model.layers import MLP, GeM, build_attention, gather_rows, masked_mean, rk4_unit_step


def strided_indices(n_valid: torch.Tensor, count: int, offset: torch.Tensor) -> torch.Tensor:
    """B×count indices spread evenly over each frame's n_valid tokens, shifted by offset in [0, 1).

    offset = 0.5 is the deterministic inference rule; a random offset per frame is the training rule.
    Frames with fewer than ``count`` tokens repeat some.
    """
    steps = torch.arange(count, device=n_valid.device, dtype=torch.float64)
    pos = (steps[None, :] + offset[:, None].double()) * n_valid[:, None].double() / count
    idx = pos.floor().long()
    return torch.minimum(idx, (n_valid[:, None] - 1).clamp(min=0))


class GlobalFusion(nn.Module):
    """GFM: metric attention over 16 + 16 sampled tokens and both average-pooled tokens; its GeM
    summary f_GFM is broadcast-added to F2D and F3D, which then pass per-modality MLPs."""

    def __init__(
        self,
        channels: int,
        attention: AttentionConfig,
        *,
        tokens_2d: int,
        tokens_3d: int,
        gate: bool = False,
        merge: str = "add",
        unit_tokens: bool = False,
    ):
        super().__init__()
        self.merge = merge  # config "gfm_merge" (model/config.py)
        self.unit_tokens = unit_tokens  # config "gfm_unit_tokens"
        # Optional zero-initialised gates on the broadcast add (config "gfm_gate"); None = the paper's add.
        self.gate_2d = nn.Parameter(torch.zeros(1)) if gate else None
        self.gate_3d = nn.Parameter(torch.zeros(1)) if gate else None
        self.tokens_2d = tokens_2d
        self.tokens_3d = tokens_3d
        self.norm = nn.LayerNorm(channels)
        self.attention = build_attention(channels, attention)
        self.gem = GeM()
        self.mlp_2d = MLP(channels)
        self.mlp_3d = MLP(channels)

    def _offsets(self, b: int, device: torch.device) -> torch.Tensor:
        if self.training:
            return torch.rand(b, device=device)
        return torch.full((b,), 0.5, device=device)

    def broadcast_bias(self, f_gfm: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """What reaches the 2D and the 3D tokens of f_GFM: itself, or times its gate (config "gfm_gate")."""
        bias_2d = f_gfm if self.gate_2d is None else self.gate_2d * f_gfm
        bias_3d = f_gfm if self.gate_3d is None else self.gate_3d * f_gfm
        return bias_2d, bias_3d

    def forward(self, f2d: torch.Tensor, f3d: torch.Tensor, mask3d: torch.Tensor):
        b, hw, _ = f2d.shape
        n_valid = mask3d.sum(dim=1)
        idx2 = strided_indices(
            torch.full((b,), hw, device=f2d.device), self.tokens_2d, self._offsets(b, f2d.device)
        )
        idx3 = strided_indices(n_valid, self.tokens_3d, self._offsets(b, f2d.device))
        tokens = torch.cat(
            [
                gather_rows(f2d, idx2),
                gather_rows(f3d, idx3),
                f2d.mean(dim=1, keepdim=True),
                masked_mean(f3d, mask3d).unsqueeze(1),
            ],
            dim=1,
        )
        if self.unit_tokens:
            tokens = nn.functional.normalize(tokens, dim=-1)
        fused = tokens + self.attention(self.norm(tokens))
        f_gfm = self.gem(fused)
        bias_2d, bias_3d = self.broadcast_bias(f_gfm)
        if self.merge == "add":
            f2d = self.mlp_2d(f2d + bias_2d[:, None, :])
            f3d = self.mlp_3d(f3d + bias_3d[:, None, :])
        else:
            f2d = f2d + self.mlp_2d.delta(f2d + bias_2d[:, None, :])
            f3d = f3d + self.mlp_3d.delta(f3d + bias_3d[:, None, :])
        return f2d, f3d * mask3d.unsqueeze(-1), f_gfm


class LocalFusion(nn.Module):
    """LFM: metric attention inside each Δh×Δw window of the image feature grid, over the window's
    pixel tokens and the 3D tokens projected into it, all windows at once (padded, masked).

    Frames without a rig (``has_calib`` False) pass through unchanged: PRFusion++'s fallback.
    """

    def __init__(
        self, channels: int, attention: AttentionConfig, grid: tuple[int, int], window: tuple[int, int]
    ):
        super().__init__()
        rows, cols = grid
        dh, dw = window
        win_rows, win_cols = -(-rows // dh), -(-cols // dw)
        self.n_windows = win_rows * win_cols
        self.pixels_per_window = dh * dw
        r = torch.arange(rows)[:, None].expand(rows, cols)
        c = torch.arange(cols)[None, :].expand(rows, cols)
        cell_window = ((r // dh) * win_cols + (c // dw)).reshape(-1)
        slot = ((r % dh) * dw + (c % dw)).reshape(-1)
        pixel_index = torch.zeros(self.n_windows, self.pixels_per_window, dtype=torch.long)
        pixel_valid = torch.zeros(self.n_windows, self.pixels_per_window, dtype=torch.bool)
        pixel_index[cell_window, slot] = torch.arange(rows * cols)
        pixel_valid[cell_window, slot] = True
        self.register_buffer("cell_window", cell_window, persistent=False)
        self.register_buffer("pixel_index", pixel_index, persistent=False)
        self.register_buffer("pixel_valid", pixel_valid, persistent=False)
        # Row of each feature-grid cell in the flattened windows×pixels attention output.
        self.register_buffer("cell_slot", cell_window * self.pixels_per_window + slot, persistent=False)
        self.norm_2d = nn.LayerNorm(channels)
        self.norm_3d = nn.LayerNorm(channels)
        self.attention = build_attention(channels, attention)
        self.mlp_2d = MLP(channels)
        self.mlp_3d = MLP(channels)
        # False while exporting (model/export.py): every window padded alike, no data-dependent shapes.
        self.compact_windows = True

    def window_of_tokens(self, token_cell: torch.Tensor, mask3d: torch.Tensor) -> torch.Tensor:
        """B×N window id of each 3D token, -1 for tokens outside the image and padding."""
        win = self.cell_window[token_cell.clamp(min=0)]
        return torch.where((token_cell >= 0) & mask3d, win, torch.full_like(win, -1))

    def _attend_windows_with_points(
        self, pixels_in, pixel_valid, x3, points_mask, keys, order, starts, rank, per_window: int
    ):
        """Attention where only the windows that hold a 3D token attend over points; elsewhere the
        pixels attend among themselves (the padded path's extra keys there are all masked, so the values
        are the same). Returns the pixels' output, the points' output rows (None: no window holds a
        point) and each token's row among them."""
        att = self.attention
        n_keys, p, c = pixels_in.shape[0], self.pixels_per_window, att.out.in_features
        out_pixels = att.attend(pixels_in, pixel_valid)
        has_points = points_mask[:, 0]  # the window's first point slot is filled
        windows = torch.nonzero(has_points).squeeze(1)  # (frame, window) keys holding points
        if not windows.numel():
            return out_pixels, None, None
        row_of_key = torch.cumsum(has_points, 0) - 1
        slot_of_token = row_of_key[keys.clamp(max=n_keys - 1)] * per_window + (rank - starts[keys])
        out = self._window_attention(
            pixels_in[windows], pixel_valid[windows], x3, order, starts[windows], points_mask[windows]
        )
        return out_pixels.index_copy(0, windows, out[:, :p]), out[:, p:].reshape(-1, c), slot_of_token

    def _window_attention(self, pixels, pixel_valid, x3, order, starts, points_mask) -> torch.Tensor:
        """Attention inside each window over its pixels and its points, the points padded to
        ``points_mask``'s width: rows ``order[starts + slot]`` of the projected 3D tokens ``x3``."""
        in_window = torch.arange(points_mask.shape[1], device=x3.device)
        source = (starts[:, None] + in_window[None, :]).clamp(max=x3.shape[0] - 1)
        points = torch.where(points_mask[..., None], x3[order[source]], x3.new_zeros(()))
        return self.attention.attend(
            torch.cat([pixels, points], dim=1), torch.cat([pixel_valid, points_mask], dim=1)
        )

    def forward(self, f2d, f3d, token_cell, mask3d, has_calib):
        """Tokens are grouped by window with gathers only (no bincount, stable sort or scatter of float
        rows); the values are those of the earlier scatter formulation bit for bit (the same rows reach
        the same slots). ``compact_windows`` (eager) attends over points only in the windows that hold
        some; off, every window is padded alike and nothing depends on the data, so the graph exports to
        ONNX. Both give the same values."""
        b, n, c = f3d.shape
        p = self.pixels_per_window
        window = self.window_of_tokens(token_cell, mask3d)
        seen = ((window >= 0) & has_calib[:, None]).reshape(-1)
        n_keys = b * self.n_windows
        position = torch.arange(b * n, device=f3d.device)
        # Key of each token: its (frame, window), or n_keys (a bin after all windows) when unseen.
        keys = torch.where(seen, (position // n) * self.n_windows + window.reshape(-1), n_keys)
        # Sorting key * (b·n) + position (unique) orders like a stable sort of the keys.
        order = torch.argsort(keys * (b * n) + position)
        counts = torch.zeros(n_keys + 1, dtype=torch.long, device=f3d.device).scatter_add_(
            0, keys, torch.ones_like(keys)
        )
        per_window = int(counts[:n_keys].max().clamp(min=1))
        starts = torch.cumsum(counts, 0) - counts
        rank = torch.empty_like(order).scatter_(0, order, position)  # position of each token in `order`

        att = self.attention
        x2 = att.project(self.norm_2d(f2d))  # B×hw×3c, each token projected once
        x3 = att.project(self.norm_3d(f3d)).reshape(b * n, -1)
        width = x3.shape[-1]
        in_window = torch.arange(per_window, device=f3d.device)
        points_mask = in_window[None, :] < counts[:n_keys, None]  # (B·windows)×per_window
        pixels_in = x2[:, self.pixel_index.reshape(-1)].view(n_keys, p, width)
        pixel_valid = self.pixel_valid[None].expand(b, -1, -1).reshape(n_keys, p)
        if self.compact_windows:
            out_pixels, out_points, slot_of_token = self._attend_windows_with_points(
                pixels_in, pixel_valid, x3, points_mask, keys, order, starts, rank, per_window
            )
        else:  # every window padded to per_window point slots: gathers only, so the graph exports to ONNX
            slot_of_token = keys * per_window + (rank - starts[keys])  # row in the padded windows, if seen
            out = self._window_attention(pixels_in, pixel_valid, x3, order, starts[:n_keys], points_mask)
            out_pixels, out_points = out[:, :p], out[:, p:].reshape(-1, c)

        mixed_2d = out_pixels.reshape(b, -1, c)[:, self.cell_slot]
        if out_points is not None:
            gathered = out_points[torch.where(seen, slot_of_token, 0)]
            mixed_3d = torch.where(seen[:, None], gathered, gathered.new_zeros(()))
        else:  # no 3D token falls in any window
            mixed_3d = out_pixels.new_zeros(b * n, c)
        delta_2d = att.out(mixed_2d)
        delta_3d = att.out(mixed_3d).view(b, n, c) * seen.view(b, n, 1)
        new_2d = self.mlp_2d(f2d + delta_2d)
        new_3d = self.mlp_3d(f3d + delta_3d) * mask3d.unsqueeze(-1)
        keep = has_calib[:, None, None]
        return torch.where(keep, new_2d, f2d), torch.where(keep, new_3d, f3d)


class NeuralDiffusion(nn.Module):
    """NDM: Beltrami-style diffusion of image tokens, dX/dt = (A(X) - I) X W_X with
    A = softmax over the top-K of (X W_Y)(X W_Y)^T, solved with a fixed-step solver over [0, 1]."""

    def __init__(self, channels: int, k: int, key_dim: int, solver: str, steps: int):
        super().__init__()
        self.k = k
        self.key_dim = key_dim
        self.solver = solver
        self.steps = steps
        self.step_size = 1.0 / steps
        self.w_y = nn.Linear(channels, key_dim, bias=False)
        self.w_x = nn.Linear(channels, channels, bias=False)

    def neighbours(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """A in sparse form: each row's top-K neighbour indices (B×L×K) and softmax weights."""
        y = self.w_y(x)
        sim = torch.einsum("bid,bjd->bij", y, y) / self.key_dim**0.5
        top = sim.topk(min(self.k, sim.shape[-1]), dim=-1)
        return top.indices, torch.softmax(top.values, dim=-1)

    def adjacency(self, x: torch.Tensor) -> torch.Tensor:
        """Dense B×L×L row-stochastic A: K weights a row, the rest zeros."""
        idx, weights = self.neighbours(x)
        # weights in x's dtype: under bf16 autocast softmax answers in float32 while x may be bfloat16
        return torch.zeros(*x.shape[:2], x.shape[1], dtype=x.dtype, device=x.device).scatter_(
            -1, idx, weights.to(x.dtype)
        )

    def diffuse(self, x: torch.Tensor) -> torch.Tensor:
        """A X as one dense B×L×L by B×L×C product. The similarity behind A is dense L×L already;
        gathering each token's K neighbours instead built a B×L×K×C tensor whose allocation and page
        faults cost more than the product (docs/experiments/2026-12-14-network-speed.md)."""
        return torch.bmm(self.adjacency(x), x)

    def dynamics(self, t: torch.Tensor | None, x: torch.Tensor) -> torch.Tensor:
        return self.w_x(self.diffuse(x) - x)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.solver == "rk4" and self.steps == 1:
            return rk4_unit_step(lambda y: self.dynamics(None, y), x)
        t = torch.tensor([0.0, 1.0], dtype=x.dtype, device=x.device)
        return odeint(self.dynamics, x, t, method=self.solver, options={"step_size": self.step_size})[-1]
