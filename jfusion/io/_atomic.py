"""Atomic file output and JSON reports.

Every writer in :mod:`jfusion.io` goes through :func:`atomic_write` or :func:`atomic_path`: the data
is written to a temporary file in the destination's own folder (same file system), flushed and
``fsync``-ed, then moved over the destination with :func:`os.replace`, which is atomic on POSIX and
Windows. A crash or an exception half-way leaves the previous file (or no file) in place, never a
truncated one; the temporary file is removed on failure. The result gets the permissions a plain
``open(path, "w")`` would give it: those of the file it replaces, else 0o666 less the umask.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import os
import pathlib
import secrets
import stat
from collections.abc import Iterator, Mapping
from typing import IO, Any

import numpy as np

from ..errors import FormatError, InputError

__all__ = ["atomic_write", "atomic_path", "to_jsonable", "write_json", "read_json", "write_figure"]


def _temp_in(path: pathlib.Path) -> pathlib.Path:
    """Create an empty temporary file next to ``path`` that keeps its suffix (tools such as
    ``cv2.FileStorage`` and ``cv2.imwrite`` pick the format from the suffix). It is created with
    mode 0o666, so the kernel applies the umask as for ``open()`` (``mkstemp`` would give 0o600,
    and reading the umask means setting it, process-wide)."""
    flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0)
    while True:
        tmp = path.parent / f".{path.stem}.{secrets.token_hex(4)}.tmp{path.suffix}"
        try:
            os.close(os.open(tmp, flags, 0o666))
            return tmp
        except FileExistsError:
            continue


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[pathlib.Path]:
    """Yield a temporary path next to ``path``; on success it replaces ``path`` atomically.

    For tools that write by file name (``cv2.FileStorage``, ``cv2.imwrite``, ``trimesh.export``,
    ``Figure.savefig``). The temporary name ends in the destination's suffix.

    Raises:
        InputError: the destination's folder does not exist.
    """
    dest = pathlib.Path(path)
    if not dest.parent.is_dir():
        raise InputError(f"path: folder {str(dest.parent)!r} does not exist")
    tmp = _temp_in(dest)
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        with contextlib.suppress(FileNotFoundError):  # a file replaced keeps its permissions
            os.chmod(tmp, stat.S_IMODE(os.stat(dest).st_mode))
        os.replace(tmp, dest)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike, *, mode: str = "w", encoding: str | None = "utf-8") -> Iterator[IO[Any]]:
    """Open a temporary file next to ``path`` for writing; on success it replaces ``path``.

    Args:
        path: the destination.
        mode: ``"w"`` (text) or ``"wb"`` (binary).
        encoding: text encoding (ignored for binary mode).

    Example:
        >>> with atomic_write("report.txt") as fh:   # doctest: +SKIP
        ...     fh.write("done\\n")
    """
    if mode not in ("w", "wb"):
        raise InputError(f"mode: expected 'w' or 'wb', got {mode!r}")
    with atomic_path(path) as tmp:
        kwargs = {} if "b" in mode else {"encoding": encoding, "newline": "\n"}
        with open(tmp, mode, **kwargs) as fh:
            yield fh
            fh.flush()


def to_jsonable(obj: Any) -> Any:
    """Convert ``obj`` to plain JSON types.

    numpy and JAX arrays become nested lists, numpy/JAX scalars Python numbers, dataclasses and
    ``eqx.Module`` instances dicts of their fields, tuples/sets lists, paths strings. JSON has no
    NaN or infinity: non-finite floats become ``null``.

    Raises:
        InputError: an object of a type with no JSON form (naming the type).
    """
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, int):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, np.generic):
        return to_jsonable(obj.item())
    if isinstance(obj, (pathlib.PurePath,)):
        return str(obj)
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple, set, frozenset)):
        return [to_jsonable(v) for v in obj]
    if hasattr(obj, "__array__") and hasattr(obj, "dtype") and hasattr(obj, "shape"):
        arr = np.asarray(obj)
        if arr.dtype.kind == "f":
            out = arr.astype(object)
            out[~np.isfinite(arr)] = None
            return out.tolist()
        return arr.tolist()
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    import equinox as eqx

    if isinstance(obj, eqx.Module):
        return {f.name: to_jsonable(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    raise InputError(f"obj: a {type(obj).__name__} has no JSON form")


def write_json(path: str | os.PathLike, obj: Any, *, indent: int | None = 2) -> None:
    """Write ``obj`` as JSON (see :func:`to_jsonable`), atomically."""
    text = json.dumps(to_jsonable(obj), indent=indent, allow_nan=False)
    with atomic_write(path) as fh:
        fh.write(text + "\n")


def read_json(path: str | os.PathLike) -> Any:
    """Read a JSON file.

    Raises:
        FormatError: the file is not valid JSON (with the line of the error).
    """
    text = pathlib.Path(path).read_text(encoding="utf-8")
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise FormatError(f"invalid JSON: {exc.msg}", path=path, line=exc.lineno) from None


def write_figure(path: str | os.PathLike, fig: Any, *, dpi: int = 150) -> None:
    """Save a matplotlib figure (PNG, or any format matplotlib knows from the suffix), atomically.

    Args:
        path: destination; the suffix picks the format.
        fig: a ``matplotlib.figure.Figure``.
        dpi: resolution in dots per inch.
    """
    fmt = pathlib.Path(path).suffix.lstrip(".").lower() or "png"
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=dpi, format=fmt)
