"""The recurrent baselines `lstm` and `gru`: torchrl's LSTMModule / GRUModule over one vector per frame.

Each frame goes through the same tokenizer as every other variant; its tokens are pooled into one vector per
sensor by learned queries (`AttentionPool`), concatenated with the ego-history token and fed, one frame per
decision, into `torchrl.modules.LSTMModule` (or `GRUModule`). The RNN's output, projected to d_model, is the
one memory token the backbone sees; its hidden state (`rnn_h`, and `rnn_c` for the LSTM) is the memory
carried between decisions, zero at an episode start (what the primer writes at reset).

Recurrent mode (several steps at once) follows the memory variants' convention: the state stored at step 0
and at every `is_init` step is loaded there, which is also what torchrl's LSTMModule does in recurrent mode.
Training (no next state wanted) runs the whole sequence through torchrl's recurrent mode in one call; when
the state after every step is wanted, each step runs through the module in sequential mode, because
recurrent mode returns the final state of each segment only. Under `torch.vmap` (torchrl's GAE with its
default arguments) the same equations run as plain torch ops on the module's weights: the fused kernels have
no batching rule.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn
from torchrl.modules import GRUModule, LSTMModule, set_recurrent_mode

from compact_agent.model.config import CompactVAConfig
from compact_agent.model.latent import AttentionPool


class RecurrentMemory(nn.Module):
    """Per-frame pooling + torchrl LSTM/GRU: frame tokens and ego token of each step -> one memory token."""

    def __init__(self, cfg: CompactVAConfig) -> None:
        super().__init__()
        if not cfg.recurrent:
            raise ValueError(f"variant={cfg.variant!r}: RecurrentMemory is for the variants 'lstm' and 'gru'")
        d, hid = cfg.d_model, cfg.rnn_hidden_size
        self.cfg = cfg
        self.pool = AttentionPool(d, cfg.n_heads, cfg.n_cam)  # one learned query per sensor
        in_size = (cfg.n_cam + 1) * d
        self.rnn: LSTMModule | GRUModule
        if cfg.variant == "lstm":
            self.state_keys: tuple[str, ...] = ("rnn_h", "rnn_c")
            self.rnn = LSTMModule(input_size=in_size, hidden_size=hid, num_layers=cfg.rnn_layers,
                                  in_keys=["rnn_in", "rnn_h", "rnn_c", "is_init"],
                                  out_keys=["rnn_out", ("next", "rnn_h"), ("next", "rnn_c")])
        else:
            self.state_keys = ("rnn_h",)
            self.rnn = GRUModule(input_size=in_size, hidden_size=hid, num_layers=cfg.rnn_layers,
                                 in_keys=["rnn_in", "rnn_h", "is_init"], out_keys=["rnn_out", ("next", "rnn_h")])
        self.out = nn.Linear(hid, d)

    @property
    def n_tokens(self) -> int:
        """Memory tokens the backbone sees: the RNN's one output token."""
        return 1

    def state_shapes(self) -> dict[str, tuple[int, int]]:
        """Hidden-state entries: name -> (layers, hidden) without batch dims (torchrl's primer layout)."""
        return {k: (self.cfg.rnn_layers, self.cfg.rnn_hidden_size) for k in self.state_keys}

    def inputs(self, frame: torch.Tensor, ego_token: torch.Tensor) -> torch.Tensor:
        """frame tokens [N, n_cam, n_img, d] and ego-history token [N, d] -> RNN input [N, (n_cam + 1) * d]."""
        pooled = self.pool(frame.flatten(1, 2))  # [N, n_cam, d]
        return torch.cat([pooled.flatten(1), ego_token], dim=1)

    def run(self, x: torch.Tensor, state: dict[str, torch.Tensor], is_init: torch.Tensor,
            next_state: bool) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """x [B, L, in], state entries [B, L, layers, hidden] (stored before each step), is_init [B, L] ->
        memory tokens [B, L, d] and (with `next_state`) the state after each step [B, L, layers, hidden]."""
        b, length = is_init.shape
        if torch._C._functorch.is_batchedtensor(x):
            # Under torch.vmap (torchrl's GAE with its default arguments vmaps the critic) the fused LSTM / GRU
            # kernels have no batching rule: the same cell equations, written out.
            y, after = self._cell_steps(x, state, is_init)
            return self.out(y), after if next_state else {}
        if not next_state:
            init = is_init.clone()
            init[:, 0] = True  # step 0 loads its stored state (torchrl starts a segment there anyway)
            td = TensorDict({"rnn_in": x, "is_init": init[..., None],
                             **{k: state[k] for k in self.state_keys}}, batch_size=[b, length])
            with set_recurrent_mode(True):
                td = self.rnn(td)
            return self.out(td.get("rnn_out")), {}
        # One step at a time in sequential mode (also inside an outer recurrent-mode context, e.g. a loss
        # module): the state after every step is exact, not only at the end of each segment.
        no_init = torch.zeros(b, 1, dtype=torch.bool, device=x.device)
        carry = {k: state[k][:, 0] for k in self.state_keys}
        ys: list[torch.Tensor] = []
        nexts: dict[str, list[torch.Tensor]] = {k: [] for k in self.state_keys}
        with set_recurrent_mode(False):
            for t in range(length):
                if t:
                    reload = is_init[:, t].view(b, 1, 1)
                    carry = {k: torch.where(reload, state[k][:, t], v) for k, v in carry.items()}
                td = self.rnn(TensorDict({"rnn_in": x[:, t], "is_init": no_init, **carry}, batch_size=[b]))
                ys.append(td.get("rnn_out"))
                carry = {k: td.get(("next", k)) for k in self.state_keys}
                for k in self.state_keys:
                    nexts[k].append(carry[k])
        return self.out(torch.stack(ys, 1)), {k: torch.stack(v, 1) for k, v in nexts.items()}

    def _cell_steps(self, x: torch.Tensor, state: dict[str, torch.Tensor], is_init: torch.Tensor
                    ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The recurrence step by step in plain torch ops (PyTorch's LSTM / GRU equations and gate order, the
        module's own weights): last-layer outputs [B, L, hidden] and the state after every step."""
        cell: nn.RNNBase = self.rnn.lstm if isinstance(self.rnn, LSTMModule) else self.rnn.gru
        lstm = isinstance(self.rnn, LSTMModule)
        b, length = is_init.shape
        carry = {k: state[k][:, 0] for k in self.state_keys}
        ys: list[torch.Tensor] = []
        nexts: dict[str, list[torch.Tensor]] = {k: [] for k in self.state_keys}
        for t in range(length):
            if t:
                reload = is_init[:, t].view(b, 1, 1)
                carry = {k: torch.where(reload, state[k][:, t], v) for k, v in carry.items()}
            inp, hs, cs = x[:, t], [], []
            for layer in range(self.cfg.rnn_layers):
                gi = F.linear(inp, getattr(cell, f"weight_ih_l{layer}"), getattr(cell, f"bias_ih_l{layer}"))
                gh = F.linear(carry["rnn_h"][:, layer], getattr(cell, f"weight_hh_l{layer}"),
                              getattr(cell, f"bias_hh_l{layer}"))
                if lstm:
                    i, f, g, o = (gi + gh).chunk(4, dim=-1)
                    c = torch.sigmoid(f) * carry["rnn_c"][:, layer] + torch.sigmoid(i) * torch.tanh(g)
                    h = torch.sigmoid(o) * torch.tanh(c)
                    cs.append(c)
                else:
                    ir, iz, i_n = gi.chunk(3, dim=-1)
                    hr, hz, h_n = gh.chunk(3, dim=-1)
                    r, z = torch.sigmoid(ir + hr), torch.sigmoid(iz + hz)
                    h = (1 - z) * torch.tanh(i_n + r * h_n) + z * carry["rnn_h"][:, layer]
                hs.append(h)
                inp = h
            carry = {"rnn_h": torch.stack(hs, 1), **({"rnn_c": torch.stack(cs, 1)} if lstm else {})}
            ys.append(inp)
            for k in self.state_keys:
                nexts[k].append(carry[k])
        return torch.stack(ys, 1), {k: torch.stack(v, 1) for k, v in nexts.items()}
