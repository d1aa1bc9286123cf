"""The recorder's subcommands (entry points of skillbus.commands): `recorder` and `demos`."""

from __future__ import annotations

import argparse

from skillbus.commands import Command

__all__ = ["RECORDER", "DEMOS"]


def _recorder_arguments(p: argparse.ArgumentParser) -> None:
    from skillbus_recorder.recorder import add_arguments

    add_arguments(p)


def _recorder(args: argparse.Namespace) -> int:
    from skillbus_recorder.recorder import config_from_args, run

    return run(config_from_args(args))


def _demos_arguments(p: argparse.ArgumentParser) -> None:
    from skillbus_recorder.client import add_arguments

    add_arguments(p)


def _demos(args: argparse.Namespace) -> int:
    from skillbus_recorder.client import run_command

    return run_command(args)


RECORDER = Command("run the demonstration recorder (SQLite store on the bus)", _recorder_arguments, _recorder,
                   order=60)
DEMOS = Command("import (files, ROS bags), simulate, record, list, show, export, delete demonstrations",
                _demos_arguments, _demos, order=70)
