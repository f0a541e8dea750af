"""The command line's layout (dgh_avatar/commands/): one module per group, nothing else defines a
subcommand, and the choices spelled out for a fast parser agree with the library's."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def test_every_group_has_its_module_and_cli_registers_exactly_those():
    from dgh_avatar.cli import build_parser
    from dgh_avatar.commands import GROUPS

    modules = {p.stem for p in (REPO / "dgh_avatar" / "commands").glob("*.py") if not p.stem.startswith("_")}
    assert set(GROUPS) == modules
    sub = next(a for a in build_parser()._actions if a.__class__.__name__ == "_SubParsersAction")
    assert list(sub.choices) == list(GROUPS)


def test_no_module_outside_commands_defines_a_subcommand():
    offenders = []
    for root in ("dgh_avatar", "adapters", "viewer"):
        for path in (REPO / root).rglob("*.py"):
            if "commands" in path.relative_to(REPO).parts:
                continue
            text = path.read_text()
            if re.search(r"\.add_parser\(|add_subparsers\(", text):
                offenders.append(str(path.relative_to(REPO)))
    # dgh_avatar/cli.py only creates the top-level subparsers object the groups register on
    assert offenders == ["dgh_avatar/cli.py"], offenders


def test_choices_spelled_out_in_the_parsers_match_the_library():
    from dgh_avatar.commands import dataset, train
    from dgh_avatar.data.appearance import PRESETS as DATA_PRESETS
    from dgh_avatar.models.appearance import METHODS, PRESETS

    assert train.APPEARANCE_METHODS == METHODS
    assert train.APPEARANCE_PRESETS == PRESETS
    assert dataset.APPEARANCE_PRESETS == tuple(sorted(DATA_PRESETS))


def test_old_import_paths_still_work():
    """The older imports (the train/cli and render/cli shims are gone: torchrun lines use ``-m dgh_avatar.cli``)."""
    from dgh_avatar.commands import dataset
    from dgh_avatar.data.appearance import add_appearance_parser

    assert add_appearance_parser is dataset.add_appearance_parser
    with pytest.raises(AttributeError):
        from dgh_avatar.data import appearance

        appearance.no_such_name  # noqa: B018


def test_module_main_runs_the_train_and_eval_groups(capsys):
    from dgh_avatar.commands.train import module_main

    assert module_main(["eval"]) == 2  # a group without its subcommand: its help
    assert "deformation" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        module_main(["demo"])  # only train and eval


def _walk(parser, name="dgh"):
    import argparse

    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub_name, sub in action.choices.items():
                yield from _walk(sub, f"{name} {sub_name}")
        elif not isinstance(action, (argparse._HelpAction, argparse._VersionAction)):
            yield name, action


def test_every_option_of_every_command_has_help_that_states_its_default():
    """A flag's default is its absence; any other option with a default says it in its help."""
    import argparse

    from dgh_avatar.cli import build_parser

    flags = (argparse._StoreTrueAction, argparse._StoreFalseAction, argparse._StoreConstAction, argparse._CountAction)
    missing, silent = [], []
    seen = 0
    for name, a in _walk(build_parser()):
        seen += 1
        label = f"{name} {'/'.join(a.option_strings) or a.dest}"
        if a.help == argparse.SUPPRESS:
            continue
        if not a.help or not a.help.strip():
            missing.append(label)
        elif (not isinstance(a, flags) and a.default not in (None, [], argparse.SUPPRESS)
              and "default" not in a.help.lower()):
            silent.append(f"{label} (default {a.default!r})")
    assert seen > 200  # every subcommand was walked
    assert missing == [], "options without help: " + ", ".join(missing)
    assert silent == [], "help that does not state the default: " + ", ".join(silent)


def test_no_out_default_points_into_the_repository():
    """A default ``--out`` is a fresh folder of the caller's, never one of the committed ones."""
    import subprocess

    from dgh_avatar.cli import build_parser

    committed = {Path(p).parts[0] for p in subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True,
                                                          text=True).stdout.split()}
    if not committed:
        pytest.skip("not a git checkout")
    outs = {f"{name} --out": a.default for name, a in _walk(build_parser()) if "--out" in a.option_strings and a.default}
    assert outs  # demo and eval have one
    for label, default in outs.items():
        assert Path(default).parts[0] not in committed, f"{label} defaults to {default}, a committed folder"
