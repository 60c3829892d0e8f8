"""torchrl contract: Collector streaming == recurrent-mode recompute (episodes and SliceSampler slices),
GAE shifted == unshifted, check_env_specs with the primer, ClipPPOLoss + GAE iterations, stepper, bad input."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch
from conftest import TINY  # the shared test-sized model
from gymnasium import spaces
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, ReplayBuffer, SliceSampler
from torchrl.envs import ExplorationType, GymWrapper, SerialEnv, check_env_specs, set_exploration_type
from torchrl.modules import set_recurrent_mode
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

import compact_agent as ca
from compact_agent.policy.actor import get_model, get_module
from compact_agent.policy.stepper import Stepper

# Tiny models on a shared 2-core machine: extra intra-op threads only add contention.
torch.set_num_threads(1)



@pytest.fixture(autouse=True)
def _one_thread():
    """Batched envs raise torch's thread count when they start; put it back for every test."""
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(1)


MEMDRIVE_IDS = ["memdrive/AllWayStop-v0", "memdrive/OccludedCrossing-v0", "memdrive/UnprotectedLeft-v0"]


class FakeMemdriveEnv(gym.Env):
    """The memdrive observation/action layout (docs/contracts.md) with random frames, 10-24 step episodes."""

    metadata: dict = {"render_modes": []}

    def __init__(self) -> None:
        self.observation_space = spaces.Dict({
            "ego": spaces.Box(-np.inf, np.inf, (6,), np.float32),
            "objects": spaces.Box(-np.inf, np.inf, (8, 7), np.float32),
            "grid": spaces.Box(0.0, 1.0, (2, 32, 32), np.float32),
        })
        self.action_space = spaces.Discrete(7)

    def _obs(self) -> dict[str, np.ndarray]:
        r = self.np_random
        objects = r.normal(size=(8, 7)).astype(np.float32)
        objects[:, 0] = (r.random(8) < 0.5).astype(np.float32)
        objects[objects[:, 0] == 0] = 0.0
        return {"ego": r.normal(size=6).astype(np.float32), "objects": objects,
                "grid": (r.random((2, 32, 32)) > 0.7).astype(np.float32)}

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        self.t, self.length = 0, int(self.np_random.integers(10, 25))
        return self._obs(), {}

    def step(self, action: int) -> tuple[dict, float, bool, bool, dict]:
        self.t += 1
        end = self.t >= self.length
        return self._obs(), float(action == 3), end and self.length % 2 == 0, end and self.length % 2 == 1, {}


def tiny_config(variant: str = "compact") -> ca.CompactVAConfig:
    """A CPU-test-sized config."""
    return ca.CompactVAConfig.small(variant, **TINY)


def make_setup(variant: str = "compact", n_envs: int = 1, seed: int = 0):
    """(env with transforms, actor, critic) on the fake env."""
    torch.manual_seed(seed)
    base = (GymWrapper(FakeMemdriveEnv(), categorical_action_encoding=True) if n_envs == 1 else
            SerialEnv(n_envs, lambda: GymWrapper(FakeMemdriveEnv(), categorical_action_encoding=True)))
    actor = ca.make_actor(base, variant, tiny_config(variant))
    env = ca.wrap_env(base, actor)
    env.set_seed(seed)
    return env, actor, ca.make_critic(actor)


def collect(env, actor, frames: int):
    """One Collector batch."""
    col = Collector(env, actor, frames_per_batch=frames, total_frames=frames, auto_register_policy_transforms=False)
    data = next(iter(col))
    col.shutdown()
    return data


def recompute(actor, data):
    """Recurrent-mode logits, values and log-probs of the stored actions."""
    td = data.clone()
    with torch.no_grad(), set_recurrent_mode(True):
        dist = actor.get_dist(td)
        ca.make_critic(actor)(td)
        return td["logits"], td["state_value"], dist.log_prob(data["action"])


def streamed_values(actor, data):
    """Values in sequential mode, each step from its stored state: what streaming the episode gives."""
    with torch.no_grad():
        return ca.make_critic(actor)(data.clone())["state_value"]


def test_check_env_specs_with_primer() -> None:
    env, actor, _ = make_setup()
    check_env_specs(env)
    td = env.reset()
    assert set(get_module(actor).state_keys) <= set(td.keys())
    assert int(td["mem_step"]) == 0


def test_collector_auto_registers_the_primer() -> None:
    from torchrl.envs import InitTracker, TransformedEnv

    torch.manual_seed(0)
    base = GymWrapper(FakeMemdriveEnv(), categorical_action_encoding=True)
    actor = ca.make_actor(base, "compact", tiny_config())
    env = TransformedEnv(base, InitTracker())
    env.set_seed(0)
    col = Collector(env, actor, frames_per_batch=30, total_frames=30, auto_register_policy_transforms=True)
    data = next(iter(col))
    col.shutdown()
    steps = data["mem_step"].flatten()
    assert steps[0] == 0 and (steps[1:] == torch.where(data["is_init"].flatten()[1:], 0, steps[:-1] + 1)).all()


def test_missing_primer_is_an_error() -> None:
    base = GymWrapper(FakeMemdriveEnv(), categorical_action_encoding=True)
    actor = ca.make_actor(base, "compact", tiny_config())
    from torchrl.envs import InitTracker, TransformedEnv

    env = TransformedEnv(base, InitTracker())
    with pytest.raises(ValueError, match="primer"):
        actor(env.reset())


@pytest.mark.parametrize("n_envs", [1, 2])
def test_streaming_equals_recurrent_on_whole_episodes(n_envs: int) -> None:
    env, actor, _ = make_setup(n_envs=n_envs)
    data = collect(env, actor, 60)
    # Every env's row crosses an episode boundary, so resets happen inside the recomputed sequence.
    assert data["next", "done"].reshape(n_envs, -1)[:, :-1].any(-1).all()
    logits, value, logp = recompute(actor, data)
    assert torch.allclose(logits, data["logits"], atol=1e-5)
    assert torch.allclose(value, streamed_values(actor, data), atol=1e-5)
    assert torch.allclose(logp, data["action_log_prob"], atol=1e-5)


def test_streaming_equals_recurrent_on_slice_sampler_slices() -> None:
    env, actor, _ = make_setup()
    data = collect(env, actor, 60)
    rb = ReplayBuffer(storage=LazyTensorStorage(60),
                      sampler=SliceSampler(slice_len=6, traj_key=("collector", "traj_ids"), strict_length=True),
                      batch_size=36)
    rb.extend(data)
    torch.manual_seed(1)
    sample = rb.sample().reshape(-1, 6)
    assert (sample["mem_step"][:, 0] > 0).any()  # slices start mid-episode, with a non-empty memory
    logits, value, logp = recompute(actor, sample)
    assert torch.allclose(logits, sample["logits"], atol=1e-5)
    assert torch.allclose(value, streamed_values(actor, sample), atol=1e-5)
    assert torch.allclose(logp, sample["action_log_prob"], atol=1e-5)
    # The trap: resetting the memory at slice starts instead of re-loading the stored state is detectable.
    zeroed = sample.clone()
    for k in get_module(actor).state_keys:
        zeroed[k][:, 0] = 0
    logits0, _, _ = recompute(actor, zeroed)
    assert not torch.allclose(logits0, sample["logits"], atol=1e-3)


def test_gae_shifted_and_unshifted_agree() -> None:
    env, actor, critic = make_setup()
    data = collect(env, actor, 50)
    assert (data["next", "truncated"] | data["next", "terminated"]).sum() >= 2
    advs = []
    # shifted=True inserts the true next entry after each truncation; budget 8 keeps every sample valid.
    for shifted in (True, False):
        gae = GAE(gamma=0.9, lmbda=0.9, value_network=critic, shifted=shifted, deactivate_vmap=not shifted,
                  shifted_budget=8)
        td = data.clone().exclude("state_value")
        with torch.no_grad(), set_recurrent_mode(True):
            gae(td)
        if shifted:
            assert td.get("shifted_valid", torch.ones(1, dtype=torch.bool)).all()
        advs.append(td["advantage"])
    assert torch.isfinite(advs[0]).all()
    assert torch.allclose(advs[0], advs[1], atol=1e-5)


def _ppo_iterations(env, actor, critic, iterations: int = 2, frames: int = 32) -> None:
    loss_mod = ClipPPOLoss(actor, critic, entropy_coeff=0.01)
    gae = GAE(gamma=0.99, lmbda=0.95, value_network=critic, shifted=True)
    opt = torch.optim.Adam(loss_mod.parameters(), lr=1e-3)
    col = Collector(env, actor, frames_per_batch=frames, total_frames=frames * iterations,
                    auto_register_policy_transforms=False)
    n = 0
    before = [p.detach().clone() for p in get_model(actor).parameters()]
    for data in col:
        with set_recurrent_mode(True):
            with torch.no_grad():
                gae(data)
            losses = loss_mod(data)
        total = losses["loss_objective"] + losses["loss_critic"] + losses["loss_entropy"]
        assert torch.isfinite(total)
        opt.zero_grad()
        total.backward()
        grads = [p.grad for p in get_model(actor).parameters() if p.grad is not None]
        assert len(grads) > 0 and all(torch.isfinite(g).all() for g in grads)
        opt.step()
        n += 1
    col.shutdown()
    assert n == iterations
    after = list(get_model(actor).parameters())
    assert any(not torch.equal(a, b) for a, b in zip(before, after, strict=True))


@pytest.mark.parametrize("variant", ["compact", "dense", "compact-cont"])
def test_ppo_two_iterations_fake_env(variant: str) -> None:
    env, actor, critic = make_setup(variant)
    _ppo_iterations(env, actor, critic, frames=20)


def _memdrive_setup(env_id: str):
    import memdrive  # noqa: F401  (registers the ids)

    assert env_id in gym.registry
    torch.manual_seed(0)
    base = GymWrapper(gym.make(env_id), categorical_action_encoding=True)
    actor = ca.make_actor(base, "compact", tiny_config())
    env = ca.wrap_env(base, actor)
    env.set_seed(0)
    return env, actor


@pytest.mark.parametrize("env_id", MEMDRIVE_IDS)
def test_ppo_two_iterations_memdrive(env_id: str) -> None:
    env, actor = _memdrive_setup(env_id)
    check_env_specs(env)
    _ppo_iterations(env, actor, ca.make_critic(actor), frames=12)


def test_parallel_train_envs_collect_what_serial_envs_collect() -> None:
    """`ppo.envs` copies stepped in worker processes (`ppo.env_workers`) give the batch the same copies give
    stepped in turn in this process (same seeding), one row per copy, and the copies play different episodes."""
    from compact_agent.train.ppo_envs import make_train_env

    env_id = "memdrive/OccludedCrossing-v0"
    _, actor = _memdrive_setup(env_id)
    par = make_train_env([env_id], actor, seed=5, envs=2, workers=True)
    ser = make_train_env([env_id], actor, seed=5, envs=2)  # the same two copies, a SerialEnv
    try:
        assert torch.get_num_threads() == 1  # the workers did not change this process's threads
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            a = par.rollout(40, actor, break_when_any_done=False)
            b = ser.rollout(40, actor, break_when_any_done=False)
    finally:
        par.close()
        ser.close()
    assert a.shape == b.shape == (2, 40)
    for key in [("next", "reward"), ("next", "done"), "action", ("next", "objects"), ("next", "ego"), ("next", "mem_l2")]:
        assert torch.equal(a[key], b[key]), key
    assert not torch.equal(a["next", "ego"][0], a["next", "ego"][1])


def test_streaming_equals_recurrent_on_memdrive() -> None:
    env, actor = _memdrive_setup("memdrive/OccludedCrossing-v0")
    data = collect(env, actor, 30)
    logits, value, logp = recompute(actor, data)
    assert torch.allclose(logits, data["logits"], atol=1e-5)
    assert torch.allclose(value, streamed_values(actor, data), atol=1e-5)
    assert torch.allclose(logp, data["action_log_prob"], atol=1e-5)
    sl = data[10:30].clone()  # a slice starting mid-episode, from its stored memory
    assert int(sl["mem_step"][0]) > 0
    logits, value, _ = recompute(actor, sl)
    assert torch.allclose(logits, sl["logits"], atol=1e-5)
    assert torch.allclose(value, streamed_values(actor, sl), atol=1e-5)


def test_deterministic_actor_and_stepper_agree() -> None:
    env, actor, _ = make_setup()
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        roll = env.rollout(20, actor, break_when_any_done=True)
    assert torch.equal(roll["action"], roll["logits"].argmax(-1))
    stepper = Stepper(get_model(actor))
    stepper.reset()
    acts = [stepper.act({k: roll[k][t].numpy() for k in ("ego", "objects", "grid")}) for t in range(roll.shape[0])]
    assert acts == roll["action"].tolist()


def test_temperature_divides_the_logits_and_keeps_the_greedy_actions() -> None:
    """The actor module's temperature (PPO's `ppo.temperature`): logits / T, the same argmax actions, the
    sampled log-probabilities of the tempered distribution; the critic's values do not depend on it."""
    rolls = {}
    for temp in (1.0, 0.25):
        env, actor, critic = make_setup()
        get_module(actor).temperature = temp
        env.set_seed(3)
        with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
            rolls[temp] = env.rollout(15, actor, break_when_any_done=True)
            with set_recurrent_mode(True):
                rolls[temp]["value"] = critic(rolls[temp].clone())["state_value"]
    cold, warm = rolls[0.25], rolls[1.0]
    assert torch.equal(cold["action"], warm["action"])
    assert torch.allclose(cold["logits"] * 0.25, warm["logits"], atol=1e-6)
    assert not torch.allclose(cold["logits"], warm["logits"])
    assert torch.equal(cold["value"], warm["value"])
    env, actor, _ = make_setup()
    get_module(actor).temperature = 0.5
    with set_exploration_type(ExplorationType.RANDOM), torch.no_grad():
        roll = env.rollout(15, actor, break_when_any_done=True)
    logp = torch.log_softmax(roll["logits"], -1).gather(-1, roll["action"].unsqueeze(-1)).squeeze(-1)
    assert torch.allclose(roll["action_log_prob"], logp, atol=1e-5)


def test_bad_observations_raise() -> None:
    env, actor, _ = make_setup()
    td = env.reset()
    bad = td.clone()
    bad["grid"] = bad["grid"][:1]
    with pytest.raises(ValueError, match="grid"):
        actor(bad.exclude("grid").set("grid", torch.zeros(1, 32, 32)))
    nan = td.clone()
    nan["ego"][0] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        actor(nan)
    stepper = Stepper(get_model(actor))
    obs = {k: td[k].numpy() for k in ("ego", "objects", "grid")}
    with pytest.raises(ValueError, match="shape"):
        stepper.act({**obs, "objects": np.zeros((7, 7), np.float32)})
    with pytest.raises(ValueError, match="dtype"):
        stepper.act({**obs, "grid": np.zeros((2, 32, 32), np.int64)})
    with pytest.raises(ValueError, match="NaN"):
        stepper.act({**obs, "ego": np.full(6, np.nan, np.float32)})
    with pytest.raises(ValueError, match="missing"):
        stepper.act({"ego": obs["ego"]})


def test_make_actor_reads_the_env_layout() -> None:
    base = GymWrapper(FakeMemdriveEnv(), categorical_action_encoding=True)
    actor = ca.make_actor(base, "sparse")
    cfg = get_model(actor).cfg
    assert (cfg.variant, cfg.ego_dim, cfg.n_objects, cfg.object_dim, cfg.grid_shape) == ("sparse", 6, 8, 7, (2, 32, 32))
    assert get_model(ca.make_actor(FakeMemdriveEnv())).cfg.variant == "compact"  # a gymnasium env works too
    with pytest.raises(ValueError, match="variant"):
        ca.make_actor(base, "bogus")


def test_gae_with_default_arguments_on_a_collector_batch() -> None:
    """torchrl's GAE(gamma, lmbda, value_network=critic) as its docs write it: no shifted, vmap on."""
    env, actor, critic = make_setup()
    data = collect(env, actor, 50)
    assert "state_value" not in data.keys()  # the actor leaves values to the critic
    default = data.clone()
    with torch.no_grad():
        GAE(gamma=0.9, lmbda=0.9, value_network=critic)(default)
    ref = data.clone()
    with torch.no_grad(), set_recurrent_mode(True):
        GAE(gamma=0.9, lmbda=0.9, value_network=critic, shifted=True, shifted_budget=8)(ref)
    assert torch.allclose(default["advantage"], ref["advantage"], atol=1e-5)


def test_primer_reachable_on_the_actor_and_public_names_listed() -> None:
    env, actor, _ = make_setup()
    assert isinstance(actor.make_tensordict_primer(), type(get_module(actor).make_tensordict_primer()))
    assert {"make_actor", "make_critic", "load", "CompactVAConfig"} <= set(dir(ca))
