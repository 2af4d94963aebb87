"""Atomic output: a result is complete or absent, never half-written."""

from __future__ import annotations

import json
import os
import stat
from pathlib import Path

import numpy as np
import pytest

from wamival.io import atomic_directory, atomic_path, read_csv_table, write_json_atomic, write_text_atomic


class Boom(Exception):
    """Raised inside a write to simulate a crash."""


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def test_atomic_path_writes_beside_the_target_and_renames(tmp_path: Path) -> None:
    target = tmp_path / "deep" / "er" / "result.txt"
    with atomic_path(target) as tmp:
        assert tmp.parent == target.parent and tmp != target
        tmp.write_text("done")
        assert not target.exists()
    assert target.read_text() == "done"
    assert [p.name for p in target.parent.iterdir()] == ["result.txt"]
    assert _mode(target) == 0o666 & ~_umask()  # not the private mode of a temporary file


def test_atomic_path_leaves_nothing_on_exception(tmp_path: Path) -> None:
    target = tmp_path / "result.txt"
    with pytest.raises(Boom), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise Boom
    assert list(tmp_path.iterdir()) == []


def test_atomic_path_keeps_the_old_file_on_exception(tmp_path: Path) -> None:
    target = tmp_path / "result.txt"
    target.write_text("old")
    os.chmod(target, 0o640)
    with pytest.raises(Boom), atomic_path(target) as tmp:
        tmp.write_text("new but incomplete")
        raise Boom
    assert target.read_text() == "old" and [p.name for p in tmp_path.iterdir()] == ["result.txt"]
    write_text_atomic(target, "new")
    assert target.read_text() == "new" and _mode(target) == 0o640  # a replaced file keeps its mode


def test_write_json_atomic_handles_numpy_and_paths(tmp_path: Path) -> None:
    target = tmp_path / "r.json"
    write_json_atomic(target, {"a": np.int64(3), "b": np.arange(3.0), "c": Path("x/y"), "d": np.bool_(True)})
    assert json.loads(target.read_text()) == {"a": 3, "b": [0.0, 1.0, 2.0], "c": "x/y", "d": True}
    with pytest.raises(TypeError, match="cannot write object as JSON"):
        write_json_atomic(tmp_path / "bad.json", {"x": object()})
    assert [p.name for p in tmp_path.iterdir()] == ["r.json"]


def test_atomic_directory_appears_only_when_complete(tmp_path: Path) -> None:
    target = tmp_path / "out"
    with atomic_directory(target) as tmp:
        (tmp / "frames").mkdir()
        (tmp / "frames" / "a.txt").write_text("1")
        assert not target.exists()
    assert (target / "frames" / "a.txt").read_text() == "1"
    assert [p.name for p in tmp_path.iterdir()] == ["out"]
    assert _mode(target) == 0o777 & ~_umask()


def test_atomic_directory_leaves_nothing_on_exception(tmp_path: Path) -> None:
    with pytest.raises(Boom), atomic_directory(tmp_path / "out") as tmp:
        (tmp / "part.txt").write_text("half")
        raise Boom
    assert list(tmp_path.iterdir()) == []


def test_atomic_directory_refuses_an_existing_directory(tmp_path: Path) -> None:
    target = tmp_path / "out"
    target.mkdir()
    (target / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError, match=r"out already exists; choose another path or pass --force"):
        with atomic_directory(target):
            raise AssertionError("the body must not run")
    assert [p.name for p in tmp_path.iterdir()] == ["out"]
    assert (target / "keep.txt").read_text() == "mine"


def test_overwrite_replaces_only_after_success(tmp_path: Path) -> None:
    target = tmp_path / "out"
    target.mkdir()
    (target / "old.txt").write_text("old")
    with pytest.raises(Boom), atomic_directory(target, overwrite=True) as tmp:
        (tmp / "new.txt").write_text("new")
        raise Boom
    assert [p.name for p in target.iterdir()] == ["old.txt"]
    assert [p.name for p in tmp_path.iterdir()] == ["out"]
    with atomic_directory(target, overwrite=True) as tmp:
        (tmp / "new.txt").write_text("new")
    assert [p.name for p in target.iterdir()] == ["new.txt"]
    assert [p.name for p in tmp_path.iterdir()] == ["out"]


def test_overwrite_never_turns_a_file_into_a_directory(tmp_path: Path) -> None:
    target = tmp_path / "out"
    target.write_text("a file in the way")
    with pytest.raises(FileExistsError, match="is not a directory"), atomic_directory(target, overwrite=True):
        pass
    assert target.read_text() == "a file in the way" and [p.name for p in tmp_path.iterdir()] == ["out"]


def test_csv_table_rows_with_their_file_lines(tmp_path: Path) -> None:
    path = tmp_path / "t.csv"
    path.write_text("b,a,extra\n1,2,x\n\n3,4\n", encoding="utf-8")
    with read_csv_table(path, ("a", "b"), what="table") as rows:
        got = list(rows)
    assert got == [(2, {"b": "1", "a": "2", "extra": "x"}), (4, {"b": "3", "a": "4", "extra": None})]


def test_csv_table_missing_file_and_columns(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match=r"track file .*nope\.csv does not exist; write it"):
        with read_csv_table(tmp_path / "nope.csv", ("a",), what="track file", fix="write it"):
            raise AssertionError("the body must not run")
    path = tmp_path / "t.csv"
    path.write_text("a,c\n1,2\n", encoding="utf-8")
    with pytest.raises(ValueError, match=r"t\.csv: missing column\(s\) b, d; expected a,b,d$"):
        with read_csv_table(path, ("a", "b", "d"), what="table"):
            raise AssertionError("the body must not run")
    with pytest.raises(ValueError, match=r"missing column\(s\) b; give a, then b$"):
        with read_csv_table(path, ("a", "b"), what="table", expected="give a, then b"):
            raise AssertionError("the body must not run")
