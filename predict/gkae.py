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

import numpy as np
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


# --------------------------------------------------------------------------------------------
# One model for any L: the Koopman part per node with shared blocks (compositional Koopman,
# Li et al., ICLR 2020). Node features are translation-invariant (velocity and the window's own
# offsets); where the UAVs are relative to each other enters as edge features r_ij = p_j − p_i.
#
# x (B, L, F), a (B, L, L), r (B, L, L, d) (relative positions / EDGE_SCALE_M)
#   -> SAGE layer 1 with edge messages: h_i = W_s x_i + mean_{j∈N(i)} φ([x_j, r_ij, |r_ij|]), ELU
#   -> SAGE layer 2 (as DenseSAGE), ELU                                    h   (B, L, G)
#   -> Koopman encoder per node: 3 FC layers, tanh                          z_i (B, L, M)
#   -> one step: z_i' = K_self z_i + K_nbr (mean_{j∈N(i)} z_j − z_i) + K_pool (mean_j z_j − z_i)
#      (the graph held at t; a node without neighbours: mean_{N(i)} z = z_i)
#   -> Koopman decoder per node: 3 FC layers, tanh; graph decoder as GKAE  y (B, H, L, out_dims)
# Every weight is shared across nodes, so one set of weights serves any L (L = 1: no neighbours).
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class NodeGkaeConfig:
    in_features: int = 45
    out_dims: int = 3
    rel_dims: int = 3
    graph_hidden: int = 32
    koopman_hidden: int = 96
    latent: int = 32
    decoder_hidden: int = 32
    decoder_layers: int = 3
    pool: bool = True  # the pooled swarm term K_pool · mean_j z_j

    def to_dict(self) -> dict:
        return asdict(self)


class EdgeSAGE(nn.Module):
    """x_i' = W_s x_i + mean_{j∈N(i)} φ([x_j, r_ij, |r_ij|]) + b, φ a 2-layer ELU MLP."""

    def __init__(self, in_ch: int, rel_dims: int, out_ch: int) -> None:
        super().__init__()
        self.lin_self = nn.Linear(in_ch, out_ch)
        self.msg = _mlp([in_ch + rel_dims + 1, out_ch, out_ch], nn.ELU)

    def forward(self, x, a, r):
        B, L, _ = x.shape
        xj = x[:, None, :, :].expand(B, L, L, x.shape[-1])
        m = self.msg(torch.cat([xj, r, torch.linalg.vector_norm(r, dim=-1, keepdim=True)], -1))  # (B, L, L, C)
        deg = a.sum(-1, keepdim=True).clamp(min=1.0)
        return self.lin_self(x) + torch.einsum("bij,bijc->bic", a, m) / deg


class NodeGKAE(nn.Module):
    """The per-node graph Koopman autoencoder: see the block comment above."""

    def __init__(self, cfg: NodeGkaeConfig) -> None:
        super().__init__()
        self.cfg = cfg
        G, Hk, M = cfg.graph_hidden, cfg.koopman_hidden, cfg.latent
        self.sage1 = EdgeSAGE(cfg.in_features, cfg.rel_dims, G)
        self.sage2 = DenseSAGE(G, G)
        self.koopman_encoder = _mlp([G, Hk, Hk, M], nn.Tanh)
        self.K_self = nn.Parameter(torch.eye(M) + 0.01 * torch.randn(M, M))
        self.K_nbr = nn.Parameter(0.01 * torch.randn(M, M))
        self.K_pool = nn.Parameter(0.01 * torch.randn(M, M)) if cfg.pool else None
        self.koopman_decoder = _mlp([M, Hk, Hk, G], nn.Tanh)
        self.graph_decoder = _mlp([G] + [cfg.decoder_hidden] * cfg.decoder_layers + [cfg.out_dims], nn.ELU)

    def embed(self, x, a, r):
        return F.elu(self.sage2(F.elu(self.sage1(x, a, r)), a))  # (B, L, G)

    def koopman_blocks(self) -> list[torch.Tensor]:
        """[K_self, K_nbr(, K_pool)], each scaled to spectral norm <= 1. The step is written on
        differences, z_i' = K_self z_i + K_nbr (mean_{N(i)} z − z_i) + K_pool (mean z − z_i) (the
        same operator family as the sum form, with K_self − K_nbr − K_pool for the sum form's
        K_self), so a swarm in consensus moves by K_self alone and K_self ~ I (the init) keeps
        the 100-step power bounded without damping it."""
        ks = [self.K_self, self.K_nbr] + ([self.K_pool] if self.K_pool is not None else [])
        if torch.is_grad_enabled():
            return [k / torch.clamp(torch.linalg.matrix_norm(k, 2), min=1.0) for k in ks]
        key = tuple((k._version, k.data_ptr()) for k in ks)  # inference: cached until a block changes
        cache = getattr(self, "_blocks_cache", None)
        if cache is None or cache[0] != key:
            cache = (key, [k / torch.clamp(torch.linalg.matrix_norm(k, 2), min=1.0) for k in ks])
            self._blocks_cache = cache
        return cache[1]

    def advance(self, z, a, n_steps: int, steps=None):
        """z (B, L, M), a (B, L, L) -> (B, n_steps + 1, L, M): the graph Koopman operator applied
        k = 0..n_steps times (the graph held at the one of time t); with `steps` (sorted, unique)
        only those k, (B, len(steps), L, M)."""
        ks = self.koopman_blocks()
        deg = a.sum(-1)
        an = a / deg.clamp(min=1.0)[..., None] + torch.diag_embed((deg == 0).to(a.dtype))  # isolated: itself
        B, L, M = z.shape
        if not torch.is_grad_enabled() and L * M <= 512:
            # inference on a small graph: one (L·M)² operator, one matmul per step
            Kd = ks[0] - ks[1] - (ks[2] if len(ks) > 2 else 0.0)
            T = torch.einsum("bij,mn->bimjn", torch.eye(L).expand(B, L, L), Kd.t())
            T = T + torch.einsum("bij,mn->bjmin", an, ks[1].t())
            if len(ks) > 2:
                T = T + torch.einsum("bij,mn->bimjn", torch.full((B, L, L), 1.0 / L), ks[2].t())
            T = T.reshape(B, L * M, L * M)
            zs = [z.reshape(B, 1, L * M)]
            for _ in range(n_steps):
                zs.append(torch.bmm(zs[-1], T))
            out = torch.cat(zs, 1).view(B, n_steps + 1, L, M)
            return out if steps is None else out[:, torch.as_tensor(steps)]
        Kst, Knt = (ks[0] - ks[1] - (ks[2] if len(ks) > 2 else 0.0)).t(), ks[1].t()
        Kpt = ks[2].t() if len(ks) > 2 else None
        keep = None if steps is None else set(steps.tolist())
        zk, zs = z, [z] if keep is None or 0 in keep else []
        for k in range(1, n_steps + 1):
            if L <= 8:  # many tiny graphs: a broadcast sum beats bmm's per-matrix loop
                nb = (an[..., None] * zk[:, None]).sum(2)
            else:
                nb = torch.bmm(an, zk)
            nxt = zk @ Kst + nb @ Knt
            if Kpt is not None:
                nxt = nxt + zk.mean(1, keepdim=True) @ Kpt
            zk = nxt
            if keep is None or k in keep:
                zs.append(zk)
        return torch.stack(zs, 1)

    def forward(self, x, a, r, n_steps: int, steps=None):
        """Outputs y (B, len(steps), L, out_dims) at the given steps (default 0..n_steps)."""
        z = self.koopman_encoder(self.embed(x, a, r))
        if steps is not None:
            steps = np.unique(np.asarray(steps, dtype=np.int64))
            if len(steps) == n_steps + 1:  # every step: no selection
                steps = None
        zs = self.advance(z, a, n_steps, steps)
        return self.graph_decoder(self.koopman_decoder(zs))
