"""The Ray backend (`--backend ray`, compact_agent.runners.ray_backend): one local Ray with 2 CPUs for the module.

Covered: the pool contract on Ray (a killed worker's task is retried, nothing lost or doubled; repeated
deaths stop with a one-line error; fn's own errors keep their type), eval / collect / a two-cell suite equal
to the local backend, batched eval grouped across Ray tasks, a tiny ladder cell trained as a Ray task, and a
tiny PPO run collecting through torchrl's RayCollector.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import memdrive
import numpy as np
import pytest

ray = pytest.importorskip("ray")
pytestmark = pytest.mark.ray  # `make test-ray` (Ray's workers start slowly: kept out of `make test`)

from test_train_e2e import data_root, tiny_recipe  # noqa: E402,F401  (data_root: the module-scoped fixture)
from test_workers import _always_die, _raise, _square_or_die, _threads  # noqa: E402

from compact_agent.runners.workers import WorkerDied, run_tasks  # noqa: E402

ENV = memdrive.ENV_IDS[1]
TESTS = Path(__file__).resolve().parent


@pytest.fixture(scope="module", autouse=True)
def local_ray() -> object:
    """A local Ray with 2 CPUs; workers import the test helpers from this directory."""
    old = os.environ.get("PYTHONPATH")
    # Inherited by the workers Ray starts (a runtime_env would make Ray start new ones for every job).
    os.environ["PYTHONPATH"] = os.pathsep.join(p for p in (str(TESTS), old) if p)
    # Ray runs its workers at nice 15: beside other jobs (a parallel test run) they would wait for the CPU.
    os.environ.setdefault("RAY_worker_niceness", "0")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    yield ray
    ray.shutdown()
    if old is None:
        os.environ.pop("PYTHONPATH", None)
    else:
        os.environ["PYTHONPATH"] = old


def _strip(res: dict) -> dict:
    return {k: v for k, v in res.items() if k != "elapsed_s"}


def test_a_killed_ray_worker_is_retried_and_nothing_is_lost_or_doubled(tmp_path: Path) -> None:
    marker = str(tmp_path / "died")
    tasks = [(i, marker if i == 5 else "") for i in range(12)]
    got = [r for _, r in run_tasks(_square_or_die, tasks, 2, backend="ray")]
    assert Path(marker).exists()  # the worker really died once
    assert sorted(got) == [(i, i * i) for i in range(12)]  # every task exactly once
    assert {r for _, r in run_tasks(_threads, range(2), 2, backend="ray")} == {1}


def test_ray_repeated_deaths_and_task_errors() -> None:
    with pytest.raises(WorkerDied, match="failed 1 times on Ray") as info:
        list(run_tasks(_always_die, [1], 2, restarts=0, what="test worker", backend="ray"))
    assert "\n" not in str(info.value) and "test worker" in str(info.value)
    with pytest.raises(KeyError, match="task"):  # fn's own error, not Ray's wrapper
        list(run_tasks(_raise, range(2), 2, backend="ray"))


def test_bad_backend_and_address_without_ray_are_one_line_errors() -> None:
    from compact_agent.runners.ray_backend import check_backend

    with pytest.raises(ValueError, match="'dask'.*expected one of"):
        check_backend("dask")
    with pytest.raises(ValueError, match="--address 'auto' is for --backend ray"):
        check_backend("local", "auto")


def test_eval_on_ray_equals_local_per_seed() -> None:
    from compact_agent.runners.evaluate import evaluate

    local = evaluate(ENV, "rule-history", 6, 11, workers=2, progress=False)
    on_ray = evaluate(ENV, "rule-history", 6, 11, workers=2, progress=False, backend="ray")
    assert _strip(on_ray) == _strip(local)  # the expert reference episodes too


def test_batched_eval_grouped_over_ray_tasks_equals_one_env(tmp_path: Path) -> None:
    from compact_agent.runners.evaluate import evaluate

    policy = "pretrained:oc-compact-s0"
    env = "memdrive/OccludedCrossing-v0"
    one = evaluate(env, policy, 4, 100_000, expert=None, progress=False)
    on_ray = evaluate(env, policy, 4, 100_000, workers=2, expert=None, progress=False, batch=2, backend="ray")
    assert on_ray["records"] == one["records"]


def test_collect_on_ray_gives_the_same_dataset(tmp_path: Path) -> None:
    from compact_agent.data.collect import collect
    from compact_agent.data.loading import dataset_to_tensordict

    local = collect(ENV, "expert", 3, 5, tmp_path / "a", workers=1, dataset_id="tt/local-v0", progress=False)
    on_ray = collect(ENV, "expert", 3, 5, tmp_path / "b", workers=2, dataset_id="tt/ray-v0", progress=False,
                     backend="ray")
    a, b = dataset_to_tensordict(local), dataset_to_tensordict(on_ray)
    assert a.shape == b.shape and set(a.keys(True, True)) == set(b.keys(True, True))
    for k in a.keys(True, True):
        np.testing.assert_array_equal(a[k].numpy(), b[k].numpy(), err_msg=str(k))


def test_two_cell_suite_on_ray_equals_local(tmp_path: Path) -> None:
    from compact_agent.experiments.suite import run_suite

    kw = dict(envs=[ENV], policies=["rule-history", "rule-memoryless"], episodes=4, seed=3, workers=2,
              progress=False)
    local = run_suite(out=tmp_path / "local", **kw)
    on_ray = run_suite(out=tmp_path / "ray", backend="ray", **kw)
    for policy in kw["policies"]:
        a = json.loads(next((tmp_path / "local").glob(f"**/*{policy}*.json")).read_text())
        b = json.loads(next((tmp_path / "ray").glob(f"**/*{policy}*.json")).read_text())
        assert _strip(a) == _strip(b)
    assert on_ray["paired"] == local["paired"]


def test_ladder_cells_train_as_parallel_ray_tasks_and_equal_local(tmp_path: Path) -> None:
    import yaml

    from compact_agent.experiments.ladder import run_ladder

    rec = tiny_recipe(tmp_path / "unused", bc={"steps": 2}, ppo={"frames": 0})
    recipe = tmp_path / "tiny.yaml"
    recipe.write_text(yaml.safe_dump(rec))
    kw = dict(episodes=2, seed=500, workers=2, progress=False, baselines=())
    local = run_ladder(recipe, ["short", "compact"], [0], out=tmp_path / "local", **kw)
    on_ray = run_ladder(recipe, ["short", "compact"], [0], out=tmp_path / "ray", backend="ray", **kw)
    for v in ("short", "compact"):
        a = json.loads((tmp_path / "local" / "cells" / f"{v}-s0.json").read_text())
        b = json.loads((tmp_path / "ray" / "cells" / f"{v}-s0.json").read_text())
        assert a["records"] == b["records"]  # same training seed, same weights, same episodes
        assert a["metrics"] == b["metrics"]
    assert set(on_ray["pooled"]) == set(local["pooled"]) == {"short", "compact"}


def test_tiny_ppo_collects_through_ray_collectors(tmp_path: Path, data_root: Path) -> None:  # noqa: F811
    from compact_agent.train.logging import read_metrics
    from compact_agent.train.pipeline import train
    from compact_agent.train.recipe import parse_recipe

    rec = tiny_recipe(data_root, ppo={"frames": 32, "frames_per_batch": 32, "slice_len": 8, "minibatch": 8,
                                      "backend": "ray", "collectors": 2}, eval={"episodes": 0})
    summary = train(parse_recipe(rec), tmp_path / "run", progress=False)
    assert summary["counters"]["ppo_frames"] == 32 and summary["counters"]["ppo_iter"] == 1
    rows = [r for r in read_metrics(tmp_path / "run", "ppo") if "frames" in r]
    assert rows and np.isfinite(rows[-1]["loss_objective"])


def test_ppo_recipe_refuses_collectors_without_ray_backend(tmp_path: Path) -> None:
    from compact_agent.train.recipe import parse_recipe

    with pytest.raises(ValueError, match="ppo.collectors: 2 collectors need ppo.backend 'ray'"):
        parse_recipe(tiny_recipe(tmp_path, ppo={"collectors": 2}))
    with pytest.raises(ValueError, match=r"ppo.backend: expected one of \['local', 'ray'\], got 'dask'"):
        parse_recipe(tiny_recipe(tmp_path, ppo={"backend": "dask"}))


def test_ray_collectors_act_with_the_weights_of_the_last_update(tiny_config) -> None:  # noqa: ANN001
    """After `update_policy_weights_()` every remote collector acts with the driver's weights: zeroed action
    heads give uniform log-probabilities in the next batch, one row per collector."""
    import math

    import torch
    from torchrl.envs import ExplorationType

    import compact_agent as ca
    from compact_agent.runners.rollout import make_env
    from compact_agent.train.ppo_envs import make_ray_collector
    from compact_agent.train.recipe import PPOSpec

    env = make_env("memdrive/OccludedCrossing-v0")
    actor = ca.make_actor(env, "compact", tiny_config())
    spec = PPOSpec(frames=64, frames_per_batch=32, slice_len=8, minibatch=8, backend="ray", collectors=2)
    col = make_ray_collector(["memdrive/OccludedCrossing-v0"], actor, 0, spec, 64,
                             {"auto_register_policy_transforms": False, "exploration_type": ExplorationType.RANDOM})
    batches = []
    try:
        for i, data in enumerate(col):
            batches.append(data["action_log_prob"])
            if i == 0:
                with torch.no_grad():
                    for name, prm in ca.get_model(actor).named_parameters():
                        if "head" in name:
                            prm.zero_()
                col.update_policy_weights_()
    finally:
        col.shutdown()
    assert [b.shape for b in batches] == [torch.Size([2, 16])] * 2
    assert batches[0].std() > 0  # the trained-from-scratch heads are not uniform
    torch.testing.assert_close(batches[1], torch.full_like(batches[1], -math.log(env.action_space.n)))
