"""`ppo.teacher` (kickstarting): each training step carries the teacher's action in the state the student reached,
and the PPO loss adds `ppo.teacher_coef` x the cross-entropy to it."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import memdrive
import numpy as np
import pytest
import torch
from test_policy_torchrl import _memdrive_setup
from test_train_e2e import data_root, tiny_recipe  # noqa: F401  (data_root is a fixture)
from torchrl.envs import ExplorationType, set_exploration_type

from compact_agent.train.cli import train
from compact_agent.train.logging import read_metrics
from compact_agent.train.ppo import TEACHER_KEY, make_train_env, teacher_labels, teacher_terms
from compact_agent.train.recipe import parse_recipe

ENV = "memdrive/OccludedCrossing-v0"


@pytest.mark.parametrize("teacher", ["rule-history", "expert"])
def test_teacher_labels_are_the_teachers_actions_on_the_visited_states(teacher: str) -> None:
    """Replaying the student's actions in a fresh env, the teacher acting on each observation (a new policy per
    episode) gives every label of the wrapped env, the first one at reset."""
    env = teacher_labels(gym.make(ENV), teacher)
    ref_env = gym.make(ENV)
    rng = np.random.default_rng(0)
    for seed in (3, 4):
        obs, info = env.reset(seed=seed)
        ref_obs, _ = ref_env.reset(seed=seed)
        ref = memdrive.make_policy(teacher, ref_env)
        ref.reset()
        labels, expected = [info[TEACHER_KEY]], [int(ref.act(ref_obs))]
        for _ in range(25):
            a = int(rng.integers(env.action_space.n))
            obs, _, term, trunc, info = env.step(a)
            ref_obs, *_ = ref_env.step(a)
            labels.append(info[TEACHER_KEY])
            expected.append(int(ref.act(ref_obs)))
            if term or trunc:
                break
        assert labels == expected
        assert all(isinstance(x, int) for x in labels)
    env.close()
    ref_env.close()


def test_collected_rows_hold_the_label_of_their_own_state() -> None:
    """In a torchrl rollout the root "teacher_action" of step t is the teacher's action on step t's observation
    (the reset's at t = 0; after an episode ends, the next episode's reset), and without a teacher the key is
    absent."""
    _, actor = _memdrive_setup(ENV)
    env = make_train_env([ENV], actor, seed=5, max_steps=6, teacher="rule-history")
    plain = make_train_env([ENV], actor, seed=5, max_steps=6)
    try:
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            data = env.rollout(14, actor, break_when_any_done=False)
            base = plain.rollout(14, actor, break_when_any_done=False)
    finally:
        env.close()
        plain.close()
    assert TEACHER_KEY not in base.keys() and TEACHER_KEY in data.keys()
    assert torch.equal(data["action"], base["action"])  # the labels do not change the episodes
    # rule-history acts on the observations alone, so a fresh one per episode, fed the stored observations,
    # must give every stored label (its env only gives the scenario's fixed ego route).
    ref_env = gym.make(ENV)
    ref_env.reset(seed=0)
    done = data["next", "done"].reshape(-1).tolist()
    labels = data[TEACHER_KEY].reshape(-1).tolist()
    starts = [0] + [t + 1 for t, d in enumerate(done[:-1]) if d]
    assert len(starts) >= 2  # the 6-step truncation reset the env within the rollout
    for t in range(len(done)):
        if t in starts:
            ref = memdrive.make_policy("rule-history", ref_env)
            ref.reset()
        obs = {k: data[k][t].numpy() for k in ("ego", "objects", "grid")}
        assert labels[t] == int(ref.act(obs)), t
    ref_env.close()


def test_teacher_terms() -> None:
    logits = torch.tensor([[[4.0, 0.0, 0.0], [0.0, 4.0, 0.0]]])  # [1, 2, 3]
    ce, agree = teacher_terms(logits, torch.tensor([[[0], [2]]]))
    expected = -(torch.log_softmax(logits, -1)[0, 0, 0] + torch.log_softmax(logits, -1)[0, 1, 2]) / 2
    assert torch.allclose(ce, expected) and float(agree) == 0.5


def test_ppo_with_a_teacher_trains_toward_its_actions(tmp_path: Path, data_root: Path) -> None:  # noqa: F811
    """Two PPO phases from the same BC weights collect the same first batch; over its epochs a large teacher
    weight lowers the cross-entropy to the teacher (and raises agreement) far below a negligible weight's. The
    recipe refuses unknown teachers and a teacher without a weight (or a weight without one)."""
    def first_iteration(coef: float, target: str = "action") -> dict:
        rec = tiny_recipe(data_root, bc={"steps": 2},
                          ppo={"frames": 32, "frames_per_batch": 16, "epochs": 4, "critic_warmup_iters": 0,
                               "lr": 1e-3, "kl_to_bc": 0.0, "teacher": "rule-history", "teacher_coef": coef,
                               "teacher_target": target},
                          eval={"episodes": 0})
        out = tmp_path / f"run{coef}{target}"
        train(parse_recipe(rec), out, progress=False)
        rows = [r for r in read_metrics(out, "ppo") if "frames" in r]
        assert len(rows) == 2 and all("teacher_ce" in r and "teacher_agree" in r for r in rows)
        return rows[0]

    weak, strong = first_iteration(1e-4), first_iteration(5.0)
    depart = first_iteration(5.0, "depart")
    assert "teacher_stopped_frac" in depart and 0.0 <= depart.get("teacher_agree", 0.0) <= 1.0
    assert weak["reward_per_step"] == strong["reward_per_step"]  # the same first batch
    assert strong["teacher_ce"] < weak["teacher_ce"] - 0.5
    assert strong["teacher_agree"] > weak["teacher_agree"] + 0.2
    rec = tiny_recipe(data_root, ppo={"teacher": "rule-history", "teacher_coef": 1.0})
    with pytest.raises(ValueError, match=r"ppo.teacher: expected '' \(none\) or one of \['expert', 'rule-history'\], got 'rule'"):
        parse_recipe({**rec, "ppo": {**rec["ppo"], "teacher": "rule"}})
    with pytest.raises(ValueError, match="a teacher needs a coefficient > 0"):
        parse_recipe({**rec, "ppo": {**rec["ppo"], "teacher_coef": 0.0}})
    with pytest.raises(ValueError, match="ppo.teacher='' with ppo.teacher_coef=0.5"):
        parse_recipe({**rec, "ppo": {**rec["ppo"], "teacher": "", "teacher_coef": 0.5}})
    with pytest.raises(ValueError, match="ppo.teacher_coef: expected >= 0, got -1.0"):
        parse_recipe({**rec, "ppo": {**rec["ppo"], "teacher_coef": -1.0}})
    with pytest.raises(ValueError, match=r"ppo.teacher_target: expected one of \['action', 'depart'\], got 'go'"):
        parse_recipe({**rec, "ppo": {**rec["ppo"], "teacher_target": "go"}})


def test_depart_terms_count_only_stopped_steps_and_only_the_decision() -> None:
    """`teacher_target: depart`: steps at or above the full-stop speed do not count; below it the loss is the
    binary cross-entropy of P(accelerate) to whether the teacher accelerates, whichever bins the two pick."""
    from memdrive.scenario import ACCEL_BINS, V_STOP

    from compact_agent.train.ppo import depart_terms

    go = [b > 0 for b in ACCEL_BINS]
    logits = torch.randn(2, 3, len(ACCEL_BINS), generator=torch.Generator().manual_seed(0), requires_grad=True)
    teacher = torch.tensor([[0, 6, 4], [3, 5, 1]])
    speed = torch.tensor([[0.0, 0.1, V_STOP], [8.0, 0.2, 0.0]])
    loss, agree, frac = depart_terms(logits, teacher, speed)
    p = torch.softmax(logits.detach(), -1)
    p_go = p[..., torch.tensor(go)].sum(-1)
    stopped = [(0, 0), (0, 1), (1, 1), (1, 2)]
    want = [-torch.log(p_go[i] if go[int(teacher[i])] else 1 - p_go[i]) for i in stopped]
    assert torch.allclose(loss, torch.stack(want).mean(), atol=1e-6)
    assert float(frac) == pytest.approx(4 / 6)
    assert float(agree) == sum((float(p_go[i]) > 0.5) == go[int(teacher[i])] for i in stopped) / 4
    loss.backward()
    assert logits.grad is not None and not logits.grad[0, 2].any() and not logits.grad[1, 0].any()
    # the teacher's bin among the accelerating ones does not matter, only the decision
    assert torch.allclose(depart_terms(logits, torch.tensor([[0, 4, 4], [3, 6, 1]]), speed)[0], loss)
    zero, agree0, frac0 = depart_terms(logits, teacher, torch.full((2, 3), 5.0))
    assert float(zero) == 0.0 and zero.requires_grad and float(frac0) == 0.0 and float(agree0) == 1.0
