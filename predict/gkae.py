"""The graph Koopman autoencoder (paper Section IV), in plain torch with dense SAGE layers.

x (B, L, F) node features, a (B, L, L) adjacency
  -> graph encoder: 2 SAGE layers (mean aggregation), ELU             h   (B, L, G)
  -> flatten the node embeddings into the graph embedding              h_G (B, L·G)
  -> Koopman encoder: 3 FC layers, tanh                                z   (B, M)
  -> Koopman matrix: z_k = K z_{k−1} = K^k z, one k per Δt tick        z_k (B, H, M)
     (K is scaled to spectral norm <= 1 so the 100-step power stays bounded)
  -> Koopman decoder: 3 FC layers, tanh                                ĥ_G (B, H, L·G)
  -> graph decoder: FC layers with ELU, `out_dims` (2 | 3) per node    y   (B, H, L, out_dims)
The node order is free in the SAGE layers (permutation-equivariant); the Koopman part sees the
joint graph embedding, so a model is built for one L.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn


@dataclass(frozen=True)
class GkaeConfig:
    n_uavs: int = 4
    in_features: int = 48
    out_dims: int = 3
    graph_hidden: int = 32  # SAGE width (paper: 4)
    koopman_hidden: int = 128  # Koopman MLP width (paper: 16)
    latent: int = 64  # Koopman dimension M (paper: 8)
    decoder_hidden: int = 32  # graph decoder width (paper: 4)
    decoder_layers: int = 3  # hidden FC layers of the graph decoder (paper: 3 of 4, then 2|3)

    def to_dict(self) -> dict:
        return asdict(self)


PAPER_SIZES = dict(graph_hidden=4, koopman_hidden=16, latent=8, decoder_hidden=4, decoder_layers=3)


class DenseSAGE(nn.Module):
    """GraphSAGE with mean aggregation on a dense adjacency: x_i' = W_s x_i + W_n mean_{j∈N(i)} x_j + b."""

    def __init__(self, in_ch: int, out_ch: int) -> None:
        super().__init__()
        self.in_ch, self.out_ch = in_ch, out_ch
        self.lin_self = nn.Linear(in_ch, out_ch)
        self.lin_neigh = nn.Linear(in_ch, out_ch, bias=False)

    def reset_parameters(self) -> None:
        self.lin_self.reset_parameters()
        self.lin_neigh.reset_parameters()

    def forward(self, x: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        deg = a.sum(-1, keepdim=True).clamp(min=1.0)  # (B, L, 1)
        x_j = torch.bmm(a, x) / deg  # (B, L, C): mean over neighbours
        return self.lin_self(x) + self.lin_neigh(x_j)

    def __repr__(self) -> str:
        return f"DenseSAGE({self.in_ch}, {self.out_ch}, aggr='mean')"


def _mlp(sizes, act) -> nn.Sequential:
    layers = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(act())
    return nn.Sequential(*layers)


class GraphEncoder(nn.Module):
    def __init__(self, in_ch: int, hidden: int) -> None:
        super().__init__()
        self.sage1 = DenseSAGE(in_ch, hidden)
        self.sage2 = DenseSAGE(hidden, hidden)

    def forward(self, x, a):
        return F.elu(self.sage2(F.elu(self.sage1(x, a)), a))  # (B, L, G)


class GKAE(nn.Module):
    def __init__(self, cfg: GkaeConfig) -> None:
        super().__init__()
        self.cfg = cfg
        L, G, Hk, M = cfg.n_uavs, cfg.graph_hidden, cfg.koopman_hidden, cfg.latent
        self.graph_encoder = GraphEncoder(cfg.in_features, G)
        self.koopman_encoder = _mlp([L * G, Hk, Hk, M], nn.Tanh)
        self.K = nn.Parameter(torch.eye(M) + 0.01 * torch.randn(M, M))
        self.koopman_decoder = _mlp([M, Hk, Hk, L * G], nn.Tanh)
        dec = [G] + [cfg.decoder_hidden] * cfg.decoder_layers + [cfg.out_dims]
        self.graph_decoder = _mlp(dec, nn.ELU)

    def embed(self, x, a):
        """(B, L, F), (B, L, L) -> graph embedding h_G (B, L·G)."""
        return self.graph_encoder(x, a).flatten(1)

    def decode_graph(self, hg):
        """(..., L·G) -> (..., L, out_dims)."""
        h = hg.unflatten(-1, (self.cfg.n_uavs, self.cfg.graph_hidden))
        return self.graph_decoder(h)

    def koopman_matrix(self) -> torch.Tensor:
        """K scaled to spectral norm <= 1, so K^k z stays bounded over a 100-step horizon
        (an unconstrained K drifted to spectral radius ~1.4 in training: 1.4^100 saturates tanh)."""
        norm = torch.linalg.matrix_norm(self.K, 2)
        return self.K / torch.clamp(norm, min=1.0)

    def advance(self, z, n_steps: int):
        """z (B, M) -> (B, n_steps + 1, M): K^k z for k = 0..n_steps.

        In inference (no grad) the powers (K^k)ᵀ are computed once per K and horizon and cached,
        so a forecast is one einsum instead of n_steps small matmuls (the CU's hot path)."""
        if torch.is_grad_enabled():
            zs = [z]
            Kt = self.koopman_matrix().t()
            for _ in range(n_steps):
                zs.append(zs[-1] @ Kt)
            return torch.stack(zs, 1)
        flat = self._powers(n_steps)  # (M, (n_steps + 1)·M)
        return (z @ flat).unflatten(1, (n_steps + 1, z.shape[1]))  # (B, n_steps + 1, M)

    def _powers(self, n_steps: int) -> torch.Tensor:
        """(M, (n_steps + 1)·M): [(K^0)ᵀ | (K^1)ᵀ | ...] side by side, cached until K changes,
        so z @ it gives every z·(K^k)ᵀ in one matmul."""
        key = (self.K._version, self.K.data_ptr(), n_steps)
        cache = getattr(self, "_power_cache", None)
        if cache is None or cache[0] != key:
            Kt = self.koopman_matrix().t()
            pows = [torch.eye(Kt.shape[0], dtype=Kt.dtype)]
            for _ in range(n_steps):
                pows.append(pows[-1] @ Kt)
            cache = (key, torch.cat(pows, dim=1))
            self._power_cache = cache
        return cache[1]

    def forward(self, x, a, n_steps: int, steps=None):
        """Outputs y (B, len(steps), L, out_dims) at the given steps (default 0..n_steps)."""
        z = self.koopman_encoder(self.embed(x, a))
        zs = self.advance(z, n_steps)
        if steps is not None:
            zs = zs[:, steps]
        return self.decode_graph(self.koopman_decoder(zs))
