"""Tasks on disk: the gateway's :class:`~services.gateway.registry.TaskRecord` revisions in SQLite,
so a restart loses no history.

One row per task holds its newest revision: the request, state, reason, step, timestamps, the
latest error vector, the bounded error history (``[[step, |e|], ...]`` as little-endian float64)
and the bounded list of state changes. A row is only ever replaced by a higher revision, so
writes that arrive out of order cannot roll a task back.

Writes never block the caller: :meth:`TaskStore.save` (the registry listener) puts the record
in a pending map keyed by task id, and one writer thread commits whatever is pending in a
single transaction. While a commit runs, newer revisions of the same task replace each other
in the map, so a servo reporting at any rate costs at most one row write per task per commit.
:meth:`TaskStore.flush` waits until everything saved so far is on disk; :meth:`close` flushes.

The stdlib ``sqlite3`` only, in WAL mode with ``synchronous=NORMAL``: a crash of the gateway
loses nothing committed; a power cut may lose the last commits. One gateway per database file.
``:memory:`` keeps the store in memory (tests). The schema carries a version
(``PRAGMA user_version``); a file written by another version is refused with a message.
"""

from __future__ import annotations

import json
import logging
import sqlite3
import threading
import time
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any, Final

import numpy as np

from services.bus.messages import TASK_STATES, TERMINAL_STATES
from services.gateway.registry import MAX_EVENTS, TaskEvent, TaskRecord
from services.gateway.settings import DEFAULT_DB, ENV_DB

__all__ = [
    "DEFAULT_DB",
    "ENV_DB",
    "SCHEMA_VERSION",
    "StoreError",
    "TaskStore",
    "record_from_row",
    "record_to_row",
]

log = logging.getLogger("promptservo.gateway")

SCHEMA_VERSION: Final = 2
"""2 adds the honest grasp verdict (``grasped``, ``referent``, ``correct``); a version 1 file is
migrated in place by adding those columns."""
MEMORY: Final = ":memory:"
RETRY_S: Final = 1.0
"""Pause before the writer retries a batch that failed to commit."""

_COLUMNS: Final = (
    "id",
    "robot",
    "prompt",
    "constraints",
    "grasp",
    "created_ns",
    "updated_ns",
    "state",
    "reason",
    "step",
    "error",
    "history",
    "started_ns",
    "finished_ns",
    "acknowledged_ns",
    "last_status_ns",
    "cancel_requested_ns",
    "restored_ns",
    "events",
    "revision",
    "grasped",
    "referent",
    "correct",
)

_SCHEMA: Final = """
CREATE TABLE IF NOT EXISTS tasks (
    seq INTEGER PRIMARY KEY,            -- creation order
    id TEXT NOT NULL UNIQUE,
    robot TEXT NOT NULL,
    prompt TEXT NOT NULL,
    constraints TEXT NOT NULL,          -- JSON list of names
    grasp INTEGER NOT NULL,
    created_ns INTEGER NOT NULL,
    updated_ns INTEGER NOT NULL,
    state TEXT NOT NULL,
    reason TEXT NOT NULL,
    step INTEGER NOT NULL,
    error TEXT,                         -- JSON list of floats, or NULL
    history BLOB NOT NULL,              -- float64 little-endian, rows of (step, |e|)
    started_ns INTEGER,
    finished_ns INTEGER,
    acknowledged_ns INTEGER,
    last_status_ns INTEGER,
    cancel_requested_ns INTEGER,
    restored_ns INTEGER,
    events TEXT NOT NULL,               -- JSON list of [state, reason, at_ns]
    revision INTEGER NOT NULL,
    grasped TEXT,                       -- the object held at the end of a grasp, or NULL
    referent TEXT,                      -- the object the prompt refers to, when known
    correct INTEGER                     -- 1 / 0: grasped is the referent; NULL: unknown
);
CREATE INDEX IF NOT EXISTS tasks_by_robot ON tasks (robot, seq);
"""

_UPSERT: Final = (
    f"INSERT INTO tasks ({', '.join(_COLUMNS)}) VALUES ({', '.join('?' for _ in _COLUMNS)}) "
    "ON CONFLICT(id) DO UPDATE SET "
    + ", ".join(f"{c} = excluded.{c}" for c in _COLUMNS if c != "id")
    + " WHERE excluded.revision > tasks.revision"
)

_TERMINAL_SQL: Final = ", ".join(f"'{s}'" for s in sorted(TERMINAL_STATES))


class StoreError(RuntimeError):
    """The task database cannot be used; the message names the file and what to do."""


# ------------------------------------------------------------------------------------ rows


def record_to_row(record: TaskRecord, max_history: int | None = None) -> tuple[Any, ...]:
    """``record`` as the values of :data:`_COLUMNS` (history cut to its newest
    ``max_history`` rows, events to the first and newest :data:`MAX_EVENTS`)."""
    history = np.asarray(record.history, dtype="<f8").reshape(-1, 2)
    if max_history is not None and len(history) > max_history:
        history = history[-max_history:]
    events = record.events
    if len(events) > MAX_EVENTS:
        events = (events[0], *events[-(MAX_EVENTS - 1) :])
    return (
        record.id,
        record.robot,
        record.prompt,
        json.dumps(list(record.constraints)),
        int(record.grasp),
        record.created_ns,
        record.updated_ns,
        record.state,
        record.reason,
        record.step,
        None if record.error is None else json.dumps([float(v) for v in record.error]),
        np.ascontiguousarray(history).tobytes(),
        record.started_ns,
        record.finished_ns,
        record.acknowledged_ns,
        record.last_status_ns,
        record.cancel_requested_ns,
        record.restored_ns,
        json.dumps([[e.state, e.reason, e.at_ns] for e in events]),
        record.revision,
        record.grasped,
        record.referent,
        None if record.correct is None else int(record.correct),
    )


def record_from_row(row: sqlite3.Row | tuple[Any, ...]) -> TaskRecord:
    """The inverse of :func:`record_to_row`; :class:`StoreError` on a row that cannot be one."""
    values = dict(zip(_COLUMNS, tuple(row), strict=True))
    try:
        state = values["state"]
        if state not in TASK_STATES:
            raise ValueError(f"unknown state {state!r}")
        history = np.frombuffer(values["history"], dtype="<f8").reshape(-1, 2).astype(np.float64)
        history.setflags(write=False)
        error = values["error"]
        events = tuple(
            TaskEvent(str(s), str(r), int(at))  # type: ignore[arg-type]
            for s, r, at in json.loads(values["events"])
        )
        return TaskRecord(
            id=str(values["id"]),
            robot=str(values["robot"]),
            prompt=str(values["prompt"]),
            constraints=tuple(str(c) for c in json.loads(values["constraints"])),
            grasp=bool(values["grasp"]),
            created_ns=int(values["created_ns"]),
            updated_ns=int(values["updated_ns"]),
            state=state,
            reason=str(values["reason"]),
            step=int(values["step"]),
            history=history,
            error=None if error is None else tuple(float(v) for v in json.loads(error)),
            started_ns=values["started_ns"],
            finished_ns=values["finished_ns"],
            acknowledged_ns=values["acknowledged_ns"],
            last_status_ns=values["last_status_ns"],
            cancel_requested_ns=values["cancel_requested_ns"],
            restored_ns=values["restored_ns"],
            events=events,
            revision=int(values["revision"]),
            grasped=values["grasped"],
            referent=values["referent"],
            correct=None if values["correct"] is None else bool(values["correct"]),
        )
    except (ValueError, TypeError, KeyError) as exc:
        raise StoreError(f"stored task {values.get('id')!r} cannot be read: {exc}") from None


# ------------------------------------------------------------------------------------ store


class TaskStore:
    """Task records in one SQLite file (see the module docstring); thread-safe."""

    def __init__(
        self,
        path: str | Path = DEFAULT_DB,
        *,
        max_tasks: int = 10_000,
        max_history: int = 5_000,
        on_error: Callable[[Exception], object] | None = None,
    ) -> None:
        """Open (creating the file, its folder and the schema as needed) and prune to
        ``max_tasks``; :class:`StoreError` when the file cannot be a task database."""
        self.path = str(path)
        self.max_tasks = max_tasks
        self.max_history = max_history
        self.on_error = on_error
        self.errors = 0
        """Batches that failed to commit (each also logged)."""
        self._db_lock = threading.Lock()
        self._cond = threading.Condition()
        self._pending: dict[str, TaskRecord] = {}
        self._writing = False
        self._closed = False
        self._conn = self._connect()
        self.prune()
        self._writer = threading.Thread(target=self._run, name="gateway-store", daemon=True)
        self._writer.start()

    def _connect(self) -> sqlite3.Connection:
        where = f"task database {self.path} (--db / {ENV_DB})"
        if self.path != MEMORY:
            try:
                Path(self.path).parent.mkdir(parents=True, exist_ok=True)
            except OSError as exc:
                raise StoreError(f"cannot create the folder of the {where}: {exc}") from None
        try:
            conn = sqlite3.connect(self.path, check_same_thread=False, isolation_level=None)
        except sqlite3.Error as exc:
            raise StoreError(f"cannot open the {where}: {exc}") from None
        try:
            conn.execute("PRAGMA busy_timeout = 5000")
            if self.path != MEMORY:
                mode = conn.execute("PRAGMA journal_mode = WAL").fetchone()[0]
                if str(mode).lower() != "wal":
                    log.warning("task database %s runs in %s mode, not WAL", self.path, mode)
            conn.execute("PRAGMA synchronous = NORMAL")
            version = int(conn.execute("PRAGMA user_version").fetchone()[0])
            tables = conn.execute(
                "SELECT name FROM sqlite_master WHERE type = 'table' AND name = 'tasks'"
            ).fetchall()
            if version == 0 and not tables:
                conn.executescript(_SCHEMA + f"PRAGMA user_version = {SCHEMA_VERSION};")
            elif version == 1:
                conn.executescript(
                    "ALTER TABLE tasks ADD COLUMN grasped TEXT;"
                    "ALTER TABLE tasks ADD COLUMN referent TEXT;"
                    "ALTER TABLE tasks ADD COLUMN correct INTEGER;"
                    f"PRAGMA user_version = {SCHEMA_VERSION};"
                )
                log.info("task database %s migrated from schema 1 to %d", where, SCHEMA_VERSION)
            elif version != SCHEMA_VERSION:
                raise StoreError(
                    f"the {where} has schema version {version}; this gateway reads version "
                    f"{SCHEMA_VERSION}. Point --db at another file (or move this one away)"
                )
        except sqlite3.DatabaseError as exc:
            conn.close()
            raise StoreError(
                f"the {where} is not a usable SQLite database ({exc}); point --db at another "
                "file or move this one away"
            ) from None
        except StoreError:
            conn.close()
            raise
        return conn

    # ---------------------------------------------------------------------------- reading

    def load(self, limit: int | None = None) -> list[TaskRecord]:
        """Stored tasks, oldest first (the newest ``limit`` when given)."""
        sql = f"SELECT {', '.join(_COLUMNS)} FROM tasks ORDER BY seq DESC"
        args: tuple[int, ...] = ()
        if limit is not None:
            sql += " LIMIT ?"
            args = (limit,)
        with self._db_lock:
            rows = self._conn.execute(sql, args).fetchall()
        return [record_from_row(row) for row in reversed(rows)]

    def get(self, task_id: str) -> TaskRecord | None:
        with self._db_lock:
            row = self._conn.execute(
                f"SELECT {', '.join(_COLUMNS)} FROM tasks WHERE id = ?", (task_id,)
            ).fetchone()
        return None if row is None else record_from_row(row)

    def __len__(self) -> int:
        with self._db_lock:
            return int(self._conn.execute("SELECT COUNT(*) FROM tasks").fetchone()[0])

    # ---------------------------------------------------------------------------- writing

    def write(self, records: Iterable[TaskRecord]) -> None:
        """Upsert ``records`` now, in one transaction (a row only moves to a higher revision);
        then prune if any of them was new."""
        batch = list(records)
        rows = [record_to_row(r, self.max_history) for r in batch]
        if not rows:
            return
        with self._db_lock:
            self._conn.execute("BEGIN IMMEDIATE")
            try:
                self._conn.executemany(_UPSERT, rows)
            except BaseException:
                self._conn.execute("ROLLBACK")
                raise
            self._conn.execute("COMMIT")
        if any(r.revision == 0 for r in batch):
            self.prune()

    def prune(self) -> int:
        """Forget the oldest finished tasks beyond ``max_tasks`` (as the registry does in
        memory); how many rows went."""
        with self._db_lock:
            count = int(self._conn.execute("SELECT COUNT(*) FROM tasks").fetchone()[0])
            excess = count - self.max_tasks
            if excess <= 0:
                return 0
            cur = self._conn.execute(
                "DELETE FROM tasks WHERE seq IN (SELECT seq FROM tasks WHERE state IN "
                f"({_TERMINAL_SQL}) ORDER BY seq LIMIT ?)",
                (excess,),
            )
            return int(cur.rowcount)

    def save(self, record: TaskRecord) -> None:
        """Queue ``record`` for the writer thread (returns at once; a registry listener)."""
        with self._cond:
            if self._closed:
                log.warning("task store closed; revision %d of %s not saved", record.revision,
                            record.id)  # fmt: skip
                return
            old = self._pending.get(record.id)
            if old is None or record.revision >= old.revision:
                self._pending[record.id] = record
            self._cond.notify_all()

    def flush(self, timeout: float = 10.0) -> bool:
        """Wait until every record saved so far is committed (or failed); False on timeout."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while self._pending or self._writing:
                left = deadline - time.monotonic()
                if left <= 0 or not self._writer.is_alive():
                    return False
                self._cond.wait(left)
        return True

    def close(self, timeout: float = 10.0) -> None:
        """Flush, stop the writer and close the file (idempotent)."""
        with self._cond:
            if self._closed:
                return
            self._closed = True
            self._cond.notify_all()
        self._writer.join(timeout)
        if self._writer.is_alive():
            log.error("task store writer did not finish within %g s; closing anyway", timeout)
        with self._db_lock:
            self._conn.close()

    def __enter__(self) -> TaskStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._pending and not self._closed:
                    self._cond.wait()
                if not self._pending:  # closed and drained
                    return
                batch = list(self._pending.values())
                self._pending.clear()
                self._writing = True
            failed = False
            try:
                self.write(batch)
            except Exception as exc:
                failed = True
                self.errors += 1
                log.exception("saving %d task record(s) to %s failed", len(batch), self.path)
                if self.on_error is not None:
                    try:
                        self.on_error(exc)
                    except Exception:
                        log.exception("task store on_error callback failed")
            with self._cond:
                self._writing = False
                if failed and not self._closed:
                    # try again shortly with whatever is newest (a full disk may clear up)
                    # (the failed batch first, so new tasks keep their creation order)
                    merged = {r.id: r for r in batch}
                    for task_id, newer in self._pending.items():
                        if task_id not in merged or newer.revision >= merged[task_id].revision:
                            merged[task_id] = newer
                    self._pending = merged
                    self._cond.notify_all()
                    self._cond.wait(RETRY_S)
                elif failed:
                    log.error("task store closing: %d record(s) were not saved", len(batch))
                self._cond.notify_all()
