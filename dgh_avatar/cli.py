"""The ``dgh`` command: registers the command groups of :mod:`dgh_avatar.commands`.

Every subcommand has ``--help`` and ``--seed``; those that report numbers take ``--json FILE``.
The group modules import their heavy dependencies inside the handlers, so ``dgh --help`` stays
fast, and the core never imports the adapters or the viewer at module level.
"""
from __future__ import annotations

import argparse
import importlib
import sys

from .commands import GROUPS


def build_parser() -> argparse.ArgumentParser:
    from . import __version__

    p = argparse.ArgumentParser(prog="dgh", description="dgh-avatar: dynamic Gaussian hair for 3DGS avatars")
    p.add_argument("--version", action="version", version=f"dgh-avatar {__version__}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    for name in GROUPS:
        importlib.import_module(f"{__package__}.commands.{name}").register(sub)
    return p


def _missing_input(args: argparse.Namespace) -> str | None:
    """The positional ``input`` path of the command when it names nothing on disk, else None."""
    from pathlib import Path

    value = getattr(args, "input", None)
    return value if isinstance(value, str) and value and not Path(value).exists() else None


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        # a group without its subcommand: show that group's help
        parser.parse_args((argv or sys.argv[1:])[:1] + ["--help"]) if (argv or sys.argv[1:]) else parser.print_help()
        return 2
    missing = _missing_input(args)
    if missing is not None:  # answered before any heavy import: a typo costs no torch start-up
        print(f"dgh {args.command}: error: {missing}: no such file or folder", file=sys.stderr)
        return 1
    early = getattr(args, "early_check", None)
    if early is not None:  # cheap checks a command answers before torch loads (e.g. an interrupted run's file)
        try:
            early(args)
        except (ValueError, OSError) as e:
            print(f"dgh {args.command}: error: {e}", file=sys.stderr)
            return 1
    from . import threads

    if threads._configured is None:  # the thread policy on torch and numba (``--threads N`` narrows it later)
        from .progress import Stage

        # commands that set ``announce`` say so before torch loads (seconds; a minute on a busy machine)
        with Stage(f"dgh {args.command}", "loading torch", enabled=getattr(args, "announce", False)):
            threads.configure()
    import warnings

    def show(message, category, filename, lineno, file=None, line=None):  # one line, no source excerpt
        print(f"dgh {args.command}: warning: {message}", file=sys.stderr)

    with warnings.catch_warnings():  # restores the caller's warning display (main() runs inside tests too)
        warnings.showwarning = show
        try:
            return int(args.func(args) or 0)
        except (ValueError, OSError) as e:  # our readers raise ValueError subclasses naming the file
            print(f"dgh {args.command}: error: {e}", file=sys.stderr)
            return 1
        except KeyboardInterrupt as e:  # Ctrl-C / SIGTERM
            from .train.loop import interrupt_exit

            return interrupt_exit(args, e)


if __name__ == "__main__":
    sys.exit(main())
