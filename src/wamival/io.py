"""Atomic file output (a result file is either complete or absent, never half-written), canonical JSON,
and the one reader of CSV tables (:func:`read_csv_table`) that every table format's reader starts with."""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import hashlib
import json
import os
import shutil
import stat
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from wamival.errors import InputError, reading

__all__ = [
    "atomic_directory",
    "atomic_path",
    "canonical_json",
    "config_hash",
    "CSVRow",
    "plain_values",
    "read_csv_table",
    "write_json_atomic",
    "write_text_atomic",
]


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it is renamed onto ``path``.

    On an exception the temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        yield tmp_path
        # mkstemp makes the file private (0600); give the result the mode a plain open() would.
        os.chmod(tmp_path, stat.S_IMODE(path.stat().st_mode) if path.is_file() else 0o666 & ~_umask())
        os.replace(tmp_path, path)
    finally:
        if tmp_path.exists():
            tmp_path.unlink()


def _umask() -> int:
    """The process umask (reading it means setting it; it is restored at once)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def write_text_atomic(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` to ``path`` atomically (UTF-8)."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def write_json_atomic(path: str | os.PathLike[str], data: Any) -> None:
    """Write ``data`` as indented JSON to ``path`` atomically."""
    write_text_atomic(path, json.dumps(data, indent=2, sort_keys=False, default=_json_default) + "\n")


def _json_default(obj: Any) -> Any:
    import numpy as np

    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    raise TypeError(f"cannot write {type(obj).__name__} as JSON")


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike[str], *, overwrite: bool = False) -> Iterator[Path]:
    """Build a directory under a temporary name and move it to ``path`` only when complete.

    Raises ``FileExistsError`` (naming the fix) when ``path`` exists and ``overwrite`` is false. With
    ``overwrite`` the old directory is replaced only after the new one is complete.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(
            f"output directory {path} already exists; choose another path or pass --force to replace it"
        )
    if (path.exists() or path.is_symlink()) and (path.is_symlink() or not path.is_dir()):
        raise FileExistsError(f"output {path} exists and is not a directory; a directory output never "
                              "replaces a file or a link: move it away or choose another path")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".part", dir=path.parent))
    try:
        yield tmp
        os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes the directory private (0700)
        if path.exists():
            old = path.with_name(f".{path.name}.old")
            _remove(old)
            os.replace(path, old)
            os.replace(tmp, path)
            _remove(old)
        else:
            os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp)


def _remove(path: Path) -> None:
    """Remove a file or a directory tree, if present."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    elif path.exists() or path.is_symlink():
        path.unlink()


def plain_values(value: Any) -> Any:
    """``value`` as JSON-ready values: dataclasses and mappings as dicts, tuples as lists, paths as text."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return plain_values(dataclasses.asdict(value))
    if isinstance(value, Mapping):
        return {str(k): plain_values(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [plain_values(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return plain_values(value.tolist())
    return value


def canonical_json(value: Any) -> str:
    """JSON with sorted keys and no spaces; dataclasses, tuples, paths and NumPy values made plain."""
    return json.dumps(plain_values(value), sort_keys=True, separators=(",", ":"), allow_nan=False)


def config_hash(config: Any) -> str:
    """SHA-256 (hex) of :func:`canonical_json` of ``config``."""
    return hashlib.sha256(canonical_json(config).encode("utf-8")).hexdigest()


#: One row of a CSV table: its line number in the file and its values by column name.
CSVRow = tuple[int, dict[str, str | None]]


@contextlib.contextmanager
def read_csv_table(
    path: str | os.PathLike[str],
    columns: Sequence[str],
    *,
    what: str,
    fix: str = "",
    expected: str | None = None,
) -> Iterator[Iterator[CSVRow]]:
    """Open a CSV table with a header row and yield an iterator over its rows.

    Parameters
    ----------
    path : path-like
        The file (UTF-8).
    columns : sequence of str
        Columns the header must name; further columns are allowed (and ignored by the readers).
    what : str
        What the file is, for the messages (e.g. ``"track file"``).
    fix : str
        How to get the file, appended to the message when it does not exist.
    expected : str, optional
        What the header should hold, for the missing-column message (default: the columns).

    Yields
    ------
    iterator of (int, dict)
        ``(line, row)`` per data row: ``line`` is the file's line number where the row ends (blank lines
        counted), ``row`` maps each header name to its text (None where a row is short).

    Raises
    ------
    FileNotFoundError
        When ``path`` does not exist, naming ``what`` and ``fix``.
    InputError
        When it is a directory, when the header lacks a column (naming the file and the missing
        columns), or when its bytes are not UTF-8 text.
    """
    path = Path(path)
    if not path.is_file():
        if path.exists():
            raise InputError(f"{path} is {'a directory' if path.is_dir() else 'not a regular file'}; give "
                             f"a {what}")
        raise FileNotFoundError(f"{what} {path} does not exist" + (f"; {fix}" if fix else ""))
    # reading(): bytes that are not UTF-8, csv errors, met while the caller iterates, name the file
    with reading(path, f"a {what}"), path.open(newline="", encoding="utf-8") as fh:
        reader = csv.DictReader(fh)
        missing = [c for c in columns if c not in (reader.fieldnames or [])]
        if missing:
            raise InputError(
                f"{path}: missing column(s) {', '.join(missing)}; "
                + (expected or f"expected {','.join(columns)}")
            )
        yield ((reader.line_num, row) for row in reader)
