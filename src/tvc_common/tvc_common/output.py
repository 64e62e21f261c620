"""Atomic output and the one JSON policy of every tool.

A reader of any file the suite writes sees the old file or the whole new one, never half of it;
a tool that writes a set of files (``params.yaml`` beside ``summary.json`` and plots) writes
them into a staging directory first (:class:`StagedOutput`) and moves them into place only
once every one of them is written, so a failed run leaves the previous set as it was.
"""

from __future__ import annotations

import json
import math
import os
import shutil
import tempfile
from typing import Any, List, Optional

import numpy as np

from tvc_common.errors import OutputError

__all__ = ["StagedOutput", "atomic_write_bytes", "atomic_write_text", "json_safe",
           "output_directory", "write_json"]


def atomic_write_bytes(path: str, data: bytes) -> None:
    """Write a file so that a reader sees the old one or the whole new one, never half."""
    directory = os.path.dirname(os.path.abspath(path)) or "."
    os.makedirs(directory, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=directory, prefix=".tmp-", suffix=os.path.basename(path))
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str, text: str) -> None:
    """:func:`atomic_write_bytes` for UTF-8 text."""
    atomic_write_bytes(path, text.encode("utf-8"))


def json_safe(obj: Any) -> Any:
    """A JSON-able copy: NaN and infinity become null (JSON has neither), numpy scalars and
    arrays plain numbers and lists, keys strings. Every tool's JSON goes through this."""
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist())
    if isinstance(obj, np.generic):
        return json_safe(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    return obj


def write_json(path: str, obj: Any) -> None:
    """``obj`` through :func:`json_safe`, indented, written atomically."""
    atomic_write_text(path, json.dumps(json_safe(obj), indent=2, sort_keys=False) + "\n")


def output_directory(out: str) -> str:
    """``out``, created if need be; :class:`~tvc_common.errors.OutputError` (one line, what
    to do) when it is a file or cannot be created."""
    if os.path.lexists(out) and not os.path.isdir(out):
        raise OutputError(f"{out}: exists and is not a directory; choose another --out")
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{out}: cannot create the output directory "
                          f"({exc.strerror or exc}); choose a writable --out") from None
    return out


class StagedOutput:
    """A set of output files written all or nothing: write them under :attr:`dir` (a
    staging directory inside ``out``, same file system), then :meth:`commit` moves each into
    ``out`` (each move an atomic rename, none before all are written). Leaving the ``with``
    block by an exception removes the staging directory and leaves ``out`` as it was.

    Examples
    --------
    >>> with StagedOutput("out/estimate") as stage:            # doctest: +SKIP
    ...     write_json(os.path.join(stage.dir, "summary.json"), summary)
    ...     written = stage.commit()
    """

    def __init__(self, out: str):
        self.out = output_directory(out)
        try:
            self.dir = tempfile.mkdtemp(prefix=".staging-", dir=self.out)
        except OSError as exc:
            raise OutputError(f"{out}: cannot write there ({exc.strerror or exc}); choose "
                              "a writable --out") from None
        self._committed: Optional[List[str]] = None

    def final(self, path: str) -> str:
        """Where a file written at ``path`` under :attr:`dir` ends up."""
        return os.path.join(self.out, os.path.relpath(path, self.dir))

    def commit(self) -> List[str]:
        """Move every staged file into ``out`` (subdirectories kept); returns the final
        paths. Call once, after every file is written."""
        moved = []
        for root, _dirs, files in os.walk(self.dir):
            for name in sorted(files):
                src = os.path.join(root, name)
                dst = self.final(src)
                os.makedirs(os.path.dirname(dst), exist_ok=True)
                os.replace(src, dst)
                moved.append(dst)
        self._committed = moved
        return moved

    def __enter__(self) -> "StagedOutput":
        return self

    def __exit__(self, *exc: Any) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)
