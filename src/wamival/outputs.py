"""Output safety: every command checks all its output paths before any work, and never loses a file.

The rules (one :class:`OutputPlan` per command run):

- an output that exists is refused unless ``--force``;
- ``--force`` replaces only what the same command wrote before: a directory holding this command's
  marker file ``.wamival`` (written inside it, so it moves into place with the directory), or a file
  whose hidden sidecar ``.NAME.wamival`` names this command and the file's current SHA-256;
- an output is never an input of the same run, and no input lies inside an output directory;
- a file output is never a directory and a directory output never a file (``simulate --force`` does
  not turn a regular file into a scene directory).

Writes stay atomic (:mod:`wamival.io`): the plan only decides, before anything is computed, whether
writing is allowed, and afterwards leaves the markers that let a later ``--force`` replace the outputs.

>>> import tempfile
>>> root = Path(tempfile.mkdtemp())
>>> plan = OutputPlan("wamival detect", force=False, inputs=[root / "scene"])
>>> plan.file(root / "scene" / "ground_truth.csv")
>>> (root / "scene").mkdir(); _ = (root / "scene" / "ground_truth.csv").write_text("frame,id\\n")
>>> try:
...     plan.check()
... except FileExistsError as exc:
...     print(str(exc).split(";")[0].replace(str(root), "ROOT"))
output ROOT/scene/ground_truth.csv already exists
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

from wamival import __version__
from wamival.io import write_json_atomic

__all__ = ["DIR_MARKER", "OutputPlan", "file_marker", "mark_directory", "written_by"]


#: Marker file inside a directory written by a command.
DIR_MARKER = ".wamival"


def file_marker(path: str | os.PathLike[str]) -> Path:
    """The hidden sidecar beside a file output that records which command wrote it: ``.NAME.wamival``."""
    path = Path(path)
    return path.with_name(f".{path.name}.wamival")


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def _read_marker(path: Path) -> dict:
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


def mark_directory(directory: str | os.PathLike[str], command: str) -> None:
    """Leave ``command``'s marker in ``directory``."""
    write_json_atomic(Path(directory) / DIR_MARKER, {"written_by": command, "wamival_version": __version__})


def written_by(path: str | os.PathLike[str]) -> str | None:
    """The command that wrote output ``path`` (a file or directory), or None when no valid marker says so.

    A file's marker holds its SHA-256: a file changed since it was written is no longer the command's.
    """
    path = Path(path)
    if path.is_dir():
        return _read_marker(path / DIR_MARKER).get("written_by")
    marker = _read_marker(file_marker(path))
    if path.is_file() and marker.get("sha256") == _sha256(path):
        return marker.get("written_by")
    return None


def _inside(child: Path, parent: Path) -> bool:
    return child == parent or parent in child.parents


@dataclass
class OutputPlan:
    """The outputs of one command run, checked together before any work.

    Parameters
    ----------
    command : str
        Who writes, e.g. ``"wamival detect"``; recorded in the markers and named in the errors.
    force : bool
        ``--force``: replace outputs this command wrote before.
    inputs : iterable of path
        Every file or directory the run reads; none may be an output or lie inside one.
    """

    command: str
    force: bool = False
    inputs: Iterable[str | os.PathLike[str] | None] = ()
    files: list[Path] = field(default_factory=list)
    directories: list[Path] = field(default_factory=list)

    def file(self, path: str | os.PathLike[str]) -> None:
        """Add a file output."""
        self.files.append(Path(path))

    def directory(self, path: str | os.PathLike[str]) -> None:
        """Add a directory output (built elsewhere and moved into place whole)."""
        self.directories.append(Path(path))

    def check(self) -> None:
        """Refuse, before any work, an output that may not be written (see the module notes).

        Raises
        ------
        FileExistsError
            An output exists and ``force`` is false, or ``force`` may not replace it.
        ValueError
            An output is an input of the run, or holds one.
        """
        inputs = [Path(os.path.realpath(p)) for p in self.inputs if p is not None]
        outputs = [(p, False) for p in self.files] + [(p, True) for p in self.directories]
        seen: dict[Path, Path] = {}
        for path, is_dir in outputs:
            real = Path(os.path.realpath(path))
            if real in seen:
                raise ValueError(f"{path} is given for two outputs of {self.command} ({seen[real]} too); "
                                 "give each output its own path")
            seen[real] = path
            for source in inputs:
                if _inside(source, real):
                    what = "is" if source == real else f"holds {source}, which is"
                    raise ValueError(f"output {path} {what} an input of this {self.command}; choose "
                                     "another output path (inputs are never overwritten)")
            if path.exists() or path.is_symlink():
                self._check_replaceable(path, is_dir)

    def _check_replaceable(self, path: Path, is_dir: bool) -> None:
        if not self.force:
            raise FileExistsError(f"output {path} already exists; choose another path, or pass --force to "
                                  f"replace what {self.command} wrote there before")
        if is_dir and not path.is_dir():
            raise FileExistsError(f"output {path} exists and is not a directory; --force replaces only a "
                                  f"directory {self.command} wrote: move the file away or choose another "
                                  "path")
        if not is_dir and not path.is_file():
            raise FileExistsError(f"output {path} exists and is not a regular file; --force replaces only a "
                                  f"file {self.command} wrote; choose another path")
        writer = written_by(path)
        if writer != self.command:
            if writer:
                why = f"was written by {writer}"
            elif is_dir:
                why = f"has no {self.command} marker ({DIR_MARKER})"
            else:
                why = f"has no {self.command} marker ({file_marker(path).name}) or was changed since"
            raise FileExistsError(f"output {path} {why}; --force replaces only what {self.command} wrote, "
                                  "so remove it yourself or choose another path")

    def mark(self) -> None:
        """After the outputs are written: leave the markers that let a later ``--force`` replace them.

        A run killed between its atomic write and this call leaves an output without a marker, which
        ``--force`` then refuses: the safe side.
        """
        for path in self.directories:
            if path.is_dir():
                mark_directory(path, self.command)
        for path in self.files:
            if path.is_file():
                write_json_atomic(file_marker(path), {"written_by": self.command, "sha256": _sha256(path),
                                                      "wamival_version": __version__})
