"""Ready files: how a service tells whoever started it that it serves.

`skillbus router`, `skillbus worker` and `skillbus recorder` take ``--ready-file PATH``.
Once the service actually serves (the router listens; a worker has declared its job
subscriber and its liveliness token; the recorder has declared its queryables and its
ingest subscriber) it writes PATH atomically (a temporary file in the same folder, then
a rename: a reader sees no file or the whole file), a small JSON object::

    {"service": "router", "pid": 1201, "zid": "8f0c...", "endpoints": ["tcp/127.0.0.1:7447"]}
    {"service": "worker", "pid": 1210, "processes": 2,
     "workers": [{"id": "host-1212-a1b2c3", "pid": 1212}, {"id": "host-1213-d4e5f6", "pid": 1213}]}
    {"service": "recorder", "pid": 1220, "db": "data/demos.sqlite", "demonstrations": 12, "schema": 1}

``pid`` is the process that was started (for ``worker -n N``, the parent: it writes the
file once all N worker processes serve, and lists them; when one dies, it removes the file
until the replacement serves, then writes it with the new id). The file is removed when the
service stops (SIGINT, SIGTERM, an error); a file left by a service killed with SIGKILL is
removed when the next one starts on the same PATH, so the file never speaks for a
process that is not serving yet. A Kubernetes readinessProbe ``test -f PATH``,
deploy/local/up.sh and skillbus.testing.harness wait on it instead of reading logs.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
from pathlib import Path
from typing import Any

from skillbus.errors import UsageError
from skillbus.files import atomic_write

__all__ = ["ReadyFile", "add_ready_file_arg", "read_ready_file"]


class ReadyFile:
    """The ready file of one service; every method does nothing when ``path`` is None.

    Created when the service starts: checks that PATH's folder exists (a usage error
    otherwise, before the service connects anywhere) and removes a stale file.
    """

    def __init__(self, path: str | os.PathLike | None) -> None:
        self.path = None if path is None else Path(path)
        if self.path is None:
            return
        if not self.path.parent.is_dir():
            raise UsageError(f"--ready-file {self.path}: the folder {self.path.parent} does not exist")
        self.remove()

    def write(self, service: str, **content: Any) -> None:
        """Write (or rewrite) the file: ``{"service": service, "pid": <this process>, **content}``."""
        if self.path is None:
            return
        data = {"service": service, "pid": os.getpid(), **content}
        atomic_write(self.path, (json.dumps(data) + "\n").encode())

    def remove(self) -> None:
        if self.path is None:
            return
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()


def add_ready_file_arg(parser: argparse.ArgumentParser, when: str) -> None:
    """The ``--ready-file PATH`` option; ``when``: what "serving" means for this service."""
    parser.add_argument(
        "--ready-file", type=Path, default=None, metavar="PATH",
        help=f"write PATH (a small JSON object) atomically once {when}, and remove it on exit: "
             "e.g. for a readinessProbe `test -f PATH` (skillbus.bus.ready)",
    )


def read_ready_file(path: str | os.PathLike) -> dict | None:
    """The content of a ready file, or None while there is none."""
    try:
        text = Path(path).read_text()
    except FileNotFoundError:
        return None
    return json.loads(text)
