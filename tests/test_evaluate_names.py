"""Policy names as users of gymnasium, torchrl and SB3 write them: run directories, non-memdrive envs,
the progress bar's count (regressions of the ecosystem report)."""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import memdrive
import numpy as np
import pytest
import torch
from conftest import TINY

from compact_agent.cli import main as cli_main
from compact_agent.runners import evaluate as ev

ENV = memdrive.ENV_IDS[1]


def test_checkpoint_of_a_run_directory_resolves_to_its_latest(tmp_path: Path) -> None:
    import compact_agent as ca
    from compact_agent.train.checkpoint import save_checkpoint

    env = gym.make(ENV)
    torch.manual_seed(0)
    cfg = ca.CompactVAConfig.small("compact", **TINY)
    actor = ca.make_actor(env, config=cfg)
    run = tmp_path / "run"
    save_checkpoint(run, "bc-0000001", actor, {"phase": "bc"}, np_rng=np.random.default_rng(0))
    a = ev.evaluate(ENV, f"checkpoint:{run}", episodes=1, seed=3, expert=None, progress=False)
    b = ev.evaluate(ENV, f"checkpoint:{run / 'checkpoints' / 'bc-0000001'}", episodes=1, seed=3, expert=None,
                    progress=False)
    assert a["records"] == b["records"]


def test_privileged_policy_on_a_non_memdrive_env_is_a_one_line_error(capsys: pytest.CaptureFixture) -> None:
    with pytest.raises(ValueError, match="not a memdrive scenario"):
        ev.resolve_policy("expert", gym.make("CartPole-v1"))
    assert cli_main(["eval", "--env", "CartPole-v1", "--policy", "expert", "--episodes", "1"]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and "memdrive" in err


def test_progress_bar_counts_the_policy_episodes(capsys: pytest.CaptureFixture) -> None:
    ev.evaluate(ENV, "rule-memoryless", episodes=3, seed=0, progress=True)  # + the expert on the same seeds
    err = capsys.readouterr().err
    assert "3/3" in err and "/6" not in err and "expert reference" in err


def test_batched_evaluation_equals_the_one_env_path_per_seed(tmp_path: Path) -> None:
    import compact_agent as ca

    torch.manual_seed(1)
    cfg = ca.CompactVAConfig.small("compact", **TINY)
    path = ca.save(ca.make_actor(gym.make(ENV), config=cfg), tmp_path / "ck")
    one = ev.evaluate(ENV, f"checkpoint:{path}", episodes=6, seed=40, expert=None, progress=False)
    many = ev.evaluate(ENV, f"checkpoint:{path}", episodes=6, seed=40, expert=None, progress=False, batch=4)
    strip = [{k: v for k, v in r.items()} for r in one["records"]]
    assert many["records"] == strip and many["metrics"] == one["metrics"]
    assert len({r["steps"] for r in one["records"]}) > 1  # episodes of different lengths: slots refill
    with pytest.raises(ValueError, match="checkpoint:PATH"):
        ev.evaluate(ENV, "rule-history", episodes=1, seed=0, batch=2, progress=False)


def test_device_cpu_works_and_cuda_without_cuda_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    import compact_agent as ca

    torch.manual_seed(1)
    cfg = ca.CompactVAConfig.small("compact", **TINY)
    path = ca.save(ca.make_actor(gym.make(ENV), config=cfg), tmp_path / "ck")
    for device in ("cpu", "auto"):
        assert cli_main(["eval", "--env", ENV, "--policy", f"checkpoint:{path}", "--episodes", "1",
                         "--expert", "none", "--device", device, "--batch", "2"]) == 0
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA: the missing-CUDA error cannot be provoked")
    for cmd in (["eval", "--env", ENV, "--policy", f"checkpoint:{path}", "--episodes", "1", "--device", "cuda"],
                ["train", "quickstart", "--out", str(tmp_path / "run"), "--device", "cuda"]):
        capsys.readouterr()
        assert cli_main(cmd) == 2
        err = capsys.readouterr().err.strip()
        assert "CUDA is not available" in err and len(err.splitlines()) == 1 and "Traceback" not in err
    assert not (tmp_path / "run").exists()  # refused before any work
