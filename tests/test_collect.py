"""`compact-agent collect`: Minari round trip, atomicity, resume after SIGKILL, bad input.

Uses a small fake env with the memdrive spaces and info keys (docs/contracts.md), registered on import of
this module so that spawned workers and subprocesses can `gym.make("test_collect:FakeDrive-v0")`.
"""

from __future__ import annotations

import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

from compact_agent.data.collect import collect
from compact_agent.data.ids import default_dataset_id, namespace_levels, parse_dataset_id, scenario_name

ACCEL_BINS = (-6.0, -3.0, -1.5, 0.0, 1.0, 2.0, 3.0)
FAKE_ID = "test_collect:FakeDrive-v0"
INFO_KEYS = (
    "time", "ego_speed", "line_offset", "stop_required", "right_of_way", "crashed", "violation", "arrived",
    "background_crash", "seed", "ego_x", "ego_y", "ego_heading",
)  # fmt: skip


class FakeDrive(gym.Env):
    """Unicycle ego approaching a stop line then turning; memdrive's spaces and info keys."""

    metadata = {"render_modes": []}

    def __init__(self, max_steps: int = 60, step_delay: float = 0.0) -> None:
        self.observation_space = gym.spaces.Dict(
            {
                "ego": gym.spaces.Box(-np.inf, np.inf, (6,), np.float32),
                "objects": gym.spaces.Box(-np.inf, np.inf, (8, 7), np.float32),
                "grid": gym.spaces.Box(0.0, 1.0, (2, 32, 32), np.float32),
            }
        )
        self.action_space = gym.spaces.Discrete(7)
        self.dt = 0.25
        self.max_steps = max_steps
        self.step_delay = step_delay
        self.scenario_params = {}

    def _obs(self) -> dict:
        ego = np.array(
            [self.v, self.a, math.sin(self.h), math.cos(self.h), self.x - self.line, min(self.t / 40.0, 1.0)],
            dtype=np.float32,
        )
        objects = np.zeros((8, 7), np.float32)
        objects[0] = [1.0, 20.0 - self.t * 0.5, 3.0, 1.0, 0.0, 4.5, 1.8]
        grid = np.zeros((2, 32, 32), np.float32)
        grid[1] = 1.0
        grid[0, (self.t % 32), 16] = 1.0
        return {"ego": ego, "objects": objects, "grid": grid}

    def _info(self) -> dict:
        return {
            "time": self.t * self.dt, "ego_speed": self.v, "line_offset": self.x - self.line,
            "stop_required": True, "right_of_way": self.t > 12, "crashed": False, "violation": False,
            "arrived": self.x > self.line + 20.0, "background_crash": False, "seed": self.seed_value,
            "ego_x": self.x, "ego_y": self.y, "ego_heading": self.h, "scenario": "fake",
        }  # fmt: skip

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.seed_value = int(seed) if seed is not None else -1
        self.line = float(self.np_random.uniform(15.0, 30.0))
        self.curv = float(self.np_random.uniform(-0.05, 0.05))
        self.scenario_params = {"line": self.line, "curvature": self.curv, "n_cross": 2}
        self.x, self.y, self.h = 0.0, 0.0, float(self.np_random.uniform(-math.pi, math.pi))
        self.v = float(self.np_random.uniform(3.0, 8.0))
        self.a, self.t = 0.0, 0
        return self._obs(), self._info()

    def step(self, action):
        if self.step_delay:
            time.sleep(self.step_delay)
        self.a = ACCEL_BINS[int(action)]
        v1 = max(self.v + self.a * self.dt, 0.0)
        s = 0.5 * self.dt * (self.v + v1)
        k = self.curv if self.x > self.line else 0.0
        h1 = self.h + k * s
        mid = 0.5 * (self.h + h1)
        self.x += s * math.cos(mid)
        self.y += s * math.sin(mid)
        self.h, self.v, self.t = h1, v1, self.t + 1
        info = self._info()
        return self._obs(), 1.0 if info["arrived"] else -0.01, info["arrived"], self.t >= self.max_steps, info


class FakeExpert:
    """Stop at the line, go when right of way holds."""

    def __init__(self, env: gym.Env) -> None:
        self.env = env.unwrapped

    def reset(self) -> None:
        """Nothing to reset."""

    def act(self, obs: dict) -> int:
        """Brake before the line until right of way, then accelerate."""
        e = self.env
        if e.t <= 12 and e.x < e.line:
            return 1 if e.line - e.x < 2.0 * e.v else 3
        return 6 if e.v < 8.0 else 3


def fake_expert(env: gym.Env) -> FakeExpert:
    """Policy factory for `--policy test_collect:fake_expert`."""
    return FakeExpert(env)


if "FakeDrive-v0" not in gym.registry:
    gym.register("FakeDrive-v0", entry_point="test_collect:FakeDrive")
    gym.register("FakeDriveSlow-v0", entry_point="test_collect:FakeDrive", kwargs={"step_delay": 0.02})

POLICY = "test_collect:fake_expert"


@pytest.fixture(autouse=True)
def _minari_tmp(tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari_home"))


def test_names() -> None:
    assert scenario_name("memdrive/OccludedCrossing-v0") == "occluded-crossing"
    # Nested like Minari's `D4RL/door/human-v2`: <env namespace>/<scenario>/<policy>-v0.
    assert default_dataset_id("memdrive/OccludedCrossing-v0", "expert") == "memdrive/occluded-crossing/expert-v0"
    assert default_dataset_id("memdrive/AllWayStop-v0", "rule-history") == "memdrive/all-way-stop/rule-history-v0"
    assert default_dataset_id(FAKE_ID, POLICY) == "fake-drive/fake-expert-v0"  # no env namespace: one level
    assert default_dataset_id("ALE/Pong-v5", "checkpoint:runs/x/checkpoints/final") == "ale/pong/final-v0"
    assert default_dataset_id("X-v0", "expert") == "gym/x/expert-v0"  # Minari refuses a 1-letter namespace
    # -v1 has the -v0 observations (its data is interchangeable); -v2's object rows are wider: their own name.
    assert default_dataset_id("memdrive/OccludedCrossing-v1", "expert") == "memdrive/occluded-crossing/expert-v0"
    assert default_dataset_id("memdrive/UnprotectedLeft-v2", "expert") == "memdrive/unprotected-left/expert-obs1-v0"


# (id, accepted): Minari 0.5's grammar, checked against minari's own parser below.
IDS = [
    ("memdrive/occluded-crossing/expert-v0", True), ("D4RL/door/human-v2", True), ("ns/name-v0", True),
    ("memdrive-crash-v0", True), ("x-v0", True), ("a/b/c/d_e-v12", True), ("memdrive/o/expert-v0", True),
    ("ab/name-v0", True), ("name-v0-v1", True), ("ns/-v0", False), ("a/name-v0", False), ("/name-v0", False),
    ("ns/name-v0/", False), ("foo.bar-v0", False), ("ns/../x-v0", False), ("no version", False), ("name", False),
    ("ns/name", False), ("ns name-v0", False), ("", False), ("-v0", False),
]  # fmt: skip


@pytest.mark.parametrize(("dataset_id", "accepted"), IDS)
def test_dataset_ids_follow_minari(dataset_id: str, accepted: bool) -> None:
    from minari.dataset.minari_dataset import parse_dataset_id as minari_parse

    try:
        theirs = minari_parse(dataset_id)
    except (ValueError, TypeError):  # TypeError: no version (Minari's int(None))
        theirs = None
    assert (theirs is not None) == accepted, theirs
    if accepted:
        assert parse_dataset_id(dataset_id) == theirs
    else:
        with pytest.raises(ValueError, match=r"--dataset-id must look like.*got"):
            parse_dataset_id(dataset_id)


def test_empty_namespace_level_is_refused() -> None:
    # Minari's regex lets `a//b` through but stores it under a/b, where its listing then fails the id check.
    with pytest.raises(ValueError, match="dataset-id"):
        parse_dataset_id("memdrive//oc/expert-v0")
    assert namespace_levels("memdrive/occluded-crossing/expert-v0") == ["memdrive", "memdrive/occluded-crossing"]
    assert namespace_levels("memdrive-crash-v0") == []


def _minari_cli(*args: str) -> str:
    from minari.cli import app
    from typer.testing import CliRunner

    result = CliRunner().invoke(app, list(args), env={"COLUMNS": "250"})
    assert result.exit_code == 0, result.output
    return result.output


def test_nested_dataset_id_through_minari(tmp_path) -> None:
    """The issue's `--dataset-id memdrive/occluded-crossing/expert-v0` was refused; Minari reads it now."""
    import minari
    from minari.namespace import get_namespace_metadata, list_local_namespaces

    from compact_agent.cli import main

    out = tmp_path / "datasets"
    nested = "memdrive/occluded-crossing/expert-v0"
    rc = main(["collect", "--env", FAKE_ID, "--policy", POLICY, "--episodes", "2", "--seed", "7", "--out", str(out),
               "--dataset-id", nested, "--no-progress"])  # fmt: skip
    assert rc == 0
    path = out / "memdrive" / "occluded-crossing" / "expert-v0"
    assert (path / "data" / "main_data.hdf5").is_file() and (path / "collection.json").is_file()
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # staging and build dirs are gone
    # The same episodes as a flat id of the same seeds.
    flat = collect(FAKE_ID, POLICY, 2, 7, tmp_path / "flat", dataset_id="ns/name-v0", progress=False)
    os.environ["MINARI_DATASETS_PATH"] = str(out)  # reset per test by the autouse fixture
    ds = minari.load_dataset(nested)
    assert ds.spec.dataset_id == nested and ds.total_episodes == 2
    ref = minari.MinariDataset(flat / "data")
    for a, b in zip(ds.iterate_episodes(), ref.iterate_episodes(), strict=True):
        for key in ("ego", "objects", "grid"):
            np.testing.assert_array_equal(a.observations[key], b.observations[key])
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.rewards, b.rewards)
        np.testing.assert_array_equal(a.infos["ego_x"], b.infos["ego_x"])
    assert [m["seed"] for m in ds.storage.get_episode_metadata(range(2))] == [7, 8]
    # Every namespace level has its metadata, as Minari's create_namespace writes it.
    assert list_local_namespaces() == ["memdrive", "memdrive/occluded-crossing"]
    assert get_namespace_metadata("memdrive") == {} and get_namespace_metadata("memdrive/occluded-crossing") == {}
    # A second dataset in the same namespaces, and a flat one beside them: all listed, metadata kept.
    (out / "memdrive" / "namespace_metadata.json").write_text(json.dumps({"description": "memdrive data"}))
    collect(FAKE_ID, POLICY, 1, 0, out, dataset_id="memdrive/occluded-crossing/rule-history-v0", progress=False)
    collect(FAKE_ID, POLICY, 1, 0, out, dataset_id="memdrive-crash-v0", progress=False)
    assert get_namespace_metadata("memdrive") == {"description": "memdrive data"}
    assert set(minari.list_local_datasets()) == {nested, "memdrive/occluded-crossing/rule-history-v0",
                                                 "memdrive-crash-v0"}
    listing = _minari_cli("list", "local")
    assert "expert-v0" in listing and "rule-history-v0" in listing and "memdrive-crash-v0" in listing
    assert "Total Episodes" in _minari_cli("show", nested)
    assert main(["data", "check", nested]) == 0  # `compact-agent data check` by the nested id


def test_default_id_is_nested_and_loads(tmp_path) -> None:
    import minari
    from minari.namespace import list_local_namespaces

    out = tmp_path / "datasets"
    path = collect(FAKE_ID, POLICY, 1, 0, out, progress=False)
    assert path == out / "fake-drive" / "fake-expert-v0"
    os.environ["MINARI_DATASETS_PATH"] = str(out)
    assert minari.load_dataset("fake-drive/fake-expert-v0").total_episodes == 1
    assert list_local_namespaces() == ["fake-drive"]
    assert json.loads((path / "collection.json").read_text())["dataset_id"] == "fake-drive/fake-expert-v0"


def test_nested_id_bad_input(tmp_path) -> None:
    collect(FAKE_ID, POLICY, 1, 0, tmp_path, dataset_id="ns/name-v0", progress=False)
    # A namespace level that is a dataset, or a file, cannot also be a namespace.
    with pytest.raises(ValueError, match=r"namespace 'ns/name-v0' is a dataset or a file"):
        collect(FAKE_ID, POLICY, 1, 0, tmp_path, dataset_id="ns/name-v0/sub-v0", progress=False)
    (tmp_path / "afile").write_text("x")
    with pytest.raises(ValueError, match=r"namespace 'afile' is a dataset or a file"):
        collect(FAKE_ID, POLICY, 1, 0, tmp_path, dataset_id="afile/sub-v0", progress=False)
    for bad in ("a/name-v0", "ns//name-v0", "ns/name.x-v0", "ns/name"):
        with pytest.raises(ValueError, match="dataset-id"):
            collect(FAKE_ID, POLICY, 1, 0, tmp_path, dataset_id=bad, progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["afile", "ns"]  # nothing else written


def test_dataset_round_trip_through_minari(tmp_path) -> None:
    import minari

    from compact_agent.data.loading import episode_metadata  # not at module level: workers import this module

    out = tmp_path / "data"
    path = collect(FAKE_ID, POLICY, 3, 10, out, dataset_id="fake-expert-v0", progress=False)
    assert path == out / "fake-expert-v0" and (path / "collection.json").exists()
    assert not [p for p in out.iterdir() if p.name.startswith(".")]  # staging and build dirs are gone
    os.environ["MINARI_DATASETS_PATH"] = str(out)
    ds = minari.load_dataset("fake-expert-v0")
    assert ds.total_episodes == 3
    env = gym.make(FAKE_ID)
    policy = fake_expert(env)
    for i, ep in enumerate(ds.iterate_episodes()):
        # Replay the same seed and compare every field.
        obs, info = env.reset(seed=10 + i)
        policy.reset()
        obs_list, acts, rews, terms, truncs, infos = [obs], [], [], [], [], [info]
        done = False
        while not done:
            a = policy.act(obs)
            obs, r, te, tr, info = env.step(a)
            obs_list.append(obs), acts.append(a), rews.append(r), terms.append(te), truncs.append(tr)
            infos.append(info)
            done = te or tr
        for key in ("ego", "objects", "grid"):
            np.testing.assert_array_equal(ep.observations[key], np.stack([o[key] for o in obs_list]))
            assert ep.observations[key].dtype == np.float32
        np.testing.assert_array_equal(ep.actions, acts)
        np.testing.assert_array_equal(ep.rewards, rews)
        np.testing.assert_array_equal(ep.terminations, terms)
        np.testing.assert_array_equal(ep.truncations, truncs)
        for key in INFO_KEYS:
            np.testing.assert_array_equal(ep.infos[key], [inf[key] for inf in infos], err_msg=key)
        assert "scenario" not in ep.infos  # strings go to the episode metadata
    metas = list(ds.storage.get_episode_metadata(range(3)))
    assert [m["seed"] for m in metas] == [10, 11, 12]
    decoded = episode_metadata(path)
    env.reset(seed=11)
    assert decoded[1]["seed"] == 11 and decoded[1]["total_steps"] == len(ds[1].rewards)
    assert decoded[1]["scenario_params"]["line"] == pytest.approx(env.unwrapped.line)
    assert decoded[1]["strings"]["scenario"] == "fake"
    coll = json.loads((path / "collection.json").read_text())
    assert coll["env_id"] == FAKE_ID and coll["episodes"] == 3 and "ego_heading" in coll["info_keys"]
    import h5py

    # The arrays were stored compressed (lossless: the replay above compared every value).
    with h5py.File(path / "data" / "main_data.hdf5", "r") as f:
        kinds = {}
        f.visititems(lambda name, obj: kinds.setdefault(name, obj.compression) if isinstance(obj, h5py.Dataset) else None)
    assert any(n.endswith("observations/grid") and c == "gzip" for n, c in kinds.items()), kinds


def test_relative_output_path(tmp_path, monkeypatch) -> None:
    """`--out runs/data` (relative, as `make quickstart` uses) must not double the path inside Minari."""
    import minari

    from compact_agent.data.loading import dataset_to_tensordict

    monkeypatch.chdir(tmp_path)
    path = collect(FAKE_ID, POLICY, 2, 0, Path("runs") / "data", dataset_id="rel-v0", progress=False)
    assert path.is_absolute() and (tmp_path / "runs" / "data" / "rel-v0" / "data" / "main_data.hdf5").exists()
    assert minari.MinariDataset(path / "data").total_episodes == 2
    assert int(dataset_to_tensordict(Path("runs") / "data" / "rel-v0")["episode"].max()) == 1


def test_two_workers_match_one(tmp_path) -> None:
    import minari

    a = collect(FAKE_ID, POLICY, 4, 0, tmp_path / "a", workers=1, dataset_id="w-v0", progress=False)
    b = collect(FAKE_ID, POLICY, 4, 0, tmp_path / "b", workers=2, dataset_id="w-v0", progress=False)
    da, db = minari.MinariDataset(a / "data"), minari.MinariDataset(b / "data")
    for ea, eb in zip(da.iterate_episodes(), db.iterate_episodes(), strict=True):
        np.testing.assert_array_equal(ea.observations["grid"], eb.observations["grid"])
        np.testing.assert_array_equal(ea.infos["ego_x"], eb.infos["ego_x"])


def test_bad_input(tmp_path) -> None:
    with pytest.raises(ValueError, match="episodes"):
        collect(FAKE_ID, POLICY, 0, 0, tmp_path)
    with pytest.raises(ValueError, match="workers"):
        collect(FAKE_ID, POLICY, 1, 0, tmp_path, workers=0)
    with pytest.raises(ValueError, match="dataset-id"):
        collect(FAKE_ID, POLICY, 1, 0, tmp_path, dataset_id="no version")
    collect(FAKE_ID, POLICY, 1, 0, tmp_path, dataset_id="x-v0", progress=False)
    with pytest.raises(ValueError, match="already exists"):
        collect(FAKE_ID, POLICY, 1, 0, tmp_path, dataset_id="x-v0", progress=False)


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "compact_agent", "collect", "--env", "test_collect:FakeDriveSlow-v0",
            "--policy", POLICY, "--no-progress", *args]  # fmt: skip


def _env() -> dict:
    return dict(
        os.environ, PYTHONPATH=os.pathsep.join([str(Path(__file__).parent), os.environ.get("PYTHONPATH", "")])
    )


def test_sigkill_then_resume_gives_complete_dataset(tmp_path) -> None:
    import minari

    out = tmp_path / "out"
    args = ["--episodes", "12", "--seed", "3", "--out", str(out), "--dataset-id", "k-v0", "--workers", "2"]
    proc = subprocess.Popen(_cli(*args), env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    staging = out / ".staging-k-v0"
    deadline = time.time() + 60
    while time.time() < deadline and len(list(staging.glob("episode_*.npz"))) < 2:
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    time.sleep(1.5)  # the orphaned workers notice within 0.5 s and exit: no more episodes appear
    n_staged = len(list(staging.glob("episode_*.npz")))
    time.sleep(1.5)
    assert len(list(staging.glob("episode_*.npz"))) == n_staged
    assert 2 <= n_staged < 12, "the run must be killed mid-way"
    assert not (out / "k-v0").exists()  # nothing that loads as a dataset
    # Without --resume it refuses to clobber the interrupted run.
    r = subprocess.run(_cli(*args), env=_env(), capture_output=True, text=True)
    assert r.returncode == 2 and "--resume" in r.stderr
    r = subprocess.run(_cli(*args, "--resume"), env=_env(), capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    ds = minari.MinariDataset(out / "k-v0" / "data")
    # The uninterrupted reference: the same dynamics without the delay.
    ref = collect(FAKE_ID, POLICY, 12, 3, tmp_path / "ref", dataset_id="k-v0", progress=False)
    ref_ds = minari.MinariDataset(ref / "data")
    assert ds.total_episodes == ref_ds.total_episodes == 12
    assert ds.total_steps == ref_ds.total_steps
    for e1, e2 in zip(ds.iterate_episodes(), ref_ds.iterate_episodes(), strict=True):
        np.testing.assert_array_equal(e1.observations["ego"], e2.observations["ego"])


def test_a_second_collection_of_a_dataset_is_refused_and_live_builds_are_kept(tmp_path) -> None:
    """Two collections into one root: the second of the same dataset fails at once and writes nothing; a
    build directory of another live collection survives a collection, a dead one's is removed."""
    import fcntl

    from compact_agent.data.build import BUILD_PREFIX
    from compact_agent.data.collect import LOCK_PREFIX

    out = tmp_path / "root"
    out.mkdir()
    fd = os.open(out / f"{LOCK_PREFIX}same-v0", os.O_RDWR | os.O_CREAT)
    fcntl.flock(fd, fcntl.LOCK_EX)
    os.write(fd, b"4242")
    try:
        with pytest.raises(ValueError, match=r"another collection of this dataset is running \(pid 4242\)"):
            collect(FAKE_ID, POLICY, 2, 0, out, dataset_id="same-v0", progress=False)
    finally:
        os.close(fd)
    assert not (out / "same-v0").exists() and not list(out.glob(".staging-*"))
    sleeper = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        live, dead = out / f"{BUILD_PREFIX}{sleeper.pid}", out / f"{BUILD_PREFIX}999999999"
        live.mkdir()
        dead.mkdir()
        path = collect(FAKE_ID, POLICY, 2, 0, out, dataset_id="other-v0", progress=False)
        assert path.is_dir() and live.is_dir() and not dead.exists()
        assert not (out / f"{LOCK_PREFIX}other-v0").exists()  # released and removed
    finally:
        sleeper.kill()
        sleeper.wait()


def test_bad_env_or_policy_writes_nothing(tmp_path) -> None:
    with pytest.raises(ValueError, match="NoSuchEnv"):
        collect("NoSuchEnv-v0", POLICY, 1, 0, tmp_path / "a")
    with pytest.raises(ValueError, match="callable"):
        collect(FAKE_ID, "test_collect:nothing_here", 1, 0, tmp_path / "b")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()


def test_real_env_through_the_cli(tmp_path, capsys) -> None:
    import minari

    from compact_agent.cli import main
    from compact_agent.model.trajectory import CONTRACT_ACCEL_BINS

    out = tmp_path / "real"
    rc = main(["collect", "--env", "memdrive/OccludedCrossing-v0", "--policy", "expert", "--episodes", "3",
               "--seed", "900", "--out", str(out), "--no-progress"])  # fmt: skip
    assert rc == 0
    path = out / "memdrive" / "occluded-crossing" / "expert-v0"  # the default id, nested like Minari's
    assert main(["data", "check", str(path)]) == 0
    assert "OK" in capsys.readouterr().out
    os.environ["MINARI_DATASETS_PATH"] = str(out)  # reset per test by the autouse fixture
    assert "memdrive/occluded-crossing/expert-v0" in minari.list_local_datasets()
    assert main(["data", "check", "memdrive/occluded-crossing/expert-v0"]) == 0  # by Minari id too
    ds = minari.load_dataset("memdrive/occluded-crossing/expert-v0")
    assert ds.total_episodes == 3
    ep = next(ds.iterate_episodes())
    t = len(ep.rewards)
    assert ep.observations["grid"].shape == (t + 1, 2, 32, 32) and ep.actions.shape == (t,)
    for key in (
        "ego_x",
        "ego_y",
        "ego_heading",
        "ego_speed",
        "crashed",
        "violation",
        "arrived",
        "line_offset",
    ):
        assert ep.infos[key].shape == (t + 1,)
    # Realised acceleration = the action's bin unless the speed clips at 0 / max or the episode ends mid-step.
    dv = np.diff(ep.infos["ego_speed"]) / 0.25
    cmd = np.asarray(CONTRACT_ACCEL_BINS)[ep.actions]
    assert np.mean(np.abs(dv - cmd) < 1e-6) > 0.9
    assert list(ds.storage.get_episode_metadata([2]))[0]["seed"] == 902
    from compact_agent.data.loading import episode_metadata

    params = episode_metadata(path)[2]["scenario_params"]  # memdrive's scenario_params(), per episode
    env = gym.make("memdrive/OccludedCrossing-v0")
    env.reset(seed=902)
    assert params == env.unwrapped.scenario_params() and isinstance(params["hidden_episode"], bool)
    assert main(["data", "check", str(tmp_path / "missing")]) == 2
