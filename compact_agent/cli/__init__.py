"""The `compact-agent` command: one subcommand per job, each implemented in the module that owns it."""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Callable, Sequence

# (subcommand, module, help). Each module defines `add_arguments(parser)` and `run(args) -> int`,
# imported lazily so `compact-agent eval --help` does not pay for importing torch.
_COMMANDS: list[tuple[str, str, str]] = [
    ("collect", "compact_agent.data.collect", "roll out a policy and write a Minari dataset"),
    ("data", "compact_agent.cli.data", "inspect and check datasets (`data check PATH`)"),
    ("train", "compact_agent.cli.train", "run a YAML training recipe (BC, DAgger, PPO)"),
    ("recipes", "compact_agent.cli.recipes", "list the shipped training recipes, or print one (`recipes NAME`)"),
    ("checkpoint", "compact_agent.cli.checkpoint", "verify checkpoints by sha256 without loading (`checkpoint check DIR`)"),
    ("pretrained", "compact_agent.cli.pretrained", "list the shipped pretrained policies (`pretrained NAME` shows one)"),
    ("eval", "compact_agent.runners.evaluate", "closed-loop evaluation of a policy on a memdrive env"),
    ("bench", "compact_agent.cli.bench", "benchmarks: `bench env | efficiency | suite | ladder | reward | train-speed`"),
    ("render", "compact_agent.runners.render", "render episodes of one or two policies to an annotated GIF"),
    ("train-sb3", "compact_agent.cli", "train a stable-baselines3 baseline (PPO, RecurrentPPO, DQN) on a memdrive env"),
]
# Commands that load checkpoints by name get `--allow-unverified` (checkpoints without checksums.json).
_LOADS_CHECKPOINTS = ("collect", "eval", "render")


class UsageError(Exception):
    """A bad command line or input file: reported as one line, exit code 2, no traceback."""


def _load(module: str) -> tuple[Callable[[argparse.ArgumentParser], None], Callable[[argparse.Namespace], int]]:
    if module == __name__:  # a thin command defined here
        return _train_sb3_arguments, _train_sb3_run
    mod = importlib.import_module(module)
    return mod.add_arguments, mod.run


def _train_sb3_arguments(parser: argparse.ArgumentParser) -> None:
    """The arguments of `python -m compact_agent.experiments.sb3_baselines`, which `train-sb3` runs."""
    from compact_agent.experiments.sb3_baselines import build_parser as sb3_parser

    for action in sb3_parser()._actions:  # its one argument table, so the two cannot drift apart
        if not isinstance(action, argparse._HelpAction):
            parser._add_action(action)


def _train_sb3_run(args: argparse.Namespace) -> int:
    """Train, save the zip and its PATH.json sidecar, print the sidecar."""
    import json

    from compact_agent.experiments.sb3_baselines import train_baseline

    meta = train_baseline(
        args.env, args.algo, args.timesteps, args.seed, args.out, n_envs=args.n_envs, gamma=args.gamma,
        extractor=args.extractor, tensorboard_log=args.tensorboard_log, verbose=0 if args.quiet else 1,
        threads=args.threads, checkpoint_every=args.checkpoint_every, resume=args.resume,
    )
    print(json.dumps(meta, indent=1))
    return 0


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """Build the parser; only the module of `command` (all of them when None) is imported."""
    from compact_agent import __version__

    parser = argparse.ArgumentParser(prog="compact-agent", description=__doc__)
    parser.add_argument("--version", action="version", version=f"compact-agent {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name, module, help_text in _COMMANDS:
        p = sub.add_parser(name, help=help_text, description=help_text)
        if command is not None and name != command:
            continue  # listed for `--help`, its module not imported
        add_arguments, run = _load(module)
        add_arguments(p)
        if name in _LOADS_CHECKPOINTS:
            p.add_argument("--allow-unverified", action="store_true",
                           help="load checkpoints that have no checksums.json (only directories you trust; "
                                "`compact-agent checkpoint seal DIR` records their checksums once)")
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
    if getattr(args, "allow_unverified", False):
        from compact_agent.io import ALLOW_UNVERIFIED_ENV

        os.environ[ALLOW_UNVERIFIED_ENV] = "1"  # read by every checkpoint load, inherited by the workers
    code = _dispatch(args)
    # Buffered output is written here at the latest, inside this process's handling, not at interpreter exit.
    return (code or 141) if _stdout_closed() else code


def _dispatch(args: argparse.Namespace) -> int:
    """Run the parsed command; bad input and known failures become one line on stderr and an exit code."""
    try:
        return int(args._run(args) or 0)
    except (UsageError, FileNotFoundError, ValueError) as exc:
        print(f"compact-agent {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError as exc:
        if _stdout_closed(after_error=True):  # `compact-agent pretrained NAME | head`: the reader left
            return 141  # 128 + SIGPIPE, as a shell reports a command killed by it
        print(f"compact-agent {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except OSError as exc:  # a full disk, a read-only directory: the writers leave the previous files intact
        print(f"compact-agent {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"compact-agent {args.command}: interrupted", file=sys.stderr)
        return 130
    except (ImportError, RuntimeError) as exc:
        # A missing extra and a worker pool that lost its workers are reported in one line; other errors
        # of these types are bugs and keep their traceback.
        from compact_agent.runners.ray_backend import MissingExtraError
        from compact_agent.runners.workers import WorkerDied

        if isinstance(exc, (MissingExtraError, WorkerDied)):
            print(f"compact-agent {args.command}: error: {exc}", file=sys.stderr)
            return 1
        raise


def _stdout_closed(after_error: bool = False) -> bool:
    """Flush stdout; True if that fails because its reader has gone (or, `after_error`, a write already failed
    and the reader is gone), and then stdout points at /dev/null so that Python's own flush at exit does not
    fail again."""
    try:
        sys.stdout.flush()
        gone = after_error and _reader_gone(sys.stdout.fileno())
    except BrokenPipeError:
        gone = True
    except (AttributeError, OSError, ValueError):  # stdout replaced by an object without a file descriptor
        return False
    if gone:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return gone


def _reader_gone(fd: int) -> bool:
    """Whether `fd` is a pipe whose reading end is closed (poll reports an error on it); False elsewhere."""
    import select

    if not hasattr(select, "poll"):
        return False
    poller = select.poll()
    poller.register(fd, select.POLLOUT)
    return any(ev & select.POLLERR for _, ev in poller.poll(0))


if __name__ == "__main__":
    sys.exit(main())
