"""The results store of a campaign: one SQLite file, one row per run, committed as each run finishes.

Layout
------
``runs``
    One row per run, keyed by (target, s, k, strategy, norm, attack_budget). Result columns: ``ok``,
    ``error`` (text of a failed run), the four distances (``dist_sum``, ``dist_mean``, ``dist_max``,
    ``dist_count``), ``steps``, the halts (``original_halted``, ``attacked_halted`` and their steps),
    ``distance`` (the one the verdicts use), ``thresholds`` and ``violated`` (JSON lists, one verdict
    per threshold E), the perturbation norms ``linf``, ``l2``, ``l0``, ``n_perturbed``, ``coverage``,
    ``wall_s``, ``finished_at`` (UTC), ``tracks``: a JSON blob with both tracks, the per-step
    distances, the same-location distance and the record's ``extra`` results, and ``verdict`` (schema
    3): a JSON list of the three-valued verdicts per threshold of a certifying campaign, NULL otherwise.
    A schema-2 store (no ``verdict``) is read as it is, its runs without verdicts; resuming it adds the
    column.
``meta``
    ``config`` (the campaign configuration as canonical JSON: sorted keys, no spaces), ``config_hash``
    (its SHA-256), ``wamival_version``, ``schema_version``, ``created_at``, and the settings a resumed
    campaign must share with the store, each under its own key (``cnn.precision``: the clean run
    and every replay run in one precision).

The file is in WAL mode with full synchronisation and every record is its own transaction, so a
campaign killed at any moment keeps every run that finished; :meth:`ResultsStore.done_keys` tells a
resumed campaign what to skip. Only the parent process writes; workers return records to it.
"""

from __future__ import annotations

import datetime as _dt
import json
import sqlite3
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from wamival import __version__
from wamival.errors import InputError, require_file
from wamival.io import canonical_json, config_hash, plain_values
from wamival.validate.distance import TrackDistances
from wamival.validate.records import RunKey, RunRecord

__all__ = [
    "ALL_COLUMNS",
    "KEY_COLUMNS",
    "SCHEMA_VERSION",
    "STORE_FILENAME",
    "load_store",
    "open_store",
    "ResultsStore",
]

#: 2: the key column ``epsilon`` renamed ``attack_budget``; 3: the ``verdict`` column added.
SCHEMA_VERSION = 3
#: Older schemas this wamival still reads, and the columns each lacks.
READABLE_SCHEMAS: dict[int, tuple[str, ...]] = {2: ("verdict",), 3: ()}
#: The store's file name inside a campaign's output directory.
STORE_FILENAME = "results.sqlite"
KEY_COLUMNS: tuple[str, ...] = ("target", "s", "k", "strategy", "norm", "attack_budget")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS runs (
    target INTEGER NOT NULL,
    s INTEGER NOT NULL,
    k INTEGER NOT NULL,
    strategy TEXT NOT NULL,
    norm TEXT NOT NULL,
    attack_budget REAL NOT NULL,
    ok INTEGER NOT NULL,
    error TEXT,
    dist_sum REAL,
    dist_mean REAL,
    dist_max REAL,
    dist_count INTEGER,
    steps INTEGER,
    original_halted INTEGER,
    attacked_halted INTEGER,
    original_halt_step INTEGER,
    attacked_halt_step INTEGER,
    distance TEXT,
    thresholds TEXT NOT NULL,
    violated TEXT NOT NULL,
    linf REAL,
    l2 REAL,
    l0 REAL,
    n_perturbed INTEGER NOT NULL,
    coverage REAL,
    wall_s REAL NOT NULL,
    finished_at TEXT NOT NULL,
    tracks TEXT NOT NULL,
    verdict TEXT,
    PRIMARY KEY (target, s, k, strategy, norm, attack_budget)
);
"""

_RESULT_COLUMNS: tuple[str, ...] = (
    "ok", "error", "dist_sum", "dist_mean", "dist_max", "dist_count", "steps", "original_halted",
    "attacked_halted", "original_halt_step", "attacked_halt_step", "distance", "thresholds", "violated",
    "linf", "l2", "l0", "n_perturbed", "coverage", "wall_s", "finished_at", "tracks", "verdict",
)
ALL_COLUMNS: tuple[str, ...] = KEY_COLUMNS + _RESULT_COLUMNS


def _config_difference(old: Any, new: Any, prefix: str = "") -> list[str]:
    if isinstance(old, dict) and isinstance(new, dict):
        out: list[str] = []
        for key in sorted(set(old) | set(new)):
            name = f"{prefix}{key}"
            if key not in old:
                out.append(f"{name} added")
            elif key not in new:
                out.append(f"{name} removed")
            else:
                out.extend(_config_difference(old[key], new[key], name + "."))
        return out
    if old != new:
        name = prefix.rstrip(".")
        if name.startswith("inputs.") and isinstance(old, str) and isinstance(new, str):  # SHA-256 digests
            return [f"the scene's {name[len('inputs.'):]} changed since the store was made "
                    f"(sha256 {old[:12]}... then, {new[:12]}... now)"]
        return [f"{name}: {json.dumps(old)} in the store, {json.dumps(new)} now"]
    return []


#: Types a stored value of each column may have (SQLite keeps whatever a hand edit put there).
_INT, _NUM, _TEXT = (int,), (int, float), (str,)
_COLUMN_TYPES: dict[str, tuple[type, ...]] = {
    "target": _INT, "s": _INT, "k": _INT, "strategy": _TEXT, "norm": _TEXT, "attack_budget": _NUM, "ok": _INT,
    "dist_sum": _NUM, "dist_mean": _NUM, "dist_max": _NUM, "dist_count": _INT, "steps": _INT,
    "original_halted": _INT, "attacked_halted": _INT, "original_halt_step": _INT,
    "attacked_halt_step": _INT, "distance": _TEXT, "thresholds": _TEXT, "violated": _TEXT, "linf": _NUM,
    "l2": _NUM, "l0": _NUM, "n_perturbed": _INT, "coverage": _NUM, "wall_s": _NUM, "tracks": _TEXT,
    "error": _TEXT, "finished_at": _TEXT, "verdict": _TEXT,
}
_NULLABLE = {"error", "dist_sum", "dist_mean", "dist_max", "dist_count", "steps", "original_halted",
             "attacked_halted", "original_halt_step", "attacked_halt_step", "distance", "linf", "l2", "l0",
             "coverage", "verdict"}


def _check_row(row: Mapping[str, Any], path: Path) -> None:
    """A row's values are of their columns' types (an edited or damaged store holds anything)."""
    for column, types in _COLUMN_TYPES.items():
        value = row[column]
        if value is None and column in _NULLABLE:
            continue
        if isinstance(value, bool) or not isinstance(value, types) or (
                isinstance(value, float) and value != value):
            key = ", ".join(f"{c}={row[c]!r}" for c in KEY_COLUMNS)
            want = {_INT: "an integer", _NUM: "a number", _TEXT: "text"}[types]
            raise InputError(f"results store {path}: the run ({key}) holds {value!r} in column {column}, "
                             f"which must be {want}; the store was edited or damaged, rerun the campaign")


class StoreLock:
    """An exclusive lock on a results store for the one process that writes it (``flock`` on the
    file ``<store>.lock``, released when the process ends, however it ends)."""

    def __init__(self, store_path: Path) -> None:
        import fcntl
        import os

        self.path = store_path.with_name(store_path.name + ".lock")
        self._fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(self._fd, 64).decode("ascii", "replace").strip() or "another process"
            os.close(self._fd)
            raise StoreLockedError(
                f"results store {store_path} is being written by {holder}; a second writer would redo its "
                "runs, so wait for it to finish (or end it) and then --resume"
            ) from None
        os.ftruncate(self._fd, 0)
        os.write(self._fd, f"wamival pid {os.getpid()}".encode("ascii"))

    def release(self) -> None:
        import os

        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


class StoreLockedError(InputError):
    """A second writer tried to open a results store that a running campaign holds."""


class ResultsStore:
    """An open results store. Create it with :func:`open_store` or :func:`load_store`."""

    def __init__(self, connection: sqlite3.Connection, path: Path, lock: StoreLock | None = None) -> None:
        self._db = connection
        self.path = path
        self._lock = lock
        schema = int(self.meta.get("schema_version", SCHEMA_VERSION))
        self._missing = READABLE_SCHEMAS.get(schema, ())

    @property
    def meta(self) -> dict[str, str]:
        return dict(self._db.execute("SELECT key, value FROM meta").fetchall())

    @property
    def config(self) -> Any:
        """The campaign configuration the store was made with (plain JSON values)."""
        return json.loads(self.meta["config"])

    @property
    def config_hash(self) -> str:
        return self.meta["config_hash"]

    def put(self, record: RunRecord) -> None:
        """Write one record (replacing a row with the same key) and commit it."""
        row = _row_from_record(record)
        placeholders = ", ".join("?" for _ in ALL_COLUMNS)
        with self._db:
            self._db.execute(
                f"INSERT OR REPLACE INTO runs ({', '.join(ALL_COLUMNS)}) VALUES ({placeholders})",
                [row[c] for c in ALL_COLUMNS],
            )

    def done_keys(self, *, include_failed: bool = True) -> set[RunKey]:
        """Keys of the runs in the store; without ``include_failed``, only the successful ones."""
        where = "" if include_failed else " WHERE ok = 1"
        rows = self._db.execute(f"SELECT {', '.join(KEY_COLUMNS)} FROM runs{where}").fetchall()
        return {RunKey(*row) for row in rows}

    def __len__(self) -> int:
        return int(self._db.execute("SELECT COUNT(*) FROM runs").fetchone()[0])

    def count_failed(self) -> int:
        return int(self._db.execute("SELECT COUNT(*) FROM runs WHERE ok = 0").fetchone()[0])

    def rows(self) -> list[dict[str, Any]]:
        """Every run as a dict of column values, ordered by key; each value checked to be of its
        column's type (:class:`~wamival.errors.InputError` naming the run and column otherwise)."""
        try:
            present = [c for c in ALL_COLUMNS if c not in self._missing]
            cursor = self._db.execute(
                f"SELECT {', '.join(present)} FROM runs ORDER BY {', '.join(KEY_COLUMNS)}"
            )
            rows = [{**dict.fromkeys(self._missing), **dict(zip(present, row, strict=True))}
                    for row in cursor.fetchall()]
        except sqlite3.DatabaseError as exc:
            raise InputError(f"results store {self.path} cannot be read ({exc}); it is damaged: restore "
                             "a copy or rerun the campaign into a new --out") from None
        for row in rows:
            _check_row(row, self.path)
        return rows

    def records(self) -> list[RunRecord]:
        """Every run as a :class:`RunRecord`, ordered by key."""
        out = []
        for row in self.rows():
            try:
                out.append(_record_from_row(row))
            except (ValueError, TypeError, KeyError) as exc:  # JSON columns edited by hand
                key = ", ".join(f"{c}={row[c]!r}" for c in KEY_COLUMNS)
                raise InputError(f"results store {self.path}: the run ({key}) cannot be read back "
                                 f"({type(exc).__name__}: {exc}); the store was edited or damaged") from None
        return out

    def __iter__(self) -> Iterator[RunRecord]:
        return iter(self.records())

    def close(self) -> None:
        self._db.close()
        if self._lock is not None:
            self._lock.release()

    def __enter__(self) -> ResultsStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _connect(path: Path) -> sqlite3.Connection:
    db = sqlite3.connect(str(path), isolation_level="DEFERRED")
    try:
        db.execute("PRAGMA journal_mode=WAL")
        db.execute("PRAGMA synchronous=FULL")
    except sqlite3.DatabaseError as exc:
        db.close()
        raise InputError(
            f"{path} is not a wamival results store ({exc}); give the store of a campaign"
        ) from None
    return db


def _check_integrity(db: sqlite3.Connection, path: Path) -> None:
    """``PRAGMA integrity_check`` of an existing store: a damaged page is an error, not a short store."""
    try:
        problems = [row[0] for row in db.execute("PRAGMA integrity_check").fetchall()]
    except sqlite3.DatabaseError as exc:
        problems = [str(exc)]
    if problems != ["ok"]:
        db.close()
        raise InputError(
            f"results store {path} is damaged (integrity check: {'; '.join(problems[:3])}); restore a copy, "
            "or rerun the campaign into a new --out"
        )


def _read_meta(db: sqlite3.Connection, path: Path) -> dict[str, str]:
    try:
        meta = dict(db.execute("SELECT key, value FROM meta").fetchall())
        db.execute("SELECT COUNT(*) FROM runs").fetchone()
    except sqlite3.DatabaseError as exc:
        db.close()
        raise InputError(
            f"{path} is not a wamival results store ({exc}); give the store of a campaign"
        ) from None
    if "config_hash" not in meta or "config" not in meta:
        db.close()
        raise InputError(f"{path} is not a wamival results store (no config in its meta table)")
    if int(meta.get("schema_version", "0")) not in READABLE_SCHEMAS:
        db.close()
        raise InputError(
            f"{path} has store schema {meta.get('schema_version')}, this wamival reads "
            f"{', '.join(map(str, READABLE_SCHEMAS))}; rerun the campaign into a new --out"
        )
    return meta


def _upgrade(db: sqlite3.Connection, meta: dict[str, str]) -> None:
    """Bring a store of an older readable schema to :data:`SCHEMA_VERSION` (adding its missing
    columns, NULL in the existing rows), so that a resumed campaign writes every column."""
    missing = READABLE_SCHEMAS[int(meta["schema_version"])]
    if not missing:
        return
    with db:
        for column in missing:
            db.execute(f"ALTER TABLE runs ADD COLUMN {column} TEXT")
        db.execute("UPDATE meta SET value = ? WHERE key = 'schema_version'", (str(SCHEMA_VERSION),))


def open_store(path: str | Path, config: Any, *, resume: bool,
               fixed: Mapping[str, str] | None = None) -> ResultsStore:
    """Create a results store for ``config``, or reopen one made by the same config.

    Parameters
    ----------
    path : path
        The SQLite file.
    config : dataclass or mapping
        The campaign configuration; stored as canonical JSON with its hash.
    resume : bool
        Reopen an existing store (it must have been made by an equal config). Without it an existing
        file is refused. With it a missing file is created.
    fixed : mapping of str to str, optional
        Settings recorded under their own meta keys (e.g. ``{"cnn.precision": "bf16"}``); resuming
        with another value is refused with a message naming the setting, before the config check.

    Raises
    ------
    FileExistsError
        ``path`` exists and ``resume`` is false.
    ValueError
        ``resume`` and the store was made by a different config or fixed setting, or ``path`` is not a
        store.
    """
    path = Path(path)
    fixed = dict(fixed or {})
    text = canonical_json(config)
    digest = config_hash(config)
    if path.exists() or path.is_symlink():
        if not resume:
            raise FileExistsError(
                f"results store {path} already exists; pass --resume to continue it, or use a new --out"
            )
        require_file(path, "a results store (results.sqlite of a campaign)")
        lock = StoreLock(path)
        try:
            db = _connect(path)
            _check_integrity(db, path)
            meta = _read_meta(db, path)
        except BaseException:
            lock.release()
            raise
        for key, value in fixed.items():
            if key in meta and meta[key] != value:
                db.close()
                lock.release()
                raise InputError(
                    f"store {path} was made with {key} = {meta[key]} and this run asks for {value}: a "
                    f"campaign keeps one {key} for its clean run and every replay; resume with --set "
                    f"{key}={meta[key]} or use a new --out"
                )
        if meta["config_hash"] != digest:
            db.close()
            lock.release()
            diff = _config_difference(json.loads(meta["config"]), json.loads(text)) or [
                "equal values of different types (e.g. 1 and 1.0)"
            ]
            raise InputError(
                f"store was made by a different config: {'; '.join(diff[:8])}"
                f"{' ...' if len(diff) > 8 else ''}; use a new --out or the same config"
            )
        _upgrade(db, meta)
        return ResultsStore(db, path, lock)
    path.parent.mkdir(parents=True, exist_ok=True)
    lock = StoreLock(path)
    if path.exists():  # another process created it between our look and our lock
        lock.release()
        raise FileExistsError(f"results store {path} appeared while this campaign started; use --resume")
    db = _connect(path)
    now = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
    with db:
        db.executescript(_SCHEMA)
        db.executemany(
            "INSERT INTO meta (key, value) VALUES (?, ?)",
            [
                ("config", text), ("config_hash", digest), ("wamival_version", __version__),
                ("schema_version", str(SCHEMA_VERSION)), ("created_at", now),
                *fixed.items(),
            ],
        )
    return ResultsStore(db, path, lock)


def load_store(path: str | Path) -> ResultsStore:
    """Open an existing store whatever its config (for reading, e.g. by the report; no lock is taken,
    and a campaign may be writing it meanwhile). Its integrity is checked first."""
    path = Path(path)
    if not (path.exists() or path.is_symlink()):
        raise FileNotFoundError(f"results store {path} does not exist; run a campaign with --out first")
    require_file(path, "a results store (results.sqlite of a campaign)")
    db = _connect(path)
    _check_integrity(db, path)
    _read_meta(db, path)
    return ResultsStore(db, path)


def _opt_float(value: float | None) -> float | None:
    return None if value is None else float(value)


def _row_from_record(r: RunRecord) -> dict[str, Any]:
    d = r.distances
    tracks = {
        "original": None if r.original is None else r.original.tolist(),
        "attacked": None if r.attacked is None else r.attacked.tolist(),
        "per_step": None if d is None else list(d.per_step),
        "same_location_px": None if d is None else d.same_location_px,
        "extra": plain_values(r.extra),
    }
    k = r.key
    return {
        "target": int(k.target), "s": int(k.s), "k": int(k.k), "strategy": k.strategy, "norm": k.norm,
        "attack_budget": float(k.attack_budget),
        "ok": int(r.ok), "error": r.error,
        "dist_sum": None if d is None else d.sum,
        "dist_mean": None if d is None else d.mean,
        "dist_max": None if d is None else d.max,
        "dist_count": None if d is None else d.count,
        "steps": None if d is None else d.steps,
        "original_halted": None if d is None else int(d.original_halted),
        "attacked_halted": None if d is None else int(d.attacked_halted),
        "original_halt_step": None if d is None else d.original_halt_step,
        "attacked_halt_step": None if d is None else d.attacked_halt_step,
        "distance": r.distance,
        "thresholds": json.dumps([float(t) for t in r.thresholds]),
        "violated": json.dumps([bool(v) for v in r.violated]),
        "linf": _opt_float(r.linf), "l2": _opt_float(r.l2), "l0": _opt_float(r.l0),
        "n_perturbed": int(r.n_perturbed),
        "coverage": _opt_float(r.coverage),
        "wall_s": float(r.wall_s),
        "finished_at": _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds"),
        "tracks": json.dumps(tracks, separators=(",", ":"), allow_nan=False),
        "verdict": json.dumps(list(r.verdicts)) if r.verdicts else None,
    }


def _track_or_none(value: list[list[float]] | None) -> np.ndarray | None:
    return None if value is None else np.asarray(value, np.float64).reshape(-1, 2)


def _record_from_row(row: Mapping[str, Any]) -> RunRecord:
    key = RunKey(*(row[c] for c in KEY_COLUMNS))
    blob = json.loads(row["tracks"])
    distances = None
    if row["ok"]:
        distances = TrackDistances(
            sum=row["dist_sum"], mean=row["dist_mean"], max=row["dist_max"], count=row["dist_count"],
            same_location_px=blob["same_location_px"], steps=row["steps"], per_step=tuple(blob["per_step"]),
            original_halt_step=row["original_halt_step"], attacked_halt_step=row["attacked_halt_step"],
        )
    return RunRecord(
        key=key,
        original=_track_or_none(blob["original"]),
        attacked=_track_or_none(blob["attacked"]),
        distances=distances,
        thresholds=tuple(json.loads(row["thresholds"])),
        violated=tuple(json.loads(row["violated"])),
        distance=row["distance"],
        linf=row["linf"], l2=row["l2"], l0=row["l0"], n_perturbed=row["n_perturbed"],
        coverage=row["coverage"], wall_s=row["wall_s"], error=row["error"], extra=blob["extra"],
        verdicts=tuple(json.loads(row["verdict"])) if row["verdict"] else (),
    )
