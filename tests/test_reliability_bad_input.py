"""Bad input everywhere: a clear error naming the value, and nothing written or changed.

Covers every env config key (parametrized over the specs the env classes define), model configs, bad
observations into the policy (Stepper and the torchrl module), the CLI in-process and in a real subprocess,
and corrupted or truncated checkpoints and datasets (the original files byte-identical afterwards).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import gymnasium as gym
import memdrive
import numpy as np
import pytest
from conftest import TINY

# ------------------------------------------------------------------------------------------- env configs


def _env_classes() -> dict[str, type]:
    import importlib

    from memdrive import _ENTRY_POINTS

    out = {}
    for env_id, entry in _ENTRY_POINTS.items():
        mod, name = entry.split(":")
        out[env_id] = getattr(importlib.import_module(mod), name)
    return out


def _spec_cases() -> list[tuple[str, str, Any, str]]:
    """(env id, key, bad value, kind) for every numeric config key each env defines."""
    from memdrive.config import COMMON_SPEC

    cases = []
    for env_id, cls in _env_classes().items():
        for key, (typ, lo, hi, _default) in {**COMMON_SPEC, **cls.SPEC}.items():
            cases.append((env_id, key, lo - 1, "below"))
            cases.append((env_id, key, hi + 1, "above"))
            cases.append((env_id, key, "3", "string"))
            cases.append((env_id, key, True, "bool"))
            cases.append((env_id, key, float("nan"), "nan"))
            cases.append((env_id, key, float("inf"), "inf"))
            if typ is int:
                cases.append((env_id, key, lo + 0.5, "fraction"))
    return cases


SPEC_CASES = _spec_cases()


def test_every_env_config_key_rejects_each_kind_of_bad_value() -> None:
    """One test over every (env, key, bad value) case: below / above the range, a string, a bool, NaN, inf and
    a fraction for integer keys (random values are the property test's, tests/test_reliability_properties.py)."""
    failures = []
    for env_id, key, value, kind in SPEC_CASES:
        try:
            gym.make(env_id, **{key: value})
        except ValueError as exc:
            msg = str(exc)
            if not (key in msg and (repr(value) in msg or str(value) in msg)) or "\n" in msg:
                failures.append(f"{env_id} {key} {kind}: unclear message {msg!r}")
            continue
        failures.append(f"{env_id} {key}={value!r} ({kind}) was accepted")
    assert not failures, failures


def test_spec_covers_every_env() -> None:
    keys = {e: {k for e2, k, _, _ in SPEC_CASES if e2 == e} for e in memdrive.ENV_IDS}
    assert all(len(v) >= 8 for v in keys.values()), keys


@pytest.mark.parametrize("env_id", memdrive.ENV_IDS)
@pytest.mark.parametrize(("kwargs", "match"), [
    ({"action_type": 3}, "action_type=3"),
    ({"render_mode": "human"}, "render_mode='human'"),  # on the class: gym.make would add HumanRendering
    ({"policy_frequency": 5}, "policy_frequency=5"),  # 12 Hz physics is not a multiple of 5
])
def test_option_keys_reject_bad_values(env_id: str, kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        _env_classes()[env_id](**kwargs)


@pytest.mark.parametrize("value", [
    "wall", [(1, 2, 3, "x")],
    [(-40, -10, -50, -5)], [(float("nan"), -10, -9, -5)], 7])
def test_occluders_reject_bad_values(value: Any) -> None:
    with pytest.raises(ValueError, match="occluders"):
        gym.make("memdrive/OccludedCrossing-v0", occluders=value)


# ------------------------------------------------------------------------------------------- model configs


@pytest.mark.parametrize(("changes", "match"), [
    ({"codebook_size": 0}, "codebook_size=0"),  # K = 0
    ({"n_img": 16, "levels": ((4, 32), (16, 1))}, "tokens_per_frame=32"),  # more tokens than N_img
    ({"history": 21}, "history=21"),  # levels no longer sum to T
    ({"d_latent": 0}, "d_latent=0"),
    ({"n_objects": 17}, "n_objects=17"),  # more object tokens than N_img
    ({"grid_shape": (2, 32)}, "grid_shape"),
    ({"levels": ((20, 16.0),)}, "level 0"),
])
def test_model_config_rejects(changes: dict, match: str) -> None:
    from compact_agent.model.config import CompactVAConfig

    with pytest.raises(ValueError, match=match):
        CompactVAConfig.small(**changes)


def _tiny() -> Any:
    from compact_agent.model.config import CompactVAConfig

    return CompactVAConfig.small("compact", **TINY)


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    import compact_agent as cp

    env = gym.make(memdrive.ENV_IDS[0])
    return cp.save(cp.make_actor(env, "compact", _tiny()), tmp_path_factory.mktemp("ck") / "ck")


def _copy_ck(src: Path, tmp_path: Path) -> Path:
    """A copy without `checksums.json`: these tests edit files by hand to reach the checks behind the
    checksum (loaded with `allow_unverified=True`, as a checkpoint written by hand has no manifest;
    tests/test_checkpoint_integrity.py covers the checksum itself)."""
    dst = tmp_path / "ck"
    shutil.copytree(src, dst)
    (dst / "checksums.json").unlink(missing_ok=True)
    return dst


def _snapshot(d: Path) -> dict[str, bytes]:
    return {str(p.relative_to(d)): p.read_bytes() for p in sorted(d.rglob("*")) if p.is_file()}


def test_latent_size_mismatch_between_config_and_weights(checkpoint: Path, tmp_path: Path) -> None:
    """config.json says d_latent=16, model.safetensors holds a d_latent=32 model."""
    import compact_agent as cp

    ck = _copy_ck(checkpoint, tmp_path)
    cfg = json.loads((ck / "config.json").read_text())
    cfg["d_latent"] = 16
    (ck / "config.json").write_text(json.dumps(cfg))
    before = _snapshot(ck)
    with pytest.raises(Exception) as err:
        cp.load(ck, allow_unverified=True)
    assert "size mismatch" in str(err.value) or "d_latent" in str(err.value)
    assert _snapshot(ck) == before


def test_latent_size_mismatch_is_a_value_error_naming_the_checkpoint(checkpoint: Path, tmp_path: Path) -> None:
    import compact_agent as cp

    ck = _copy_ck(checkpoint, tmp_path)
    cfg = json.loads((ck / "config.json").read_text())
    cfg["d_latent"] = 16
    (ck / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match=str(ck)):
        cp.load(ck, allow_unverified=True)


# ------------------------------------------------------------------------------------------- observations


def _good_obs() -> dict[str, np.ndarray]:
    obs, _ = gym.make(memdrive.ENV_IDS[0]).reset(seed=0)
    return obs


BAD_OBS = [
    ("ego", np.zeros((1, 6), np.float32), "shape"),
    ("objects", np.zeros((8, 6), np.float32), "shape"),
    ("grid", np.zeros((32, 32, 2), np.float32), "shape"),
    ("ego", np.zeros(6, np.int32), "dtype"),
    ("objects", np.zeros((8, 7), bool), "dtype"),
    ("grid", np.zeros((2, 32, 32), np.uint8), "dtype"),
    ("objects", np.full((8, 7), np.nan, np.float32), "NaN"),
    ("grid", np.full((2, 32, 32), np.inf, np.float32), "inf"),
    ("ego", np.array(["a"] * 6), "dtype"),
]


@pytest.mark.parametrize(("key", "value", "match"), BAD_OBS, ids=[f"{k}-{m}-{i}" for i, (k, _, m) in
                                                                   enumerate(BAD_OBS)])
def test_stepper_rejects_bad_observations_and_keeps_its_memory(key: str, value: np.ndarray, match: str) -> None:
    import torch

    from compact_agent.model.backbone import CompactVA
    from compact_agent.policy.stepper import Stepper

    torch.manual_seed(0)
    stepper = Stepper(CompactVA(_tiny()))
    obs = _good_obs()
    stepper.act(obs)
    state = {k: v.clone() for k, v in stepper.state.items()}
    with pytest.raises(ValueError, match=match) as err:
        stepper.act({**obs, key: value})
    assert key in str(err.value)
    # A refused observation leaves the memory as it was: the next good step is the same as without it.
    assert all(torch.equal(state[k], stepper.state[k]) for k in state)


@pytest.mark.parametrize(("key", "value", "match"), [c for c in BAD_OBS if c[1].dtype.kind != "U"],
                         ids=[f"{k}-{m}-{i}" for i, (k, v, m) in enumerate(BAD_OBS) if v.dtype.kind != "U"])
def test_torchrl_module_rejects_bad_observations(key: str, value: np.ndarray, match: str) -> None:
    import torch
    from tensordict import TensorDict

    from compact_agent.model.backbone import CompactVA
    from compact_agent.policy.actor import CompactVAModule

    model = CompactVA(_tiny())
    module = CompactVAModule(model)
    obs = _good_obs()
    td = TensorDict({k: torch.as_tensor(v) for k, v in obs.items()}, batch_size=[])
    for k, (shape, dtype) in model.state_spec().items():
        td.set(k, torch.zeros(shape, dtype=dtype))
    td.set("is_init", torch.ones(1, dtype=torch.bool))
    module(td.clone())  # the good observation passes
    bad = td.clone().exclude(key).set(key, torch.as_tensor(value))
    with pytest.raises(ValueError, match=match) as err:
        module(bad)
    assert key in str(err.value)
    assert "logits" not in bad.keys()  # nothing written into the tensordict


def test_stepper_rejects_non_dict_observation() -> None:
    from compact_agent.model.backbone import CompactVA
    from compact_agent.policy.stepper import Stepper

    with pytest.raises(ValueError, match="dict"):
        Stepper(CompactVA(_tiny())).act(np.zeros(6, np.float32))


# ------------------------------------------------------------------------------------------- CLI


def _cli_cases(tmp: Path, ck: Path) -> list[tuple[list[str], str, Path | None]]:
    """(argv, text the error line must contain, output path that must not appear)."""
    out = tmp / "out.json"
    recipe = Path(__file__).parent.parent / "recipes" / "quickstart.yaml"
    return [
        (["eval", "--env", memdrive.ENV_IDS[0], "--policy", "checkpoint:" + str(tmp / "nope"), "--episodes", "1",
          "--json", str(out), "--no-progress"], "nope", out),
        (["eval", "--env", memdrive.ENV_IDS[0], "--policy", "greedy", "--episodes", "1", "--json", str(out),
          "--no-progress"], "greedy", out),
        (["eval", "--env", "memdrive/NoSuch-v0", "--policy", "expert", "--episodes", "1", "--json", str(out),
          "--no-progress"], "NoSuch", out),
        (["eval", "--env", memdrive.ENV_IDS[0], "--policy", "expert", "--episodes", "1", "--json", str(out),
          "--env-kwargs", '{"time_limit": -1}', "--no-progress"], "time_limit=-1", out),
        (["eval", "--env", memdrive.ENV_IDS[0], "--policy", "sb3:" + str(tmp / "nope.zip"), "--episodes", "1",
          "--json", str(out), "--no-progress"], "nope.zip", out),
        (["render", "--env", memdrive.ENV_IDS[0], "--policy", "greedy", "--out", str(tmp / "a.gif")], "greedy",
         tmp / "a.gif"),
        (["collect", "--env", memdrive.ENV_IDS[0], "--policy", "greedy", "--episodes", "1", "--out",
          str(tmp / "ds"), "--no-progress"], "greedy", tmp / "ds"),
        (["data", "check", str(tmp / "missing-ds"), "--json", str(out)], "missing-ds", out),
        (["train", str(tmp / "missing.yaml"), "--out", str(tmp / "run"), "--json", str(out)], "missing.yaml",
         tmp / "run"),
        (["train", str(recipe), "--set", "bc.lrr=1", "--out", str(tmp / "run"), "--json", str(out)], "bc.lrr",
         tmp / "run"),
        (["train", str(recipe), "--set", "nosuch=1", "--out", str(tmp / "run"), "--json", str(out)], "nosuch",
         tmp / "run"),
        (["train", str(recipe), "--set", "model.d_model=7", "--out", str(tmp / "run"), "--json", str(out)],
         "d_model", tmp / "run"),
        (["eval", "--env", memdrive.ENV_IDS[0], "--policy", "checkpoint:" + str(ck), "--episodes", "1",
          "--json", str(out), "--no-progress", "--env-kwargs", '{"action_type": "continuous"}'], "Discrete", out),
    ]


CLI_IDS = ["eval-missing-ckpt", "eval-unknown-policy", "eval-unknown-env", "eval-bad-env-kwargs",
           "eval-missing-sb3", "render-unknown-policy", "collect-unknown-policy", "data-missing",
           "train-missing-recipe", "train-bad-set-nested", "train-bad-set-top", "train-bad-model-set",
           "eval-ckpt-on-wrong-action-space"]


@pytest.mark.parametrize("case", range(len(CLI_IDS)), ids=CLI_IDS)
def test_cli_bad_input_exit_2_one_line_nothing_written(case: int, tmp_path: Path, checkpoint: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    from compact_agent.cli import main

    argv, needle, artefact = _cli_cases(tmp_path, checkpoint)[case]
    before = sorted(p.name for p in tmp_path.iterdir())
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith(f"compact-agent {argv[0]}: error:") and needle in lines[0], lines[0]
    assert artefact is None or not artefact.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == before  # nothing else appeared either


def test_cli_real_subprocess_bad_policy(tmp_path: Path) -> None:
    out = tmp_path / "r.json"
    r = subprocess.run([sys.executable, "-m", "compact_agent", "eval", "--env", memdrive.ENV_IDS[1], "--policy",
                        "checkpoint:" + str(tmp_path / "missing"), "--episodes", "1", "--json", str(out)],
                       capture_output=True, text=True, env={**os.environ, "OMP_NUM_THREADS": "1"})
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "Traceback" not in r.stderr, r.stderr
    assert "missing" in r.stderr and not out.exists()


def test_cli_argparse_errors_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    from compact_agent.cli import main

    with pytest.raises(SystemExit) as ex:
        main(["eval", "--env", memdrive.ENV_IDS[0], "--policy", "expert", "--episodes", "many"])
    assert ex.value.code == 2 and "Traceback" not in capsys.readouterr().err


# ------------------------------------------------------------------------------------------- checkpoints


def _corruptions() -> list[tuple[str, Any]]:
    def trunc_half(d: Path) -> None:
        f = d / "model.safetensors"
        f.write_bytes(f.read_bytes()[: f.stat().st_size // 2])

    def trunc_header(d: Path) -> None:
        (d / "model.safetensors").write_bytes(b"\x10\x00")

    def zero_weights_file(d: Path) -> None:
        (d / "model.safetensors").write_bytes(b"")

    def garbage_config(d: Path) -> None:
        (d / "config.json").write_text("{garbage")

    def list_config(d: Path) -> None:
        (d / "config.json").write_text("[1, 2]")

    def bad_field_config(d: Path) -> None:
        cfg = json.loads((d / "config.json").read_text())
        cfg["codebook_size"] = 0
        (d / "config.json").write_text(json.dumps(cfg))

    return [("truncated-weights", trunc_half), ("truncated-header", trunc_header), ("empty-weights", zero_weights_file),
            ("garbage-config", garbage_config), ("list-config", list_config), ("bad-field-config", bad_field_config)]


CORRUPTIONS = _corruptions()


@pytest.mark.parametrize(("name", "corrupt"), CORRUPTIONS, ids=[n for n, _ in CORRUPTIONS])
def test_corrupted_checkpoint_refused_files_untouched(name: str, corrupt: Any, checkpoint: Path,
                                                      tmp_path: Path) -> None:
    import compact_agent as cp

    ck = _copy_ck(checkpoint, tmp_path)
    corrupt(ck)
    before = _snapshot(ck)
    listing = sorted(p.name for p in tmp_path.iterdir())
    with pytest.raises(ValueError):
        cp.load(ck)
    assert _snapshot(ck) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == listing


@pytest.mark.parametrize(("name", "corrupt"), CORRUPTIONS, ids=[n for n, _ in CORRUPTIONS])
def test_corrupted_checkpoint_value_error_naming_the_file(name: str, corrupt: Any, checkpoint: Path,
                                                          tmp_path: Path) -> None:
    import compact_agent as cp

    ck = _copy_ck(checkpoint, tmp_path)
    corrupt(ck)
    with pytest.raises(ValueError) as err:
        cp.load(ck)
    msg = str(err.value)
    assert "config.json" in msg or "model.safetensors" in msg or str(ck) in msg or "codebook_size" in msg, msg


@pytest.mark.parametrize(("name", "corrupt"), [c for c in CORRUPTIONS if c[0] in ("truncated-weights", "garbage-config")],
                         ids=["truncated-weights", "garbage-config"])
def test_corrupted_checkpoint_cli_exit_2(name: str, corrupt: Any, checkpoint: Path, tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    from compact_agent.cli import main

    ck = _copy_ck(checkpoint, tmp_path)
    corrupt(ck)
    before = _snapshot(ck)
    out = tmp_path / "r.json"
    try:
        rc = main(["eval", "--env", memdrive.ENV_IDS[0], "--policy", f"checkpoint:{ck}", "--episodes", "1",
                   "--json", str(out), "--no-progress"])
    finally:
        assert _snapshot(ck) == before and not out.exists()
    err = capsys.readouterr().err
    assert rc == 2 and err.strip().count("\n") == 0, err


# ------------------------------------------------------------------------------------------- datasets


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from compact_agent.data.collect import collect

    root = tmp_path_factory.mktemp("datasets")
    return collect(memdrive.ENV_IDS[1], "rule-history", 2, 0, root, dataset_id="rel-data-v0", progress=False)


def _truncate_h5(ds: Path) -> Path:
    f = ds / "data" / "main_data.hdf5"
    f.write_bytes(f.read_bytes()[: f.stat().st_size * 2 // 3])
    return f


def test_truncated_dataset_loader_refuses_and_leaves_files_untouched(dataset: Path, tmp_path: Path) -> None:
    from compact_agent.data.loading import dataset_to_tensordict

    ds = tmp_path / dataset.name
    shutil.copytree(dataset, ds)
    _truncate_h5(ds)
    before = _snapshot(ds)
    listing = sorted(str(p) for p in tmp_path.rglob("*"))
    with pytest.raises(Exception):  # noqa: B017 -- which exception is the xfail below
        dataset_to_tensordict(ds)
    assert _snapshot(ds) == before
    assert sorted(str(p) for p in tmp_path.rglob("*")) == listing  # no token cache or lock file left


def test_truncated_dataset_loader_error_names_the_file(dataset: Path, tmp_path: Path) -> None:
    from compact_agent.data.loading import dataset_to_tensordict

    ds = tmp_path / dataset.name
    shutil.copytree(dataset, ds)
    _truncate_h5(ds)
    before = _snapshot(ds)
    listing = sorted(str(p) for p in tmp_path.rglob("*"))
    with pytest.raises(ValueError) as err:
        dataset_to_tensordict(ds)
    assert "main_data.hdf5" in str(err.value) or str(ds) in str(err.value), str(err.value)
    assert _snapshot(ds) == before
    assert sorted(str(p) for p in tmp_path.rglob("*")) == listing  # no token cache or lock file left


def test_truncated_dataset_cli_check_exit_2_files_untouched(dataset: Path, tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    from compact_agent.cli import main

    ds = tmp_path / dataset.name
    shutil.copytree(dataset, ds)
    _truncate_h5(ds)
    before = _snapshot(ds)
    out = tmp_path / "summary.json"
    assert main(["data", "check", str(ds), "--json", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.strip().count("\n") == 0 and "Traceback" not in err, err
    assert _snapshot(ds) == before and not out.exists()


def test_garbage_metadata_dataset_clear_error(dataset: Path, tmp_path: Path) -> None:
    from compact_agent.cli.data import check_dataset

    ds = tmp_path / dataset.name
    shutil.copytree(dataset, ds)
    meta = next(ds.rglob("metadata.json"), None)
    assert meta is not None, "Minari 0.5 writes data/metadata.json"
    meta.write_text("{not json")
    before = _snapshot(ds)
    with pytest.raises(ValueError):
        check_dataset(str(ds))
    assert _snapshot(ds) == before
