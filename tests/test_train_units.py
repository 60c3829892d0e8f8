"""Units of the training loop the end-to-end tests only touch: BCData's slices and loss mask, the lr schedule,
the KL-to-BC term of PPO."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from compact_agent.data.loading import BCData
from compact_agent.train.bc import lr_at
from compact_agent.train.ppo_loss import kl_categorical as _kl_categorical


def _rows(lengths: list[int]) -> TensorDict:
    """Episodes of the given lengths; each row's ego[0] is its global index (to trace what a slice holds)."""
    n = sum(lengths)
    episode = torch.cat([torch.full((t,), i) for i, t in enumerate(lengths)])
    step = torch.cat([torch.arange(t) for t in lengths])
    ego = torch.zeros(n, 6)
    ego[:, 0] = torch.arange(n, dtype=torch.float32)
    fut = torch.zeros(n, 16, dtype=torch.int64)
    fut[:, 0] = torch.arange(n) % 3  # a1 changes on most steps
    return TensorDict({"ego": ego, "objects": torch.zeros(n, 8, 7), "grid": torch.zeros(n, 2, 32, 32),
                       "episode": episode, "step": step, "is_init": step == 0, "future_tokens": fut}, [n])


def test_loss_mask_mid_episode_and_across_episodes() -> None:
    data = BCData(_rows([10, 6]))
    g = torch.Generator().manual_seed(0)
    for _ in range(20):
        b = data.sample(8, 5, span=3, generator=g)
        idx = b["ego"][..., 0].long()
        for row, mask in zip(idx, b["loss_mask"], strict=True):
            start = int(row[0])
            ep = data.rows["episode"][start]
            from_reset = int(data.rows["step"][start]) == 0
            for t in range(5):
                same = start + t < data.n and int(data.rows["episode"][min(start + t, data.n - 1)]) == int(ep)
                # Counted only inside the slice's episode, and only once the memory is exact.
                assert bool(mask[t]) == (same and (from_reset or t >= 2)), (start, t)
        assert b["is_init"][:, 0].all() and not b["is_init"][:, 1:].any()


def test_episode_start_slices_and_key_frame_weights() -> None:
    data = BCData(_rows([10, 6]))
    b = data.sample(64, 4, span=3, generator=torch.Generator().manual_seed(1), start_frac=1.0, change_weight=3.0)
    starts = b["ego"][:, 0, 0].long()
    assert set(starts.tolist()) <= {0, 10}  # every slice starts at an episode start: all steps count
    assert b["loss_mask"].all()
    w = b["loss_weight"]
    changed = data.changed[b["ego"][..., 0].long()]
    assert torch.equal(w, 1.0 + 3.0 * changed.float()) and (w == 4.0).any() and (w == 1.0).any()


def test_lr_schedule_warms_up_then_cosine_decays_to_a_tenth() -> None:
    assert lr_at(0, 100, 1.0, 10) == pytest.approx(0.1)
    assert lr_at(9, 100, 1.0, 10) == pytest.approx(1.0)
    assert lr_at(10, 100, 1.0, 10) == pytest.approx(1.0)
    assert lr_at(55, 100, 1.0, 10) == pytest.approx(0.1 + 0.9 * 0.5 * (1 + math.cos(math.pi * 0.5)))
    assert lr_at(100, 100, 1.0, 10) == pytest.approx(0.1)
    values = [lr_at(s, 100, 1.0, 10) for s in range(10, 101)]
    assert all(a >= b for a, b in zip(values, values[1:], strict=False))


def test_kl_to_bc_is_the_categorical_kl_of_policy_from_reference() -> None:
    g = torch.Generator().manual_seed(0)
    cur, ref = torch.randn(5, 7, generator=g), torch.randn(5, 7, generator=g)
    p, q = torch.softmax(cur, -1), torch.softmax(ref, -1)
    expected = (p * (p.log() - q.log())).sum(-1)
    assert torch.allclose(_kl_categorical(cur, ref), expected, atol=1e-6)
    assert torch.allclose(_kl_categorical(cur, cur), torch.zeros(5), atol=1e-6)
    assert (_kl_categorical(cur, ref) > 0).all()
    # Its gradient pulls the policy toward the reference: one step lowers the KL.
    x = cur.clone().requires_grad_(True)
    _kl_categorical(x, ref).sum().backward()
    assert (_kl_categorical(x.detach() - 0.1 * x.grad, ref) < _kl_categorical(cur, ref)).all()


class _CountingExpert:
    """A fake privileged expert: action = (its step count) % 7, so every label names its step."""

    def __init__(self, env: object) -> None:
        self.t = 0

    def reset(self) -> None:
        self.t = 0

    def act(self, obs: object) -> int:
        a = self.t % 7
        self.t += 1
        return a


def test_dagger_labels_are_the_experts_next_h_actions_and_the_student_drives(monkeypatch: pytest.MonkeyPatch,
                                                                            tmp_path) -> None:
    import memdrive
    import numpy as np
    from test_train_e2e import tiny_recipe

    from compact_agent.model.trajectory import TrajectoryTokenizer
    from compact_agent.train import bc
    from compact_agent.train.pipeline import build_actor
    from compact_agent.train.recipe import parse_recipe
    from compact_agent.train.run import Run

    recipe = parse_recipe(tiny_recipe(tmp_path, dagger={"rounds": 1, "episodes": 2, "beta": 0.0, "steps": 1},
                                      env="memdrive/OccludedCrossing-v0"))
    torch.manual_seed(0)
    actor = build_actor(recipe)
    teachers: list[str] = []
    monkeypatch.setattr(memdrive, "make_policy", lambda name, env: teachers.append(name) or _CountingExpert(env))
    executed: list[int] = []
    step = memdrive.scenario.MemDriveEnv.step

    def spy(self, action):  # type: ignore[no-untyped-def]
        executed.append(int(action))
        return step(self, action)

    monkeypatch.setattr(memdrive.scenario.MemDriveEnv, "step", spy)
    tok = TrajectoryTokenizer(horizon=recipe.model["horizon"])
    run = Run(recipe=recipe, out=tmp_path, logger=None, np_rng=np.random.default_rng(0), state=None,  # type: ignore[arg-type]
              actor=actor, cache={"tokenizer": tok})
    rows, stats = bc.dagger_rollouts(run, 0)
    assert stats["episodes"] == 2 and stats["expert_executed_frac"] == 0.0
    assert teachers == ["expert", "expert"]  # the default teacher, one per episode
    h = recipe.model["horizon"]
    for ep in range(2):
        fut = rows["future_tokens"][rows["episode"] == ep]
        t = fut.shape[0]
        labels = torch.arange(t) % 7
        padded = torch.cat([labels, labels[-1:].expand(h)])
        for s in range(t):  # accel tokens = the expert's actions at this and the next H-1 visited steps
            assert torch.equal(fut[s, 0::2], padded[s:s + h]), (ep, s)
    # beta 0: the student drove every step (its actions, not the labels, reached the env).
    assert len(executed) == rows.shape[0]
    assert executed != [int(x) for x in (torch.cat([torch.arange(int((rows["episode"] == e).sum())) % 7
                                                     for e in range(2)]))]
    # `dagger.teacher: rule-history` labels with the non-privileged rule policy instead.
    teachers.clear()
    run.recipe = parse_recipe(tiny_recipe(tmp_path, dagger={"rounds": 1, "episodes": 1, "beta": 0.0, "steps": 1,
                                                            "teacher": "rule-history"},
                                          env="memdrive/OccludedCrossing-v0"))
    bc.dagger_rollouts(run, 0)
    assert teachers == ["rule-history"]
