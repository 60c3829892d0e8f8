"""Crash safety: SIGKILL at the moments the existing tests do not reach, then rerun / --resume.

Already covered elsewhere: SIGKILL of `collect` while staging episodes on a fake env with one worker
(tests/test_collect.py) and SIGKILL of `train` mid-phase then `--resume` (tests/test_train_e2e.py). Here:
`collect` on a memdrive env with two worker processes (no orphans, resume equals an uninterrupted run),
`collect` killed while it builds the Minari dataset, `eval --json --trace` killed mid-run, and a kill
injected between the filesystem steps of the checkpoint writers (`compact_agent.save`, `save_checkpoint`).
`bench suite` killed mid-run then --resume is tested by its owner (tests/test_bench_suite.py).
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import memdrive
import numpy as np
import pytest
from conftest import TINY

ENV = memdrive.ENV_IDS[1]
CHILD_ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def _children(pid: int) -> list[int]:
    """Pids whose parent is `pid` (from /proc; psutil is not a dependency)."""
    out = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid:
                out.append(int(d.name))
    return out


def _alive(pid: int) -> bool:
    try:
        state = (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


def _wait_for(cond: object, timeout: float, proc: subprocess.Popen) -> None:
    deadline = time.time() + timeout
    while time.time() < deadline:
        if cond():  # type: ignore[operator]
            return
        if proc.poll() is not None:
            raise AssertionError(f"process ended (rc {proc.returncode}) before the kill point: "
                                 f"{proc.stderr.read().decode()[-2000:] if proc.stderr else ''}")
        time.sleep(0.01)
    raise AssertionError("kill point not reached in time")


def _collect_cmd(out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "compact_agent", "collect", "--env", ENV, "--policy", "rule-history",
            "--episodes", "40", "--seed", "5", "--out", str(out), "--dataset-id", "crash-v0", "--no-progress",
            *extra]


def _assert_same_dataset(a: Path, b: Path) -> None:
    import minari

    da, db = minari.MinariDataset(a / "data"), minari.MinariDataset(b / "data")
    assert da.total_episodes == db.total_episodes == 40 and da.total_steps == db.total_steps
    for ea, eb in zip(da.iterate_episodes(), db.iterate_episodes(), strict=True):
        for k in ("ego", "objects", "grid"):
            np.testing.assert_array_equal(ea.observations[k], eb.observations[k])
        np.testing.assert_array_equal(ea.actions, eb.actions)


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from compact_agent.data.collect import collect

    return collect(ENV, "rule-history", 40, 5, tmp_path_factory.mktemp("ref"), dataset_id="crash-v0",
                   progress=False)


def test_sigkill_collect_with_two_workers_then_resume(tmp_path: Path, reference: Path) -> None:
    from compact_agent.cli import main

    out = tmp_path / "out"
    staging = out / ".staging-crash-v0"
    proc = subprocess.Popen(_collect_cmd(out, "--workers", "2"), env=CHILD_ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    _wait_for(lambda: len(list(staging.glob("episode_*.npz"))) >= 3, 120, proc)
    workers = _children(proc.pid)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    n_staged = len(list(staging.glob("episode_*.npz")))
    assert 3 <= n_staged < 40, "the run must be killed mid-way"
    # Orphaned spawn workers notice the dead parent and exit instead of running on.
    deadline = time.time() + 30
    while time.time() < deadline and any(_alive(w) for w in workers):
        time.sleep(0.1)
    assert not any(_alive(w) for w in workers), f"orphaned workers still running: {workers}"
    # Nothing under the dataset's name: `data check` refuses, a fresh run refuses to clobber the staging.
    assert not (out / "crash-v0").exists()
    assert main(["data", "check", str(out / "crash-v0")]) == 2
    r = subprocess.run(_collect_cmd(out, "--workers", "2"), env=CHILD_ENV, capture_output=True, text=True)
    assert r.returncode == 2 and "--resume" in r.stderr
    r = subprocess.run(_collect_cmd(out, "--workers", "2", "--resume"), env=CHILD_ENV, capture_output=True,
                       text=True)
    assert r.returncode == 0, r.stderr
    _assert_same_dataset(out / "crash-v0", reference)
    assert main(["data", "check", str(out / "crash-v0")]) == 0


def test_sigkilled_collect_worker_is_replaced_and_the_dataset_equals_a_clean_run(tmp_path: Path,
                                                                                reference: Path) -> None:
    out = tmp_path / "out"
    staging = out / ".staging-crash-v0"
    proc = subprocess.Popen(_collect_cmd(out, "--workers", "2"), env=CHILD_ENV, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)
    _wait_for(lambda: len(list(staging.glob("episode_*.npz"))) >= 3, 120, proc)
    workers = [p for p in _children(proc.pid) if b"spawn_main" in Path(f"/proc/{p}/cmdline").read_bytes()]
    assert workers, "no worker processes"
    os.kill(workers[0], signal.SIGKILL)  # the worker, not the command
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err.decode()[-2000:]
    _assert_same_dataset(out / "crash-v0", reference)


def test_sigkill_collect_while_building_the_dataset_then_resume(tmp_path: Path, reference: Path) -> None:
    from compact_agent.cli import main

    out = tmp_path / "out"
    proc = subprocess.Popen(_collect_cmd(out), env=CHILD_ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    _wait_for(lambda: any(out.glob(".build-*/*")), 120, proc)  # Minari is writing the dataset
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (out / "crash-v0").exists(), "a half-built dataset is visible under its final name"
    assert main(["data", "check", str(out / "crash-v0")]) == 2
    r = subprocess.run(_collect_cmd(out, "--resume"), env=CHILD_ENV, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    _assert_same_dataset(out / "crash-v0", reference)
    assert not list(out.glob(".build-*")), "the killed run's build directory was left behind"


def test_sigkill_eval_mid_run_leaves_no_results_and_rerun_completes(tmp_path: Path) -> None:
    from compact_agent.runners.evaluate import evaluate

    js, trace = tmp_path / "r.json", tmp_path / "t.jsonl"
    cmd = [sys.executable, "-m", "compact_agent.cli", "eval", "--env", ENV, "--policy", "rule-history",
           "--episodes", "60", "--seed", "3", "--expert", "none", "--json", str(js), "--trace", str(trace)]
    proc = subprocess.Popen(cmd, env=CHILD_ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    buf = b""
    os.set_blocking(proc.stderr.fileno(), False)  # type: ignore[union-attr]
    deadline = time.time() + 120
    while time.time() < deadline:  # tqdm reports episodes done on stderr
        chunk = proc.stderr.read() if proc.stderr else None  # type: ignore[union-attr]
        buf += chunk or b""
        done = [int(m) for m in __import__("re").findall(rb"\| *(\d+)/60", buf)]
        if done and max(done) >= 5:
            break
        assert proc.poll() is None, buf.decode()[-2000:]
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not js.exists() and not trace.exists(), "partial results under the final names"
    ref = evaluate(ENV, "rule-history", 60, 3, expert=None, json_path=js, trace_path=trace, progress=False)
    res = json.loads(js.read_text())
    assert res["episodes"] == 60 and len(res["records"]) == 60 and res["metrics"] == json.loads(
        json.dumps(ref["metrics"]))
    assert {json.loads(line)["episode"] for line in trace.read_text().splitlines()} == set(range(60))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r.json", "t.jsonl"]  # no temporaries left


# ------------------------------------------------------------------------------ kill injected between fs steps

_RENAMES = ("replace", "rename")  # os functions that publish a file system change; plus saving._exchange


def _sigkill_after(kill_after: int, os_functions: tuple[str, ...]) -> None:
    """In a forked child: SIGKILL this process right after the `kill_after`-th call of the named os functions
    or of compact_agent.policy.saving's atomic exchange."""
    from compact_agent.policy import saving as cp

    calls = [0]

    def killing(real: object) -> object:
        def wrapped(*a: object, **kw: object) -> object:
            out = real(*a, **kw)  # type: ignore[operator]
            calls[0] += 1
            if calls[0] == kill_after:
                os.kill(os.getpid(), signal.SIGKILL)
            return out
        return wrapped

    for name in os_functions:
        setattr(os, name, killing(getattr(os, name)))
    cp._exchange = killing(cp._exchange)  # type: ignore[assignment]


def _inject(mode: str, dest: Path, kill_after: int) -> int:
    """Save once, then save again over it in a forked child that SIGKILLs itself right after its
    `kill_after`-th rename (os.replace, os.rename or compact_agent.policy.saving's atomic exchange); return the
    negative signal number if it was killed, else its exit code (3: it finished before that rename).

    A fork, not a fresh interpreter: the same kill, without paying torch's import for every kill point.
    """
    import gymnasium as gym
    import torch

    import compact_agent as ca
    import compact_agent.train.checkpoint as ck
    from compact_agent.model.config import CompactVAConfig
    from compact_agent.policy import saving as cp

    cfg = CompactVAConfig.small("compact", **TINY)
    torch.manual_seed(0)
    actor = ca.make_actor(gym.make("memdrive/AllWayStop-v0"), "compact", cfg)

    def save() -> None:
        if mode == "policy":
            cp.save(actor, dest)
        else:
            ck.save_checkpoint(dest, "final", actor, {"phase": "final", "counters": {}},
                               np_rng=np.random.default_rng(0))

    save()  # a complete first version
    pid = os.fork()
    if pid == 0:  # child: never returns into pytest
        try:
            _sigkill_after(kill_after, _RENAMES)
            save()
        finally:
            os._exit(3)
    _, status = os.waitpid(pid, 0)
    return -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)


def _every_kill_point(mode: str, tmp_path: Path, check: object) -> list[str]:
    """Kill the re-save after each of its renames in turn; return what `check(dest)` raised per kill point."""
    problems = []
    for k in range(1, 20):
        dest = tmp_path / f"k{k}" / ("ck" if mode == "policy" else "run")
        rc = _inject(mode, dest, k)
        if rc == 3:  # the save finished before a k-th rename: every kill point was tried
            assert k > 1, "the re-save made no rename at all"
            return problems
        assert rc == -signal.SIGKILL, rc
        try:
            check(dest)  # type: ignore[operator]
        except Exception as exc:  # noqa: BLE001 -- reported with the kill point
            problems.append(f"killed after rename {k}: {type(exc).__name__}: {exc}")
    raise AssertionError("more than 19 renames in one save")


def test_policy_save_killed_after_any_rename_leaves_a_loadable_checkpoint(tmp_path: Path) -> None:
    from compact_agent.policy import saving as cp

    assert _every_kill_point("policy", tmp_path, cp.load) == []


def test_train_checkpoint_resave_killed_after_any_rename_is_resumable(tmp_path: Path) -> None:
    from compact_agent.policy import saving as cp
    from compact_agent.policy.saving import latest_checkpoint
    from compact_agent.train.checkpoint import read_metadata

    def check(out: Path) -> None:
        latest = latest_checkpoint(out)
        assert latest is not None and read_metadata(latest)["phase"] == "final"
        cp.load(latest)

    assert _every_kill_point("train", tmp_path, check) == []


# ------------------------------------------------------------------------------ kill during checkpoint rotation

_FS_MUTATIONS = ("replace", "rename", "unlink", "rmdir", "remove")


def _kill_rotation(out: Path, kill_after: int) -> int:
    """Three periodic saves with keep=2, the third in a forked child that SIGKILLs itself right after its
    `kill_after`-th file system mutation (rename, unlink, rmdir, atomic exchange): before, during and after
    the rename of the pruned checkpoint and its delete. Return -SIGKILL, or 3 when the save finished first.
    """
    from test_train_checkpoint import _save_plain, _setup

    import compact_agent.train.checkpoint as ck

    actor, _, opt = _setup()
    for step in range(2):
        ck.save_checkpoint(out, f"bc-{step:07d}", actor, {"step": step}, optimizers={"main": opt}, keep=2,
                           save_actor=_save_plain)
    pid = os.fork()
    if pid == 0:
        try:
            _sigkill_after(kill_after, _FS_MUTATIONS)
            ck.save_checkpoint(out, "bc-0000002", actor, {"step": 2}, optimizers={"main": opt}, keep=2,
                               save_actor=_save_plain)
        finally:
            os._exit(3)
    _, status = os.waitpid(pid, 0)
    return -os.WTERMSIG(status) if os.WIFSIGNALED(status) else os.WEXITSTATUS(status)


def test_rotation_killed_at_every_fs_step_leaves_only_complete_checkpoints(tmp_path: Path) -> None:
    from test_train_checkpoint import _save_plain, _setup

    from compact_agent.train.checkpoint import list_checkpoints, read_metadata, save_checkpoint

    tried = 0
    for k in range(1, 60):
        out = tmp_path / f"k{k}"
        rc = _kill_rotation(out, k)
        if rc == 3:
            break
        assert rc == -signal.SIGKILL, rc
        tried += 1
        root = out / "checkpoints"
        # No visible name without its files: every non-hidden entry is a complete checkpoint.
        visible = sorted(p.name for p in root.iterdir() if not p.name.startswith("."))
        assert visible == [p.name for p in list_checkpoints(out)], (k, visible)
        # The next save rotates without tripping over what the kill left, and cleans the leftovers.
        actor, _, _ = _setup()
        save_checkpoint(out, "bc-0000003", actor, {"step": 3}, keep=2, save_actor=_save_plain)
        names = [p.name for p in list_checkpoints(out)]
        assert names[-1] == "bc-0000003" and len(names) == 2, (k, names)
        assert not [p.name for p in root.iterdir() if p.name.startswith(".")], k
        assert read_metadata(out / "latest")["step"] == 3
    assert tried >= 8, f"only {tried} kill points: the save made fewer file system steps than expected"


# ------------------------------------------------------------------------------ random SIGKILL of training

@pytest.mark.slow
def test_training_killed_at_random_points_resumes_to_the_uninterrupted_result(tmp_path: Path) -> None:
    """20 trials: `compact-agent train` (BC, a DAgger round, PPO) SIGKILLed after a random delay, resumed
    to the end; every checkpoint loads and BC+DAgger ends with the weights of an uninterrupted run."""
    import random

    import torch
    import yaml
    from safetensors.torch import load_file
    from test_train_e2e import _check_all_checkpoints_load, _spawn, tiny_recipe

    from compact_agent.data.collect import collect
    from compact_agent.data.ids import default_dataset_id
    from compact_agent.train.pipeline import train
    from compact_agent.train.recipe import load_recipe

    env_id = "memdrive/OccludedCrossing-v0"
    root = tmp_path / "data"
    collect(env_id, "expert", 2, 0, root, workers=1, dataset_id=default_dataset_id(env_id, "expert"), progress=False)
    rec = tiny_recipe(root, bc={"steps": 8}, ppo={"frames": 48}, eval={"episodes": 0},
                      dagger={"rounds": 1, "episodes": 1, "steps": 4, "beta": 0.0})
    recipe_file = tmp_path / "tiny.yaml"
    recipe_file.write_text(yaml.safe_dump(rec))
    ref = tmp_path / "ref"
    train(load_recipe(recipe_file), ref, progress=False)
    ref_bc = load_file(str(ref / "checkpoints" / "bc" / "model.safetensors"))
    rng = random.Random(0)
    outcomes = []
    for trial in range(20):
        out = tmp_path / f"t{trial}"
        proc = _spawn(recipe_file, out, resume=False)
        delay = rng.uniform(3.0, 14.0)
        try:
            proc.wait(timeout=delay)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
        phase = os.readlink(out / "latest").split("/")[-1] if (out / "latest").is_symlink() else "none"
        summary = train(load_recipe(recipe_file), out, resume=True, progress=False)
        assert summary["counters"]["bc_step"] == 8 and summary["counters"]["ppo_frames"] == 48, trial
        _check_all_checkpoints_load(out)
        got = load_file(str(out / "checkpoints" / "bc" / "model.safetensors"))
        same = all(torch.equal(got[k], ref_bc[k]) for k in ref_bc)
        outcomes.append((trial, round(delay, 1), phase, proc.returncode, same))
    killed = [o for o in outcomes if o[3] == -signal.SIGKILL]
    print("trial, delay s, latest checkpoint at the kill, rc, BC+DAgger weights equal the reference:", outcomes)
    assert len(killed) >= 10, outcomes
    assert all(o[4] for o in outcomes), [o for o in outcomes if not o[4]]
