"""The paper's recurrent baselines (Section V-A) at its sizes: 10 layers of 16 hidden units over
a 0.8 s (8-tick) input window. RNN, GRU, LSTM and BiLSTM read the window and a linear head maps
the last hidden state to every UAV's output over the horizon; LSTM-AE encodes the window with a
5-layer LSTM and unrolls a 5-layer LSTM decoder over the horizon (10 layers in all).

Input per tick: the joint standardised tracked state of all L UAVs, (B, W, L·2·dims). Output:
y (B, H, L, out_dims), the same scaled correction to constant velocity the GKAE predicts
(predict.features), so every learned method gets the same data and output parametrisation.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

KINDS = ("rnn", "gru", "lstm", "bilstm", "lstm_ae")


@dataclass(frozen=True)
class RecurrentConfig:
    kind: str = "lstm"
    n_uavs: int = 4
    in_features: int = 24
    out_dims: int = 3
    horizon_steps: int = 100
    hidden: int = 16
    layers: int = 10

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {self.kind!r}")

    def to_dict(self) -> dict:
        return asdict(self)


class RecurrentForecaster(nn.Module):
    def __init__(self, cfg: RecurrentConfig) -> None:
        super().__init__()
        self.cfg = cfg
        L, H, d = cfg.n_uavs, cfg.horizon_steps, cfg.out_dims
        if cfg.kind == "lstm_ae":
            n_enc = cfg.layers // 2
            self.encoder = nn.LSTM(cfg.in_features, cfg.hidden, n_enc, batch_first=True)
            self.decoder = nn.LSTM(cfg.hidden, cfg.hidden, cfg.layers - n_enc, batch_first=True)
            self.head = nn.Linear(cfg.hidden, L * d)
        else:
            rnn = {"rnn": nn.RNN, "gru": nn.GRU, "lstm": nn.LSTM, "bilstm": nn.LSTM}[cfg.kind]
            self.encoder = rnn(cfg.in_features, cfg.hidden, cfg.layers, batch_first=True,
                               bidirectional=cfg.kind == "bilstm")
            width = cfg.hidden * (2 if cfg.kind == "bilstm" else 1)
            self.head = nn.Linear(width, H * L * d)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (B, W, L·2·dims) -> y (B, H, L, out_dims)."""
        cfg = self.cfg
        B = x.shape[0]
        out, _ = self.encoder(x)  # (B, W, hidden·dirs)
        last = out[:, -1]
        if cfg.kind == "lstm_ae":
            seq = last[:, None, :].expand(B, cfg.horizon_steps, cfg.hidden)
            dec, _ = self.decoder(seq.contiguous())  # (B, H, hidden)
            return self.head(dec).view(B, cfg.horizon_steps, cfg.n_uavs, cfg.out_dims)
        return self.head(last).view(B, cfg.horizon_steps, cfg.n_uavs, cfg.out_dims)
