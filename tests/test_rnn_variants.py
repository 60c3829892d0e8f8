"""The recurrent baselines `lstm` and `gru` (torchrl's LSTMModule / GRUModule over one pooled vector per
frame): shapes and size, the hidden state carries the past and a reset clears it, acting (steppers,
streaming, the torchrl actor in both modes) equals the sequence forward that training uses, BC lowers the
loss, checkpoints round-trip, recipes accept them."""

from __future__ import annotations

import json
from typing import Any

import gymnasium as gym
import memdrive  # noqa: F401  (registers the env ids)
import numpy as np
import pytest
import torch
from tensordict import TensorDict

import compact_agent as ca
from compact_agent.data.loading import BCData
from compact_agent.model.backbone import CompactVA, compute_bc_loss
from compact_agent.model.config import VARIANTS, CompactVAConfig
from compact_agent.policy.actor import actor_from_model, config_for_env, get_model
from compact_agent.policy.stepper import BatchStepper, Stepper
from compact_agent.policy.streaming import StreamingDecider
from compact_agent.train.bc import make_optimizer

RNNS = ("lstm", "gru")
ENV = "memdrive/AllWayStop-v0"
ATOL = 1e-5


def _perturb(model: torch.nn.Module, scale: float = 0.05) -> None:
    # Fresh inits share structure (zero biases, tiny tokens); random weights make "equal" a real check.
    g = torch.Generator().manual_seed(3)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=g) * scale)


def _model(variant: str, tiny_config: Any, env: Any = None, **overrides: Any) -> CompactVA:
    torch.manual_seed(0)
    cfg = tiny_config(variant, **overrides)
    model = CompactVA(config_for_env(env, config=cfg) if env is not None else cfg)
    _perturb(model)
    return model.eval()


def _obs(cfg: CompactVAConfig, b: int, length: int, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    objects = torch.rand(b, length, cfg.n_objects, cfg.object_dim, generator=g)
    objects[..., 0] = (objects[..., 0] > 0.3).float()  # present flags
    return {"ego": torch.randn(b, length, cfg.ego_dim, generator=g), "objects": objects,
            "grid": torch.rand(b, length, *cfg.grid_shape, generator=g)}


def _empty_state(model: CompactVA, b: int, length: int) -> dict[str, torch.Tensor]:
    return {k: v[:, None].expand(b, length, *v.shape[1:]) for k, v in model.initial_state(b).items()}


def _episode_obs(env: Any, steps: int, seed: int) -> list[dict[str, np.ndarray]]:
    """Observations of one expert-free episode (action 3 = keep speed), up to `steps` steps."""
    obs, _ = env.reset(seed=seed)
    out = [obs]
    while len(out) < steps:
        obs, _, term, trunc, _ = env.step(3)
        if term or trunc:
            break
        out.append(obs)
    return out


def _stack(obs: list[dict[str, np.ndarray]]) -> dict[str, torch.Tensor]:
    return {k: torch.as_tensor(np.stack([o[k] for o in obs]), dtype=torch.float32)[None] for k in obs[0]}


# ---------------------------------------------------------------------------------------------- shapes
@pytest.mark.parametrize("variant", RNNS)
def test_variants_are_listed_and_forward_shapes(variant: str, tiny_config: Any) -> None:
    assert variant in VARIANTS
    model = _model(variant, tiny_config)
    cfg = model.cfg
    hid = cfg.rnn_hidden_size
    spec = model.state_spec()
    expected = {"rnn_h", "rnn_c"} if variant == "lstm" else {"rnn_h"}
    assert set(spec) == expected | {"mem_ego", "mem_step"}
    assert spec["rnn_h"][0] == (cfg.rnn_layers, hid)
    b, length = 3, 5
    out = model.steps(_obs(cfg, b, length), _empty_state(model, b, length), torch.zeros(b, length, dtype=torch.bool))
    assert out["accel_logits"].shape == (b, length, cfg.n_accel_bins)
    assert out["value"].shape == (b, length)
    assert out["features"].shape == (b, length, cfg.d_model)
    assert out["memory_tokens"].shape == (b * length, 1, cfg.d_model)  # one memory token: the RNN output
    for k in expected:
        assert out[f"next_{k}"].shape == (b, length, cfg.rnn_layers, hid)
    assert cfg.memory_tokens() == model.memory.n_tokens == 1 and cfg.span == cfg.history and cfg.intent == "none"
    assert model.latent is None


def test_parameter_count_matches_noplan_at_the_recipe_size() -> None:
    # The v1 recipes' model (d_model 32, 1 layer, 40 frames): lstm and gru within 1% of noplan (157,608).
    kw = dict(d_model=32, n_heads=2, n_layers=1, history=40, levels=((8, 2), (8, 2), (24, 1)))
    count = {v: sum(p.numel() for p in CompactVA(CompactVAConfig.small(v, **kw)).parameters())
             for v in ("noplan", "lstm", "gru")}
    assert count["noplan"] == 157_608
    for v in RNNS:
        assert abs(count[v] - count["noplan"]) / count["noplan"] < 0.01, count


def test_bad_rnn_sizes_are_refused() -> None:
    with pytest.raises(ValueError, match="rnn_hidden=-1"):
        CompactVAConfig.small("lstm", rnn_hidden=-1)
    with pytest.raises(ValueError, match="rnn_layers=0"):
        CompactVAConfig.small("gru", rnn_layers=0)
    assert CompactVAConfig.small("gru", rnn_hidden=40).rnn_hidden_size == 40


# ---------------------------------------------------------------------------------------------- memory
@pytest.mark.parametrize("variant", RNNS)
def test_hidden_state_carries_an_early_frame_and_reset_clears_it(variant: str, tiny_config: Any) -> None:
    model = _model(variant, tiny_config, rnn_layers=2)
    cfg = model.cfg
    length = cfg.ego_history + 4  # past the ego-history window: only the RNN can remember frame 0
    a = _obs(cfg, 1, length, seed=1)
    b = {k: v.clone() for k, v in a.items()}
    b["objects"][:, 0] = torch.rand_like(b["objects"][:, 0])
    b["grid"][:, 0] = torch.rand_like(b["grid"][:, 0])  # frame 0 differs; every ego state is the same
    two = {k: torch.cat([a[k], b[k]]) for k in a}
    no_init = torch.zeros(2, length, dtype=torch.bool)
    with torch.no_grad():
        out = model.steps(two, _empty_state(model, 2, length), no_init)["accel_logits"]
        assert (out[0, -1] - out[1, -1]).abs().max() > 1e-4
        # An episode start at step 2 (its stored state is the empty one): from there on both rows are equal.
        init = no_init.clone()
        init[:, 2] = True
        out = model.steps(two, _empty_state(model, 2, length), init)["accel_logits"]
        torch.testing.assert_close(out[0, 2:], out[1, 2:], atol=ATOL, rtol=0)
        assert (out[0, 0] - out[1, 0]).abs().max() > 1e-4
    # The streaming decider: after a reset an episode acts as on a fresh decider.
    dec, fresh = StreamingDecider(model, 1), StreamingDecider(model, 1)
    for t in range(length):
        dec.decide({k: v[1:, t] for k, v in two.items()})
    dec.reset()
    assert all(bool((v == 0).all()) for v in dec.state.values())
    for t in range(length):
        x = {k: v[0:1, t] for k, v in two.items()}
        torch.testing.assert_close(dec.decide(x), fresh.decide(x), atol=0, rtol=0)


# ---------------------------------------------------------------------------------------------- acting
@pytest.mark.parametrize("variant", RNNS)
def test_stepper_and_streaming_equal_the_sequence_forward(variant: str, tiny_config: Any) -> None:
    env = gym.make(ENV)
    try:
        model = _model(variant, tiny_config, env)
        obs = _episode_obs(env, 14, seed=2)
    finally:
        env.close()
    length = len(obs)
    assert length > model.cfg.span
    fast, ref = Stepper(model), Stepper(model, fast=False)
    traced, compiled = Stepper(model, trace=True), Stepper(model, compile=True)  # compile: eager for an RNN
    acted = torch.stack([fast.logits(o) for o in obs])
    referenced = torch.stack([ref.logits(o) for o in obs])
    for other in (traced, compiled):
        torch.testing.assert_close(torch.stack([other.logits(o) for o in obs]), acted, atol=ATOL, rtol=0)
    x = _stack(obs)
    init = torch.zeros(1, length, dtype=torch.bool)
    with torch.no_grad():
        seq = model.steps(x, _empty_state(model, 1, length), init)
        # What the BC loss runs: every step decoded, no next states (torchrl's recurrent mode in one call).
        train = model.steps(x, _empty_state(model, 1, length), init, decode=torch.ones(1, length, dtype=torch.bool),
                            next_state=False)
    torch.testing.assert_close(acted, seq["accel_logits"][0], atol=ATOL, rtol=0)
    torch.testing.assert_close(referenced, seq["accel_logits"][0], atol=ATOL, rtol=0)
    torch.testing.assert_close(train["accel_logits"], seq["accel_logits"][0], atol=ATOL, rtol=0)
    # The carried state equals the sequence's state after the last step.
    for k, v in fast.state.items():
        torch.testing.assert_close(v[0, 0].float(), seq[f"next_{k}"][0, -1].float(), atol=ATOL, rtol=0)


@pytest.mark.parametrize("variant", RNNS)
def test_batch_stepper_rows_equal_batch_one_with_staggered_resets(variant: str, tiny_config: Any) -> None:
    env = gym.make(ENV)
    try:
        model = _model(variant, tiny_config, env)
        eps = [_episode_obs(env, 10, seed=s) for s in (4, 5)]
    finally:
        env.close()
    batch, single = BatchStepper(model, 2), [Stepper(model), Stepper(model)]
    # Slot 1 starts 3 steps late and is reset once more halfway (a new episode on the same slot).
    for t in range(len(eps[0])):
        slots = [0] + ([1] if t >= 3 else [])
        if t == 6:
            batch.reset(1)
            single[1].reset()
        obs = [eps[0][t]] + ([eps[1][t - 3]] if t >= 3 else [])
        got = batch.logits(slots, obs)
        for row, s in enumerate(slots):
            torch.testing.assert_close(got[row], single[s].logits(obs[row]), atol=ATOL, rtol=0)


@pytest.mark.parametrize("variant", RNNS)
def test_torchrl_actor_recurrent_mode_equals_its_rollout(variant: str, tiny_config: Any) -> None:
    from test_policy_torchrl import FakeMemdriveEnv
    from torchrl.envs import GymWrapper
    from torchrl.envs.utils import ExplorationType, set_exploration_type
    from torchrl.modules import set_recurrent_mode

    base = GymWrapper(FakeMemdriveEnv(), categorical_action_encoding=True)
    torch.manual_seed(0)
    actor = ca.make_actor(base, variant, tiny_config(variant))
    _perturb(get_model(actor))
    env = ca.wrap_env(base, actor)
    env.set_seed(0)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        roll = env.rollout(20, actor, break_when_any_done=False)
        assert bool(roll["is_init"][1:].any())  # an episode boundary inside the rollout
        td = roll.exclude("logits", "action", "action_log_prob", "next")
        with set_recurrent_mode(True):
            again = actor(td.clone())
    torch.testing.assert_close(again["logits"], roll["logits"], atol=ATOL, rtol=0)


@pytest.mark.parametrize("variant", RNNS)
def test_gae_under_vmap_equals_gae_without(variant: str, tiny_config: Any) -> None:
    # torchrl's GAE with its default arguments vmaps the critic, where the fused LSTM / GRU kernels have no
    # batching rule: the written-out cell equations run there and must give the same values.
    from test_policy_torchrl import FakeMemdriveEnv
    from torchrl.envs import GymWrapper
    from torchrl.objectives.value import GAE

    base = GymWrapper(FakeMemdriveEnv(), categorical_action_encoding=True)
    torch.manual_seed(0)
    actor = ca.make_actor(base, variant, tiny_config(variant, rnn_layers=2))
    _perturb(get_model(actor))
    critic = ca.make_critic(actor)
    env = ca.wrap_env(base, actor)
    env.set_seed(1)
    with torch.no_grad():
        data = env.rollout(20, actor, break_when_any_done=False)
        assert bool(data["is_init"][1:].any())
        a, b = data.clone(), data.clone()
        GAE(gamma=0.99, lmbda=0.95, value_network=critic)(a)
        GAE(gamma=0.99, lmbda=0.95, value_network=critic, deactivate_vmap=True)(b)
    for key in ("state_value", "advantage", ("next", "state_value")):
        torch.testing.assert_close(a[key], b[key], atol=ATOL, rtol=0)


# ---------------------------------------------------------------------------------------------- training
def _rows(cfg: CompactVAConfig, episodes: int = 4, steps: int = 12) -> TensorDict:
    """Synthetic BC rows: every step's acceleration tokens are the label shown in frame 0's grid."""
    g = torch.Generator().manual_seed(0)
    n = episodes * steps
    grid = torch.rand(n, *cfg.grid_shape, generator=g) * 0.1
    tokens = torch.full((n, 2 * cfg.horizon), 5, dtype=torch.int64)  # straight: curvature token 5
    for e in range(episodes):
        label = e % cfg.n_accel_bins
        grid[e * steps, 0] += label / cfg.n_accel_bins
        tokens[e * steps:(e + 1) * steps, 0::2] = label
    objects = torch.rand(n, cfg.n_objects, cfg.object_dim, generator=g)
    return TensorDict({"ego": torch.randn(n, cfg.ego_dim, generator=g), "objects": objects, "grid": grid,
                       "episode": torch.arange(episodes).repeat_interleave(steps),
                       "step": torch.arange(steps).repeat(episodes),
                       "is_init": torch.arange(steps).repeat(episodes) == 0, "future_tokens": tokens},
                      batch_size=[n])


@pytest.mark.parametrize("variant", RNNS)
def test_bc_steps_lower_the_loss(variant: str, tiny_config: Any) -> None:
    torch.manual_seed(0)
    model = CompactVA(tiny_config(variant)).train()
    data = BCData(_rows(model.cfg))
    opt = make_optimizer(model, 3e-3, 0.0)
    g = torch.Generator().manual_seed(1)
    fixed = data.sample(8, 12, model.cfg.span, generator=torch.Generator().manual_seed(7), start_frac=0.5)
    with torch.no_grad():
        before = float(compute_bc_loss(model, fixed)["loss"])
    for _ in range(25):
        batch = data.sample(8, 12, model.cfg.span, generator=g, start_frac=0.5)
        out = compute_bc_loss(model, batch, action_weight=1.0)
        opt.zero_grad(set_to_none=True)
        out["loss"].backward()
        opt.step()
    with torch.no_grad():
        after = float(compute_bc_loss(model, fixed)["loss"])
    assert after < 0.5 * before, (before, after)
    # Gradients reach the recurrent cell and the frame pooling.
    out = compute_bc_loss(model, fixed)
    out["loss"].backward()
    rnn = get_model(model).memory
    assert all(p.grad is not None and float(p.grad.abs().sum()) > 0 for p in rnn.parameters())


# ---------------------------------------------------------------------------------------------- checkpoints
@pytest.mark.parametrize("variant", RNNS)
def test_checkpoint_round_trip_gives_identical_actions(variant: str, tiny_config: Any, tmp_path: Any) -> None:
    env = gym.make(ENV)
    try:
        model = _model(variant, tiny_config, env)
        path = ca.save(actor_from_model(model), tmp_path / variant)
        assert json.loads((path / "config.json").read_text())["variant"] == variant
        loaded = ca.load_stepper(path, env)
        policy = ca.load_policy(f"checkpoint:{path}", env, threads=None)
        obs = _episode_obs(env, 12, seed=6)
    finally:
        env.close()
    assert loaded.model.cfg == model.cfg
    sd_a, sd_b = model.state_dict(), loaded.model.state_dict()
    assert sd_a.keys() == sd_b.keys() and all(torch.equal(sd_a[k], sd_b[k]) for k in sd_a)
    orig = Stepper(model)
    for _ in range(2):  # the second pass after a reset: the memory starts empty again
        policy.reset()
        for o in obs:
            a = orig.act(o)
            assert loaded.act(o) == a and int(policy.act(o)) == a
        loaded.reset()
        orig.reset()


def test_recipe_accepts_the_recurrent_variants() -> None:
    from compact_agent.train.recipe import model_config, parse_recipe

    for variant in RNNS:
        r = parse_recipe({"variant": variant, "model": {"d_model": 32, "rnn_hidden": 48, "rnn_layers": 2}})
        cfg = model_config(r)
        assert (cfg.variant, cfg.rnn_hidden_size, cfg.rnn_layers) == (variant, 48, 2)
    with pytest.raises(ValueError, match="rnn_hidden"):
        parse_recipe({"variant": "lstm", "model": {"rnn_hidden": -3}})
    with pytest.raises(ValueError, match="bc.T"):  # the burn-in is the history, as for every variant
        parse_recipe({"variant": "gru", "bc": {"T": 4}})


def test_bench_efficiency_policies_time_an_lstm_checkpoint(tmp_path: Any, tiny_config: Any) -> None:
    from compact_agent.bench import policy_latency

    env = gym.make("memdrive/OccludedCrossing-v0")
    try:
        model = _model("lstm", tiny_config, env)
    finally:
        env.close()
    name = "checkpoint:" + str(ca.save(actor_from_model(model), tmp_path / "lstm"))
    res = policy_latency.bench_policies([name], "memdrive/OccludedCrossing-v0", rounds=1, decisions=1,
                                    thread_counts=[1], timeout=60.0, rss=False)
    assert {(r["path"], r["batch"]) for r in res["rows"]} == {(p, b) for p in policy_latency.PATHS for b in (1, 32)}
    assert all(r["variant"] == "lstm" and r["memory_tokens"] == 1 and r["decision_ms"] > 0 for r in res["rows"])


def test_docs_size_table_matches_the_models() -> None:
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "model.md").read_text()
    kw = dict(d_model=32, n_heads=2, n_layers=1, history=40, levels=((8, 2), (8, 2), (24, 1)))
    rows = {}
    for line in text.splitlines():
        cells = [c.strip().strip("`") for c in line.strip().strip("|").split("|")]
        if len(cells) == 4 and cells[0] in VARIANTS and cells[1].replace(",", "").isdigit():
            rows[cells[0]] = tuple(int(c.replace(",", "")) for c in cells[1:])
    assert set(rows) == set(VARIANTS)
    for v, (total, train_only, tokens) in rows.items():
        cfg = CompactVAConfig.small(v, **kw)
        model = CompactVA(cfg)
        post = sum(p.numel() for n, p in model.named_parameters() if n.startswith(("latent.posterior", "latent.rec_head")))
        assert (sum(p.numel() for p in model.parameters()), post, cfg.memory_tokens()) == (total, train_only, tokens), v


@pytest.mark.parametrize("variant", RNNS)
def test_tiny_ppo_run_moves_the_recurrent_weights(variant: str, tmp_path: Any) -> None:
    # PPO's loss runs the actor in torchrl's recurrent mode over slices: the run finishes with finite losses
    # and the LSTM / GRU weights moved.
    from test_train_e2e import tiny_recipe

    from compact_agent.policy.saving import save
    from compact_agent.train.logging import read_metrics
    from compact_agent.train.pipeline import build_actor, train
    from compact_agent.train.recipe import parse_recipe

    base = parse_recipe({**tiny_recipe(tmp_path / "no-data", eval={"episodes": 0}), "variant": variant})
    torch.manual_seed(5)
    src = save(build_actor(base), tmp_path / "init")
    rec = {**tiny_recipe(tmp_path / "no-data", bc={"steps": 0}, eval={"episodes": 0}), "variant": variant,
           "init": f"checkpoint:{src}"}
    summary = train(parse_recipe(rec), tmp_path / "run", progress=False)
    assert summary["counters"]["ppo_frames"] == 32
    rows = [r for r in read_metrics(tmp_path / "run", "ppo") if "frames" in r]
    assert rows and all(np.isfinite(r["loss_objective"]) for r in rows)
    from safetensors.torch import load_file

    start, final = (load_file(str(p / "model.safetensors")) for p in (src, tmp_path / "run" / "checkpoints" / "final"))
    moved = [k for k in start if k.startswith("memory.rnn.") and not torch.equal(start[k], final[k])]
    assert moved, "PPO did not update the recurrent cell"


def test_tiny_recipe_bc_dagger_ppo_eval_runs_an_lstm(tmp_path: Any) -> None:
    # The whole pipeline a v1 recipe runs (expert data, BC, a DAgger round, PPO, evaluation) on `lstm`.
    from test_train_e2e import tiny_recipe

    from compact_agent.data.collect import collect
    from compact_agent.data.ids import default_dataset_id
    from compact_agent.train.pipeline import train
    from compact_agent.train.recipe import parse_recipe

    env_id = "memdrive/OccludedCrossing-v0"
    root = tmp_path / "data"
    collect(env_id, "expert", 2, 0, root, workers=1, dataset_id=default_dataset_id(env_id, "expert"), progress=False)
    rec = tiny_recipe(root, dagger={"rounds": 1, "episodes": 1, "steps": 2, "seed": 50_000})
    recipe = parse_recipe({**rec, "variant": "lstm"})
    summary = train(recipe, tmp_path / "run", progress=False)
    c = summary["counters"]
    assert (c["bc_step"], c["dagger_round"], c["ppo_frames"]) == (4, 1, 32)
    ev = json.loads((tmp_path / "run" / "eval.json").read_text())
    assert 0.0 <= ev[env_id]["final"]["metrics"]["success_rate"] <= 1.0
    assert get_model(ca.load(tmp_path / "run" / "checkpoints" / "final")).cfg.variant == "lstm"
