"""Determinism: a pickled env continues exactly like the original (here and in another process), and a
checkpoint's evaluation is a function of its seed (in-process twice and in a fresh subprocess).

Same-seed episodes across processes for rule policies are in tests/test_memdrive_api.py.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import subprocess
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import memdrive
import numpy as np
import pytest
from conftest import TINY  # the shared test-sized model

CASES = [(e, o) for e in memdrive.ENV_IDS for o in ({}, {"action_type": "continuous"})]
IDS = [f"{e.split('/')[1]}-{o.get('action_type', 'discrete')}" for e, o in CASES]
N_STEPS = 25
# A CPU-test-sized model (the untrained network is enough: determinism, not skill, is under test).


def _actions(env: gym.Env, n: int, seed: int) -> list[Any]:
    env.action_space.seed(seed)
    return [env.action_space.sample() for _ in range(n)]


def _digest_steps(env: gym.Env, actions: list[Any]) -> tuple[str, int]:
    """Hash of every (obs, reward, terminated, truncated, info) from stepping `actions`; steps taken."""
    h = hashlib.sha256()
    n = 0
    for a in actions:
        obs, r, term, trunc, info = env.step(a)
        n += 1
        for k in sorted(obs):
            h.update(np.ascontiguousarray(obs[k]).tobytes())
        h.update(json.dumps([float(r), bool(term), bool(trunc), info], sort_keys=True, default=str).encode())
        if term or trunc:
            break
    return h.hexdigest(), n


@pytest.mark.parametrize(("env_id", "opts"), CASES, ids=IDS)
def test_pickled_env_continues_identically(env_id: str, opts: dict) -> None:
    env = gym.make(env_id, **opts)
    env.reset(seed=11)
    acts = _actions(env, 40, seed=0)
    for a in acts[:5]:  # pickle mid-episode, not only right after reset
        env.step(a)
    clone = pickle.loads(pickle.dumps(env))
    assert clone is not env
    d1, n1 = _digest_steps(env, acts[5:])
    d2, n2 = _digest_steps(clone, acts[5:])
    assert (d1, n1) == (d2, n2) and n1 > 1
    # Both reset to the same next episode too (the env's own generator was pickled with it).
    o1, i1 = env.reset()
    o2, i2 = clone.reset()
    assert i1["seed"] == i2["seed"] and all(np.array_equal(o1[k], o2[k]) for k in o1)


_CHILD = """
import pickle, sys
sys.path.insert(0, {tests!r})
from test_reliability_determinism import _digest_steps
env, actions = pickle.loads(sys.stdin.buffer.read())
print(*_digest_steps(env, actions))
"""


def test_pickled_env_continues_identically_in_another_process() -> None:
    blobs, expected = [], []
    for env_id, opts in CASES[:3] + CASES[3:4]:
        env = gym.make(env_id, **opts)
        env.reset(seed=23)
        acts = _actions(env, N_STEPS, seed=1)
        blobs.append(pickle.dumps((env, acts)))
        expected.append(_digest_steps(env, acts))
    code = _CHILD.format(tests=str(Path(__file__).parent))
    for blob, (digest, n) in zip(blobs, expected, strict=True):
        out = subprocess.run([sys.executable, "-c", code], input=blob, capture_output=True, check=True).stdout
        assert out.decode().split() == [digest, str(n)]


def _eval_argv(ckpt: Path, json_path: Path, trace_path: Path) -> list[str]:
    return ["eval", "--env", "memdrive/UnprotectedLeft-v0", "--policy", f"checkpoint:{ckpt}", "--episodes", "2",
            "--seed", "7", "--expert", "none", "--env-kwargs", '{"time_limit": 2.5}', "--no-progress",
            "--json", str(json_path), "--trace", str(trace_path)]


def _stable(path: Path) -> dict[str, Any]:
    res = json.loads(path.read_text())
    res.pop("elapsed_s")  # wall-clock time, the one field allowed to differ
    return res


@pytest.fixture
def one_thread() -> Any:
    """One torch thread: on the shared 2-core box a tiny model runs ~5x faster than with two."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


def test_checkpoint_evaluation_is_deterministic_given_the_seed(tmp_path: Path, one_thread: None) -> None:
    import compact_agent as cp
    from compact_agent.cli import main
    from compact_agent.model.config import CompactVAConfig

    env = gym.make("memdrive/UnprotectedLeft-v0")
    ckpt = cp.save(cp.make_actor(env, "compact", CompactVAConfig.small("compact", **TINY)), tmp_path / "ck")
    before = {p.name: p.read_bytes() for p in ckpt.iterdir()}
    for i in range(2):
        assert main(_eval_argv(ckpt, tmp_path / f"r{i}.json", tmp_path / f"t{i}.jsonl")) == 0
    r = subprocess.run([sys.executable, "-m", "compact_agent.cli", *_eval_argv(ckpt, tmp_path / "r2.json",
                                                                              tmp_path / "t2.jsonl")],
                       capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 0, r.stderr
    res = [_stable(tmp_path / f"r{i}.json") for i in range(3)]
    assert res[0] == res[1] == res[2]
    assert len(res[0]["records"]) == 2 and [rec["seed"] for rec in res[0]["records"]] == [7, 8]
    traces = [(tmp_path / f"t{i}.jsonl").read_bytes() for i in range(3)]
    assert traces[0] == traces[1] == traces[2] and traces[0].count(b"\n") > 4
    # Evaluation only reads the checkpoint.
    assert {p.name: p.read_bytes() for p in ckpt.iterdir()} == before
