"""Does a policy's memory still hold the car that the occluder now hides? A linear probe on the recurrent state.

    python scripts/memory_probe.py --policies oc-compact-s0 oc-dense-s0 oc-short-s0 --episodes 600 \
        --seed 400000 [--json PATH]

Each pretrained OccludedCrossing policy drives its own episodes (seeds SEED..SEED+N-1, none of them a test
seed of the ladder). At the first step where the ego has stopped at the line (speed < 0.5 m/s, within 3 m of
it), its recurrent state is recorded (the memory tokens its backbone reads at the next decision, flattened; and each level's alone), with the episode's case: "hidden" (a
car seen on the approach is inside the hidden stretch now) or not ("none", "control"). A logistic regression
(standardised features, L2 chosen on a validation split) is fitted on the first 60% of the episodes and
tested on the last 40%. High held-out accuracy: the memory carries the hidden car and the policy's
hesitation comes from how it reads it; chance-level accuracy: the compression lost it. `short` (1 s of
context) is the control: what the current frames alone give away.
"""

from __future__ import annotations

import argparse
import math
from typing import Any

import gymnasium as gym
import memdrive  # noqa: F401  (registers the memdrive/* ids)
import numpy as np
import torch

from compact_agent.policy.saving import load_model
from compact_agent.policy.stepper import BatchStepper
from compact_agent.pretrained import index

ENV = "memdrive/OccludedCrossing-v0"


def _model(name: str) -> Any:
    """A pretrained policy's network by name, or a checkpoint's (`checkpoint:PATH`)."""
    from importlib.resources import as_file

    from compact_agent.pretrained import pretrained_dir

    if name.startswith("checkpoint:"):
        return load_model(name.removeprefix("checkpoint:"))
    with as_file(pretrained_dir(name)) as path:
        return load_model(path)


def level_sizes(model: Any) -> list[int]:
    """Tokens per level in the backbone's memory sequence, oldest level first (as `assemble` orders them)."""
    mem, cfg = model.memory, model.cfg
    return [len(mem.slot_ages(k)) * cfg.n_cam * mem.layout[k][1] for k in reversed(range(len(mem.layout)))]


def memory_tokens(model: Any, state: dict[str, torch.Tensor], i: int) -> torch.Tensor:
    """The memory tokens the backbone reads at slot i's next decision [M, d] (the state after this step)."""
    mem = model.memory
    with torch.no_grad():
        buffers = [state[f"mem_l{k}"][i] for k in range(len(mem.layout))]  # [1, C_k, tok_k, d]
        return mem.assemble(buffers, state["mem_step"][i].reshape(1))[0]


def stop_states(name: str, episodes: int, seed: int, batch: int = 16) -> tuple[np.ndarray, np.ndarray, int]:
    """(memory tokens [n, M, d], hidden labels [n], episodes that never stopped) for one pretrained policy."""
    env_id = ENV if name.startswith("checkpoint:") else index()[name]["env"]
    model = _model(name)
    feats: list[np.ndarray] = []
    labels: list[bool] = []
    never = 0
    seeds = list(range(seed, seed + episodes))
    for start in range(0, episodes, batch):
        chunk = seeds[start:start + batch]
        envs = [gym.make(env_id) for _ in chunk]
        stepper = BatchStepper(model, len(chunk))
        obs, live, case = {}, set(range(len(chunk))), {}
        for i, (env, s) in enumerate(zip(envs, chunk, strict=True)):
            obs[i], _ = env.reset(seed=s)
            case[i] = env.unwrapped.scenario_params()["case"]
        while live:
            slots = sorted(live)
            actions = stepper.act(slots, [obs[i] for i in slots])
            for i, a in zip(slots, actions, strict=True):
                obs[i], _, term, trunc, info = envs[i].step(a)
                if info["ego_speed"] < 0.5 and abs(info["line_offset"]) < 3.0:
                    feats.append(memory_tokens(model, stepper.state, i).numpy())
                    labels.append(case[i] == "hidden")
                    live.discard(i)
                elif term or trunc:
                    never += 1
                    live.discard(i)
        for env in envs:
            env.close()
    return np.stack(feats), np.array(labels), never


def fit_probe(x: np.ndarray, y: np.ndarray, train_frac: float = 0.6) -> dict[str, Any]:
    """Logistic regression on the first `train_frac` (L2 picked on its last quarter), tested on the rest."""
    n = len(y)
    n_tr = int(n * train_frac)
    n_fit = int(n_tr * 0.75)
    mu, sd = x[:n_tr].mean(0), x[:n_tr].std(0) + 1e-6
    z = torch.as_tensor((x - mu) / sd, dtype=torch.float32)
    t = torch.as_tensor(y, dtype=torch.float32)

    def train(rows: slice, l2: float) -> torch.Tensor:
        w = torch.zeros(z.shape[1] + 1, requires_grad=True)
        opt = torch.optim.LBFGS([w], max_iter=200, line_search_fn="strong_wolfe")

        def closure() -> torch.Tensor:
            opt.zero_grad()
            logit = z[rows] @ w[:-1] + w[-1]
            loss = torch.nn.functional.binary_cross_entropy_with_logits(logit, t[rows]) + l2 * (w[:-1] ** 2).sum()
            loss.backward()
            return loss

        opt.step(closure)
        return w.detach()

    def acc(w: torch.Tensor, rows: slice) -> float:
        pred = (z[rows] @ w[:-1] + w[-1]) > 0
        return float((pred == t[rows].bool()).float().mean())

    grid = [1e-4, 1e-3, 1e-2, 1e-1, 1.0]
    val = {l2: acc(train(slice(0, n_fit), l2), slice(n_fit, n_tr)) for l2 in grid}
    best = max(grid, key=lambda l2: (val[l2], l2))
    w = train(slice(0, n_tr), best)
    test = slice(n_tr, n)
    n_test = n - n_tr
    a = acc(w, test)
    base = max(float(t[test].mean()), 1 - float(t[test].mean()))
    half = 1.96 * math.sqrt(max(a * (1 - a), 1e-9) / n_test)
    return {"test_accuracy": a, "ci95": [a - half, a + half], "majority_baseline": base, "n_train": n_tr,
            "n_test": n_test, "l2": best, "features": int(z.shape[1]), "hidden_share": float(t.mean())}


def main() -> None:
    """Probe each policy and print one row each."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policies", nargs="+", default=["oc-compact-s0", "oc-dense-s0", "oc-short-s0"],
                    help="pretrained OccludedCrossing policy names, or checkpoint:PATH")
    ap.add_argument("--episodes", type=int, default=600)
    ap.add_argument("--seed", type=int, default=400_000)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = {}
    print("| policy | features of | stopped episodes | hidden share | features | probe accuracy (held out) | "
          "majority |")
    print("|---|---|---|---|---|---|---|")
    for name in args.policies:
        x, y, never = stop_states(name, args.episodes, args.seed)
        sizes = level_sizes(_model(name))
        bounds = np.cumsum([0, *sizes])
        parts = {"all memory": x.reshape(len(y), -1)}
        if len(sizes) > 1:
            for j, size in enumerate(sizes):
                parts[f"level {len(sizes) - j} ({size} tokens)"] = x[:, bounds[j]:bounds[j + 1]].reshape(len(y), -1)
        rows[name] = {"stopped": len(y), "never_stopped": never, "probes": {}}
        for part, feats in parts.items():
            r = fit_probe(feats, y)
            rows[name]["probes"][part] = r
            print(f"| {name} | {part} | {len(y)} | {r['hidden_share']:.2f} | {r['features']} | "
                  f"{100 * r['test_accuracy']:.1f} [{100 * r['ci95'][0]:.1f}, {100 * r['ci95'][1]:.1f}] "
                  f"(n={r['n_test']}) | {100 * r['majority_baseline']:.1f} |", flush=True)
    if args.json:
        from compact_agent.io import write_json

        write_json(args.json, {"episodes": args.episodes, "seed": args.seed, "probes": rows})


if __name__ == "__main__":
    main()
