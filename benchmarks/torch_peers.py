"""PyTorch peers of ``models.SpeechEncoder`` for the training benchmark (the [bench] extra).

Two networks of the same layer sizes: 3 × [Linear → BatchNorm1d over batch × time → ReLU →
Dropout], a GRU whose last state goes through BatchNorm → ReLU → Dropout → Linear.

- :class:`StockSpeechEncoder` is what a PyTorch user writes: stock modules with their default
  init, ``torch.nn.GRU`` (one fused kernel; its gates are ``reset_after=True`` maths, a user's
  pick). The headline comparison.
- :class:`KerasMathsSpeechEncoder` has gesture-jax's maths exactly: a hand-written Keras GRU
  (``reset_after=False``) stepped in Python with the input projection as one matmul before the
  loop, the same init (xavier-uniform kernels, orthogonal recurrent kernel, zero biases, no bias
  before BatchNorm); :func:`load_from_flax` copies a flax model into it. BatchNorm momentum 0.01 is
  torch's convention for Keras' 0.99 (torch keeps an unbiased running variance; flax the biased).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


def _hard_sigmoid(x: torch.Tensor) -> torch.Tensor:
    """Keras 2.2 hard_sigmoid clip(0.2·x + 0.5, 0, 1) (torch's F.hardsigmoid uses x/6)."""
    return torch.clamp(0.2 * x + 0.5, 0.0, 1.0)


def _gate(gate: str):
    if gate == "sigmoid":
        return torch.sigmoid
    if gate == "hard_sigmoid":
        return _hard_sigmoid
    raise ValueError(f"unknown GRU gate {gate!r} (valid: sigmoid, hard_sigmoid)")


class KerasMathsSpeechEncoder(nn.Module):
    """Speech network (B, T, in_dim) → (B, out_dim), identical in maths to ``SpeechEncoder``."""

    def __init__(
        self,
        in_dim: int,
        out_dim: int,
        hidden: int = 256,
        dropout: float = 0.1,
        gate: str = "sigmoid",
    ):
        super().__init__()
        self.hidden = hidden
        self.act = _gate(gate)
        self.frame_dense = nn.ModuleList(
            nn.Linear(d, hidden, bias=False) for d in (in_dim, hidden, hidden)
        )
        self.frame_bn = nn.ModuleList(
            nn.BatchNorm1d(hidden, eps=1e-3, momentum=0.01) for _ in range(3)
        )
        self.gru_input = nn.Linear(hidden, 3 * hidden)
        self.recurrent_kernel = nn.Parameter(torch.empty(hidden, 3 * hidden))
        self.head_bn = nn.BatchNorm1d(hidden, eps=1e-3, momentum=0.01)
        self.out = nn.Linear(hidden, out_dim)
        self.drop = nn.Dropout(dropout)
        for linear in (*self.frame_dense, self.gru_input, self.out):
            nn.init.xavier_uniform_(linear.weight)
            if linear.bias is not None:
                nn.init.zeros_(linear.bias)
        nn.init.orthogonal_(self.recurrent_kernel)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, _ = x.shape
        n = self.hidden
        for dense, bn in zip(self.frame_dense, self.frame_bn):
            x = bn(dense(x).reshape(b * t, n)).reshape(b, t, n)
            x = self.drop(torch.relu(x))
        xz, xr, xh = self.gru_input(x).split(n, dim=-1)
        u_zr, u_h = self.recurrent_kernel[:, : 2 * n], self.recurrent_kernel[:, 2 * n :]
        h = x.new_zeros(b, n)
        for i in range(t):
            rec_z, rec_r = (h @ u_zr).split(n, dim=-1)
            z = self.act(xz[:, i] + rec_z)
            r = self.act(xr[:, i] + rec_r)
            h = z * h + (1.0 - z) * torch.tanh(xh[:, i] + (r * h) @ u_h)
        h = self.drop(torch.relu(self.head_bn(h)))
        return self.out(h)


class StockSpeechEncoder(nn.Module):
    """The same layer sizes in stock PyTorch modules (default init), ``nn.GRU`` for the GRU."""

    def __init__(self, in_dim: int, out_dim: int, hidden: int = 256, dropout: float = 0.1):
        super().__init__()
        self.frame_dense = nn.ModuleList(nn.Linear(d, hidden) for d in (in_dim, hidden, hidden))
        self.frame_bn = nn.ModuleList(nn.BatchNorm1d(hidden) for _ in range(3))
        self.gru = nn.GRU(hidden, hidden, batch_first=True)
        self.head_bn = nn.BatchNorm1d(hidden)
        self.out = nn.Linear(hidden, out_dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, _ = x.shape
        for dense, bn in zip(self.frame_dense, self.frame_bn):
            x = self.drop(torch.relu(bn(dense(x).flatten(0, 1)).view(b, t, -1)))
        _, h = self.gru(x)
        return self.out(self.drop(torch.relu(self.head_bn(h[-1]))))


PEERS = {"stock_torch": StockSpeechEncoder, "keras_maths_torch": KerasMathsSpeechEncoder}


def _tensor(a) -> torch.Tensor:
    return torch.from_numpy(np.array(a, dtype=np.float32))


@torch.no_grad()
def load_from_flax(torch_model: KerasMathsSpeechEncoder, flax_variables) -> KerasMathsSpeechEncoder:
    """Copy a flax ``SpeechEncoder``'s params and batch stats into ``torch_model``; return it."""
    params, stats = flax_variables["params"], flax_variables["batch_stats"]

    def linear(module, p):
        module.weight.copy_(_tensor(p["kernel"]).T)
        if module.bias is not None:
            module.bias.copy_(_tensor(p["bias"]))

    def batch_norm(module, p, s):
        module.weight.copy_(_tensor(p["scale"]))
        module.bias.copy_(_tensor(p["bias"]))
        module.running_mean.copy_(_tensor(s["mean"]))
        module.running_var.copy_(_tensor(s["var"]))

    for i in range(3):
        linear(torch_model.frame_dense[i], params[f"frame_dense_{i}"])
        batch_norm(torch_model.frame_bn[i], params[f"frame_bn_{i}"], stats[f"frame_bn_{i}"])
    linear(torch_model.gru_input, params["gru"]["input"])
    torch_model.recurrent_kernel.copy_(_tensor(params["gru"]["recurrent_kernel"]))
    batch_norm(torch_model.head_bn, params["head_bn"], stats["head_bn"])
    linear(torch_model.out, params["out"])
    return torch_model
