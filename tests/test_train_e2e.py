"""A tiny recipe end to end (BC, DAgger, PPO, eval), SIGKILL + --resume, and eval of the result by the CLI."""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import torch
import yaml
from conftest import TINY
from safetensors.torch import load_file

import compact_agent
from compact_agent.cli import main as cli_main
from compact_agent.policy.saving import latest_checkpoint
from compact_agent.train.checkpoint import (
    list_checkpoints,
    load_training_state,
    read_metadata,
)
from compact_agent.train.logging import read_metrics
from compact_agent.train.pipeline import train
from compact_agent.train.recipe import load_recipe, parse_recipe

ENV = "memdrive/OccludedCrossing-v0"
ROOT = Path(__file__).resolve().parents[1]
# The model tests' CPU-sized configuration (8 frames of history).
TINY_MODEL = {**TINY, "levels": [list(x) for x in TINY["levels"]]}


def tiny_recipe(root: Path, **sections: dict) -> dict:
    """A recipe that runs in seconds: 2 expert episodes, a few BC steps, 2 PPO iterations of 16 frames."""
    r = {
        "name": "tiny",
        "env": ENV,
        "variant": "compact",
        "model": TINY_MODEL,
        "dataset": {"root": str(root), "episodes": 2, "seed": 0, "workers": 1},
        "bc": {"steps": 4, "batch": 2, "T": 8, "warmup": 1, "log_every": 1, "eval_every": 0,
               "eval_episodes": 0},
        "dagger": {"rounds": 0},
        "ppo": {"frames": 32, "frames_per_batch": 16, "epochs": 1, "minibatch": 8, "slice_len": 8,
                "critic_warmup_iters": 1, "kl_to_bc": 0.1},
        "eval": {"episodes": 1, "seed": 100_000, "workers": 1, "baselines": ["rule-memoryless"]},
        "checkpoint_every": 2,
        "keep_checkpoints": 2,
        "threads": 1,
    }
    for key, value in sections.items():
        if isinstance(value, dict):
            r[key] = {**r.get(key, {}), **value}
        else:
            r[key] = value
    return r


@pytest.fixture(scope="module")
def data_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One tiny expert dataset shared by the tests of this file (collected through the first run)."""
    from compact_agent.data.collect import collect
    from compact_agent.data.ids import default_dataset_id

    root = tmp_path_factory.mktemp("data")
    collect(ENV, "expert", 2, 0, root, workers=1, dataset_id=default_dataset_id(ENV, "expert"), progress=False)
    return root


def _weights(ckpt: Path) -> dict[str, torch.Tensor]:
    return load_file(str(ckpt / "model.safetensors"))


def _check_all_checkpoints_load(out: Path) -> None:
    ckpts = list_checkpoints(out)
    assert ckpts
    for ckpt in ckpts:
        actor = compact_agent.load(ckpt)  # the model's own loader accepts every checkpoint directory
        assert sum(p.numel() for p in actor.parameters()) > 0
        meta = load_training_state(ckpt, restore_rng=False)
        assert meta["recipe"]["name"] == "tiny" and "counters" in meta and "git_commit" in meta


def test_tiny_recipe_bc_dagger_ppo_end_to_end(tmp_path: Path, data_root: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    import compact_agent.runners.evaluate as evaluate_mod

    recipe = parse_recipe(tiny_recipe(data_root, dagger={"rounds": 1, "episodes": 1, "steps": 2, "seed": 50_000}))
    out = tmp_path / "run"
    calls: list[bool] = []  # per final evaluation: did it run the expert itself?
    real = evaluate_mod.evaluate

    def spy(*args: Any, **kwargs: Any) -> dict[str, Any]:
        if kwargs.get("json_path"):
            calls.append(kwargs.get("expert_records") is None)
        return real(*args, **kwargs)

    monkeypatch.setattr(evaluate_mod, "evaluate", spy)
    summary = train(recipe, out, progress=False)
    assert calls == [True, False, False]  # the expert's reference episodes run once, for the first policy
    c = summary["counters"]
    assert (c["bc_step"], c["dagger_round"], c["ppo_iter"], c["ppo_frames"]) == (4, 1, 2, 32)
    phases = {r["phase"] for r in read_metrics(out)}
    assert {"bc", "dagger", "ppo", "eval"} <= phases
    # Each pipeline phase's wall and CPU time, in the summary and in metrics.jsonl.
    assert set(summary["phases"]) == {"collect", "bc", "dagger", "ppo", "eval"}
    assert all(t["wall_s"] >= 0 and t["cpu_s"] >= 0 for t in summary["phases"].values())
    assert summary["phases"]["bc"]["cpu_s"] > 0
    assert {r["of"] for r in read_metrics(out, "timing")} == set(summary["phases"])
    bc_rec = read_metrics(out, "bc")[0]
    for key in ("traj", "kl", "commit", "accel_acc", "codebook_active_fraction", "lr"):
        assert key in bc_rec
    dagger_rows = [r for r in read_metrics(out, "dagger") if "rows" in r and "expert_executed_frac" in r]
    assert dagger_rows and dagger_rows[0]["rows"] > 0
    assert (out / "dagger" / "round_0.npz").is_file()
    ev = json.loads((out / "eval.json").read_text())
    assert set(ev[ENV]) == {"final", "bc", "rule-memoryless", "paired"}
    assert 0.0 <= ev[ENV]["final"]["metrics"]["success_rate"] <= 1.0
    paired = ev[ENV]["paired"]
    assert set(paired) == {"final - bc", "final - rule-memoryless", "bc - rule-memoryless"}
    row = paired["final - bc"]["success_rate"]
    assert row["n_pairs"] == 1 and row["diff"] == pytest.approx(row["a"] - row["b"])
    saved = json.loads((out / "eval" / ENV.replace("/", "_") / "bc.json").read_text())
    assert len(saved["records"]) == 1  # every episode's record is kept for later comparisons
    first = json.loads((out / "eval" / ENV.replace("/", "_") / "final.json").read_text())
    assert saved["expert_records"] == first["expert_records"] and first["expert_records"]
    # After the warm-up iteration the actor itself moves too (PPO updates reach the shared trunk).
    before, after = _weights(out / "checkpoints" / "bc"), _weights(out / "checkpoints" / "final")
    assert any(not torch.equal(before[k], after[k]) for k in before if not k.startswith("backbone.value_head."))
    names = [p.name for p in list_checkpoints(out)]
    assert "bc" in names and "final" in names
    _check_all_checkpoints_load(out)
    assert latest_checkpoint(out).name == "final"
    assert read_metadata(out / "checkpoints" / "final")["phase"] == "done"


def test_critic_warmup_moves_only_the_value_head(tmp_path: Path, data_root: Path) -> None:
    # Episodes cut at 6 steps: the batch holds truncations, which GAE's shifted mode must budget for.
    recipe = parse_recipe(tiny_recipe(data_root, ppo={"frames": 16, "max_episode_steps": 6}, eval={"episodes": 0}))
    out = tmp_path / "run"
    train(recipe, out, progress=False)
    before, after = _weights(out / "checkpoints" / "bc"), _weights(out / "checkpoints" / "final")
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    assert changed and all(k.startswith("backbone.value_head.") for k in changed), changed
    ppo = [r for r in read_metrics(out, "ppo") if "frames" in r]
    assert ppo[0]["episodes"] >= 2  # the truncations happened


def test_ppo_with_parallel_env_copies(tmp_path: Path, data_root: Path) -> None:
    """`ppo.envs: 2`: two env copies (in this process, and in worker processes), one row each; episodes cut
    at 6 steps end in both rows and GAE budgets their truncations. Bad `ppo.envs` values are refused by name."""
    rec = tiny_recipe(data_root, ppo={"frames": 32, "frames_per_batch": 32, "slice_len": 8, "envs": 2,
                                      "max_episode_steps": 6}, eval={"episodes": 0})
    for workers in (False, True):
        rec["ppo"]["env_workers"] = workers
        out = tmp_path / f"run-{workers}"
        summary = train(parse_recipe(rec), out, progress=False)
        assert summary["counters"]["ppo_frames"] == 32 and summary["counters"]["ppo_iter"] == 1
        row = [r for r in read_metrics(out, "ppo") if "frames" in r][0]
        assert row["episodes"] >= 4 and math.isfinite(row["loss_critic"])
    with pytest.raises(ValueError, match="ppo.envs: expected"):
        parse_recipe(tiny_recipe(data_root, ppo={"envs": 0}))
    with pytest.raises(ValueError, match="ppo.envs: 2 env copies need ppo.backend 'local'"):
        parse_recipe(tiny_recipe(data_root, ppo={"envs": 2, "backend": "ray", "frames_per_batch": 32}))
    with pytest.raises(ValueError, match="ppo.envs: each of the 4 env copies"):
        parse_recipe(tiny_recipe(data_root, ppo={"envs": 4}))


def _spawn(recipe_file: Path, out: Path, resume: bool) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "compact_agent", "train", str(recipe_file), "--out", str(out), "--no-progress"]
    if resume:
        cmd.append("--resume")
    env = {**os.environ, "SDL_VIDEODRIVER": "dummy", "MPLBACKEND": "Agg"}
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _kill_when(proc: subprocess.Popen, out: Path, names: tuple[str, ...], timeout: float = 150.0) -> str:
    """SIGKILL `proc` as soon as `out/latest` points at one of the checkpoints `names`."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise AssertionError(f"the run ended before a checkpoint in {names}: {proc.stderr.read().decode()}")
        link = out / "latest"
        if link.is_symlink() and os.readlink(link).split("/")[-1] in names:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            return os.readlink(link)
        time.sleep(0.05)
    proc.kill()
    raise AssertionError(f"no checkpoint in {names} within {timeout} s")


def test_ppo_runs_its_policy_at_ppo_temperature(tmp_path: Path, data_root: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """`ppo.temperature`: every actor forward of the PPO phase (collection, loss, the BC reference of the KL)
    runs at it, and the run's actor is back at 1 when the phase ends."""
    from compact_agent.policy.actor import CompactVAModule, get_module
    from compact_agent.train import ppo

    seen: list[float] = []
    real_forward, real_phase = CompactVAModule.forward, ppo.train_ppo
    after: list[float] = []

    def forward(self: CompactVAModule, td: Any) -> Any:
        if self.role == "actor":
            seen.append(self.temperature)
        return real_forward(self, td)

    def phase(run: Any) -> None:
        real_phase(run)
        after.append(get_module(run.actor).temperature)

    monkeypatch.setattr(CompactVAModule, "forward", forward)
    monkeypatch.setattr(ppo, "train_ppo", phase)
    rec = tiny_recipe(data_root, ppo={"frames": 16, "critic_warmup_iters": 0, "temperature": 0.5},
                      eval={"episodes": 0})
    summary = train(parse_recipe(rec), tmp_path / "run", progress=False)
    assert summary["counters"]["ppo_iter"] == 1
    assert len(seen) > 16 and set(seen) == {0.5}  # 16 collection steps, then the loss and KL passes
    assert after == [1.0]


def test_sigkill_mid_phase_then_resume(tmp_path: Path, data_root: Path) -> None:
    rec = tiny_recipe(data_root, bc={"steps": 8}, ppo={"frames": 48}, eval={"episodes": 0})
    recipe_file = tmp_path / "tiny.yaml"
    recipe_file.write_text(yaml.safe_dump(rec))
    out = tmp_path / "run"
    # Killed inside BC (after its first periodic checkpoint), then inside PPO (after its first iteration).
    _kill_when(_spawn(recipe_file, out, resume=False), out, ("bc-0000002", "bc-0000004", "bc-0000006"))
    assert read_metadata(latest_checkpoint(out))["counters"]["bc_step"] < 8
    _check_all_checkpoints_load(out)
    _kill_when(_spawn(recipe_file, out, resume=True), out, ("ppo-000001", "ppo-000002"))
    assert 0 < read_metadata(latest_checkpoint(out))["counters"]["ppo_iter"] < 3
    _check_all_checkpoints_load(out)
    summary = train(load_recipe(recipe_file), out, resume=True, progress=False)
    assert summary["counters"]["bc_step"] == 8 and summary["counters"]["ppo_frames"] == 48
    _check_all_checkpoints_load(out)
    # BC resumed exactly: same weights as an uninterrupted run of the same recipe (optimizer, RNG, counters).
    ref = tmp_path / "ref"
    train(parse_recipe({**rec, "ppo": {**rec["ppo"], "frames": 0}}), ref, progress=False)
    a, b = _weights(out / "checkpoints" / "bc"), _weights(ref / "checkpoints" / "bc")
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_resume_refuses_a_changed_recipe_and_fresh_run_refuses_old_out(tmp_path: Path, data_root: Path) -> None:
    rec = tiny_recipe(data_root, bc={"steps": 2}, ppo={"frames": 0}, eval={"episodes": 0})
    out = tmp_path / "run"
    train(parse_recipe(rec), out, progress=False)
    with pytest.raises(ValueError, match="--resume"):
        train(parse_recipe(rec), out, progress=False)
    with pytest.raises(ValueError, match="bc.lr"):
        train(parse_recipe({**rec, "bc": {**rec["bc"], "lr": 1e-2}}), out, resume=True, progress=False)
    # The evaluation's envs in lockstep and processes are not part of what the run computes.
    train(parse_recipe({**rec, "eval": {**rec["eval"], "batch": 4, "workers": 2}}), out, resume=True, progress=False)


def test_cli_eval_on_the_trained_checkpoint(tmp_path: Path, data_root: Path) -> None:
    rec = tiny_recipe(data_root, bc={"steps": 2}, ppo={"frames": 0}, eval={"episodes": 0})
    recipe_file = tmp_path / "tiny.yaml"
    recipe_file.write_text(yaml.safe_dump(rec))
    out = tmp_path / "run"
    assert cli_main(["train", str(recipe_file), "--out", str(out), "--no-progress",
                     "--json", str(tmp_path / "summary.json")]) == 0
    assert json.loads((tmp_path / "summary.json").read_text())["counters"]["bc_step"] == 2
    res = tmp_path / "eval.json"
    assert cli_main(["eval", "--env", ENV, "--policy", f"checkpoint:{out / 'checkpoints' / 'final'}",
                     "--episodes", "1", "--seed", "2000", "--json", str(res)]) == 0
    assert json.loads(res.read_text())["episodes"] == 1
    assert cli_main(["train", str(recipe_file), "--out", str(tmp_path / "x"), "--set", "bc.nope=1"]) == 2


class _Logger:
    """Records what `ensure_datasets` logs."""

    def __init__(self) -> None:
        self.records: list[tuple[str, dict]] = []

    def log(self, phase: str, step: int, values: dict) -> None:
        """Keep the record."""
        self.records.append((phase, dict(values)))


def test_datasets_live_under_nested_minari_ids(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A run stores each dataset at <root>/<dataset id>, the id now nested: memdrive/occluded-crossing/expert-v0."""
    import minari
    from minari.namespace import list_local_namespaces

    from compact_agent.train.pipeline import dataset_path, ensure_datasets
    from compact_agent.train.run import Run

    root = tmp_path / "root"
    recipe = parse_recipe(tiny_recipe(root))
    path = dataset_path(recipe, tmp_path / "run", ENV)
    assert path == root / "memdrive" / "occluded-crossing" / "expert-v0"
    logger = _Logger()
    run = Run(recipe=recipe, out=tmp_path / "run", logger=logger, np_rng=None, state=None, progress=False)
    assert ensure_datasets(run) == {ENV: str(path)}
    assert [phase for phase, _ in logger.records] == ["collect"]
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    assert minari.load_dataset("memdrive/occluded-crossing/expert-v0").total_episodes == 2
    assert list(minari.list_local_datasets()) == ["memdrive/occluded-crossing/expert-v0"]
    assert list_local_namespaces() == ["memdrive", "memdrive/occluded-crossing"]
    assert not [p for p in root.iterdir() if p.name.startswith(".")]  # no staging left over
    ensure_datasets(run)  # present: not collected again
    assert len(logger.records) == 1
    # Without dataset.root the run's own <out>/data is the root.
    bare = parse_recipe({k: v for k, v in tiny_recipe(root).items() if k != "dataset"})
    assert dataset_path(bare, tmp_path / "run", ENV) == tmp_path / "run" / "data" / "memdrive/occluded-crossing/expert-v0"


def test_ppo_model_selection_on_validation_seeds(tmp_path: Path, data_root: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """ppo-best is the best of BC and each validated PPO iteration on seeds disjoint from the test seeds;
    the evaluation reports it beside the last iterate, running each distinct set of weights once."""
    import compact_agent.runners.evaluate as evaluate_mod
    from compact_agent.io import sha256_file

    rec = tiny_recipe(data_root, bc={"steps": 2}, ppo={"frames": 32, "val_episodes": 2, "val_seed": 200_000},
                      eval={"episodes": 1, "seed": 100_000, "baselines": []})
    out = tmp_path / "run"
    final_evals: list[str] = []
    real = evaluate_mod.evaluate

    def spy(env_id: str, policy: Any, *args: Any, **kwargs: Any) -> dict[str, Any]:
        if kwargs.get("json_path"):
            final_evals.append(policy)
        return real(env_id, policy, *args, **kwargs)

    monkeypatch.setattr(evaluate_mod, "evaluate", spy)
    summary = train(parse_recipe(rec), out, progress=False)
    digests = {sha256_file(out / "checkpoints" / c / "model.safetensors") for c in ("final", "bc", "ppo-best")}
    assert len(final_evals) == len(digests)
    vals = read_metrics(out, "ppo_val")
    assert [r["iter"] for r in vals] == [0, 1, 2]  # BC first, then every iteration
    best = max(vals, key=lambda r: (r["val_success"], -r["iter"]))
    assert all(r["val_score"] == r["val_success"] for r in vals)  # the default metric is success
    assert summary["metrics"]["ppo_best"] == {"iter": best["iter"], "val_success": best["val_success"],
                                              "val_score": best["val_success"]}
    assert (out / "checkpoints" / "ppo-best" / "model.safetensors").is_file()
    ev = json.loads((out / "eval.json").read_text())[ENV]
    assert {"final", "bc", "ppo_best"} <= set(ev) and "ppo_best - bc" in ev["paired"]
    # ppo-best holds the weights of BC (iteration 0) or of the last iterate (2): its evaluation is theirs.
    saved = {k: json.loads((out / "eval" / ENV.replace("/", "_") / f"{k}.json").read_text())
             for k in ("bc", "final", "ppo_best")}
    twin = {0: "bc", 2: "final"}.get(best["iter"])
    if twin is not None:
        assert saved["ppo_best"]["records"] == saved[twin]["records"]
        assert saved["ppo_best"]["policy"].endswith("ppo-best") and saved[twin]["policy"].endswith(twin.replace("_", "-"))
    with pytest.raises(ValueError, match="overlap the evaluation seeds"):
        parse_recipe({**rec, "ppo": {**rec["ppo"], "val_seed": 100_000}})
    with pytest.raises(ValueError, match=r"ppo.val_metric: expected one of \['success', 'go_sr', 'success_go'\], got 'go'"):
        parse_recipe({**rec, "ppo": {**rec["ppo"], "val_metric": "go"}})
    ul = {**rec, "env": ["memdrive/UnprotectedLeft-v1"], "ppo": {**rec["ppo"], "val_metric": "success_go"}}
    with pytest.raises(ValueError, match="UnprotectedLeft-v1 has no stop line, so Go SR is undefined"):
        parse_recipe(ul)
    assert parse_recipe({**ul, "ppo": {**ul["ppo"], "val_metric": "success"}}).ppo.val_metric == "success"


def test_ppo_model_selection_by_success_and_go_sr(tmp_path: Path, data_root: Path) -> None:
    """val_metric success_go scores each candidate by the mean of validation success and Go SR and keeps the
    best by that score (a late departure counts as half a failure)."""
    rec = tiny_recipe(data_root, bc={"steps": 2}, ppo={"frames": 32, "val_episodes": 3, "val_seed": 200_000,
                                                       "val_metric": "success_go"},
                      eval={"episodes": 1, "seed": 100_000, "baselines": []})
    out = tmp_path / "run"
    summary = train(parse_recipe(rec), out, progress=False)
    vals = read_metrics(out, "ppo_val")
    assert [r["iter"] for r in vals] == [0, 1, 2]
    for r in vals:
        assert r["val_go_sr"] is not None and 0.0 <= r["val_go_sr"] <= 1.0
        assert r["val_score"] == pytest.approx(0.5 * (r["val_success"] + r["val_go_sr"]))
    best = max(vals, key=lambda r: (r["val_score"], -r["iter"]))
    assert summary["metrics"]["ppo_best"] == {"iter": best["iter"], "val_success": best["val_success"],
                                              "val_score": best["val_score"]}


def test_ppo_from_init_weights_needs_no_dataset(tmp_path: Path) -> None:
    """init=checkpoint:PATH with bc.steps 0 and no DAgger: PPO starts from those weights, no data collected;
    a checkpoint of another model is refused before the run directory is written."""
    from compact_agent.policy.saving import save
    from compact_agent.train.pipeline import build_actor

    base = parse_recipe(tiny_recipe(tmp_path / "no-data", eval={"episodes": 0}))
    torch.manual_seed(123)  # weights unlike the run's own seeded init
    src = save(build_actor(base), tmp_path / "init")
    rec = tiny_recipe(tmp_path / "no-data", init=f"checkpoint:{src}", bc={"steps": 0}, eval={"episodes": 0})
    out = tmp_path / "run"
    summary = train(parse_recipe(rec), out, progress=False)
    assert not (tmp_path / "no-data").exists()  # nothing was collected
    assert summary["counters"]["bc_step"] == 0 and summary["counters"]["ppo_frames"] == 32
    start, final = _weights(out / "checkpoints" / "bc"), _weights(out / "checkpoints" / "final")
    assert all(torch.equal(v, start[k]) for k, v in _weights(src).items())  # BC alone == the init weights
    assert any(not torch.equal(v, start[k]) for k, v in final.items())  # and PPO moved them

    other = tiny_recipe(tmp_path / "no-data", init=f"checkpoint:{src}", bc={"steps": 0},
                        model={**TINY_MODEL, "d_model": 16})
    with pytest.raises(ValueError, match="d_model: recipe 16 vs init 32"):
        train(parse_recipe(other), tmp_path / "refused", progress=False)
    assert not (tmp_path / "refused").exists()
    for bad in ("checkpoint:", "weights.pt", "pretrained"):
        with pytest.raises(ValueError, match="init: expected 'pretrained:NAME' or 'checkpoint:PATH'"):
            parse_recipe({**rec, "init": bad})
    with pytest.raises(ValueError, match="unknown pretrained policy 'nope'"):
        train(parse_recipe({**rec, "init": "pretrained:nope"}), tmp_path / "nope", progress=False)


def test_batched_final_evaluation_equals_one_env(tmp_path: Path, data_root: Path) -> None:
    """eval.batch steps the checkpoints' evaluation envs in lockstep; the per-seed results are the same."""
    runs = {}
    for batch in (1, 3):
        rec = tiny_recipe(data_root, bc={"steps": 2}, ppo={"frames": 0},
                          eval={"episodes": 3, "batch": batch, "baselines": []})
        train(parse_recipe(rec), tmp_path / f"b{batch}", progress=False)
        ev = json.loads((tmp_path / f"b{batch}" / "eval" / ENV.replace("/", "_") / "final.json").read_text())
        runs[batch] = [(e["seed"], e["success"], e["steps"], e["return"]) for e in ev["records"]]
    assert runs[1] == runs[3]
    with pytest.raises(ValueError, match="eval.batch"):
        parse_recipe(tiny_recipe(data_root, eval={"batch": 0}))
