"""The names of the Minari datasets: `<env namespace>/<scenario>/<policy>-v0`, parsed and checked like Minari's ids."""

from __future__ import annotations

import re

import gymnasium as gym

# Minari 0.5's id grammar (minari.dataset.minari_dataset.DATASET_ID_RE, minari.namespace.NAMESPACE_REGEX),
# with the version required: Minari's parse_dataset_id fails on an id without one.
NAMESPACE_RE = re.compile(r"[-_\w][-_\w/]*[-_\w]+")
DATASET_ID_RE = re.compile(rf"(?:(?P<namespace>{NAMESPACE_RE.pattern})/)?(?P<name>[-_\w]+?)-v(?P<version>\d+)")


def _kebab(text: str) -> str:
    """`OccludedCrossing` -> `occluded-crossing`, `rule_history` -> `rule-history` (lower case, digits, -)."""
    text = re.sub(r"([a-z0-9])([A-Z])", r"\1-\2", text)
    text = re.sub(r"([A-Z]+)([A-Z][a-z])", r"\1-\2", text)  # an acronym before a word: HTTPServer
    return re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")


def _split_env_id(env_id: str) -> tuple[list[str], str]:
    """(namespace parts, name without version) of a gymnasium id, without any `module:` prefix."""
    *namespace, name = env_id.split(":")[-1].split("/")
    return [p for p in namespace if p], re.sub(r"-v\d+$", "", name)


def scenario_name(env_id: str) -> str:
    """Short lower-case scenario name of a gymnasium id: memdrive/OccludedCrossing-v0 -> occluded-crossing."""
    return _kebab(_split_env_id(env_id)[1]) or "env"


def _policy_name(policy: str) -> str:
    # `checkpoint:runs/x/checkpoints/final` -> final, `module:make_expert` -> make-expert.
    tail = re.split(r"[\\/]", policy.split(":")[-1].rstrip("/\\"))[-1]
    return _kebab(tail) or "policy"


def _observation_version(env_id: str) -> int:
    """The `observation_version` a registered id passes its env (memdrive's -v2 ids: 1), else 0."""
    import memdrive  # noqa: F401  (registers the memdrive/* ids)

    spec = gym.registry.get(env_id)
    return int(spec.kwargs.get("observation_version", 0)) if spec is not None else 0


def default_dataset_id(env_id: str, policy: str) -> str:
    """Default Minari id `<env namespace>/<scenario>/<policy>-v0`, e.g. memdrive/occluded-crossing/expert-v0.

    Nested like Minari's own ids (`D4RL/door/human-v2`); an env without a namespace gives `<scenario>/<policy>-v0`.
    Ids whose observations differ get their own name: `<policy>-obs1-v0` for observation version 1 (-v2 ids),
    so a shared datasets root never hands one layout's data to a model of the other.
    """
    namespace_parts, _ = _split_env_id(env_id)
    namespace = "/".join([*(_kebab(p) or "env" for p in namespace_parts), scenario_name(env_id)])
    if not NAMESPACE_RE.fullmatch(namespace):  # Minari wants 2+ characters: a one-letter env name alone
        namespace = f"gym/{namespace}"
    obs = _observation_version(env_id)
    return f"{namespace}/{_policy_name(policy)}{f'-obs{obs}' if obs else ''}-v0"


def parse_dataset_id(dataset_id: str) -> tuple[str | None, str, int]:
    """(namespace or None, name, version) of a Minari id like `memdrive/occluded-crossing/expert-v0`.

    Accepts what Minari accepts, nested namespaces included, except empty namespace levels (`a//b`), which
    Minari would store under `a/b` and then fail to list.
    """
    match = DATASET_ID_RE.fullmatch(dataset_id) if isinstance(dataset_id, str) else None
    namespace = match["namespace"] if match else None
    if match is None or (namespace is not None and "" in namespace.split("/")):
        raise ValueError(
            "--dataset-id must look like '[namespace/[sub-namespace/...]]name-vN' (Minari's ids: letters, digits, "
            f"_ and -, each namespace 2+ characters, e.g. memdrive/occluded-crossing/expert-v0), got {dataset_id!r}"
        )
    return namespace, match["name"], int(match["version"])


def namespace_levels(dataset_id: str) -> list[str]:
    """Every namespace above a dataset, outermost first: memdrive/oc/expert-v0 -> [memdrive, memdrive/oc]."""
    namespace = parse_dataset_id(dataset_id)[0]
    parts = namespace.split("/") if namespace else []
    return ["/".join(parts[: i + 1]) for i in range(len(parts))]
