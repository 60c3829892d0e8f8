"""The `compact-agent` command: one subcommand per job, each implemented in the module that owns it."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Callable, Sequence

# (subcommand, module, help). Each module defines `add_arguments(parser)` and `run(args) -> int`,
# imported lazily so `compact-agent eval --help` does not pay for importing torch.
_COMMANDS: list[tuple[str, str, str]] = [
    ("collect", "compact_agent.collect", "roll out a policy and write a Minari dataset"),
    ("data", "compact_agent.data_cli", "inspect and check datasets (`data check PATH`)"),
    ("train", "compact_agent.train.cli", "run a YAML training recipe (BC, DAgger, PPO)"),
    ("recipes", "compact_agent.train.recipes_cli", "list the shipped training recipes, or print one (`recipes NAME`)"),
    ("checkpoint", "compact_agent.checkpoint_cli", "verify checkpoints by sha256 without loading (`checkpoint check DIR`)"),
    ("pretrained", "compact_agent.pretrained_cli", "list the shipped pretrained policies (`pretrained NAME` shows one)"),
    ("eval", "compact_agent.evaluate", "closed-loop evaluation of a policy on a memdrive env"),
    ("bench", "compact_agent.bench.cli", "benchmarks: `bench env | efficiency | suite | ladder | reward | train-speed`"),
    ("render", "compact_agent.render", "render episodes of a policy to a GIF"),
]


class UsageError(Exception):
    """A bad command line or input file: reported as one line, exit code 2, no traceback."""


def _load(module: str) -> tuple[Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]]:
    mod = importlib.import_module(module)
    return mod.add_arguments, mod.run


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """Build the parser; only the module of `command` (all of them when None) is imported."""
    parser = argparse.ArgumentParser(prog="compact-agent", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, module, help_text in _COMMANDS:
        p = sub.add_parser(name, help=help_text, description=help_text)
        if command is not None and name != command:
            continue  # listed for `--help`, its module not imported
        add_arguments, run = _load(module)
        add_arguments(p)
        p.set_defaults(_run=run)
    return parser


def _command_of(argv: Sequence[str]) -> str | None:
    """The subcommand named in argv (the first word that is not an option), if it is one of ours."""
    names = {name for name, _, _ in _COMMANDS}
    for word in argv:
        if not word.startswith("-"):
            return word if word in names else None
    return None


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `compact-agent` console script."""
    argv = list(sys.argv[1:] if argv is None else argv)
    command = _command_of(argv)
    # An unknown or missing command imports nothing: argparse then reports it.
    parser = build_parser(command) if command is not None else build_parser("")
    args = parser.parse_args(argv)
    try:
        return int(args._run(args) or 0)
    except (UsageError, FileNotFoundError, ValueError) as exc:
        print(f"compact-agent {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a full disk, a read-only directory: the writers leave the previous files intact
        print(f"compact-agent {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"compact-agent {args.command}: interrupted", file=sys.stderr)
        return 130
    except (ImportError, RuntimeError) as exc:
        # A missing extra and a worker pool that lost its workers are reported in one line; other errors
        # of these types are bugs and keep their traceback.
        from compact_agent.ray_backend import MissingExtraError
        from compact_agent.rollout import WorkerDied

        if isinstance(exc, (MissingExtraError, WorkerDied)):
            print(f"compact-agent {args.command}: error: {exc}", file=sys.stderr)
            return 1
        raise


if __name__ == "__main__":
    sys.exit(main())
