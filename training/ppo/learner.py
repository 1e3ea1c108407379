"""Shared-parameter PPO (Schulman et al. 2017), CleanRL-style: one actor for every robot.

One :meth:`PPO.update` is one PPO iteration on a rollout of every swarm (arrays over time T,
swarm E and robot n, flattened to B = T * E * n robot-steps, of which the live ones are used)::

    advantages, returns = GAE(rewards, values, ends, gamma, lambda)          # [T, E, n]
    for epoch in update_epochs:
        for minibatch mb (shuffled, minibatch_size robot-steps):
            logits = actor(obs[mb]);  ratio = exp(log pi(a|s) - log pi_old(a|s))
            A = normalised advantages[mb]
            policy loss  = mean(max(-A ratio, -A clip(ratio, 1 - eps, 1 + eps)))
            value loss   = 0.5 mean(max((V - R)^2, (V_old + clip(V - V_old, +-eps) - R)^2))
            loss = policy loss - entropy_coef * entropy + value_coef * value loss
            Adam step, gradients clipped to max_grad_norm (actor and critic together)
        optional early stop when the approximate KL exceeds target_kl

Departures from the thesis (which trains a Double DQN) and from CleanRL's PPO:

* The policy's network is the thesis' Q-network shape (LSTM 50, MLP 50-50) with its outputs
  read as logits; the critic is separate and may see privileged ground truth (networks.py).
* Episodes that end by the step limit (or are cut by the end of the rollout) bootstrap with the
  critic's value of the last observation: the deployed policy runs far beyond a training
  episode, so the step limit is not a terminal state.  Collisions (training episodes end there,
  thesis 5.3.6), completion and divergence are terminal.
* Every random draw (action sampling, minibatch order) comes from one numpy Generator owned by
  the runner, and the networks are initialised from a seeded torch Generator: a run is
  bit-reproducible per seed on one thread.
* Robots the fault model has failed take no part in the loss (they cannot act).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

from training.modules import QNetworkConfig
from training.ppo.config import PPOConfig
from training.ppo.networks import PRIVILEGED_FEATURES, Critic, make_actor

__all__ = ["PPO", "Rollout", "gae"]


@dataclass
class Rollout:
    """One iteration's data, time-major: [T, E, n, ...] (E swarms of n robots, T ticks)."""

    obs: np.ndarray  # [T, E, n, K, F] float32 contract windows
    privileged: np.ndarray  # [T, E, n, P] float32 (P = 0 for a local critic)
    actions: np.ndarray  # [T, E, n] int64
    logprobs: np.ndarray  # [T, E, n] float32 log pi_old(a|s)
    values: np.ndarray  # [T, E, n] float32 V_old(s)
    rewards: np.ndarray  # [T, E, n] float32 (truncations already carry gamma V(s_last))
    ends: np.ndarray  # [T, E] bool: the episode ended after tick t (the next obs is a new episode's)
    live: np.ndarray  # [T, E, n] bool: the robot could act (not failed)
    next_values: np.ndarray  # [E, n] float32 V of the observation after the last tick


def gae(rewards: np.ndarray, values: np.ndarray, ends: np.ndarray, next_values: np.ndarray,
        gamma: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """Generalised advantage estimation over [T, E, n]; ``ends`` [T, E] stops the recursion."""
    T = rewards.shape[0]
    adv = np.zeros_like(rewards, dtype=np.float64)  # [T, E, n]
    last = np.zeros(rewards.shape[1:], dtype=np.float64)  # [E, n]
    for t in reversed(range(T)):
        nonterminal = 1.0 - ends[t].astype(np.float64)[:, None]  # [E, 1]
        next_v = next_values if t == T - 1 else values[t + 1]
        delta = rewards[t] + gamma * next_v * nonterminal - values[t]
        last = delta + gamma * lam * nonterminal * last
        adv[t] = last
    returns = adv + values
    return adv.astype(np.float32), returns.astype(np.float32)


class PPO:
    """Actor, critic and their optimiser; see the module docstring."""

    def __init__(self, config: PPOConfig, network: QNetworkConfig, *, seed: int, learning_rate: float) -> None:
        self.config = config
        gen = torch.Generator().manual_seed(seed)
        self.actor = make_actor(network, gen)
        privileged = PRIVILEGED_FEATURES if config.critic == "centralised" else 0
        self.critic = Critic(network, config.critic_lstm_units, config.critic_mlp, privileged, gen)
        self.privileged = privileged
        self.optimizer = torch.optim.Adam([*self.actor.parameters(), *self.critic.parameters()], lr=learning_rate, eps=1e-5)

    def set_learning_rate(self, lr: float) -> None:
        for group in self.optimizer.param_groups:
            group["lr"] = lr

    @torch.no_grad()
    def act(self, obs: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Sampled actions and their log-probabilities, each [M], for windows [M, K, F]."""
        logits = self.actor(torch.from_numpy(obs))  # [M, A]
        logp_all = torch.log_softmax(logits, dim=1)  # [M, A]
        probs = logp_all.exp().double().numpy()
        u = rng.random(len(probs))[:, None]  # inverse-CDF sampling from our own generator
        actions = np.minimum((np.cumsum(probs, axis=1) < u).sum(axis=1), probs.shape[1] - 1).astype(np.int64)
        logp = logp_all.gather(1, torch.from_numpy(actions)[:, None]).squeeze(1)
        return actions, logp.numpy()

    @torch.no_grad()
    def value(self, obs: np.ndarray, privileged: np.ndarray, chunk: int = 4096) -> np.ndarray:
        """V [M] of windows [M, K, F] with their privileged features [M, P], in chunks."""
        out = [self.critic(torch.from_numpy(obs[i:i + chunk]), torch.from_numpy(privileged[i:i + chunk])).numpy()
               for i in range(0, len(obs), chunk)]
        return np.concatenate(out) if out else np.zeros(0, np.float32)

    def update(self, rollout: Rollout, rng: np.random.Generator) -> dict[str, float]:
        cfg = self.config
        adv, returns = gae(rollout.rewards, rollout.values, rollout.ends, rollout.next_values, cfg.gamma, cfg.gae_lambda)
        live = rollout.live.reshape(-1)  # [B]
        k, f = rollout.obs.shape[-2:]
        obs = torch.from_numpy(rollout.obs.reshape(-1, k, f)[live])  # [L, K, F]
        priv = torch.from_numpy(rollout.privileged.reshape(live.size, -1)[live])  # [L, P]
        actions = torch.from_numpy(rollout.actions.reshape(-1)[live])  # [L]
        old_logp = torch.from_numpy(rollout.logprobs.reshape(-1)[live])
        old_v = torch.from_numpy(rollout.values.reshape(-1)[live])
        b_adv = torch.from_numpy(adv.reshape(-1)[live])
        b_ret = torch.from_numpy(returns.reshape(-1)[live])
        count = obs.shape[0]
        mb = min(cfg.minibatch_size, count)
        stats: dict[str, list[float]] = {"policy_loss": [], "value_loss": [], "entropy": [], "approx_kl": [], "clipfrac": []}
        for _epoch in range(cfg.update_epochs):
            order = rng.permutation(count)
            for start in range(0, count, mb):
                idx = torch.from_numpy(order[start:start + mb])
                logits = self.actor(obs[idx])  # [m, A]
                logp_all = torch.log_softmax(logits, dim=1)
                new_logp = logp_all.gather(1, actions[idx][:, None]).squeeze(1)  # [m]
                entropy = -(logp_all.exp() * logp_all).sum(1).mean()
                log_ratio = new_logp - old_logp[idx]
                ratio = log_ratio.exp()
                with torch.no_grad():
                    approx_kl = ((ratio - 1.0) - log_ratio).mean()  # the low-variance k3 estimator
                    clipfrac = ((ratio - 1.0).abs() > cfg.clip_coef).float().mean()
                a = b_adv[idx]
                if cfg.normalize_advantages and len(idx) > 1:
                    a = (a - a.mean()) / (a.std() + 1e-8)
                pg_loss = torch.max(-a * ratio, -a * torch.clamp(ratio, 1 - cfg.clip_coef, 1 + cfg.clip_coef)).mean()
                v = self.critic(obs[idx], priv[idx])  # [m]
                if cfg.clip_value_loss:
                    v_clipped = old_v[idx] + torch.clamp(v - old_v[idx], -cfg.clip_coef, cfg.clip_coef)
                    v_loss = 0.5 * torch.max((v - b_ret[idx]) ** 2, (v_clipped - b_ret[idx]) ** 2).mean()
                else:
                    v_loss = 0.5 * ((v - b_ret[idx]) ** 2).mean()
                loss = pg_loss - cfg.entropy_coef * entropy + cfg.value_coef * v_loss
                self.optimizer.zero_grad()
                loss.backward()
                nn.utils.clip_grad_norm_([*self.actor.parameters(), *self.critic.parameters()], cfg.max_grad_norm)
                self.optimizer.step()
                for key, value in (("policy_loss", pg_loss), ("value_loss", v_loss), ("entropy", entropy),
                                   ("approx_kl", approx_kl), ("clipfrac", clipfrac)):
                    stats[key].append(float(value.detach()))
            if cfg.target_kl is not None and stats["approx_kl"][-1] > cfg.target_kl:
                break
        var = float(b_ret.var()) if count > 1 else 0.0
        explained = float("nan") if var == 0.0 else 1.0 - float((b_ret - old_v).var()) / var
        out = {key: float(np.mean(v)) if v else float("nan") for key, v in stats.items()}
        out["explained_variance"] = explained
        out["samples"] = float(count)
        return out

    # ---- state -------------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {"actor": self.actor.state_dict(), "critic": self.critic.state_dict(), "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict[str, Any]) -> None:
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.optimizer.load_state_dict(state["optimizer"])
