"""Integrity: a checkpoint records the sha256 of every file; a flipped byte inside the tensor data (header
intact) is a one-line error naming the file at load, in `load_training_state` and in `checkpoint check`."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import gymnasium as gym
import memdrive
import numpy as np
import pytest
import torch
from conftest import TINY  # the shared test-sized model

import compact_agent as ca
from compact_agent.cli import main as cli_main
from compact_agent.train.checkpoint import load_training_state, save_checkpoint, verify_checkpoint


def _flip_inside_tensor_data(f: Path) -> None:
    raw = bytearray(f.read_bytes())
    header = 8 + int.from_bytes(raw[:8], "little")  # safetensors: u64 header length, JSON header, data
    raw[header + (len(raw) - header) // 2] ^= 0xFF
    f.write_bytes(bytes(raw))


@pytest.fixture()
def run(tmp_path: Path, tiny_config: Any) -> Path:
    torch.manual_seed(0)
    actor = ca.make_actor(gym.make(memdrive.ENV_IDS[1]), config=tiny_config())
    opt = torch.optim.AdamW(actor.parameters(), lr=1e-3)
    actor.module[0].model.bos.sum().backward()
    opt.step()
    save_checkpoint(tmp_path / "run", "bc", actor, {"phase": "bc"}, optimizers={"bc": opt},
                    np_rng=np.random.default_rng(0))
    return tmp_path / "run"


def test_checksums_recorded_and_verified(run: Path, capsys: pytest.CaptureFixture) -> None:
    ck = run / "checkpoints" / "bc"
    meta = json.loads((ck / "metadata.json").read_text())
    assert set(meta["files"]) == {"config.json", "model.safetensors", "optimizer.safetensors"}
    assert verify_checkpoint(ck) == ["config.json", "model.safetensors", "optimizer.safetensors"]
    assert cli_main(["checkpoint", "check", str(run)]) == 0  # a run directory: its latest
    assert "OK" in capsys.readouterr().out


def test_flipped_weight_bytes_refuse_to_load(run: Path, capsys: pytest.CaptureFixture) -> None:
    ck = run / "checkpoints" / "bc"
    _flip_inside_tensor_data(ck / "model.safetensors")
    with pytest.raises(ValueError, match=r"model\.safetensors: sha256 .* does not match") as info:
        ca.load(ck)
    assert "\n" not in str(info.value)
    assert cli_main(["checkpoint", "check", str(ck)]) == 1
    assert "FAIL" in capsys.readouterr().err
    assert cli_main(["eval", "--env", memdrive.ENV_IDS[1], "--policy", f"checkpoint:{ck}", "--episodes", "1"]) == 2


def test_flipped_optimizer_bytes_refuse_to_resume(run: Path) -> None:
    ck = run / "checkpoints" / "bc"
    _flip_inside_tensor_data(ck / "optimizer.safetensors")
    with pytest.raises(ValueError, match=r"optimizer\.safetensors: sha256"):
        load_training_state(ck)


def test_plain_save_records_checksums(tmp_path: Path) -> None:
    actor = ca.make_actor(gym.make(memdrive.ENV_IDS[1]), config=ca.CompactVAConfig.small("compact", **TINY))
    path = ca.save(actor, tmp_path / "m")
    assert json.loads((path / "checksums.json").read_text()).keys() == {"config.json", "model.safetensors"}
    _flip_inside_tensor_data(path / "model.safetensors")
    with pytest.raises(ValueError, match="sha256"):
        ca.load(path)


@pytest.mark.parametrize("fault", ["ENOSPC", "EROFS"])
def test_full_disk_or_read_only_while_saving_keeps_the_previous_checkpoint(
        run: Path, fault: str, monkeypatch: pytest.MonkeyPatch) -> None:
    import errno

    import compact_agent.train.checkpoint as ck_mod

    before = verify_checkpoint(run / "checkpoints" / "bc")
    code = getattr(errno, fault)

    def failing(*args: object, **kwargs: object) -> None:
        raise OSError(code, "injected " + fault, str(args[1]) if len(args) > 1 else "")

    # ENOSPC while writing the optimizer file; EROFS when publishing the new directory.
    target = "save_file" if fault == "ENOSPC" else "replace_dir"
    monkeypatch.setattr(ck_mod, target, failing)
    actor = ca.load(run / "checkpoints" / "bc")
    with pytest.raises(OSError, match="injected"):
        save_checkpoint(run, "bc", actor, {"phase": "bc"}, np_rng=np.random.default_rng(1))
    monkeypatch.undo()
    assert verify_checkpoint(run / "checkpoints" / "bc") == before  # the old one, intact
    assert (run / "latest").resolve() == (run / "checkpoints" / "bc").resolve()
    assert not [p.name for p in (run / "checkpoints").iterdir() if p.name.startswith(".")]  # nothing left over
    ca.load(run / "checkpoints" / "bc")


def test_cli_reports_an_os_error_in_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                            capsys: pytest.CaptureFixture) -> None:
    import errno

    import compact_agent.io as io_mod

    def full(*args: object, **kwargs: object) -> None:
        raise OSError(errno.ENOSPC, "No space left on device", str(args[0]))

    monkeypatch.setattr(io_mod, "atomic_write_text", full)
    rc = cli_main(["eval", "--env", memdrive.ENV_IDS[1], "--policy", "rule-memoryless", "--episodes", "1",
                   "--expert", "none", "--json", str(tmp_path / "r.json")])
    err = capsys.readouterr().err
    assert rc == 1 and "No space left on device" in err and "Traceback" not in err
    assert not (tmp_path / "r.json").exists()


def test_dataset_files_hashed_and_verified(tmp_path: Path) -> None:
    """collect records the sha256 of the data files; a changed byte fails `data check` and the training load."""
    from compact_agent.data.collect import collect
    from compact_agent.data.loading import dataset_to_tensordict, verify_dataset_files

    path = collect(memdrive.ENV_IDS[1], "rule-memoryless", 2, 0, tmp_path, dataset_id="integ-v0", progress=False)
    assert verify_dataset_files(path) == ["data/main_data.hdf5", "data/metadata.json"]
    assert cli_main(["data", "check", str(path)]) == 0
    f = path / "data" / "main_data.hdf5"
    raw = bytearray(f.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    f.write_bytes(bytes(raw))
    assert cli_main(["data", "check", str(path)]) == 2
    with pytest.raises(ValueError, match=r"main_data\.hdf5: sha256"):
        dataset_to_tensordict(path)
