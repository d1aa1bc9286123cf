"""Writing demonstration files: :func:`write_demo_file` exports a
:class:`~skillbus.demos.raw.RawDemo` as JSON, CSV or NPZ (:data:`WRITE_FORMATS`), which
:func:`skillbus.demos.read.read_demo_file` reads back exactly."""

from __future__ import annotations

import io
import json
import os
from pathlib import Path

import numpy as np

from skillbus.demos.raw import READER_KEYS, RawDemo, demo_error
from skillbus.demos.read import JSON_FORMAT, JSON_VERSION
from skillbus.files import atomic_write
from skillbus.robot.model import JOINT_NAMES

__all__ = ["WRITE_FORMATS", "write_demo_file"]

#: Values of write_demo_file's ``fmt``.
WRITE_FORMATS = ("json", "csv", "npz")


def write_demo_file(raw: RawDemo, path: str | os.PathLike, fmt: str) -> None:
    """Export a recorded demonstration; :func:`read_demo_file` reads back t, q and units exactly.

    Parameters
    ----------
    raw : RawDemo
    path : str or path-like
        Written through a temporary file and an atomic rename.
    fmt : {"json", "csv", "npz"}
        json: the skillbus-demo layout; ``raw.meta`` (except the text readers' keys) is
        its "meta" and must be JSON-serialisable. csv: ``# units: ...``, then
        ``time,shoulder_pan_joint,...,wrist_3_joint``, floats as repr() (exact); no meta.
        npz: arrays t, q and units; no meta.
    """
    path = Path(path)
    if fmt not in WRITE_FORMATS:
        raise demo_error(raw.source, f"cannot be written as fmt={fmt!r}, expected one of {', '.join(WRITE_FORMATS)}")
    if fmt == "json":
        meta = {k: v for k, v in raw.meta.items() if k not in READER_KEYS}
        doc = {
            "format": JSON_FORMAT,
            "version": JSON_VERSION,
            "units": raw.units,
            "joint_names": list(JOINT_NAMES),
            "t": raw.t.tolist(),
            "q": raw.q.tolist(),
            "meta": meta,
        }
        try:
            data = json.dumps(doc).encode()
        except (TypeError, ValueError) as exc:
            raise demo_error(raw.source, f"cannot be written to JSON: its meta is not JSON data ({exc})") from None
    elif fmt == "csv":
        out = [f"# units: {raw.units}", ",".join(("time", *JOINT_NAMES))]
        for t, row in zip(raw.t.tolist(), raw.q.tolist(), strict=True):
            out.append(",".join(repr(x) for x in (t, *row)))
        data = ("\n".join(out) + "\n").encode()
    else:
        buf = io.BytesIO()
        np.savez(buf, t=raw.t, q=raw.q, units=np.array(raw.units))
        data = buf.getvalue()
    try:
        atomic_write(path, data)
    except OSError as exc:
        raise demo_error(raw.source, f"cannot be written to {path}: {exc.strerror or exc}") from exc
