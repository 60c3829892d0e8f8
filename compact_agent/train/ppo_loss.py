"""PPO's loss: torchrl's ClipPPOLoss plus the terms the shipped recipes use, as one torchrl LossModule.

- `ClipPPOLoss` (clipped objective, smooth-L1 critic, entropy bonus, normalised advantages);
- `kl_to_bc` x KL(pi || pi_BC): the frozen BC policy, compared at PPO's temperature, keeps PPO near it;
- the privileged critic (`PrivilegedValue`): the shared critic whose value head also reads the env's
  right-of-way flag (asymmetric actor-critic; the actor never reads it).
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import ClipPPOLoss, LossModule

from compact_agent.train.ppo_envs import PRIVILEGED_KEYS

if TYPE_CHECKING:
    from compact_agent.train.recipe import PPOSpec

# The terms `PPOLoss.total` adds up, in this order (the order is part of the floating-point result).
LOSS_TERMS = ("loss_objective", "loss_critic", "loss_entropy", "loss_kl_to_bc")


class PrivilegedValue(TensorDictModuleBase):
    """The shared critic whose value head also reads an embedding of `PRIVILEGED_KEYS`, added to the decision
    features; the embedding starts at zero, so at first the value is the shared critic's."""

    def __init__(self, actor: torch.nn.Module) -> None:
        from compact_agent.policy.actor import get_model, make_critic

        super().__init__()
        self.critic = make_critic(actor, features=True)
        self.embed = torch.nn.Linear(len(PRIVILEGED_KEYS), get_model(actor).cfg.d_model)
        torch.nn.init.zeros_(self.embed.weight)
        torch.nn.init.zeros_(self.embed.bias)
        self.in_keys = [*self.critic.in_keys, *PRIVILEGED_KEYS]
        self.out_keys = ["state_value"]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Write "state_value" = value_head(features + embed(privileged))."""
        missing = [k for k in PRIVILEGED_KEYS if k not in tensordict.keys()]
        if missing:
            raise ValueError(f"privileged critic: {missing} missing from the tensordict; the training envs must "
                             "read them from the info (make_train_env(..., privileged=True))")
        td = self.critic(tensordict)
        feats = td.get("critic_features")
        priv = torch.stack([td.get(k).reshape(feats.shape[:-1]).to(feats.dtype) for k in PRIVILEGED_KEYS], -1)
        value = self.critic.model.backbone.value_head(feats + self.embed(priv))
        td.set("state_value", value.reshape(*feats.shape[:-1], 1))
        return td


def kl_categorical(logits: torch.Tensor, ref_logits: torch.Tensor) -> torch.Tensor:
    """KL(softmax(logits) || softmax(ref_logits)) over the last dim."""
    logp, logq = torch.log_softmax(logits, -1), torch.log_softmax(ref_logits, -1)
    return (logp.exp() * (logp - logq)).sum(-1)


class PPOLoss(LossModule):
    """ClipPPOLoss over recurrent slices, plus `kl_to_bc` x KL to the frozen BC policy `ref` (when given)."""

    def __init__(self, actor: TensorDictModuleBase, critic: TensorDictModuleBase, p: PPOSpec,
                 ref: TensorDictModuleBase | None = None) -> None:
        super().__init__()
        self.clip_ppo = ClipPPOLoss(actor, critic, clip_epsilon=p.clip, entropy_coeff=p.entropy,
                                    critic_coeff=p.critic_coef, normalize_advantage=True,
                                    loss_critic_type="smooth_l1")
        self.actor, self.ref, self.kl_coef = actor, ref, p.kl_to_bc

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The loss terms of one minibatch of slices (each re-loads the memory stored at its first step)."""
        with set_recurrent_mode(True):
            out = self.clip_ppo(tensordict)
        if self.ref is not None:
            with set_recurrent_mode(True):
                cur = self.actor(tensordict.select(*self.actor.in_keys).clone())["logits"]
            with torch.no_grad(), set_recurrent_mode(True):
                ref_logits = self.ref(tensordict.select(*self.ref.in_keys).clone())["logits"]
            kl = kl_categorical(cur, ref_logits).mean()
            out.set("loss_kl_to_bc", self.kl_coef * kl)
            out.set("kl_to_bc", kl.detach())
        return out

    @staticmethod
    def total(losses: TensorDictBase, critic_only: bool = False) -> torch.Tensor:
        """The loss to minimise: the critic's alone during the warm-up, else every term in `LOSS_TERMS`."""
        if critic_only:
            return losses["loss_critic"]
        total = losses["loss_objective"]
        for key in LOSS_TERMS[1:]:
            if key in losses.keys():
                total = total + losses[key]
        return total
