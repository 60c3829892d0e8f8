"""Safe loading: a crafted pickle payload planted wherever a loader might look is refused or ignored, and the
marker file its `__reduce__` would create proves it never ran.

Loaders under test: `compact_agent.load` / `load_stepper` / `compact-agent eval --policy checkpoint:DIR`, the
training checkpoint loaders used by `train --resume` (`load_training_state`, `load_actor_weights`), the token
cache of `compact_agent.data.loading.compute_tokens` and the staged episodes `collect --resume` reads.
"""

from __future__ import annotations

import contextlib
import io
import pickle
import re
import shutil
from pathlib import Path
from typing import Any

import gymnasium as gym
import memdrive
import numpy as np
import pytest
import torch
from conftest import TINY


class Payload:
    """Unpickling this creates `marker` (a stand-in for arbitrary code execution)."""

    def __init__(self, marker: Path) -> None:
        self.marker = str(marker)

    def __reduce__(self) -> tuple[Any, tuple[str, str]]:
        return (open, (self.marker, "w"))


def _raw_pickle(marker: Path) -> bytes:
    return pickle.dumps({"state_dict": Payload(marker)}, protocol=4)


def _torch_zip(marker: Path) -> bytes:
    buf = io.BytesIO()
    torch.save({"state": Payload(marker), "w": torch.zeros(2)}, buf)
    return buf.getvalue()


def _npy_object(marker: Path) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.array([Payload(marker)], dtype=object), allow_pickle=True)
    return buf.getvalue()


KINDS = {"pickle": _raw_pickle, "torch.save": _torch_zip, "npy-object": _npy_object}


def test_payloads_really_execute_when_unpickled(tmp_path: Path) -> None:
    """The payloads are live: unpickling them the unsafe way does create the marker."""
    for kind, make in KINDS.items():
        marker = tmp_path / f"{kind}.marker"
        blob = make(marker)
        if kind == "pickle":
            pickle.loads(blob)
        elif kind == "torch.save":
            torch.load(io.BytesIO(blob), weights_only=False)
        else:
            np.load(io.BytesIO(blob), allow_pickle=True)
        assert marker.exists(), kind
        # ...and the safe way refuses them.
        marker.unlink()
        if kind == "torch.save":
            with pytest.raises(pickle.UnpicklingError):
                torch.load(io.BytesIO(blob), weights_only=True)
        elif kind == "npy-object":
            with pytest.raises(ValueError):
                np.load(io.BytesIO(blob), allow_pickle=False)
        assert not marker.exists()


def _tiny() -> Any:
    from compact_agent.model.config import CompactVAConfig

    return CompactVAConfig.small("compact", **TINY)


@pytest.fixture(scope="module")
def train_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real training checkpoint (config.json, model.safetensors, optimizer.safetensors, metadata.json)."""
    import compact_agent as cp
    from compact_agent.train.checkpoint import save_checkpoint

    actor = cp.make_actor(gym.make(memdrive.ENV_IDS[0]), "compact", _tiny())
    opt = torch.optim.Adam(cp.get_model(actor).parameters(), lr=1e-3)
    loss = sum(p.sum() for p in cp.get_model(actor).parameters())
    loss.backward()
    opt.step()
    out = tmp_path_factory.mktemp("run")
    return save_checkpoint(out, "bc-1", actor, {"phase": "bc", "counters": {}}, optimizers={"bc": opt},
                           np_rng=np.random.default_rng(0))


def _copy(src: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "ck"
    shutil.copytree(src, dst)
    return dst


def _loaders(ck: Path) -> dict[str, Any]:
    import compact_agent as cp
    from compact_agent.train.checkpoint import load_actor_weights, load_training_state

    def eval_cli() -> None:
        from compact_agent.cli import main

        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            rc = main(["eval", "--env", memdrive.ENV_IDS[0], "--policy", f"checkpoint:{ck}", "--episodes", "1",
                       "--expert", "none", "--env-kwargs", '{"time_limit": 1.0}', "--no-progress"])
        if rc != 0:
            raise ValueError(f"eval exit {rc}: {err.getvalue()}")

    def resume_state() -> None:
        opt = torch.optim.Adam(cp.get_model(cp.make_actor(gym.make(memdrive.ENV_IDS[0]), "compact", _tiny()))
                               .parameters())
        load_training_state(ck, optimizers={"bc": opt}, np_rng=np.random.default_rng(1))

    def actor_weights() -> None:
        load_actor_weights(cp.get_model(cp.make_actor(gym.make(memdrive.ENV_IDS[0]), "compact", _tiny())), ck)

    return {"load": lambda: cp.load(ck), "load_stepper": lambda: cp.load_stepper(ck, gym.make(memdrive.ENV_IDS[0])),
            "eval-cli": eval_cli, "load_training_state": resume_state, "load_actor_weights": actor_weights}


EXTRA_NAMES = ["model.pt", "optimizer.pt", "pytorch_model.bin", "training_state.pt", "rng.pt", "extra.pkl",
               "actor.pth", "model.ckpt", "optimizer.npy"]


@pytest.mark.parametrize("name", EXTRA_NAMES)
def test_extra_payload_file_is_refused_or_ignored_and_never_runs(name: str, train_checkpoint: Path,
                                                                 tmp_path: Path) -> None:
    ck = _copy(train_checkpoint, tmp_path)
    marker = tmp_path / "PWNED"
    kind = "npy-object" if name.endswith(".npy") else ("torch.save" if name.endswith((".pt", ".pth", ".bin"))
                                                       else "pickle")
    (ck / name).write_bytes(KINDS[kind](marker))
    outcomes = {}
    for loader, call in _loaders(ck).items():
        try:
            call()
            outcomes[loader] = "ignored"
        except ValueError as exc:
            assert name in str(exc), (loader, str(exc))  # a refusal names the file it refused
            outcomes[loader] = "refused"
        assert not marker.exists(), f"{loader} unpickled {name}"
    # The model loaders refuse any file they do not know; the resume loaders read only their own files.
    assert outcomes["load"] == outcomes["load_stepper"] == outcomes["eval-cli"] == "refused"


@pytest.mark.parametrize("kind", list(KINDS))
@pytest.mark.parametrize("target", ["model.safetensors", "optimizer.safetensors", "config.json", "metadata.json"])
def test_pickle_where_safetensors_or_json_is_expected(target: str, kind: str, train_checkpoint: Path,
                                                      tmp_path: Path) -> None:
    ck = _copy(train_checkpoint, tmp_path)
    marker = tmp_path / "PWNED"
    (ck / target).write_bytes(KINDS[kind](marker))
    refused = set()
    for loader, call in _loaders(ck).items():
        try:
            call()
        except Exception:  # noqa: BLE001 -- any refusal is acceptable here; the marker is what matters
            refused.add(loader)
        assert not marker.exists(), f"{loader} unpickled {target}"
    readers = {"model.safetensors": {"load", "load_stepper", "eval-cli", "load_actor_weights"},
               "optimizer.safetensors": {"load_training_state"},
               "config.json": {"load", "load_stepper", "eval-cli"},
               "metadata.json": {"load_training_state"}}[target]
    assert readers <= refused, f"{sorted(readers - refused)} accepted a pickle as {target}"


def test_torch_file_saved_weights_only_loads_but_pickle_inside_does_not(tmp_path: Path) -> None:
    """What `torch.load(weights_only=True)` guarantees, pinned for this torch version."""
    marker = tmp_path / "PWNED"
    ok = io.BytesIO()
    torch.save({"exp_avg": torch.ones(3), "step": 4}, ok)
    ok.seek(0)
    assert torch.load(ok, weights_only=True)["step"] == 4
    with pytest.raises(pickle.UnpicklingError):
        torch.load(io.BytesIO(_torch_zip(marker)), weights_only=True)
    assert not marker.exists()


# ------------------------------------------------------------------------------------------- data files


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from compact_agent.data.collect import collect

    root = tmp_path_factory.mktemp("datasets")
    return collect(memdrive.ENV_IDS[0], "rule-history", 2, 0, root, dataset_id="safe-data-v0", progress=False)


def test_token_cache_with_pickled_arrays_never_runs(dataset: Path, tmp_path: Path) -> None:
    from compact_agent.data.loading import TOKENS_FILE, compute_tokens

    ds = tmp_path / dataset.name
    shutil.copytree(dataset, ds)
    compute_tokens(ds)  # writes tokens.npz + tokenizer.json
    marker = tmp_path / "PWNED"
    with open(ds / TOKENS_FILE, "wb") as f:
        np.savez(f, future_pose=np.array([Payload(marker)], dtype=object), fingerprint=np.array([Payload(marker)],
                 dtype=object), request=np.array([Payload(marker)], dtype=object))
    with pytest.raises(ValueError, match="pickle"):
        compute_tokens(ds)
    assert not marker.exists()


def test_collect_resume_with_a_pickled_staged_episode_never_runs(tmp_path: Path) -> None:
    from compact_agent.data.collect import collect

    out = tmp_path / "out"
    collect(memdrive.ENV_IDS[1], "rule-history", 1, 0, out, dataset_id="a-v0", progress=False)
    # An interrupted run's staging dir, with episode 0 replaced by a pickle-bearing npz.
    staging = out / ".staging-b-v0"
    staging.mkdir()
    import json

    from compact_agent.data.build import RunConfig

    (staging / "run.json").write_text(json.dumps(RunConfig(memdrive.ENV_IDS[1], "rule-history", 2, 0,
                                                           "b-v0").to_dict(), indent=2))
    marker = tmp_path / "PWNED"
    from compact_agent.data.collect import _episode_path

    with open(_episode_path(staging, 0), "wb") as f:
        np.savez(f, obs_ego=np.array([Payload(marker)], dtype=object))
    with pytest.raises(Exception):  # noqa: B017 -- refusal of any kind; the marker is what is under test
        collect(memdrive.ENV_IDS[1], "rule-history", 2, 0, out, resume=True, dataset_id="b-v0", progress=False)
    assert not marker.exists()
    assert not (out / "b-v0").exists()  # no dataset built from the bad staging


# ------------------------------------------------------------------------------------------- source scan

_UNSAFE = [
    (re.compile(r"torch\.load\((?![^)]*weights_only\s*=\s*True)"), "torch.load without weights_only=True"),
    (re.compile(r"\bpickle\.loads?\("), "pickle.load"),
    (re.compile(r"\bcloudpickle\.loads?\("), "cloudpickle.load"),
    (re.compile(r"allow_pickle\s*=\s*True"), "allow_pickle=True"),
    (re.compile(r"\bdill\.loads?\("), "dill.load"),
    (re.compile(r"\byaml\.load\("), "yaml.load (use safe_load)"),
]


def test_no_unsafe_deserialisation_in_the_package_sources() -> None:
    root = Path(__file__).resolve().parent.parent
    hits = []
    for path in sorted([*(root / "compact_agent").rglob("*.py"), *(root / "envs").rglob("*.py")]):
        for lineno, line in enumerate(path.read_text().splitlines(), 1):
            code = line.split("#", 1)[0]
            for pattern, what in _UNSAFE:
                if pattern.search(code):
                    hits.append(f"{path.relative_to(root)}:{lineno}: {what}: {line.strip()}")
    assert not hits, "\n".join(hits)
