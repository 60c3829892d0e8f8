"""The product surface: --version, the pretrained model card, train-sb3, unverified checkpoints and `checkpoint
seal`, and `compact-agent render` (512 px annotated frames, two policies side by side)."""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import gymnasium as gym
import memdrive
import numpy as np
import pytest

import compact_agent as ca
from compact_agent.cli import main as cli_main
from compact_agent.io import ALLOW_UNVERIFIED_ENV
from compact_agent.pretrained import index

NAME = "oc-compact-s0"


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        cli_main(["--version"])
    assert exc.value.code == 0 and capsys.readouterr().out.strip() == f"compact-agent {ca.__version__}"


def test_pretrained_prints_a_short_model_card(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    rec = index()[NAME]
    assert cli_main(["pretrained", NAME]) == 0
    card = capsys.readouterr().out
    assert len(card.splitlines()) < 30
    won, n = rec["results"]["counts"]["success_rate"]
    for text in ("OccludedCrossing", rec["variant"], rec["recipe"]["name"], rec["commit"], f"{won}/{n}",
                 "MB on disk", "parameters", f"compact-agent train {NAME}.yaml"):
        assert text in card, text
    assert cli_main(["pretrained", NAME, "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == rec  # the whole record
    assert cli_main(["pretrained", NAME, "--recipe"]) == 0
    (tmp_path / "r.yaml").write_text(capsys.readouterr().out)
    from compact_agent.train.recipe import load_recipe, upgrade_recipe

    loaded = load_recipe(tmp_path / "r.yaml", []).to_dict()
    # What the card's command trains: every recorded value, in today's schema (keys added since then take
    # their defaults; the loss settings recorded under bc: are model: fields now).
    assert all(loaded[k] == v if not isinstance(v, dict) else {**loaded[k], **v} == loaded[k]
               for k, v in upgrade_recipe(rec["recipe"]).items())
    assert loaded["model"]["lambda_kl"] == rec["recipe"]["bc"]["lambda_kl"]
    assert cli_main(["pretrained", "--json"]) == 2


def test_train_sb3_subcommand(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["train-sb3", "--env", "memdrive/Nope-v0", "--algo", "ppo", "--timesteps", "8",
                     "--out", str(tmp_path / "m.zip")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    out = tmp_path / "ppo.zip"
    assert cli_main(["train-sb3", "--env", "memdrive/AllWayStop-v0", "--algo", "ppo", "--timesteps", "64",
                     "--n-envs", "1", "--quiet", "--out", str(out)]) == 0
    assert out.is_file() and json.loads(capsys.readouterr().out)["algo"] == "ppo"


# ------------------------------------------------------------------------------ unverified checkpoints


@pytest.fixture()
def no_allow_env() -> Any:
    os.environ.pop(ALLOW_UNVERIFIED_ENV, None)
    yield
    os.environ.pop(ALLOW_UNVERIFIED_ENV, None)  # `--allow-unverified` sets it for the process


@pytest.fixture()
def unsealed(tmp_path: Path) -> Path:
    src = Path(str(ca.pretrained.pretrained_dir(NAME)))  # type: ignore[attr-defined]
    ck = tmp_path / "copy"
    shutil.copytree(src, ck)
    (ck / "checksums.json").unlink()
    return ck


def _flip(f: Path) -> None:
    raw = bytearray(f.read_bytes())
    raw[len(raw) // 2] ^= 0xFF  # inside the tensor data: the header still parses
    f.write_bytes(bytes(raw))


def test_checkpoint_without_checksums_is_refused_unless_allowed(unsealed: Path, no_allow_env: Any,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(ValueError, match="no checksums.json.*checkpoint seal") as err:
        ca.load(unsealed)
    assert "\n" not in str(err.value)
    ca.load(unsealed, allow_unverified=True)
    env = "memdrive/OccludedCrossing-v0"
    cmd = ["eval", "--env", env, "--policy", f"checkpoint:{unsealed}", "--episodes", "1", "--no-progress"]
    assert cli_main(cmd) == 2
    assert "no checksums.json" in capsys.readouterr().err
    assert cli_main([*cmd, "--allow-unverified"]) == 0


def test_flipped_byte_without_checksums_is_refused(unsealed: Path, no_allow_env: Any) -> None:
    _flip(unsealed / "model.safetensors")
    with pytest.raises(ValueError, match="no checksums.json"):
        ca.load_policy(f"checkpoint:{unsealed}", gym.make("memdrive/OccludedCrossing-v0"))


def test_seal_then_a_flipped_byte_is_always_refused(unsealed: Path, no_allow_env: Any,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    assert cli_main(["checkpoint", "seal", str(unsealed)]) == 0
    assert "OK" in capsys.readouterr().out
    ca.load(unsealed)  # sealed: loads without the flag
    _flip(unsealed / "model.safetensors")
    for kw in ({}, {"allow_unverified": True}):
        with pytest.raises(ValueError, match=r"model\.safetensors: sha256 .* does not match"):
            ca.load(unsealed, **kw)
    assert cli_main(["checkpoint", "seal", str(unsealed)]) == 1  # never re-sealed over a corrupted file
    assert "does not match" in capsys.readouterr().err
    assert cli_main(["checkpoint", "seal", str(unsealed / "nope")]) == 2


def test_seal_refuses_a_directory_that_does_not_load(tmp_path: Path, no_allow_env: Any,
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "ck").mkdir()
    (tmp_path / "ck" / "config.json").write_text("{}")
    assert cli_main(["checkpoint", "seal", str(tmp_path / "ck")]) == 1
    assert "missing ['model.safetensors']" in capsys.readouterr().err
    assert not (tmp_path / "ck" / "checksums.json").exists()


# ------------------------------------------------------------------------------------------------ render


def test_render_frames_are_512_px_and_two_policies_double_the_width(tmp_path: Path) -> None:
    from compact_agent.runners import render as rd

    env = "memdrive/UnprotectedLeft-v0"  # its episodes are the shortest to draw at 512 px
    two, fps = rd.render_side_by_side(env, ["expert", "rule-memoryless"], seed=0)
    assert two[0].shape == (512 + rd.PANEL_H, 1024, 3) and fps > 0
    one, _ = rd.render_episodes(env, "expert", seed=0, size=128)
    assert one[0].shape == (128 + rd.PANEL_H, 128, 3)
    import imageio.v2 as imageio

    out = tmp_path / "ab.gif"
    assert cli_main(["render", "--env", env, "--policy", "expert", "--policy", "rule-history",
                     "--size", "128", "--out", str(out)]) == 0
    assert imageio.mimread(out)[0].shape[:2] == (128 + rd.PANEL_H, 256)
    assert cli_main(["render", "--env", env, "--policy", "expert", "--policy", "expert", "--policy", "random",
                     "--out", str(tmp_path / "c.gif")]) == 2


def test_render_draws_hidden_vehicles_where_they_are() -> None:
    from memdrive.render import HALF_EXTENT

    from compact_agent.runners import render as rd

    env = gym.make("memdrive/OccludedCrossing-v0", render_mode="rgb_array", render_size=512)
    obs, _ = env.reset(seed=1)
    expert = memdrive.make_policy("expert", env)
    expert.reset()
    for _ in range(3):  # on seed 1 a crossing car is hidden and in view at this step
        obs, *_ = env.step(expert.act(obs))
    u = env.unwrapped
    vis = u.visible_mask()
    hidden = [k for k, v in enumerate(u.vehicles) if k and v.active and not vis[k] and not v.occludes
              and np.all(np.abs(u.xy[k]) < HALF_EXTENT - 3)]
    assert hidden
    k = hidden[0]
    # A point inside the car, off the cross the plain view draws: the ghost fills it.
    p = u.xy[k] + u.vehicles[k].length / 4 * np.array([np.cos(u.heading[k]), np.sin(u.heading[k])])
    col, row = [int((p[0] + HALF_EXTENT) / (2 * HALF_EXTENT) * 512), int((HALF_EXTENT - p[1]) / (2 * HALF_EXTENT) * 512)]
    plain = env.render()
    ann = rd._Annotator(env, "expert")
    ann.start()
    frame = ann.frame(plain, 8.0, 3, ["VIOLATION"], 1.0)
    r, g, b = (int(c) for c in frame[row, col])
    assert r > g + 40 and b > g + 40 and not np.array_equal(frame[row, col], plain[row, col])


def test_step_events_name_what_rose() -> None:
    from compact_agent.runners.render import step_events

    before = {"stopped": False, "ego_entered": False, "violation": False}
    assert step_events(before, {**before, "stopped": True}) == ["full stop at the line"]
    assert step_events(before, {**before, "ego_entered": True, "violation": True}) == [
        "departed (crossed the line)", "VIOLATION"]
    assert step_events(before, before) == []


def test_output_into_a_closed_pipe_ends_quietly() -> None:
    """`compact-agent pretrained NAME | head`: the reader is gone; no traceback, no error line, exit 141."""
    import subprocess
    import sys

    p = subprocess.Popen([sys.executable, "-m", "compact_agent.cli", "pretrained", "occluded-crossing", "--json"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    assert p.stdout is not None and p.stderr is not None
    p.stdout.close()  # before the command writes anything
    err = p.stderr.read().decode()
    assert p.wait(timeout=120) == 141 and err == ""


def test_a_broken_pipe_that_is_not_stdout_is_reported(capsys: pytest.CaptureFixture[str]) -> None:
    import argparse

    from compact_agent.cli import _dispatch

    def run(args: argparse.Namespace) -> int:
        raise BrokenPipeError(32, "Broken pipe")

    assert _dispatch(argparse.Namespace(command="eval", _run=run)) == 1
    assert "compact-agent eval: error: [Errno 32] Broken pipe" in capsys.readouterr().err
