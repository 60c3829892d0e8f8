"""Training recipes: a YAML file parsed into dataclasses, refused before any work if a key or value is wrong."""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium
import yaml

from compact_agent.model.config import VARIANTS
from compact_agent.seeds import check_seeds
from compact_agent.train.schema import build, check_bounds, coerce, field_types, nonneg, one_of, pos, unit

if TYPE_CHECKING:
    from importlib.resources.abc import Traversable

    from compact_agent.model.config import CompactVAConfig

DATA_POLICIES: tuple[str, ...] = ("expert", "rule-history")
# PPO model selection scores (`ppo.val_metric`): success rate; Go SR (a stop-required episode counts only if the
# ego left within t_tol of its right of way, docs/metrics.md); their mean, which charges a late departure half
# a failure, so an iterate that buys success by hesitating is not preferred.
VAL_METRICS: tuple[str, ...] = ("success", "go_sr", "success_go")


@dataclass
class DatasetSpec:
    """Where the expert dataset lives, and how to collect it when it is missing."""

    # A Minari datasets root holding `<env namespace>/<scenario>/<policy>-v0` per env (collected there when missing);
    # None: `<out>/data`. Share one root between runs to train several variants on the same data.
    root: str | None = None
    policy: str = one_of("expert", DATA_POLICIES)
    episodes: int = pos(50)
    seed: int = nonneg(0)
    workers: int = pos(1)


@dataclass
class BCSpec:
    """Behaviour cloning: the paper's loss (its weights and horizon are `model:` fields) over windows of T frames."""

    steps: int = nonneg(1000)
    batch: int = pos(32)
    lr: float = pos(3e-4)
    weight_decay: float = nonneg(0.01)
    warmup: int = nonneg(50)
    T: int = pos(20)  # history frames per training window (>= the variant's span)
    grad_clip: float = pos(1.0)
    eval_every: int = nonneg(0)  # 0: closed-loop evaluation only at the end of the phase
    eval_episodes: int = nonneg(10)
    log_every: int = pos(10)
    # Departures from the paper's uniform loss, all off by default (docs/training.md, "BC weighting"):
    action_weight: float = nonneg(0.0)  # extra cross-entropy weight on the action token a1 (what the env executes)
    change_weight: float = nonneg(0.0)  # extra weight on steps whose expert action differs from the previous step's
    start_frac: float = unit(0.0)  # fraction of slices that start at an episode start (every step has exact memory)


@dataclass
class DaggerSpec:
    """DAgger: the student drives, the privileged expert relabels every state it visits, data is aggregated."""

    rounds: int = nonneg(0)
    episodes: int = pos(10)
    beta: float = unit(0.5)  # probability that the expert's action (not the student's) is executed, decayed per round
    beta_decay: float = unit(0.5)
    steps: int = nonneg(200)  # BC steps on the aggregated data after each round
    seed: int = nonneg(50_000)
    # Who labels the student's states: the privileged `expert`, or `rule-history`, which sees only what the
    # student sees (its own track memory of the observations) and so never acts on what cannot be observed.
    teacher: str = one_of("expert", DATA_POLICIES)


@dataclass
class PPOSpec:
    """PPO fine-tuning from the BC checkpoint."""

    frames: int = nonneg(0)  # 0: no PPO phase
    frames_per_batch: int = pos(256)
    epochs: int = pos(4)
    minibatch: int = pos(64)  # slices of `slice_len` steps per minibatch are `minibatch // slice_len`
    slice_len: int = pos(16)
    clip: float = unit(0.2)
    gamma: float = unit(0.99)
    lmbda: float = unit(0.95)
    entropy: float = nonneg(0.01)
    critic_coef: float = pos(0.5)
    critic_warmup_iters: int = nonneg(2)
    kl_to_bc: float = nonneg(0.0)
    # PPO trains and samples softmax(logits / temperature), the KL to BC compares both policies at it, and the
    # greedy policy (evaluation, validation) is the same at any temperature. Below 1 the rollouts stay near
    # the greedy policy, so their outcomes are about its decisions rather than about sampling noise.
    temperature: float = 1.0
    lr: float = pos(1e-4)
    critic_lr: float = pos(3e-4)
    grad_clip: float = pos(1.0)
    max_episode_steps: int = nonneg(0)  # 0: the env's own time limit
    # Model selection on validation seeds (disjoint from eval's): `checkpoints/ppo-best` is the best of BC and
    # every `val_every`-th PPO iteration by `val_metric` (VAL_METRICS); 0 episodes: off.
    val_episodes: int = nonneg(0)
    val_every: int = pos(1)
    val_seed: int = nonneg(200_000)
    val_metric: str = one_of("success", VAL_METRICS)
    # Collection: `local` (one torchrl Collector in this process) or `ray` (`collectors` torchrl RayCollector
    # workers, each stepping its own envs with a copy of the policy; RAY_ADDRESS picks the cluster).
    backend: str = one_of("local", ("local", "ray"))
    collectors: int = pos(1)
    # Copies of each env id stepped together with one batched policy forward per step (torchrl SerialEnv in
    # this process; `env_workers: true`: each copy in its own worker process, ParallelEnv). Local backend only.
    # The per-step cost is mostly the policy's, so batching pays and worker IPC does not (docs/benchmarks.md).
    envs: int = pos(1)
    env_workers: bool = False
    # Reward terms overriding those of the env ids' reward version in PPO's training envs only
    # (docs/scenarios.md, "Reward"), e.g. {wait: -0.1}; validation and evaluation never read the reward.
    reward: dict[str, float] = field(default_factory=dict)
    # Scenario config overrides (docs/scenarios.md) of PPO's training envs only, e.g. {yield_prob: 0.25} to
    # meet more of the cases BC gets wrong; validation and evaluation keep the recipe's envs as they are.
    env_kwargs: dict[str, Any] = field(default_factory=dict)
    # Asymmetric actor-critic: the value head also reads the env's privileged right-of-way flag
    # (ppo_envs.PRIVILEGED_KEYS) during PPO; the actor, and every checkpoint of it, still reads its observations only.
    privileged_critic: bool = False


@dataclass
class EvalSpec:
    """Closed-loop evaluation on seeds disjoint from the training data."""

    episodes: int = nonneg(20)
    seed: int = nonneg(100_000)
    workers: int = pos(1)
    # Envs stepped in lockstep with one batched forward when evaluating checkpoints: the same per-seed results as
    # 1, x5.4-5.9 the episodes/s at 32 (docs/benchmarks.md).
    batch: int = pos(32)
    baselines: list[str] = field(default_factory=lambda: ["rule-memoryless"])


@dataclass
class Recipe:
    """A whole training run: env(s), dataset, model, BC, DAgger, PPO, evaluation."""

    name: str = "run"
    env: list[str] = field(default_factory=lambda: ["memdrive/OccludedCrossing-v0"])
    variant: str = "compact"
    model: dict[str, Any] = field(default_factory=dict)  # overrides of CompactVAConfig.small()
    dataset: DatasetSpec = field(default_factory=DatasetSpec)
    bc: BCSpec = field(default_factory=BCSpec)
    dagger: DaggerSpec = field(default_factory=DaggerSpec)
    ppo: PPOSpec = field(default_factory=PPOSpec)
    eval: EvalSpec = field(default_factory=EvalSpec)
    seed: int = nonneg(0)
    checkpoint_every: int = pos(200)  # BC/DAgger steps between checkpoints; PPO checkpoints every iteration
    keep_checkpoints: int = pos(3)
    threads: int = nonneg(0)  # 0: leave torch's thread count alone
    # Start from trained weights instead of a fresh model: "pretrained:NAME" or "checkpoint:PATH", whose model
    # configuration must equal the recipe's. With bc.steps 0 and no DAgger, no dataset is needed (PPO only).
    init: str = ""

    def to_dict(self) -> dict[str, Any]:
        """The recipe as plain JSON-able data (what metadata.json records)."""
        return dataclasses.asdict(self)


# ----------------------------------------------------------------------------------------------- checks


def _check_ppo_env_kwargs(env_ids: list[str], kwargs: dict[str, Any]) -> None:
    """Each recipe env must accept `ppo.env_kwargs`: checked by the scenario's own config validation, over the
    id's registered kwargs, without building an env."""
    if not isinstance(kwargs, dict) or not all(isinstance(k, str) for k in kwargs):
        raise ValueError(f"ppo.env_kwargs: expected a mapping of scenario config keys, got {kwargs!r}")
    if "reward" in kwargs:
        raise ValueError("ppo.env_kwargs.reward: reward terms go in ppo.reward")
    for env_id in env_ids:  # registered memdrive ids (checked before)
        given = dict(kwargs)  # as gym.make passes them to the constructor: the id's kwargs, then these
        try:
            if "render_mode" in given:
                raise ValueError("render_mode is not a scenario config key (training envs do not render)")
            _scenario_class(env_id).validate_config(given.pop("config", None),
                                                    **{**gymnasium.spec(env_id).kwargs, **given})
        except (ValueError, TypeError) as exc:
            raise ValueError(f"ppo.env_kwargs: {env_id} refuses {kwargs!r}: {exc}") from None


def _scenario_class(env_id: str) -> Any:
    """The scenario class a registered memdrive id builds (its config checks and class attributes)."""
    from gymnasium.envs.registration import load_env_creator

    entry = gymnasium.spec(env_id).entry_point
    return load_env_creator(entry) if isinstance(entry, str) else entry


def _check_val_metric(env_ids: list[str], metric: str) -> None:
    """Go SR (and so `go_sr`, `success_go`) exists only for scenarios with a stop line (docs/metrics.md)."""
    for env_id in env_ids:  # registered memdrive ids (checked before): `stop_required` is a scenario class attribute
        if not getattr(_scenario_class(env_id), "stop_required", False):
            raise ValueError(f"ppo.val_metric={metric!r}: {env_id} has no stop line, so Go SR is undefined there; "
                             "use 'success'")


# CompactVAConfig fields that the recipe sets from elsewhere, so that one value has one place.
_MODEL_FROM_RECIPE = {"variant": "variant"}
# The model's loss settings: every recipe records them under `model:` (filled in at the config's defaults), so a
# stored recipe says which loss it trained with. Until 0.2 they were `bc.lambda_kl`, `bc.lambda_commit`, `bc.H`.
LOSS_KEYS: tuple[str, ...] = ("lambda_kl", "lambda_commit", "horizon")
MOVED_KEYS: dict[str, str] = {"bc.lambda_kl": "model.lambda_kl", "bc.lambda_commit": "model.lambda_commit",
                              "bc.H": "model.horizon"}


def _check_model_overrides(model: dict[str, Any]) -> dict[str, Any]:
    """Check `model:` keys against CompactVAConfig and coerce their values; LOSS_KEYS are always filled in."""
    from compact_agent.model.config import CompactVAConfig  # the model package owns the config schema

    types_ = field_types(CompactVAConfig)
    out = {}
    for key, value in {**{k: CompactVAConfig.__dataclass_fields__[k].default for k in LOSS_KEYS}, **model}.items():
        if key in _MODEL_FROM_RECIPE:
            raise ValueError(f"model.{key}: set it with the recipe key {_MODEL_FROM_RECIPE[key]!r} instead")
        if key not in types_:
            raise ValueError(f"unknown recipe key 'model.{key}'; expected a CompactVAConfig field: {sorted(types_)}")
        tp = types_[key]
        try:
            out[key] = coerce(f"model.{key}", value, tp)
        except TypeError:
            out[key] = value  # a structured field (levels, grid_shape): CompactVAConfig validates it itself
    return out


def model_config(recipe: Recipe) -> CompactVAConfig:
    """The CompactVAConfig a recipe describes: `CompactVAConfig.small(variant)` + `model:`."""
    from compact_agent.model.config import CompactVAConfig

    try:
        cfg = CompactVAConfig.small(recipe.variant, **recipe.model)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"model: {exc}") from None
    if (recipe.bc.steps or recipe.dagger.rounds) and recipe.bc.T < cfg.span:  # PPO alone trains on whole segments
        raise ValueError(f"bc.T: windows of {recipe.bc.T} frames are shorter than the {cfg.span} frames of "
                         f"history variant {recipe.variant!r} reads; expected bc.T >= {cfg.span}")
    return cfg


def _check_ppo(recipe: Recipe) -> None:
    """PPO's cross-field constraints: batch geometry, reward terms, env kwargs, selection metric, backend."""
    p, n_env = recipe.ppo, len(recipe.env)
    per_env = p.frames_per_batch // n_env
    if p.frames_per_batch % n_env:
        raise ValueError(f"ppo.frames_per_batch: expected a multiple of the number of envs ({n_env}), "
                         f"got {p.frames_per_batch}")
    if per_env % p.slice_len:
        raise ValueError(f"ppo.slice_len: expected a divisor of the {per_env} steps per env of a batch "
                         f"(ppo.frames_per_batch / envs), got {p.slice_len}")
    if p.minibatch % p.slice_len or p.minibatch > p.frames_per_batch:
        raise ValueError(f"ppo.minibatch: expected a multiple of ppo.slice_len ({p.slice_len}) and <= "
                         f"ppo.frames_per_batch ({p.frames_per_batch}), got {p.minibatch}")
    if not (math.isfinite(p.temperature) and p.temperature > 0):
        raise ValueError(f"ppo.temperature: expected a finite number > 0, got {p.temperature!r}")
    from memdrive.config import REWARD_TERMS

    for term, value in p.reward.items():
        if term not in REWARD_TERMS:
            raise ValueError(f"ppo.reward.{term}: unknown reward term; expected one of {list(REWARD_TERMS)}")
        try:
            p.reward[term] = coerce(f"ppo.reward.{term}", value, float)
        except ValueError:
            raise ValueError(f"ppo.reward.{term}: expected a number, got {value!r}") from None
        if not math.isfinite(p.reward[term]):
            raise ValueError(f"ppo.reward.{term}: expected a finite number, got {value!r}")
    if p.env_kwargs:
        _check_ppo_env_kwargs(recipe.env, p.env_kwargs)
    if p.val_metric != "success" and p.val_episodes and p.frames:
        _check_val_metric(recipe.env, p.val_metric)
    if p.collectors > 1 and p.backend != "ray":
        raise ValueError(f"ppo.collectors: {p.collectors} collectors need ppo.backend 'ray' (got {p.backend!r})")
    if p.envs > 1 and p.backend != "local":
        raise ValueError(f"ppo.envs: {p.envs} env copies need ppo.backend 'local' (got {p.backend!r}); "
                         "with 'ray', ppo.collectors parallelises the collection")
    if per_env % (p.envs * p.slice_len):
        raise ValueError(f"ppo.envs: each of the {p.envs} env copies gets a whole number of ppo.slice_len "
                         f"({p.slice_len}) steps only if they divide the {per_env} steps per env id of a batch")
    if per_env % (p.collectors * p.slice_len):
        raise ValueError(f"ppo.collectors: each of the {p.collectors} collectors gets a whole number of "
                         f"ppo.slice_len ({p.slice_len}) steps per env only if they divide the {per_env} steps "
                         "per env of a batch")


def _check_seeds(recipe: Recipe) -> None:
    """Training, DAgger, validation and evaluation episodes on disjoint seeds, each inside its named range."""
    d, g, p, e = recipe.dataset, recipe.dagger, recipe.ppo, recipe.eval
    e_seeds = range(e.seed, e.seed + e.episodes)
    v_seeds = range(p.val_seed, p.val_seed + p.val_episodes)
    if p.val_episodes and e.episodes and e_seeds.start < v_seeds.stop and v_seeds.start < e_seeds.stop:
        raise ValueError(f"ppo.val_seed: validation seeds {v_seeds.start}..{v_seeds.stop - 1} overlap the evaluation "
                         f"seeds {e_seeds.start}..{e_seeds.stop - 1}; model selection must not see the test seeds")
    train_ranges = {"dataset": (d.seed, d.seed + d.episodes)}
    if g.rounds:
        train_ranges["dagger"] = (g.seed, g.seed + g.rounds * g.episodes)
    n_eval = max(e.episodes, recipe.bc.eval_episodes)
    for name, (lo, hi) in train_ranges.items():
        if lo < e.seed + n_eval and e.seed < hi:
            raise ValueError(f"eval.seed: evaluation seeds [{e.seed}, {e.seed + n_eval}) overlap the {name} "
                             f"seeds [{lo}, {hi}); expected disjoint seeds")
    if g.rounds and d.seed < g.seed + g.rounds * g.episodes and g.seed < d.seed + d.episodes:
        raise ValueError(f"dagger.seed: DAgger seeds overlap the dataset seeds [{d.seed}, {d.seed + d.episodes})")
    # Each purpose draws its episodes from its own named range (compact_agent.seeds, docs/contracts.md).
    check_seeds("dataset.seed", d.seed, d.episodes if (recipe.bc.steps or g.rounds) else 0, ("data",))
    check_seeds("dagger.seed", g.seed, g.rounds * g.episodes, ("dagger",))
    check_seeds("ppo.val_seed", p.val_seed, p.val_episodes if p.frames else 0, ("validation",))
    check_seeds("eval.seed", e.seed, n_eval, ("test", "report"))


def validate(recipe: Recipe) -> Recipe:
    """Check every value's range and cross-field constraints; raise ValueError naming the key."""
    if not recipe.env:
        raise ValueError("env: expected at least one env id")
    from memdrive import ALL_ENV_IDS, POLICY_NAMES  # ids: -v0, the -v1 reward, the -v2 observation

    for i, env_id in enumerate(recipe.env):
        if env_id not in ALL_ENV_IDS:
            raise ValueError(f"env[{i}]: unknown env id {env_id!r}; expected one of {list(ALL_ENV_IDS)}")
    if recipe.variant not in VARIANTS:
        raise ValueError(f"variant: unknown variant {recipe.variant!r}; expected one of {list(VARIANTS)}")
    if not recipe.name or "/" in recipe.name:
        raise ValueError(f"name: expected a non-empty name without '/', got {recipe.name!r}")
    recipe.model = _check_model_overrides(recipe.model)
    check_bounds(recipe)
    _check_ppo(recipe)
    for i, name in enumerate(recipe.eval.baselines):
        if name not in POLICY_NAMES and not name.startswith(("checkpoint:", "sb3:")):
            raise ValueError(f"eval.baselines[{i}]: unknown policy {name!r}; expected one of {list(POLICY_NAMES)}, "
                             "checkpoint:PATH or sb3:PATH")
    _check_seeds(recipe)
    if recipe.init and not (recipe.init.startswith(("pretrained:", "checkpoint:")) and recipe.init.split(":", 1)[1]):
        raise ValueError(f"init: expected 'pretrained:NAME' or 'checkpoint:PATH' (or empty), got {recipe.init!r}")
    model_config(recipe)  # builds (and so validates) the model configuration
    return recipe


# ----------------------------------------------------------------------------------------------- entry points


def _apply_override(data: dict[str, Any], assignment: str) -> None:
    if "=" not in assignment:
        raise ValueError(f"--set {assignment!r}: expected key=value, e.g. bc.lr=1e-3")
    key, raw = assignment.split("=", 1)
    parts = key.strip().split(".")
    if not all(parts):
        raise ValueError(f"--set {assignment!r}: expected a dotted key such as bc.lr")
    # Check the path against the schema here so that a typo in a nested key is named as typed.
    cls: Any = Recipe
    for i, part in enumerate(parts):
        full = ".".join(parts[: i + 1])
        if cls is None:
            raise ValueError(f"--set {key}: {'.'.join(parts[:i])!r} is not a section")
        types_ = field_types(cls)
        if full in MOVED_KEYS:
            raise ValueError(f"--set {full}: moved to {MOVED_KEYS[full]} (the model's loss settings are `model:` fields)")
        if part not in types_:
            raise ValueError(f"--set: unknown recipe key {full!r}; expected one of {sorted(types_)}")
        if cls is Recipe and part == "model":
            if len(parts) != 2:
                raise ValueError(f"--set {key}: model overrides are one level deep (model.FIELD)")
            break  # model fields are checked against CompactVAConfig by validate()
        tp = types_[part]
        cls = tp if dataclasses.is_dataclass(tp) else None
    node = data
    for part in parts[:-1]:
        node = node.setdefault(part, {})
        if not isinstance(node, dict):
            raise ValueError(f"--set {key}: {part!r} is not a section in the recipe")
    try:
        node[parts[-1]] = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as exc:
        raise ValueError(f"--set {key}: value {raw!r} is not valid YAML ({str(exc).splitlines()[0]})") from exc


def parse_recipe(data: Mapping[str, Any], overrides: Sequence[str] = ()) -> Recipe:
    """Build and validate a Recipe from parsed YAML plus `key=value` overrides."""
    plain: dict[str, Any] = yaml.safe_load(yaml.safe_dump(dict(data) if data is not None else {}))  # deep copy
    data = plain
    for old, new in _moved(data):
        raise ValueError(f"{old}: moved to {new} (the model's loss settings are `model:` fields); a stored recipe "
                         "(recipe.json, `compact-agent pretrained NAME --recipe`) is converted when it is read")
    for assignment in overrides:
        _apply_override(data, assignment)
    return validate(build(Recipe, data, ""))


def load_recipe(path: str | os.PathLike[str] | Traversable, overrides: Sequence[str] = ()) -> Recipe:
    """Read a recipe YAML file, apply `--set` overrides and validate the result."""
    # A shipped recipe is a Traversable, a plain Path unless the package is imported from a zip.
    path = Path(path) if isinstance(path, (str, os.PathLike)) else path
    if not path.is_file():
        raise FileNotFoundError(f"recipe {str(path)!r} does not exist")
    try:
        data = yaml.safe_load(path.read_text())
    except yaml.YAMLError as exc:
        raise ValueError(f"recipe {str(path)!r} is not valid YAML: {exc}") from None
    if data is None or data == {}:
        # An empty file would otherwise start a default run of an hour or more.
        raise ValueError(f"recipe {str(path)!r} is empty; expected a mapping of recipe keys (`compact-agent recipes "
                         "quickstart` prints a complete one)")
    if not isinstance(data, Mapping):
        raise ValueError(f"recipe {str(path)!r}: expected a mapping at the top level, got {type(data).__name__}")
    return parse_recipe(data, overrides)


def recipe_from_dict(data: Mapping[str, Any]) -> Recipe:
    """Rebuild a Recipe from `Recipe.to_dict()` output, also one stored by an older version."""
    return parse_recipe(upgrade_recipe(data))


# Keys removed since 0.1 because their results were negative (docs/findings.md), with the value that meant
# "off": a stored recipe holding that value computes what it computed without the key.
REMOVED_KEYS: dict[str, dict[str, Any]] = {
    "ppo": {"teacher": "", "teacher_coef": 0.0, "teacher_target": "action", "privileged_aux": 0.0},
}


def _moved(data: Mapping[str, Any]) -> list[tuple[str, str]]:
    """The MOVED_KEYS (old, new) that `data` still has at their old place."""
    out = []
    for old, new in MOVED_KEYS.items():
        section, key = old.split(".")
        if isinstance(data.get(section), Mapping) and key in data[section]:
            out.append((old, new))
    return out


def _move_keys(data: Mapping[str, Any]) -> dict[str, Any]:
    """A stored recipe dict with the MOVED_KEYS at their new place (a run written before the move resumes)."""
    out = {k: dict(v) if isinstance(v, Mapping) else v for k, v in data.items()}
    for old, new in _moved(out):
        (section, key), (new_section, new_key) = old.split("."), new.split(".")
        value = out[section].pop(key)
        out.setdefault(new_section, {}).setdefault(new_key, value)
    return out


def _drop_removed(data: Mapping[str, Any]) -> dict[str, Any]:
    """`data` without the REMOVED_KEYS that hold their off value; ValueError for one that was on."""
    out = dict(data)
    for section, keys in REMOVED_KEYS.items():
        if not isinstance(out.get(section), Mapping):
            continue
        sec = dict(out[section])
        for key, off in keys.items():
            if key in sec:
                if sec[key] != off:
                    raise ValueError(f"{section}.{key}={sec[key]!r}: this option was removed after it did not help "
                                     "(docs/findings.md); the run needs compact-agent 0.1")
                del sec[key]
        out[section] = sec
    return out


def upgrade_recipe(data: Mapping[str, Any]) -> dict[str, Any]:
    """A stored recipe dict in today's schema: removed keys at their off value dropped, moved keys moved."""
    return _move_keys(_drop_removed(data))


def with_defaults(data: Mapping[str, Any]) -> dict[str, Any]:
    """A stored recipe dict with the keys added since it was written filled in at their defaults.

    A run or ladder started before a recipe key existed resumes when the new key keeps its default (the run
    computes what it computed); a value that differs is still reported by the resume check.
    """
    defaults = Recipe().to_dict()
    data = upgrade_recipe(data)

    def fill(d: Any, base: Any) -> Any:
        if not (isinstance(d, Mapping) and isinstance(base, Mapping)):
            return d
        return {**{k: v for k, v in base.items() if k not in d}, **{k: fill(v, base.get(k)) for k, v in d.items()}}

    return fill(dict(data), defaults)
