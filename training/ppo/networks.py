"""The PPO actor (what robots run) and its critic (training only).

Actor: the DDQN's network (:class:`training.modules.LSTMQNetwork`, thesis Figure 5.7) unchanged,
its five outputs read as action logits, so ``swarm-export`` writes the same graph (``obs
[B, 4, 33] -> q [B, 5]``) and the runtime and the C generator run it as they run a Q-network;
deployed greedily (argmax of the logits)::

    window [B, 4, 33] -> LSTM(33 -> 50) -> last [B, 50] -> 50 -> 50 -> logits [B, 5]

Critic: its own LSTM over the same window, its last output joined with ``privileged`` features
the robot cannot sense, taken from the twin's ground truth (the centralised critic of MAPPO-style
training; it never leaves training)::

    window [B, 4, 33] -> LSTM(33 -> 64) -> last [B, 64] ++ privileged [B, P] -> 64 -> 64 -> V [B]

Privileged features of robot i (:func:`privileged_features`, P = 20): log(1 + D_i), log(1 + D_T/n),
the four nearest other robots in i's frame (dx, dy, distance, clipped at 3 m; a present flag),
the episode's elapsed fraction, and whether i is alive.  With ``critic = "local"`` P = 0: the
critic sees what the actor sees.

Departure from the DDQN's initialisation: the actor's last layer is scaled by 0.01 after the
Glorot init (CleanRL's small-gain policy head), so the first policy is near uniform.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from training.modules import LSTMQNetwork, QNetworkConfig

__all__ = ["PRIVILEGED_FEATURES", "NEAREST_K", "make_actor", "Critic", "privileged_features"]

NEAREST_K = 4
_CLIP_M = 3.0
PRIVILEGED_FEATURES = 2 + 4 * NEAREST_K + 2


def make_actor(config: QNetworkConfig, generator: torch.Generator) -> LSTMQNetwork:
    actor = LSTMQNetwork(config, generator)
    last = actor.head[-1]
    assert isinstance(last, nn.Linear)
    with torch.no_grad():
        last.weight.mul_(0.01)  # near-uniform first policy
    return actor


class Critic(nn.Module):
    """V(window, privileged) -> [B]; ``privileged_features`` 0 gives a critic of the window alone."""

    def __init__(self, net: QNetworkConfig, lstm_units: int, mlp: tuple[int, ...], privileged: int,
                 generator: torch.Generator) -> None:
        super().__init__()
        self.privileged = privileged
        self.lstm = nn.LSTM(input_size=net.input_features, hidden_size=lstm_units, batch_first=True)
        layers: list[nn.Module] = []
        width = lstm_units + privileged
        for hidden in mlp:
            layers += [nn.Linear(width, hidden), nn.Tanh()]
            width = hidden
        layers.append(nn.Linear(width, 1))
        self.head = nn.Sequential(*layers)
        with torch.no_grad():
            for p in self.lstm.parameters():
                if p.dim() == 2:
                    nn.init.xavier_uniform_(p, generator=generator)
                else:
                    p.zero_()
            for m in self.head:
                if isinstance(m, nn.Linear):
                    nn.init.xavier_uniform_(m.weight, generator=generator)
                    m.bias.zero_()

    def forward(self, window: torch.Tensor, privileged: torch.Tensor) -> torch.Tensor:
        out, _ = self.lstm(window)  # [B, K, H]
        x = out[:, -1, :]  # [B, H]
        if self.privileged:
            x = torch.cat([x, privileged], dim=1)  # [B, H + P]
        return self.head(x).squeeze(1)  # [B]


def privileged_features(poses: np.ndarray, discrepancy: np.ndarray, alive: np.ndarray, elapsed: float) -> np.ndarray:
    """[n, PRIVILEGED_FEATURES] float32 from the twin's ground truth (see the module docstring)."""
    n = poses.shape[0]
    xy, yaw = poses[:, :2], poses[:, 2]
    rel = xy[None, :, :] - xy[:, None, :]  # [i, j, 2] j relative to i, world frame
    dist = np.linalg.norm(rel, axis=2)  # [n, n]
    np.fill_diagonal(dist, np.inf)
    order = np.argsort(dist, axis=1, kind="stable")[:, :NEAREST_K]  # [n, <=K]
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    picked = np.take_along_axis(rel, order[:, :, None], axis=1)  # [n, k, 2]
    local_x = c * picked[:, :, 0] + s * picked[:, :, 1]  # into i's frame
    local_y = -s * picked[:, :, 0] + c * picked[:, :, 1]
    d = np.take_along_axis(dist, order, axis=1)
    k = order.shape[1]
    near = np.zeros((n, NEAREST_K, 4))
    near[:, :k, 0] = np.clip(local_x, -_CLIP_M, _CLIP_M)
    near[:, :k, 1] = np.clip(local_y, -_CLIP_M, _CLIP_M)
    near[:, :k, 2] = np.minimum(d, _CLIP_M)
    near[:, :k, 3] = 1.0
    d_i = np.log1p(np.maximum(discrepancy, 0.0))
    d_mean = np.full(n, np.log1p(max(float(discrepancy.mean()), 0.0)))
    out = np.concatenate([d_i[:, None], d_mean[:, None], near.reshape(n, -1),
                          np.full((n, 1), elapsed), alive.astype(np.float64)[:, None]], axis=1)
    return out.astype(np.float32)
