"""`compact-agent bench suite`: cells on shared seeds, paired summary, resume (also after SIGKILL), SB3 baselines."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from memdrive.metrics import episode_values

from compact_agent.cli import main
from compact_agent.experiments import suite
from compact_agent.experiments.sb3_baselines import train_baseline

ENVS = ["memdrive/OccludedCrossing-v0", "memdrive/UnprotectedLeft-v0"]
POLICIES = ["expert", "rule-memoryless"]
ROOT = Path(__file__).resolve().parents[1]


def _stable(summary: dict) -> dict:
    """The summary without what legitimately differs between runs (timings, output paths)."""
    return {k: v for k, v in summary.items() if k not in ("timing", "out", "cell_files")}


def _cells(out: Path) -> list[Path]:
    return sorted((out / "cells").glob("*.json"))


def test_tiny_suite_cells_paired_summary_and_resume(tmp_path: Path) -> None:
    out = tmp_path / "suite"
    s = suite.run_suite(ENVS, POLICIES, episodes=3, seed=11, out=out, progress=False)
    cells = _cells(out)
    assert len(cells) == 4
    for env_id in ENVS:
        for policy in POLICIES:
            cell = json.loads(suite.cell_path(out, env_id, policy).read_text())
            assert cell["env"] == env_id and cell["policy"] == policy
            assert [r["seed"] for r in cell["records"]] == [11, 12, 13]
    # Paired differences are over the same seeds and equal the mean of per-seed differences.
    env = ENVS[0]
    row = s["paired"][env]["rule-memoryless"]["success_rate"]
    assert row["n_pairs"] == 3
    a = episode_values(json.loads(suite.cell_path(out, env, "rule-memoryless").read_text())["records"], "success_rate")
    b = episode_values(json.loads(suite.cell_path(out, env, "expert").read_text())["records"], "success_rate")
    assert row["diff"] == pytest.approx(sum(a[k] - b[k] for k in a) / 3)
    assert s["tables"][env]["expert"]["counts"]["success_rate"][1] == 3
    # The suite's own expert cell gives the stop duration error (cells are run without a side expert).
    assert s["tables"][env]["expert"]["metrics"]["stop_dur_err_s"] == pytest.approx(0.0)
    assert s["paired"][env]["rule-memoryless"]["stop_dur_err_s"]["n_pairs"] >= 1
    md = (out / "summary.md").read_text()
    assert "| policy | success | Go SR | Stop SR | roll-through | collision | violation | timeout |" in md
    assert f"### {ENVS[1]}" in md and "Paired by seed, policy - expert" in md
    assert json.loads((out / "summary.json").read_text())["seeds"] == [11, 13]

    # Resume: delete one cell; only that one is recomputed, the others are not rewritten.
    victim = suite.cell_path(out, ENVS[1], "expert")
    mtimes = {p: p.stat().st_mtime_ns for p in cells if p != victim}
    victim.unlink()
    s2 = suite.run_suite(ENVS, POLICIES, episodes=3, seed=11, out=out, resume=True, progress=False)
    assert s2["timing"]["computed"] == [[ENVS[1], "expert"]]
    assert len(s2["timing"]["reused"]) == 3
    assert victim.exists()
    assert {p: p.stat().st_mtime_ns for p in mtimes} == mtimes
    assert _stable(s2) == _stable(s)

    # A half-written cell never counts; a cell from other settings is refused rather than mixed in.
    victim.write_text(victim.read_text()[:100])
    s3 = suite.run_suite(ENVS, POLICIES, episodes=3, seed=11, out=out, resume=True, progress=False)
    assert s3["timing"]["computed"] == [[ENVS[1], "expert"]]
    with pytest.raises(ValueError, match="computed with"):
        suite.run_suite(ENVS, POLICIES, episodes=2, seed=11, out=out, resume=True, progress=False)


def test_sigkill_then_resume_equals_uninterrupted(tmp_path: Path) -> None:
    killed, clean = tmp_path / "killed", tmp_path / "clean"
    cmd = [sys.executable, "-m", "compact_agent", "bench", "suite", "--envs", *ENVS, "--policies", *POLICIES,
           "--episodes", "6", "--seed", "3", "--no-progress", "--out"]
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy", "MPLBACKEND": "Agg"}
    proc = subprocess.Popen([*cmd, str(killed)], cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while not _cells(killed) and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, proc.stderr.read().decode() if proc.stderr else ""
    proc.stderr.close()
    done = _cells(killed)
    assert 1 <= len(done) < 4, "the kill should land mid-run"
    assert not (killed / "summary.json").exists()

    resumed = suite.run_suite(ENVS, POLICIES, episodes=6, seed=3, out=killed, resume=True, progress=False)
    assert len(resumed["timing"]["reused"]) == len(done)
    assert len(_cells(killed)) == 4
    uninterrupted = suite.run_suite(ENVS, POLICIES, episodes=6, seed=3, out=clean, progress=False)
    assert _stable(resumed) == _stable(uninterrupted)


def test_sb3_ppo_baseline_trains_saves_and_runs_in_suite(tmp_path: Path) -> None:
    from compact_agent.runners.sb3 import sb3_algorithm

    model = tmp_path / "ppo.zip"
    meta = train_baseline(ENVS[0], "ppo", timesteps=256, seed=0, out=model, n_envs=1, verbose=0)
    assert model.is_file() and sb3_algorithm(model) == "PPO"
    assert meta["timesteps"] >= 256 and meta["hyperparams"]["learning_rate"] == 5e-4
    assert json.loads(model.with_suffix(".zip.json").read_text())["algo"] == "ppo"
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temporary left behind
    policy = f"sb3:{model}"
    out = tmp_path / "suite"
    s = suite.run_suite([ENVS[0]], ["rule-memoryless", policy], episodes=2, seed=5, out=out, progress=False)
    cell = json.loads(suite.cell_path(out, ENVS[0], policy).read_text())
    assert cell["policy"] == policy and [r["seed"] for r in cell["records"]] == [5, 6]
    assert s["paired"][ENVS[0]][policy]["success_rate"]["n_pairs"] == 2


def test_sb3_baselines_bad_input() -> None:
    with pytest.raises(ValueError, match="algo 'a2c'"):
        train_baseline(ENVS[0], "a2c", 100, 0, "x.zip")
    with pytest.raises(ValueError, match="ending in .zip"):
        train_baseline(ENVS[0], "ppo", 100, 0, "model")
    with pytest.raises(ValueError, match="unknown env id"):
        train_baseline("memdrive/Nope-v0", "ppo", 100, 0, "x.zip")
    with pytest.raises(ValueError, match="tensorboard"):
        train_baseline(ENVS[0], "ppo", 100, 0, "x.zip", tensorboard_log="tb")


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--envs", "memdrive/Nope-v0", "--policies", "expert"], "unknown env id 'memdrive/Nope-v0'"),
        (["--envs", ENVS[0], "--policies", "expert", "wizard"], "unknown policy 'wizard'"),
        (["--envs", ENVS[0], "--policies", "expert", "sb3:/no/such.zip"], "does not exist"),
        (["--envs", ENVS[0], "--policies", "expert", "random", "--reference", "rule-history"], "--reference"),
        (["--envs", ENVS[0], "--policies", "expert", "expert"], "more than once"),
        (["--envs", ENVS[0], "--policies", "expert", "--episodes", "0"], "episodes=0"),
    ],
)
def test_bad_names_exit_2_before_any_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], extra: list[str], message: str
) -> None:
    out = tmp_path / "suite"
    assert main(["bench", "suite", *extra, "--out", str(out), "--no-progress"]) == 2
    assert message in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("algo, expected, steps", [("dqn", "DQN", 300), ("recurrent-ppo", "RecurrentPPO", 128)])
def test_sb3_dqn_and_recurrent_ppo_save_and_load_as_policies(tmp_path: Path, algo: str, expected: str, steps: int) -> None:
    from compact_agent.runners.rollout import make_env, resolve_policy, run_episode
    from compact_agent.runners.sb3 import sb3_algorithm

    model = tmp_path / f"{algo}.zip"
    meta = train_baseline(ENVS[1], algo, timesteps=steps, seed=1, out=model, n_envs=1, verbose=0)
    assert sb3_algorithm(model) == expected and meta["timesteps"] >= steps
    env = make_env(ENVS[1])
    try:
        infos, outcome = run_episode(env, resolve_policy(f"sb3:{model}", env), seed=4)
    finally:
        env.close()
    assert infos[0]["seed"] == 4 and (outcome["terminated"] or outcome["truncated"])
