"""The package's error for bad input, and the checks every file reader starts with.

:class:`InputError` is what a reader raises when a file's content is not what it should be: its message
names the file (and the line, key or array), what was expected and the fix. It is a ``ValueError``, so
a caller that catches ``ValueError`` keeps working; the fuzz test of the readers
(``tests/unit/test_fuzz_readers.py``) asserts that malformed files give this error or a valid result,
never another exception.

>>> from pathlib import Path
>>> try:
...     require_file(Path("."), "a ground-truth CSV")
... except InputError as exc:
...     print(exc)
. is a directory; give a ground-truth CSV
"""

from __future__ import annotations

import contextlib
import csv
import math
import os
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import numpy as np


__all__ = ["InputError", "finite_number", "read_npy", "read_npz", "reading", "require_file"]


class InputError(ValueError):
    """A file or value is not what it should be; the message names it, what was expected and the fix."""


def require_file(path: str | os.PathLike[str], what: str) -> Path:
    """``path`` as a Path when it is a regular file (or a link to one).

    Raises ``FileNotFoundError`` when it does not exist and :class:`InputError` when it is something
    else (a directory, a device), both naming the path and ``what`` it should be.
    """
    path = Path(path)
    if path.is_file():
        return path
    if path.exists():
        kind = "a directory" if path.is_dir() else "not a regular file"
        raise InputError(f"{path} is {kind}; give {what}")
    raise FileNotFoundError(f"{what} {path} does not exist")


@contextlib.contextmanager
def reading(path: str | os.PathLike[str], what: str) -> Iterator[None]:
    """Turn the low-level errors of parsing ``path`` into :class:`InputError` naming it and ``what``.

    Covers bytes that are not UTF-8, the ``csv`` module's errors (an over-long field, a NUL byte) and
    a path that turns out to be a directory.
    """
    try:
        yield
    except UnicodeDecodeError as exc:
        raise InputError(
            f"{path} is not UTF-8 text (byte {exc.start} is {exc.object[exc.start:exc.start + 1]!r}); "
            f"give {what} saved as UTF-8"
        ) from None
    except csv.Error as exc:
        raise InputError(f"{path} is not {what} ({exc})") from None
    except IsADirectoryError:
        raise InputError(f"{path} is a directory; give {what}") from None


def finite_number(value: float, name: str) -> float:
    """``value`` when it is a finite number, else :class:`InputError` naming ``name``."""
    if not math.isfinite(value):
        raise InputError(f"{name} must be a finite number, got {value}")
    return value


def _array_errors() -> tuple[type[BaseException], ...]:
    import zipfile
    import zlib

    return (ValueError, EOFError, OSError, zipfile.BadZipFile, zlib.error, KeyError, NotImplementedError)


def read_npy(path: str | os.PathLike[str], what: str, *, npz_key: str | None = None) -> np.ndarray:
    """One numeric array from an ``.npy`` file (or from array ``npz_key`` of an ``.npz`` archive).

    Never unpickles. Raises :class:`InputError` naming the file and what it should be for anything
    else: a pickle, a truncated file, an archive without ``npz_key``, or an array that is not of real
    numbers (objects, strings, complex).
    """
    import numpy as np

    path = require_file(path, what)
    try:
        # our own handle, closed whatever np.load raises (it leaks its own on a broken archive)
        with path.open("rb") as fh:
            loaded = np.load(fh, allow_pickle=False)
            if isinstance(loaded, np.lib.npyio.NpzFile):
                with loaded:
                    if npz_key is None or npz_key not in loaded.files:
                        held = ", ".join(loaded.files[:8]) or "no arrays"
                        raise InputError(f"{path} is an .npz archive ({held})" + (
                            f" without an array {npz_key!r}" if npz_key else "") + f"; give {what}")
                    loaded = loaded[npz_key]
    except InputError:
        raise
    except _array_errors() as exc:
        raise InputError(f"{path} is not a NumPy .npy array file ({_why(exc)}); give {what}") from None
    arr = np.asarray(loaded)
    if arr.dtype.kind not in "biuf":
        raise InputError(f"{path} holds an array of dtype {arr.dtype}; give {what} (real numbers)")
    return arr


def read_npz(path: str | os.PathLike[str], what: str, names: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The arrays ``names`` of an ``.npz`` archive, read in full (so a truncated member fails here).

    Never unpickles; :class:`InputError` naming the file, the missing or unreadable array and ``what``
    the file should be.
    """
    import numpy as np

    path = require_file(path, what)
    try:
        with path.open("rb") as fh:  # our own handle: see read_npy
            z = np.load(fh, allow_pickle=False)
            if not isinstance(z, np.lib.npyio.NpzFile):
                raise InputError(f"{path} is an .npy array, not an .npz archive; give {what}")
            with z:
                missing = [n for n in names if n not in z.files]
                if missing:
                    raise InputError(f"{path} has no array(s) {', '.join(missing)}; give {what}")
                return {n: np.asarray(z[n]) for n in names}
    except InputError:
        raise
    except _array_errors() as exc:
        raise InputError(f"{path} is not a readable .npz archive ({_why(exc)}); give {what}") from None


def _why(exc: BaseException) -> str:
    text = str(exc)
    if "allow_pickle" in text or "pickled" in text:
        return "it holds pickled Python objects, which wamival never loads"
    return f"{type(exc).__name__}: {text}" if text else type(exc).__name__
