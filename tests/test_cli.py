"""The `skillbus` command line: every command parses, and each loads only what it needs."""

from __future__ import annotations

import subprocess
import sys

import pytest

from skillbus.cli import build_parser, commands

HEAVY = ("pybullet", "rerun", "zenoh", "sqlite3", "scipy", "rosbags")


def _loaded(*argv: str) -> set[str]:
    """The heavy top-level modules `skillbus <argv>` has imported by the time it exits."""
    code = ("import sys\nfrom skillbus.cli import main\ntry:\n    main(sys.argv[1:])\nexcept SystemExit:\n    pass\n"
            f"print(sorted({{m.split('.')[0] for m in sys.modules}} & set({HEAVY!r})))")
    done = subprocess.run([sys.executable, "-c", code, *argv], capture_output=True, text=True, timeout=120)
    return set(eval(done.stdout.strip().splitlines()[-1]))  # noqa: S307 - our own printed list


@pytest.mark.parametrize("argv, allowed", [
    (("--help",), set()),
    (("export", "--help"), set()),
    (("summary", "--help"), set()),
    (("demos", "list", "--help"), {"zenoh", "sqlite3"}),
    (("status", "--help"), {"zenoh"}),
])
def test_a_command_loads_only_what_it_needs(argv, allowed):
    loaded = _loaded(*argv)
    assert loaded <= allowed, f"`skillbus {' '.join(argv)}` imported {sorted(loaded - allowed)}"


def test_the_full_parser_knows_every_command_and_its_options():
    parser = build_parser()
    for name in commands():
        args = {"learn": ["learn", "t.toml"], "check": ["check", "t.toml"], "view": ["view", "r"],
                "summary": ["summary", "r"], "export": ["export", "r", "--format", "csv", "--out", "o"],
                "demos": ["demos", "list"], "calibrate": ["calibrate", "arm.csv"]}.get(name, [name])
        ns = parser.parse_args(args)
        assert ns.command == name and callable(ns.func)
    assert parser.parse_args(["learner", "t.toml"]).distributed is True
    # Global options before the command are skipped when finding it.
    assert build_parser(only="summary").parse_args(["--log-level", "debug", "summary", "r"]).runs == ["r"]
