"""The SQLite task store on its own: rows, revisions, coalescing, pruning, files, errors."""

from __future__ import annotations

import dataclasses
import sqlite3
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from services.gateway import store as store_module
from services.gateway.registry import MAX_EVENTS, TaskEvent, TaskRecord
from services.gateway.store import (
    SCHEMA_VERSION,
    StoreError,
    TaskStore,
    record_from_row,
    record_to_row,
)

S = 1_000_000_000
T0 = 1_760_000_000 * S


def record(task_id: str = "t0", **kw: object) -> TaskRecord:
    base: dict[str, object] = {
        "id": task_id,
        "robot": "arm-0",
        "prompt": "grasp the yellow banana",
        "constraints": ("p2p", "par"),
        "grasp": True,
        "created_ns": T0,
        "updated_ns": T0,
        "events": (TaskEvent("queued", "", T0),),
    }
    base.update(kw)
    return TaskRecord(**base)  # type: ignore[arg-type]


def advanced(r: TaskRecord, **kw: object) -> TaskRecord:
    return dataclasses.replace(r, revision=r.revision + 1, **kw)  # type: ignore[arg-type]


def same(a: TaskRecord, b: TaskRecord) -> bool:
    fields = [f.name for f in dataclasses.fields(TaskRecord) if f.name != "history"]
    return all(getattr(a, f) == getattr(b, f) for f in fields) and np.array_equal(
        a.history, b.history
    )


@pytest.fixture
def mem() -> Iterator[TaskStore]:
    s = TaskStore(":memory:")
    yield s
    s.close()


def test_a_record_survives_its_row_exactly() -> None:
    history = np.array([[0, 31.5], [1, 12.25], [2, 0.125]])
    history.setflags(write=False)
    full = record(
        state="servoing",
        reason="on target",
        step=2,
        history=history,
        error=(0.5, -0.25, 1e-9),
        started_ns=T0 + 1,
        acknowledged_ns=T0 + 2,
        last_status_ns=T0 + 3,
        cancel_requested_ns=T0 + 4,
        restored_ns=T0 + 5,
        finished_ns=None,
        events=(TaskEvent("queued", "", T0), TaskEvent("servoing", "on target", T0 + 3)),
        revision=7,
        grasp=False,
        constraints=("l2l",),
    )
    back = record_from_row(record_to_row(full))
    assert same(back, full) and not back.history.flags.writeable
    assert back.history.dtype == np.float64
    plain = record_from_row(record_to_row(record()))
    assert same(plain, record()) and plain.history.shape == (0, 2) and plain.error is None


def test_rows_are_bounded() -> None:
    long = record(
        history=np.column_stack([np.arange(100), np.linspace(10, 0, 100)]),
        events=tuple(TaskEvent("servoing", f"r{i}", T0 + i) for i in range(MAX_EVENTS + 50)),
    )
    back = record_from_row(record_to_row(long, max_history=10))
    assert back.history[:, 0].tolist() == list(range(90, 100))
    assert len(back.events) == MAX_EVENTS
    assert back.events[0].reason == "r0" and back.events[-1].reason == f"r{MAX_EVENTS + 49}"


def test_a_broken_row_is_named() -> None:
    row = list(record_to_row(record("bad")))
    row[7] = "exploded"  # state
    with pytest.raises(StoreError, match="'bad'.*unknown state"):
        record_from_row(tuple(row))


def test_saves_land_in_order_and_only_move_forward(mem: TaskStore) -> None:
    a, b, c = record("a"), record("b", robot="arm-1"), record("c", robot="arm-2")
    for r in (a, b, c):
        mem.save(r)
    a2 = advanced(a, state="servoing", step=3)
    mem.save(a2)
    assert mem.flush()
    assert [r.id for r in mem.load()] == ["a", "b", "c"]
    assert [r.id for r in mem.load(limit=2)] == ["b", "c"]  # the newest two, oldest first
    assert same(mem.get("a"), a2) and mem.get("zzz") is None  # type: ignore[arg-type]
    mem.write([a])  # an older revision arriving late changes nothing
    assert mem.get("a").state == "servoing"  # type: ignore[union-attr]
    assert len(mem) == 3


def test_many_revisions_from_many_threads_end_at_the_newest(mem: TaskStore) -> None:
    def run(i: int) -> None:
        r = record(f"t{i}", robot=f"arm-{i}")
        mem.save(r)
        for step in range(1, 200):
            r = advanced(r, step=step, state="servoing")
            mem.save(r)
        mem.save(advanced(r, state="succeeded", finished_ns=T0 + 9))

    threads = [threading.Thread(target=run, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert mem.flush()
    got = {r.id: r for r in mem.load()}
    assert set(got) == {"t0", "t1", "t2", "t3"}
    assert all(r.state == "succeeded" and r.revision == 200 and r.step == 199 for r in got.values())


def test_prune_keeps_active_tasks_and_the_newest_finished() -> None:
    with TaskStore(":memory:", max_tasks=3) as s:
        rows = [record(f"t{i}", state="succeeded" if i != 1 else "servoing") for i in range(6)]
        s.write(rows)  # new tasks trigger a prune
        assert [r.id for r in s.load()] == ["t1", "t4", "t5"]


def test_a_file_gets_its_folder_wal_and_reopens(tmp_path: Path) -> None:
    path = tmp_path / "deep" / "er" / "gw.sqlite3"
    with TaskStore(path) as s:
        s.save(record("a"))
    assert path.is_file()
    conn = sqlite3.connect(path)
    assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
    assert conn.execute("PRAGMA user_version").fetchone()[0] == SCHEMA_VERSION
    conn.close()
    with TaskStore(path) as s:  # close() flushed the save
        assert [r.id for r in s.load()] == ["a"]


def test_files_it_cannot_use_are_refused_with_their_name(tmp_path: Path) -> None:
    junk = tmp_path / "junk.sqlite3"
    junk.write_bytes(b"this is not a database, it is a text file" * 100)
    with pytest.raises(StoreError, match="not a usable SQLite database") as err:
        TaskStore(junk)
    assert str(junk) in str(err.value) and "--db" in str(err.value)
    other = tmp_path / "other.sqlite3"
    conn = sqlite3.connect(other)
    conn.execute("PRAGMA user_version = 99")
    conn.execute("CREATE TABLE tasks (x)")
    conn.commit()
    conn.close()
    with pytest.raises(StoreError, match="schema version 99"):
        TaskStore(other)
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(StoreError, match="cannot create the folder"):
        TaskStore(blocker / "gw.sqlite3")


def test_a_failed_commit_is_retried_and_counted(
    mem: TaskStore, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setattr(store_module, "RETRY_S", 0.01)
    errors: list[Exception] = []
    mem.on_error = errors.append
    real = mem.write
    calls = []

    def flaky(records: object) -> None:
        calls.append(1)
        if len(calls) == 1:
            raise sqlite3.OperationalError("disk I/O error")
        real(records)  # type: ignore[arg-type]

    monkeypatch.setattr(mem, "write", flaky)
    mem.save(record("a"))
    assert mem.flush(5.0)
    assert mem.errors == 1 and len(errors) == 1 and [r.id for r in mem.load()] == ["a"]


def test_save_after_close_is_dropped_quietly() -> None:
    s = TaskStore(":memory:")
    s.close()
    s.close()  # idempotent
    s.save(record("late"))  # logged, not raised
