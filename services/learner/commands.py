"""The learner's subcommands (entry points of skillbus.commands): `learn` and `learner`."""

from __future__ import annotations

import argparse

from skillbus.commands import Command

__all__ = ["LEARN", "LEARNER"]


def _arguments(p: argparse.ArgumentParser) -> None:
    from skillbus_learner.run import add_arguments

    add_arguments(p)


def _learn(args: argparse.Namespace) -> int:
    if args.from_execution is not None:
        from skillbus_learner.from_execution import check_args, step_from_execution

        check_args(args)
        out = step_from_execution(args.from_execution, args.out, args.run)
        print(f"run written to {out}")
        return 0
    from skillbus_learner.run import config_from_args, run

    out = run(config_from_args(args))
    print(f"run written to {out}")
    return 0


LEARN = Command("learn a task in this process and write a run folder", _arguments, _learn, order=10)
LEARNER = Command("learn with roll-outs on the bus (= learn --distributed)", _arguments, _learn,
                  {"distributed": True}, order=50)
