"""Closed-loop evaluation, the eval/render CLI, on a small fake stop-sign env that emits the contract's info keys."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pytest
from memdrive.metrics import METRICS, aggregate, episode_record

from compact_agent.runners import evaluate as ev
from compact_agent.runners import render as rd
from compact_agent.runners import rollout

ACCEL = (-6.0, -3.0, -1.5, 0.0, 1.0, 2.0, 3.0)
DT = 0.25
FAKE_ID = "test_evaluate:FakeStop-v0"  # "module:id" makes gym.make import this module (also in workers)


class FakeStopEnv(gym.Env):
    """1-D approach to a stop line: right of way comes a seeded delay after the ego stops in the zone."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, render_mode: str | None = None, max_steps: int = 80) -> None:
        self.render_mode = render_mode
        self.max_steps = max_steps
        self.observation_space = gym.spaces.Dict(
            {
                "ego": gym.spaces.Box(-np.inf, np.inf, (6,), np.float32),
                "objects": gym.spaces.Box(-np.inf, np.inf, (8, 7), np.float32),
                "grid": gym.spaces.Box(0.0, 1.0, (2, 32, 32), np.float32),
            }
        )
        self.action_space = gym.spaces.Discrete(len(ACCEL))

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[dict, dict]:
        super().reset(seed=seed)
        self.seed_ = -1 if seed is None else int(seed)
        self.x = -float(self.np_random.uniform(20.0, 30.0))
        self.v = float(self.np_random.uniform(6.0, 10.0))
        self.row_delay = float(self.np_random.uniform(0.5, 3.0))
        self.a = 0.0
        self.t = 0.0
        self.k = 0
        self.stop_t: float | None = None
        self.violation = False
        return self._obs(), self._info(False, False)

    @property
    def right_of_way(self) -> bool:
        return self.stop_t is not None and self.t >= self.stop_t + self.row_delay

    def _obs(self) -> dict[str, np.ndarray]:
        grid = np.zeros((2, 32, 32), np.float32)
        grid[1] = 1.0
        ego = np.array([self.v, self.a, 0.0, 1.0, self.x, min(1.0, max(0.0, (self.x + 30) / 45))], np.float32)
        return {"ego": ego, "objects": np.zeros((8, 7), np.float32), "grid": grid}

    def _info(self, crashed: bool, arrived: bool) -> dict[str, Any]:
        return {
            "time": self.t,
            "ego_speed": self.v,
            "line_offset": self.x,
            "stop_required": True,
            "right_of_way": self.right_of_way,
            "crashed": crashed,
            "violation": self.violation,
            "arrived": arrived,
            "background_crash": False,
            "seed": self.seed_,
            "scenario": "FakeStop",
            "accel": np.float32(self.a),
        }

    def step(self, action: int) -> tuple[dict, float, bool, bool, dict]:
        assert self.action_space.contains(action), action
        before = self.x
        self.a = ACCEL[int(action)]
        self.v = float(np.clip(self.v + self.a * DT, 0.0, 15.0))
        self.x += self.v * DT
        self.t += DT
        self.k += 1
        if self.stop_t is None and self.v < 0.5 and -3.0 <= self.x <= 0.5:
            self.stop_t = self.t
        crossing = before <= 0.5 < self.x
        if crossing and not self.right_of_way:
            self.violation = True
        crashed = crossing and self.violation and self.v > 4.0
        arrived = self.x >= 15.0 and not crashed
        reward = 1.0 if arrived else (-1.0 if crashed else -0.01)
        truncated = self.k >= self.max_steps and not (crashed or arrived)
        return self._obs(), reward, crashed or arrived, truncated, self._info(crashed, arrived)

    def render(self) -> np.ndarray:
        img = np.full((32, 96, 3), 255, np.uint8)
        img[:, 60] = (255, 0, 0)  # the stop line
        col = int(np.clip(60 + 2 * self.x, 0, 95))
        img[12:20, max(0, col - 4) : col + 1] = (0, 0, 255)
        return img


if "FakeStop-v0" not in gym.registry:
    gym.register("FakeStop-v0", entry_point=FakeStopEnv)


class FakeExpert:
    """Privileged: brakes to a stop about 1 m before the line, goes as soon as it has right of way."""

    def __init__(self, env: gym.Env) -> None:
        self.env = env.unwrapped

    def reset(self) -> None:
        pass

    def act(self, obs: dict) -> int:
        e = self.env
        if e.right_of_way or e.x > 0.5:
            return 6
        target = np.sqrt(max(0.0, 2 * 2.5 * (-1.0 - e.x)))
        want = (target - e.v) / DT
        return int(np.argmin([abs(a - want) for a in ACCEL]))


class FakeRoller:
    """Memoryless and careless: drives on at constant speed (rolls through)."""

    def __init__(self, env: gym.Env) -> None:
        pass

    def reset(self) -> None:
        pass

    def act(self, obs: dict) -> np.ndarray:
        return np.array(3)


def fake_expert(env: gym.Env) -> FakeExpert:
    return FakeExpert(env)


def fake_roller(env: gym.Env) -> FakeRoller:
    return FakeRoller(env)


def fake_random(env: gym.Env) -> Any:
    """Uses env.action_space.sample(), so it is reproducible only if evaluation seeds the action space."""

    class RandomPolicy:
        def reset(self) -> None:
            pass

        def act(self, obs: dict) -> int:
            return env.action_space.sample()

    return RandomPolicy()


def _plain_mode() -> int:
    """The permissions open() would give a new file under the current umask."""
    import os

    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


def test_fake_expert_stops_and_goes() -> None:
    res = ev.evaluate(FAKE_ID, fake_expert, episodes=6, seed=100, expert=fake_expert, progress=False)
    assert res["metrics"]["stop_sr"] == 1.0
    assert res["metrics"]["go_sr"] == 1.0
    assert res["metrics"]["success_rate"] == 1.0
    assert res["metrics"]["stop_dur_err_s"] == 0.0  # the expert against itself
    assert res["expert_records"] is None  # not run twice when the policy is the expert
    assert [r["seed"] for r in res["records"]] == list(range(100, 106))
    assert [r["episode"] for r in res["records"]] == list(range(6))


def test_roller_rolls_through_and_collides(tmp_path: Path) -> None:
    out = tmp_path / "res.json"
    res = ev.evaluate(FAKE_ID, fake_roller, episodes=4, seed=0, expert=fake_expert, json_path=out, progress=False)
    m = res["metrics"]
    assert m["roll_through_rate"] == 1.0 and m["stop_sr"] == 0.0 and m["go_sr"] == 0.0
    assert m["violation_rate"] == 1.0 and m["collision_rate"] == 1.0
    assert res["counts"]["go_sr"] == [0, 4]
    saved = json.loads(out.read_text())
    for key in ("env", "policy", "episodes", "seed", "metrics", "ci95", "counts", "records"):
        assert key in saved
    assert set(METRICS) <= set(saved["metrics"])
    assert saved["metrics"] == res["metrics"]
    assert len(saved["expert_records"]) == 4
    assert not list(tmp_path.glob(".*tmp"))  # atomic write leaves no temporary file
    assert out.stat().st_mode & 0o777 == _plain_mode()


def test_same_seed_pairs_across_policies() -> None:
    a = ev.evaluate(FAKE_ID, fake_expert, episodes=5, seed=7, expert=None, progress=False)
    b = ev.evaluate(FAKE_ID, fake_roller, episodes=5, seed=7, expert=fake_expert, progress=False)
    assert [r["seed"] for r in a["records"]] == [r["seed"] for r in b["records"]]
    assert a["metrics"]["stop_dur_err_s"] is None  # no expert, no pairing
    cmp = ev.compare(a, b)
    assert cmp["rows"]["go_sr"]["diff"] == pytest.approx(1.0)
    assert cmp["rows"]["go_sr"]["n_pairs"] == 5
    assert cmp["rows"]["collision_rate"]["diff"] == pytest.approx(-1.0)
    assert "go_sr" in ev.format_compare(cmp)
    c = ev.evaluate(FAKE_ID, fake_roller, episodes=2, seed=500, expert=None, progress=False)
    with pytest.raises(ValueError, match="share no seed"):
        ev.compare(a, c)


def test_reused_expert_records_give_the_results_of_running_the_expert_again() -> None:
    kw = dict(episodes=4, seed=31, expert=fake_expert, progress=False)
    first = ev.evaluate(FAKE_ID, fake_roller, **kw)
    fresh = ev.evaluate(FAKE_ID, fake_random, **kw)
    reused = ev.evaluate(FAKE_ID, fake_random, expert_records=first["expert_records"], **kw)
    for key in ("records", "expert_records", "metrics", "ci95", "counts"):
        assert reused[key] == fresh[key], key
    assert ev.reference_records(first) == first["expert_records"]
    as_expert = ev.evaluate(FAKE_ID, fake_expert, **kw)  # the policy is the expert: its own records are the reference
    assert as_expert["expert_records"] is None and ev.reference_records(as_expert) == first["expert_records"]
    assert ev.reference_records(ev.evaluate(FAKE_ID, fake_random, episodes=4, seed=31, expert=None,
                                            progress=False)) is None
    with pytest.raises(ValueError, match=r"cover seeds \[31, 32, 33, 34\] \(4 records\); this evaluation runs "
                                         r"seeds 32\.\.35"):
        ev.evaluate(FAKE_ID, fake_random, episodes=4, seed=32, expert=fake_expert, progress=False,
                    expert_records=first["expert_records"])
    with pytest.raises(ValueError, match="expert=None"):
        ev.evaluate(FAKE_ID, fake_random, episodes=4, seed=31, expert=None, progress=False,
                    expert_records=first["expert_records"])


def test_trace_recomputes_metrics(tmp_path: Path) -> None:
    trace = tmp_path / "trace.jsonl"
    res = ev.evaluate(FAKE_ID, fake_random, episodes=4, seed=3, expert=None, trace_path=trace, progress=False)
    lines = trace.read_text().splitlines()
    assert sum(r["steps"] for r in res["records"]) == len(lines)
    first = json.loads(lines[0])
    assert first["episode"] == 0 and first["step"] == 0 and isinstance(first["accel"], float)
    episodes = ev.read_trace(trace)
    records = [episode_record(episodes[i]) for i in sorted(episodes)]
    assert aggregate(records)["metrics"] == res["metrics"]


def test_random_policy_reproducible() -> None:
    a = ev.evaluate(FAKE_ID, fake_random, episodes=3, seed=11, expert=None, progress=False)
    b = ev.evaluate(FAKE_ID, fake_random, episodes=3, seed=11, expert=None, progress=False)
    assert a["records"] == b["records"]


def test_workers_match_single_process() -> None:
    kw = dict(episodes=6, seed=21, expert=fake_expert, progress=False)
    one = ev.evaluate(FAKE_ID, fake_random, workers=1, **kw)
    two = ev.evaluate(FAKE_ID, fake_random, workers=2, **kw)
    assert one["records"] == two["records"]
    assert one["expert_records"] == two["expert_records"]
    assert one["metrics"] == two["metrics"] and one["ci95"] == two["ci95"]
    with pytest.raises(ValueError, match="cannot be sent to worker processes"):
        ev.evaluate(FAKE_ID, lambda env: FakeRoller(env), workers=2, **kw)


def test_bad_inputs() -> None:
    with pytest.raises(ValueError, match="unknown env id"):
        ev.evaluate("memdrive/NoSuchEnv-v0", fake_expert, episodes=1, seed=0, progress=False)
    with pytest.raises(ValueError, match="episodes=0"):
        ev.evaluate(FAKE_ID, fake_expert, episodes=0, seed=0, progress=False)
    with pytest.raises(ValueError, match="workers=0"):
        ev.evaluate(FAKE_ID, fake_expert, episodes=1, seed=0, workers=0, progress=False)
    env = gym.make(FAKE_ID)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ev.resolve_policy("checkpoint:/nonexistent/ckpt", env)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ev.resolve_policy("sb3:/nonexistent/model.zip", env)
    with pytest.raises(ValueError, match="expected a path"):
        ev.resolve_policy("sb3:", env)
    with pytest.raises(ValueError):
        ev.resolve_policy("no-such-policy", env)
    with pytest.raises(ValueError, match="expected one integer"):
        rollout.to_env_action([1, 2], env.action_space)
    with pytest.raises(ValueError, match="JSON-representable"):
        rollout.jsonable(object(), "thing")


def _parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    ev.add_arguments(parser)
    return parser.parse_args(argv)


def test_cli_run_raises_the_errors_main_reports() -> None:
    with pytest.raises(ValueError, match="unknown env id"):
        ev.run(_parse(["--env", "memdrive/NoSuchEnv-v0", "--policy", "expert", "--no-progress"]))
    with pytest.raises(FileNotFoundError, match="does not exist"):
        ev.run(_parse(["--env", FAKE_ID, "--policy", "checkpoint:/nonexistent", "--no-progress"]))
    with pytest.raises(ValueError, match="--env-kwargs"):
        ev.run(_parse(["--env", FAKE_ID, "--policy", "expert", "--env-kwargs", "[1]", "--no-progress"]))


def test_cli_main_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    from compact_agent import cli

    cli.build_parser()  # every subcommand's module imports
    rc = cli.main(["eval", "--env", "memdrive/NoSuchEnv-v0", "--policy", "expert", "--episodes", "1", "--no-progress"])
    assert rc == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown env id" in err[0]


def test_cli_eval_prints_table_and_writes_json(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Fake policies have no CLI name: parse a real command line, then put the factory in its place.
    argv = ["--env", FAKE_ID, "--policy", "x", "--episodes", "3", "--expert", "none", "--no-progress"]
    args = _parse([*argv, "--json", str(tmp_path / "r.json")])
    args.policy = fake_expert
    assert ev.run(args) == 0
    out = capsys.readouterr().out
    assert "go_sr" in out and "95% CI" in out and "3/3" in out
    assert json.loads((tmp_path / "r.json").read_text())["counts"]["go_sr"] == [3, 3]


def test_render_gif(tmp_path: Path) -> None:
    import imageio.v2 as imageio

    frames, fps = rd.render_episodes(FAKE_ID, fake_expert, seed=0, episodes=2)
    assert fps == 4 and len(frames) > 10 and frames[0].shape == (32, 96, 3)
    out = rd.write_gif(tmp_path / "sub" / "ep.gif", frames, fps)
    back = imageio.mimread(out)
    # Pillow merges identical consecutive frames (the ego waiting at the line) into longer ones.
    assert 10 < len(back) <= len(frames) and back[0].shape[:2] == (32, 96)
    assert not list((tmp_path / "sub").glob(".*"))
    assert out.stat().st_mode & 0o777 == _plain_mode()
    with pytest.raises(ValueError, match=".gif"):
        rd.write_gif(tmp_path / "ep.png", frames, fps)


def test_env_kwargs_reach_the_env_and_time_limit_is_timeout() -> None:
    res = ev.evaluate(
        FAKE_ID, fake_expert, episodes=3, seed=0, env_kwargs={"max_steps": 5}, expert=None, progress=False
    )
    assert res["env_kwargs"] == {"max_steps": 5}
    assert res["metrics"]["timeout_rate"] == 1.0 and res["metrics"]["success_rate"] == 0.0
    assert all(r["truncated"] and r["steps"] == 5 for r in res["records"])


def test_cli_render_writes_gif(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    parser = argparse.ArgumentParser()
    rd.add_arguments(parser)
    args = parser.parse_args(["--env", FAKE_ID, "--policy", "x", "--seed", "4", "--out", str(tmp_path / "a.gif")])
    args.policy = fake_roller
    assert rd.run(args) == 0
    assert (tmp_path / "a.gif").stat().st_size > 0 and "wrote" in capsys.readouterr().out
    args.out = str(tmp_path / "a.mp4")
    with pytest.raises(ValueError, match=".gif"):
        rd.run(args)


def fails_in_workers(env: gym.Env) -> FakeRoller:
    import multiprocessing

    if multiprocessing.current_process().name != "MainProcess":
        raise RuntimeError("policy construction failed in a worker")
    return FakeRoller(env)


def test_worker_errors_propagate_instead_of_hanging() -> None:
    with pytest.raises(RuntimeError, match="failed in a worker"):
        ev.evaluate(FAKE_ID, fails_in_workers, episodes=2, seed=0, workers=2, expert=None, progress=False)


# ------------------------------------------------------------------ the real memdrive envs
MEMDRIVE_ID = "memdrive/AllWayStop-v0"


def test_memdrive_eval_cli_json_and_trace(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from compact_agent import cli

    j, t = tmp_path / "r.json", tmp_path / "t.jsonl"
    argv = ["eval", "--env", MEMDRIVE_ID, "--policy", "rule-memoryless", "--episodes", "3", "--seed", "50"]
    assert cli.main([*argv, "--json", str(j), "--trace", str(t), "--no-progress"]) == 0
    assert "go_sr" in capsys.readouterr().out
    res = json.loads(j.read_text())
    assert (res["env"], res["policy"], res["episodes"], res["seed"]) == (MEMDRIVE_ID, "rule-memoryless", 3, 50)
    assert [r["seed"] for r in res["records"]] == [50, 51, 52]
    assert [r["seed"] for r in res["expert_records"]] == [50, 51, 52]
    assert res["counts"]["stop_dur_err_s"][0] >= 1
    episodes = ev.read_trace(t)
    records = [episode_record(episodes[i]) for i in sorted(episodes)]
    assert aggregate(records, res["expert_records"])["metrics"] == res["metrics"]


def test_memdrive_workers_match_single_process() -> None:
    kw = dict(episodes=4, seed=5, expert=None, progress=False)
    one = ev.evaluate(MEMDRIVE_ID, "random", workers=1, **kw)
    two = ev.evaluate(MEMDRIVE_ID, "random", workers=2, **kw)
    assert one["records"] == two["records"]


def test_memdrive_render(tmp_path: Path) -> None:
    frames, fps = rd.render_episodes(MEMDRIVE_ID, "expert", seed=3)
    assert len(frames) > 5 and frames[0].ndim == 3
    assert rd.write_gif(tmp_path / "aws.gif", frames, fps).stat().st_size > 0


def test_memdrive_checkpoint_policy(tmp_path: Path) -> None:
    import compact_agent as cp

    # An untrained "short" model over a 2 s time limit: this checks the plumbing, not the policy.
    env = ev.make_env(MEMDRIVE_ID)
    path = cp.save(cp.make_actor(env, variant="short"), tmp_path / "ckpt")
    res = ev.evaluate(
        MEMDRIVE_ID,
        f"checkpoint:{path}",
        episodes=1,
        seed=0,
        expert=None,
        env_kwargs={"time_limit": 2.0},
        progress=False,
    )
    assert res["policy"] == f"checkpoint:{path}" and 1 <= res["records"][0]["steps"] <= 8
