"""The PPO actor-critic (separate tanh MLPs, orthogonal init, as CleanRL), GAE and the clipped update.

State-dict keys are `critic.{0,2,4}.*` and `actor.{0,2,4}.*` for two hidden layers: checkpoints of every
earlier version load into this class unchanged.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch
import torch.nn as nn

from . import distributed


def layer_init(layer: nn.Linear, std: float = math.sqrt(2), bias: float = 0.0) -> nn.Linear:
    """Orthogonal weights with gain `std`, constant bias."""
    nn.init.orthogonal_(layer.weight, std)
    nn.init.constant_(layer.bias, bias)
    return layer


def mlp(n_in: int, hidden: int, layers: int, n_out: int, out_std: float) -> nn.Sequential:
    """`layers` tanh hidden layers of `hidden` units, then a linear head with gain `out_std`."""
    mods: list[nn.Module] = []
    for i in range(layers):
        mods += [layer_init(nn.Linear(n_in if i == 0 else hidden, hidden)), nn.Tanh()]
    mods.append(layer_init(nn.Linear(hidden if layers else n_in, n_out), std=out_std))
    return nn.Sequential(*mods)


def free_moves_slot(cfg) -> slice:
    """The `free_moves` slot of `cfg`'s observation (for `Agent(mask_moves=...)`); `ValueError` when the
    preset has none (only `nav` has it)."""
    from taichi_city.config import observation_layout

    slots = {name: s for name, s, _ in observation_layout(cfg)}
    if "free_moves" not in slots:
        raise ValueError(f"action masking needs the nav observation (free_moves); the {cfg.obs_preset!r} preset has none")
    return slots["free_moves"]


class Agent(nn.Module):
    """Actor and critic over the env's flat observation. Both heads start near zero (std 0.01): a
    critic whose first values exceed the paper's tiny rewards would drown the first advantages."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: int = 256, layers: int = 2,
                 mask_moves: slice | None = None):
        """`mask_moves`: the observation's `free_moves` slot (`nav` preset); when given, the move actions
        whose flag is 0 (into a building or out of the field) get probability 0 in every call, so masking
        is part of the policy and needs no separate input (turns, the actions after the moves, stay)."""
        super().__init__()
        self.critic = mlp(obs_dim, hidden, layers, 1, out_std=0.01)
        self.actor = mlp(obs_dim, hidden, layers, n_actions, out_std=0.01)
        self.mask_moves = mask_moves

    @property
    def obs_dim(self) -> int:
        return self.actor[0].in_features

    def logits(self, obs: torch.Tensor) -> torch.Tensor:
        """Action logits in float32, masked moves at -1e9 (finite: entropies stay finite)."""
        logits = self.actor(obs).float()
        if self.mask_moves is not None:
            blocked = obs[:, self.mask_moves] < 0.5
            n = blocked.shape[1]
            logits = torch.cat([logits[:, :n].masked_fill(blocked, -1e9), logits[:, n:]], dim=1)
        return logits

    def value(self, obs: torch.Tensor) -> torch.Tensor:
        return self.critic(obs).squeeze(-1).float()

    def act(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Sample actions (Gumbel-max); return them with their log-probabilities and the values."""
        logp_all = torch.log_softmax(self.logits(obs), dim=-1)
        gumbel = -torch.log(-torch.log(torch.rand_like(logp_all).clamp_(1e-20, 1.0)))
        action = torch.argmax(logp_all + gumbel, dim=-1)
        return action, logp_all.gather(-1, action[:, None]).squeeze(-1), self.value(obs)

    def evaluate(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Log-probabilities of `action` (int64), entropies and values (float32 also under autocast)."""
        logp_all = torch.log_softmax(self.logits(obs), dim=-1)
        entropy = -(logp_all.exp() * logp_all).sum(-1)
        return logp_all.gather(-1, action[:, None]).squeeze(-1), entropy, self.value(obs)

    def policy_action(self, obs: torch.Tensor, stochastic: bool) -> torch.Tensor:
        """The action evaluation flies: the most likely one, or a sample."""
        logits = self.logits(obs)
        if stochastic:
            return torch.multinomial(torch.softmax(logits, -1), 1).squeeze(-1)
        return logits.argmax(-1)


ADAM_IMPLEMENTATIONS = ("fused", "foreach", "for-loop")
"""torch's Adam kernels: one fused kernel over all parameters, per-op lists, or a loop over parameters."""


def make_optimizer(agent: nn.Module, learning_rate: float, implementation: str = "fused") -> torch.optim.Adam:
    """Adam over both networks (eps 1e-5 as CleanRL); `implementation` picks torch's kernel (same maths)."""
    if implementation not in ADAM_IMPLEMENTATIONS:
        raise ValueError(f"Adam implementation must be one of {ADAM_IMPLEMENTATIONS}, got {implementation!r}")
    return torch.optim.Adam(agent.parameters(), lr=learning_rate, eps=1e-5, fused=implementation == "fused" or None,
                            foreach=implementation == "foreach" if implementation != "fused" else None)


def bf16_is_fast(device: torch.device | str) -> bool:
    """Whether bfloat16 matrix work has hardware support here (CPU: AMX or AVX512-BF16; CUDA: Ampere+)."""
    if torch.device(device).type == "cuda":
        return torch.cuda.is_bf16_supported()
    return bool(torch.cpu._is_amx_tile_supported() or torch.cpu._is_avx512_bf16_supported())


def autocast(device: torch.device | str, bf16: bool):
    """Matrix products in bfloat16 with float32 weights, gradients and Adam state (a no-op when off)."""
    return torch.autocast(torch.device(device).type, dtype=torch.bfloat16, enabled=bf16)


def compute_gae(rewards: torch.Tensor, values: torch.Tensor, dones: torch.Tensor, next_value: torch.Tensor,
                gamma: float, lam: float) -> torch.Tensor:
    """Advantages `(T, N)`. `dones[t]` is 1 where the episode ended with step t's action (no carry over
    to step t + 1); `next_value` is V of the observation after the last step."""
    adv = torch.zeros_like(rewards)
    last = torch.zeros_like(next_value)
    for t in reversed(range(rewards.shape[0])):
        nv = next_value if t == rewards.shape[0] - 1 else values[t + 1]
        carry = 1.0 - dones[t]
        delta = rewards[t] + gamma * nv * carry - values[t]
        last = delta + gamma * lam * carry * last
        adv[t] = last
    return adv


# ------------------------------------------------------------------------------------------ the update


@dataclass(frozen=True)
class Batch:
    """One rollout flattened to `(B, ...)` (this rank's share of the global batch)."""

    obs: torch.Tensor
    actions: torch.Tensor  # int64
    logp: torch.Tensor
    values: torch.Tensor
    advantages: torch.Tensor
    returns: torch.Tensor


@dataclass(frozen=True)
class UpdateConfig:
    """The PPO loss and optimiser settings of one update (fields named as `Args`)."""

    update_epochs: int = 3
    num_minibatches: int = 16
    clip_coef: float = 0.2
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    norm_adv: bool = True
    clip_vloss: bool = False
    bf16: bool = False

    @classmethod
    def of(cls, args: object) -> UpdateConfig:
        """The settings of an `Args`-like object."""
        return cls(**{f.name: getattr(args, f.name) for f in fields(cls)})


def minibatch_plan(batch_size: int, cfg: UpdateConfig, device: torch.device | str) -> list[torch.Tensor]:
    """Index sets of every minibatch of every epoch: a fresh shuffle per epoch, cut into
    `num_minibatches` equal parts. With several ranks each draws its own plan over its own share, and
    global minibatch k is the union of every rank's part k (equal shares, so rank means average to the
    global mean)."""
    size = batch_size // cfg.num_minibatches
    plan = []
    for _ in range(cfg.update_epochs):
        perm = torch.randperm(batch_size, device=device)
        plan += [perm[lo : lo + size] for lo in range(0, batch_size, size)]
    return plan


def ppo_update(agent: Agent, optimizer: torch.optim.Optimizer, b: Batch, plan: list[torch.Tensor],
               cfg: UpdateConfig) -> dict[str, float] | None:
    """The clipped PPO update over the minibatches of `plan`; the losses of the last minibatch, or None
    (and no step taken) when a gradient is not finite.

    Data parallel (`distributed`): each rank passes its share of each global minibatch; advantages are
    normalised with the global minibatch's mean and standard deviation, and gradients are averaged over
    the ranks before clipping, so each step is the one a single process with the global minibatch takes.
    """
    params = [p for p in agent.parameters()]
    clipfracs = []
    for idx in plan:
        with autocast(b.obs.device, cfg.bf16):
            new_logp, entropy, new_val = agent.evaluate(b.obs[idx], b.actions[idx])
        log_ratio = new_logp - b.logp[idx]
        ratio = log_ratio.exp()
        with torch.no_grad():
            old_approx_kl = (-log_ratio).mean()
            approx_kl = ((ratio - 1) - log_ratio).mean()
            clipfracs.append(((ratio - 1.0).abs() > cfg.clip_coef).float().mean())
        mb_adv = b.advantages[idx]
        if cfg.norm_adv:
            mean, std = distributed.global_mean_std(mb_adv, len(idx) * distributed.world_size())
            mb_adv = (mb_adv - mean) / (std + 1e-8)
        pg_loss = torch.max(-mb_adv * ratio, -mb_adv * ratio.clamp(1 - cfg.clip_coef, 1 + cfg.clip_coef)).mean()
        if cfg.clip_vloss:
            v_clipped = b.values[idx] + (new_val - b.values[idx]).clamp(-cfg.clip_coef, cfg.clip_coef)
            v_loss = 0.5 * torch.max((new_val - b.returns[idx]) ** 2, (v_clipped - b.returns[idx]) ** 2).mean()
        else:
            v_loss = 0.5 * ((new_val - b.returns[idx]) ** 2).mean()
        entropy_loss = entropy.mean()
        loss = pg_loss - cfg.ent_coef * entropy_loss + cfg.vf_coef * v_loss
        optimizer.zero_grad()
        loss.backward()
        distributed.average_gradients(params)
        grad_norm = nn.utils.clip_grad_norm_(params, cfg.max_grad_norm, foreach=True)
        if not torch.isfinite(grad_norm):  # the same on every rank: the gradients are averaged
            return None
        optimizer.step()
    losses = torch.stack([v_loss, pg_loss, entropy_loss, old_approx_kl, approx_kl, torch.stack(clipfracs).mean()])
    losses = distributed.all_sum(losses.detach()) / distributed.world_size()
    return dict(zip(("value_loss", "policy_loss", "entropy", "old_approx_kl", "approx_kl", "clipfrac"), losses.tolist()))
