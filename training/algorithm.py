"""Double DQN learner with importance-weighted loss (thesis 5.5, 5.6, Algorithm 4, section 6.1).

One :meth:`DoubleDQN.update` is one learner step of Algorithm 4, given a minibatch sampled from
the prioritized replay memory:

1. Double-DQN target (van Hasselt et al.): the online network picks the next action, the target
   network scores it, and termination stops the bootstrap::

       a*_j = argmax_a Q(s'_j, a)                        (online)
       z_j  = r_j + gamma * (1 - terminated_j) * Q_hat(s'_j, a*_j)   (target)

2. TD error ``delta_j = z_j - Q(s_j, a_j)`` with the weights *before* this step; it is returned for
   the priority update ``p_j = |delta_j| + xi``.
3. One optimiser step on ``L = (1/B) sum_j w_j (z_j - Q(s_j, a_j))^2`` (eq. 5.25).
4. Every ``target_copy_steps`` (C = 20) learner steps, the target network becomes a hard copy of
   the online network.

Two additions, both off by default (the thesis' learner):

* ``n_step`` > 1: the rows are n-step transitions (:mod:`training.nstep`), bootstrapped with
  ``gamma ** n_step``.
* ``update(batch, margin_weight=lambda)``: DQfD's large-margin loss (Hester et al. 2018) on the
  rows that carry an expert's action ``a_E`` (``batch.expert_action >= 0``)::

      L_E = (1/B) sum_j w_j [has a_E]_j (max_a [Q(s_j, a) + m [a != a_E]] - Q(s_j, a_E))
      L   = L_TD + lambda L_E

Acting during training uses the online network (Algorithm 4: "Find Q(lambda_t, a)" with the
policy network) through Boltzmann exploration.  Between stages, :meth:`load_target_into_both`
implements "stage j starts from stage j-1's TARGET weights".

Threads: the learner runs on the CPU and leaves ``torch.set_num_threads`` to the caller.

Departures from the thesis and its code (deliberate):

* Terminated transitions use ``z = r`` (the thesis' text says so; its code bootstrapped through
  terminal states).  Truncation by the step limit is not termination and still bootstraps.
* Optimiser: SGD as in the thesis by default, Adam selectable; the thesis gives no momentum, so
  SGD has none unless ``sgd_momentum`` is set.
* Optional gradient-norm clipping (``grad_clip_norm``), off by default as in the thesis; the
  gradient norm is reported in the step statistics either way.
* :meth:`load_target_into_both` starts a fresh optimiser state by default (the optimiser's
  moments belong to the previous stage's trajectory); pass ``reset_optimizer=False`` to keep it.

``step_per_action`` (off by default) is the learner step as the thesis' code ran it, not a
departure: its TensorFlow graph had one loss and one SGD optimiser per action, and each learner
step split the minibatch by the action taken and ran one optimiser step per action on that
sub-batch's mean loss (up to five steps per learner step, each action's mean weighted equally
whatever its count).  Here the Double-DQN targets and the TD errors for the priorities are
computed once, before the first sub-step (the thesis' code recomputed each group's target after
the previous group's step); ``target_copy_steps`` still counts learner steps (one per
environment step), as the thesis' code counted environment steps.
"""

from __future__ import annotations

import copy
import logging
from dataclasses import dataclass, field, fields
from typing import Any, Callable, Mapping, Protocol

import numpy as np
import torch
from torch import nn

from runtime.errors import ConfigError, ContractError, UnknownNameError, check_known_keys
from training.exploration import DEFAULT_MIN_TEMPERATURE, boltzmann_action
from training.modules import LSTMQNetwork, QNetworkConfig

__all__ = ["DQNConfig", "DoubleDQN", "TransitionBatch", "OPTIMIZERS"]

logger = logging.getLogger(__name__)

OPTIMIZERS = ("sgd", "adam")


class TransitionBatch(Protocol):
    """What :meth:`DoubleDQN.update` reads (``training.replay.Batch`` satisfies it)."""

    obs: np.ndarray  # [B, K, F] float32
    action: np.ndarray  # [B] int
    reward: np.ndarray  # [B] float
    next_obs: np.ndarray  # [B, K, F] float32
    terminated: np.ndarray  # [B] bool
    weights: np.ndarray  # [B] float
    # optional: expert_action [B] int (-1: no label), read by the margin loss


@dataclass(frozen=True)
class DQNConfig:
    """Learner settings; defaults are the thesis' (6.1 and Table 6.2, stage 1)."""

    gamma: float = 0.9
    target_copy_steps: int = 20  # C: learner steps between hard target copies
    optimizer: str = "sgd"  # one of OPTIMIZERS
    learning_rate: float = 1e-3  # stage 1; later stages call set_learning_rate
    batch_size: int = 2000  # B: the runner samples this many per learner step
    grad_clip_norm: float | None = None  # None: no clipping (thesis)
    sgd_momentum: float = 0.0
    adam_betas: tuple[float, float] = (0.9, 0.999)
    adam_eps: float = 1e-8
    # True: one optimiser step per action on that action's sub-batch (the thesis' code, see above)
    step_per_action: bool = False
    network: QNetworkConfig = field(default_factory=QNetworkConfig)
    n_step: int = 1  # rows are n-step transitions, bootstrapped with gamma ** n_step (thesis: 1)

    def __post_init__(self) -> None:
        if isinstance(self.n_step, bool) or not isinstance(self.n_step, int) or self.n_step < 1:
            raise ConfigError(f"n_step must be an integer >= 1 (1: one-step targets, the thesis); got {self.n_step!r}")
        if not 0.0 <= self.gamma <= 1.0:
            raise ConfigError(f"gamma must lie in [0, 1], got {self.gamma}")
        if int(self.target_copy_steps) < 1:
            raise ConfigError(f"target_copy_steps must be a positive integer, got {self.target_copy_steps}")
        if self.optimizer not in OPTIMIZERS:
            raise UnknownNameError(f"unknown optimizer {self.optimizer!r}; valid: {', '.join(OPTIMIZERS)}")
        if not self.learning_rate > 0.0:
            raise ConfigError(f"learning_rate must be > 0, got {self.learning_rate}")
        if int(self.batch_size) < 1:
            raise ConfigError(f"batch_size must be a positive integer, got {self.batch_size}")
        if self.grad_clip_norm is not None and not self.grad_clip_norm > 0.0:
            raise ConfigError(f"grad_clip_norm must be > 0 or None (no clipping), got {self.grad_clip_norm}")
        if not 0.0 <= self.sgd_momentum < 1.0:
            raise ConfigError(f"sgd_momentum must lie in [0, 1), got {self.sgd_momentum}")
        object.__setattr__(self, "adam_betas", tuple(float(b) for b in self.adam_betas))

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> "DQNConfig":
        """Build from a TOML table (``network`` may be a sub-table); unknown keys are an error."""
        check_known_keys(data, [f.name for f in fields(cls)], "learner")
        kwargs = dict(data)
        if isinstance(kwargs.get("network"), Mapping):
            kwargs["network"] = QNetworkConfig.from_mapping(kwargs["network"])
        return cls(**kwargs)


NetworkSpec = Callable[[], nn.Module] | nn.Module | None


class DoubleDQN:
    """Online and target Q-networks, the optimiser, and one-step Double-DQN updates.

    ``network`` is a factory (called once; the target is a deep copy), a module (used as the
    online network; the target is a deep copy), or None for ``LSTMQNetwork(config.network)``
    initialised from ``seed``.  Online and target start with identical weights.
    """

    def __init__(self, config: DQNConfig = DQNConfig(), network: NetworkSpec = None, *, seed: int | None = None) -> None:
        self.config = config
        if network is None:
            generator = torch.Generator().manual_seed(seed) if seed is not None else None
            online = LSTMQNetwork(config.network, generator=generator)
        elif isinstance(network, nn.Module):
            online = network
        elif callable(network):
            online = network()
            if not isinstance(online, nn.Module):
                raise ConfigError(f"network factory must return a torch.nn.Module, got {type(online).__name__}")
        else:
            raise ConfigError(f"network must be a factory, an nn.Module or None, got {type(network).__name__}")
        self.online: nn.Module = online
        self.target: nn.Module = copy.deepcopy(online)
        self.target.requires_grad_(False)
        self.target.eval()
        self.online.train()
        self._learning_rate = float(config.learning_rate)
        self.optimizer = self._make_optimizer()
        self.learner_steps = 0  # total update() calls
        self.steps_since_copy = 0  # update() calls since the target was last set

    # ---- acting -------------------------------------------------------------------------------
    def q_values(self, windows: np.ndarray | torch.Tensor) -> np.ndarray:
        """Online-network Q-values [n, A] for windows [n, K, F]."""
        x = self._as_tensor(windows, "windows")
        with torch.inference_mode():
            return self.online(x).numpy().astype(np.float64)

    def act(
        self,
        windows: np.ndarray | torch.Tensor,
        temperature: float,
        rng: np.random.Generator,
        min_temperature: float = DEFAULT_MIN_TEMPERATURE,
    ) -> np.ndarray:
        """Boltzmann actions [n] (int64) from the online network; greedy when T < min_temperature."""
        return boltzmann_action(self.q_values(windows), temperature, rng, min_temperature)

    # ---- learning -----------------------------------------------------------------------------
    @torch.no_grad()
    def compute_targets(self, reward: torch.Tensor, next_obs: torch.Tensor, terminated: torch.Tensor) -> torch.Tensor:
        """Double-DQN targets z [B] from rewards [B], next windows [B, K, F], termination flags [B]."""
        next_action = self.online(next_obs).argmax(dim=1, keepdim=True)  # [B, 1]  online selects
        next_q = self.target(next_obs).gather(1, next_action).squeeze(1)  # [B]   target evaluates
        not_done = (~terminated).to(next_q.dtype)  # [B]   0 where terminated: z = r
        discount = self.config.gamma if self.config.n_step == 1 else self.config.gamma**self.config.n_step
        return reward + discount * not_done * next_q

    def update(self, batch: TransitionBatch, *, margin_weight: float = 0.0, margin_m: float = 0.8,
               td_weight: float = 1.0, margin_obs: np.ndarray | None = None) -> dict[str, Any]:
        """One learner step on ``batch``; returns statistics and the TD errors for the priorities.

        ``margin_weight`` > 0 adds DQfD's large-margin loss (margin ``margin_m``) on the rows whose
        ``batch.expert_action`` is >= 0 (see the module docstring); the statistics then also hold
        ``margin_loss`` and ``expert_agreement`` (share of labelled rows whose argmax is a_E).
        ``td_weight`` scales the TD loss (0: behaviour cloning by the margin loss alone).
        ``margin_obs`` [B, K, F]: the windows the margin loss scores instead of ``batch.obs`` (e.g.
        with the previous-action features scrambled, :func:`training.imitation.scramble_previous_action`).

        Keys: ``td_errors`` (np.ndarray [B], z - Q before the step), ``loss``, ``mean_abs_td``,
        ``mean_q`` (Q(s, a) before the step), ``mean_target``, ``grad_norm`` (before clipping),
        ``learning_rate``, ``learner_steps`` (after the step) and ``target_copied``.
        """
        obs = self._as_tensor(batch.obs, "obs")  # [B, K, F]
        next_obs = self._as_tensor(batch.next_obs, "next_obs")  # [B, K, F]
        b = obs.shape[0]
        action = torch.as_tensor(np.asarray(batch.action), dtype=torch.int64).reshape(-1)  # [B]
        reward = torch.as_tensor(np.asarray(batch.reward), dtype=torch.float32).reshape(-1)  # [B]
        terminated = torch.as_tensor(np.asarray(batch.terminated), dtype=torch.bool).reshape(-1)  # [B]
        weights = torch.as_tensor(np.asarray(batch.weights), dtype=torch.float32).reshape(-1)  # [B]
        for name, t in (("action", action), ("reward", reward), ("terminated", terminated), ("weights", weights)):
            if t.shape[0] != b:
                raise ContractError(f"batch {name} has {t.shape[0]} entries; obs has {b}")
        if next_obs.shape != obs.shape:
            raise ContractError(f"batch next_obs has shape {tuple(next_obs.shape)}; obs has {tuple(obs.shape)}")

        z = self.compute_targets(reward, next_obs, terminated)  # [B]
        extra: dict[str, float] = {}
        labels = getattr(batch, "expert_action", None)
        if self.config.step_per_action:
            if margin_weight > 0.0 and labels is not None:
                raise ConfigError("step_per_action has no large-margin (expert) loss; use the full-batch learner step")
            loss, q, delta, grad_norm = self._steps_per_action(obs, action, z, weights)
        else:
            q_all = self.online(obs)  # [B, A]
            self._check_actions(action, q_all.shape[1])
            q = q_all.gather(1, action[:, None]).squeeze(1)  # [B]
            delta = z - q  # [B]
            loss = (weights * delta.pow(2)).mean()  # eq. 5.25
            if td_weight != 1.0:
                loss = td_weight * loss
            if margin_weight > 0.0 and labels is not None:
                a_e = torch.as_tensor(np.asarray(labels), dtype=torch.int64).reshape(-1)  # [B], -1 = none
                has = (a_e >= 0).to(q_all.dtype)  # [B]
                a_e = a_e.clamp(min=0)
                if margin_obs is not None:  # another forward pass: the TD loss keeps the true windows
                    q_all = self.online(self._as_tensor(margin_obs, "margin_obs"))  # [B, A]
                margins = torch.full_like(q_all, float(margin_m)).scatter(1, a_e[:, None], 0.0)  # [B, A]
                q_e = q_all.gather(1, a_e[:, None]).squeeze(1)  # [B]
                j_e = (q_all + margins).max(dim=1).values - q_e  # [B] >= 0
                margin_loss = (weights * has * j_e).sum() / b
                loss = loss + margin_weight * margin_loss
                agree = ((q_all.argmax(dim=1) == a_e).to(q_all.dtype) * has).sum() / has.sum().clamp(min=1.0)
                extra = {"margin_loss": float(margin_loss.detach()), "expert_agreement": float(agree)}
            grad_norm = self._optimizer_step(loss)

        self.learner_steps += 1
        self.steps_since_copy += 1
        copied = self.steps_since_copy >= self.config.target_copy_steps
        if copied:
            self.sync_target()

        td = delta.detach().numpy().astype(np.float64)
        return {
            "td_errors": td,
            "loss": float(loss.detach()),
            "mean_abs_td": float(np.abs(td).mean()) if b else 0.0,
            "mean_q": float(q.detach().mean()) if b else 0.0,
            "mean_target": float(z.mean()) if b else 0.0,
            "grad_norm": float(grad_norm),
            "learning_rate": self._learning_rate,
            "learner_steps": self.learner_steps,
            "target_copied": copied,
            **extra,
        }

    def _optimizer_step(self, loss: torch.Tensor) -> torch.Tensor:
        """Backward, optional clipping, one optimiser step; the gradient norm before clipping."""
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        max_norm = self.config.grad_clip_norm if self.config.grad_clip_norm is not None else float("inf")
        grad_norm = torch.nn.utils.clip_grad_norm_(self.online.parameters(), max_norm)
        self.optimizer.step()
        return grad_norm

    @staticmethod
    def _check_actions(action: torch.Tensor, n_actions: int) -> None:
        if action.numel() and (int(action.min()) < 0 or int(action.max()) >= n_actions):
            raise ContractError(f"batch actions must lie in [0, {n_actions}), got [{int(action.min())}, {int(action.max())}]")

    def _steps_per_action(
        self, obs: torch.Tensor, action: torch.Tensor, z: torch.Tensor, weights: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The thesis' code's learner step: one optimiser step per action on its own sub-batch.

        Returns (mean of the sub-batch losses, Q(s, a) [B] and delta [B] before the first
        sub-step, largest sub-step gradient norm).
        """
        with torch.no_grad():
            q_all = self.online(obs)  # [B, A]  before any sub-step: the priorities' TD errors
        self._check_actions(action, q_all.shape[1])
        q = q_all.gather(1, action[:, None]).squeeze(1)  # [B]
        delta = z - q  # [B]
        losses, norms = [], []
        for a in torch.unique(action).tolist():  # ascending action index, as the thesis' loop
            rows = torch.nonzero(action == a).squeeze(1)  # [B_a]
            q_a = self.online(obs[rows])[:, a]  # [B_a]  with the weights of the previous sub-step
            loss_a = (weights[rows] * (z[rows] - q_a).pow(2)).mean()  # eq. 5.25 over the sub-batch
            norms.append(self._optimizer_step(loss_a))
            losses.append(loss_a.detach())
        loss = torch.stack(losses).mean() if losses else torch.zeros(())
        grad_norm = torch.stack(norms).max() if norms else torch.zeros(())
        return loss, q.detach(), delta.detach(), grad_norm

    def sync_target(self) -> None:
        """Hard copy: target weights = online weights."""
        self.target.load_state_dict(self.online.state_dict())
        self.steps_since_copy = 0

    # ---- stages -------------------------------------------------------------------------------
    @property
    def learning_rate(self) -> float:
        return self._learning_rate

    def set_learning_rate(self, learning_rate: float) -> None:
        """Change the optimiser's step size (Algorithm 4: reduced from stage to stage)."""
        if not learning_rate > 0.0:
            raise ConfigError(f"learning_rate must be > 0, got {learning_rate}")
        self._learning_rate = float(learning_rate)
        for group in self.optimizer.param_groups:
            group["lr"] = self._learning_rate

    def load_target_into_both(self, target_state: Mapping[str, torch.Tensor], reset_optimizer: bool = True) -> None:
        """Start a stage from the previous stage's TARGET weights: copy them into online and target."""
        self.online.load_state_dict(target_state)
        self.target.load_state_dict(target_state)
        self.steps_since_copy = 0
        logger.info("learner: online and target set from the previous stage's target (optimizer %s)",
                    "reset" if reset_optimizer else "kept")
        if reset_optimizer:
            self.optimizer = self._make_optimizer()

    # ---- checkpoints --------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        """Online, target and optimiser states plus counters (tensors, dicts and ints only)."""
        return {
            "online": self.online.state_dict(),
            "target": self.target.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "learning_rate": self._learning_rate,
            "learner_steps": self.learner_steps,
            "steps_since_copy": self.steps_since_copy,
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        missing = sorted({"online", "target", "optimizer", "learner_steps", "steps_since_copy"} - set(state))
        if missing:
            raise ConfigError(f"learner state is missing keys {missing}")
        self.online.load_state_dict(state["online"])
        self.target.load_state_dict(state["target"])
        self.optimizer.load_state_dict(state["optimizer"])
        self._learning_rate = float(state.get("learning_rate", self.optimizer.param_groups[0]["lr"]))
        for group in self.optimizer.param_groups:
            group["lr"] = self._learning_rate
        self.learner_steps = int(state["learner_steps"])
        self.steps_since_copy = int(state["steps_since_copy"])

    # ---- helpers ------------------------------------------------------------------------------
    def _make_optimizer(self) -> torch.optim.Optimizer:
        params = self.online.parameters()
        if self.config.optimizer == "sgd":
            return torch.optim.SGD(params, lr=self._learning_rate, momentum=self.config.sgd_momentum)
        return torch.optim.Adam(params, lr=self._learning_rate, betas=self.config.adam_betas, eps=self.config.adam_eps)

    @staticmethod
    def _as_tensor(x: np.ndarray | torch.Tensor, name: str) -> torch.Tensor:
        t = x if isinstance(x, torch.Tensor) else torch.from_numpy(np.ascontiguousarray(x, dtype=np.float32))
        if t.ndim != 3:
            raise ContractError(f"{name} must be [B, history_k, features], got shape {tuple(t.shape)}")
        return t.to(torch.float32)
