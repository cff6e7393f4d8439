"""Actor and critic networks for many agents at once, with stacked weights.

Each agent has its own actor (state -> 27 action logits) and critic (state -> value), the
paper's Table 3 shape 16-256-256-256 (its "5 outputs" cannot index 27 actions: the actor
has 27 outputs and the critic 1). All agents' networks are held as stacked tensors with a
leading agent axis and evaluated with batched matrix products, so training n agents costs
one pass, not a Python loop. With n_agents = 1 the same class is the live companion's policy.

Weights leave this module as named float32 arrays in ``torch.nn.Linear`` layout
(``actor.0.weight`` is (out, in)), the format federation and checkpoints use.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from fedserver import NamedArrays


class StackedMLP(nn.Module):
    """n independent tanh MLPs with identical shapes; input (n, b, in) -> (n, b, out)."""

    def __init__(
        self,
        n_models: int,
        sizes: Sequence[int],
        out_gain: float,
        generator: torch.Generator,
    ) -> None:
        super().__init__()
        self.n_models = n_models
        self.sizes = tuple(sizes)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        n_layers = len(sizes) - 1
        for i, (fan_in, fan_out) in enumerate(itertools.pairwise(sizes)):
            gain = out_gain if i == n_layers - 1 else float(np.sqrt(2.0))
            # Stored (n, in, out) so that x @ w needs no transpose and the weight gradient
            # comes out contiguous; exported in nn.Linear's (out, in) layout.
            w = torch.empty(n_models, fan_in, fan_out)
            for m in range(n_models):
                # Orthogonal init per model (CleanRL's layer_init), from the passed generator.
                w[m] = _orthogonal(fan_out, fan_in, gain, generator).T
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(torch.zeros(n_models, 1, fan_out)))
        self.deferred: list[tuple[int, torch.Tensor, torch.Tensor]] | None = None
        """When a list, backward leaves weight gradients to :meth:`write_grads` and records
        each layer's (index, input, output gradient) here instead."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if self.deferred is None or not torch.is_grad_enabled():
                x = torch.baddbmm(b, x, w)
            else:
                x = _DeferredLinear.apply(x, w, b, (self.deferred, i))
            if i < last:
                x = torch.tanh(x)
        return x

    @torch.no_grad()
    def deferred_sq_norms(self) -> torch.Tensor:
        """(n_models,) squared norm of every model's whole gradient, from the records.

        For W = X^T D with X (b, in) and D (b, out), ||W||^2 = sum((X X^T) * (D D^T)):
        a (b, b) product per model instead of a pass over every weight.
        """
        sq = torch.zeros(self.n_models)
        for _, x, dy in self.deferred or []:
            gram = torch.bmm(x, x.transpose(1, 2)) * torch.bmm(dy, dy.transpose(1, 2))
            sq += gram.sum(dim=(1, 2)) + dy.sum(dim=1).square().sum(dim=1)
        # The Gram sum is >= 0 only in exact arithmetic: for a gradient near zero its
        # rounding errors can leave it slightly negative, and the square root of that (the
        # clip norm) was NaN, which made every weight of the model NaN (a wind_plume run
        # failed so after 2,082 updates).
        return sq.clamp_(min=0.0)

    @torch.no_grad()
    def write_grads(self, scale: torch.Tensor | None = None) -> None:
        """Write every parameter's .grad from the records, times ``scale`` (n_models,)."""
        for i, x, dy in self.deferred or []:
            if scale is not None:
                dy = dy * scale.view(-1, 1, 1)
            w, b = self.weights[i], self.biases[i]
            if w.grad is None:
                w.grad = torch.empty_like(w)
                b.grad = torch.empty_like(b)
            assert b.grad is not None  # allocated together with w.grad just above
            torch.bmm(x.transpose(1, 2), dy, out=w.grad)
            torch.sum(dy, dim=1, keepdim=True, out=b.grad)
        if self.deferred is not None:
            self.deferred.clear()


class _DeferredLinear(torch.autograd.Function):
    """x @ w + b whose backward passes the input gradient on and records (x, dy).

    The optimizer step is memory-bound; writing the weight gradients once, into buffers
    that persist, after the per-model clip coefficient is known, saves a norm pass, a
    scaling pass and a fresh allocation of every gradient per step.
    """

    @staticmethod
    def forward(
        ctx: Any,
        x: torch.Tensor,
        w: torch.Tensor,
        b: torch.Tensor,
        record: tuple[list[tuple[int, torch.Tensor, torch.Tensor]], int],
    ) -> torch.Tensor:
        ctx.save_for_backward(x, w)
        ctx.record = record
        return torch.baddbmm(b, x, w)

    @staticmethod
    def backward(ctx: Any, dy: torch.Tensor) -> tuple[torch.Tensor | None, None, None, None]:
        x, w = ctx.saved_tensors
        records, index = ctx.record
        records.append((index, x.detach(), dy.detach()))
        dx = torch.bmm(dy, w.transpose(1, 2)) if ctx.needs_input_grad[0] else None
        return dx, None, None, None


def _orthogonal(rows: int, cols: int, gain: float, generator: torch.Generator) -> torch.Tensor:
    flat = torch.randn(max(rows, cols), min(rows, cols), generator=generator)
    q, r = torch.linalg.qr(flat)
    q = q * torch.sign(torch.diagonal(r))
    if rows < cols:
        q = q.T
    return gain * q[:rows, :cols].contiguous()


class ActorCritic(nn.Module):
    """Actor and critic of ``n_agents`` agents (stacked)."""

    def __init__(
        self,
        n_agents: int,
        obs_dim: int,
        n_actions: int,
        actor_hidden: Sequence[int] = (256, 256, 256),
        critic_hidden: Sequence[int] = (256, 256, 256),
        seed: int = 0,
    ) -> None:
        super().__init__()
        gen = torch.Generator().manual_seed(seed)
        self.n_agents = n_agents
        self.obs_dim = obs_dim
        self.n_actions = n_actions
        self.actor = StackedMLP(n_agents, (obs_dim, *actor_hidden, n_actions), 0.01, gen)
        self.critic = StackedMLP(n_agents, (obs_dim, *critic_hidden, 1), 1.0, gen)

    def logits_and_values(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """obs (n, b, d) -> logits (n, b, A), values (n, b)."""
        return self.actor(obs), self.critic(obs).squeeze(-1)

    @torch.no_grad()
    def act(
        self, obs: np.ndarray, generator: torch.Generator, greedy: bool = False
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One decision for every agent: obs (n, d) -> actions, log-probs, values, each (n,).

        With ``n_agents == 1`` and n > 1 rows, the one model acts for every row (the
        centralized baseline's shared policy).
        """
        x = torch.as_tensor(obs, dtype=torch.float32)
        x = x.unsqueeze(1) if self.n_agents > 1 or x.shape[0] == 1 else x.unsqueeze(0)
        logits, values = self.logits_and_values(x)
        logp_all = torch.log_softmax(logits, dim=-1)
        if greedy:
            actions = logp_all.argmax(dim=-1)
        else:
            actions = torch.multinomial(
                logp_all.exp().reshape(-1, self.n_actions), 1, generator=generator
            )
            actions = actions.reshape(logp_all.shape[:-1])
        logp = logp_all.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
        return (
            actions.reshape(-1).numpy(),
            logp.reshape(-1).numpy(),
            values.reshape(-1).numpy(),
        )

    @torch.no_grad()
    def values(self, obs: np.ndarray) -> np.ndarray:
        """Critic values (n,) of obs (n, d), one row per agent (or all rows, one model)."""
        x = torch.as_tensor(obs, dtype=torch.float32)
        x = x.unsqueeze(1) if self.n_agents > 1 or x.shape[0] == 1 else x.unsqueeze(0)
        return self.critic(x).reshape(-1).numpy()

    # -- named weights ---------------------------------------------------------------
    def _named_stacks(self) -> list[tuple[str, torch.Tensor]]:
        out = []
        for net_name, net in (("actor", self.actor), ("critic", self.critic)):
            for i, (w, b) in enumerate(zip(net.weights, net.biases, strict=True)):
                out.append((f"{net_name}.{i}.weight", w))
                out.append((f"{net_name}.{i}.bias", b))
        return out

    def get_weights(self, agent: int) -> NamedArrays:
        """Agent ``agent``'s networks as named float32 arrays (nn.Linear layout)."""
        out: NamedArrays = {}
        for name, t in self._named_stacks():
            arr = t.detach()[agent]
            out[name] = (arr.squeeze(0) if name.endswith(".bias") else arr.T).numpy().copy()
        return out

    @torch.no_grad()
    def set_weights(self, agent: int, weights: NamedArrays) -> None:
        """Load named arrays (as :meth:`get_weights` gives) into agent ``agent``."""
        stacks = dict(self._named_stacks())
        missing = set(stacks) - set(weights)
        extra = set(weights) - set(stacks)
        if missing or extra:
            raise ValueError(
                f"weights do not match the network: missing {sorted(missing)}, "
                f"unexpected {sorted(extra)}"
            )
        for name, t in stacks.items():
            arr = torch.as_tensor(np.asarray(weights[name], dtype=np.float32))
            target = t[agent]
            is_bias = name.endswith(".bias")
            expected = target.shape[1:] if is_bias else target.T.shape
            if tuple(arr.shape) != tuple(expected):
                raise ValueError(
                    f"{name}: expected shape {tuple(expected)}, got {tuple(arr.shape)}"
                )
            target.copy_(arr.reshape(target.shape) if is_bias else arr.T)

    def n_parameters_per_agent(self) -> int:
        return sum(int(t[0].numel()) for _, t in self._named_stacks())
