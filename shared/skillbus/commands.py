"""What a `skillbus` subcommand is, for the command above the services to find it.

The library never imports a service: each service declares its subcommands as
:class:`Command` objects in a light module of its own (``commands.py``: argparse only,
the service itself imported when the command runs), and names them as entry points of
the group ``skillbus.commands`` in pyproject.toml; `skillbus` (skillbus.cli) loads those
beside its own tools. ``order`` places a command in `skillbus --help`.
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

__all__ = ["Command", "LOG_FORMAT", "ENTRY_POINTS"]

#: The services' log line (every process skillbus starts logs with it).
LOG_FORMAT = "%(asctime)s %(name)s[%(process)d] %(levelname)s %(message)s"
#: The entry-point group of the services' subcommands.
ENTRY_POINTS = "skillbus.commands"


@dataclass(frozen=True)
class Command:
    """A subcommand: its help line, its arguments, what it runs, and extra defaults."""

    help: str
    arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]
    defaults: dict[str, Any] = field(default_factory=dict)
    order: int = 100
