"""The worker's storage calls on SQLite: leases, dirty sessions, estimates never go back."""

from __future__ import annotations

import json

from singlelink.app import storage
from singlelink.app.db import Database


def test_leases_dirty_sessions_and_estimate_order(tmp_path) -> None:
    db = Database(f"sqlite:///{tmp_path / 'w.db'}")
    db.migrate()
    with db.write() as s:
        session, _ = storage.create_session(s, "t", "car", None, None, None, None, {})
        sid = session.session_id
    rows = [
        {"t": float(t), "x": 0.0, "y": 0.0, "phi": 0.0, "covariance_json": None} for t in (1, 2)
    ]
    db.write_grouped(lambda s: storage.append_batch(s, sid, "poses", "a", "d1", rows))
    db.write_grouped(lambda s: storage.append_batch(s, sid, "poses", "b", "d2", rows[:1]))
    with db.read() as s:
        assert storage.dirty_sessions(s, "w1", 1000.0) == [sid]
    with db.write(durable=False) as s:
        assert storage.claim_session(s, sid, "w1", 1000.0, 60.0)
    with db.read() as s:
        assert storage.dirty_sessions(s, "w2", 1010.0) == []  # leased by w1
        assert storage.dirty_sessions(s, "w1", 1010.0) == [sid]
    with db.write(durable=False) as s:
        assert not storage.claim_session(s, sid, "w2", 1010.0, 60.0)
        summary = {"status": "no_fix", "current": {}}
        assert storage.store_estimate(s, sid, 2, "no_fix", summary, 1.0)
        # an older estimate never replaces a newer one; pre-serialised JSON is stored as given
        assert not storage.store_estimate(s, sid, 1, "no_fix", "{}", 1.0)
        storage.release_session(s, sid, "w1")
    with db.write(durable=False) as s:
        assert storage.claim_session(s, sid, "w2", 1010.0, 60.0)  # released
    with db.read() as s:
        head = storage.session_by_id(s, sid)
        assert (head.log_seq, head.estimated_seq, head.dirty_since) == (2, 2, None)
        assert storage.dirty_sessions(s, "w2", 1020.0) == []
        estimate = storage.get_estimate(s, sid)
        assert estimate is not None and estimate.log_seq == 2
        assert json.loads(estimate.summary_json) == summary
        log = storage.load_log(s, sid, after_seq=1)
        assert [(k.seq, k.t) for k in log.keyframes] == []  # batch b was a duplicate
        assert [(k.seq, k.t) for k in storage.load_log(s, sid).keyframes] == [(1, 1.0), (1, 2.0)]
    db.dispose()


def test_shards_partition_dirty_sessions_and_steal_the_stale(tmp_path) -> None:
    db = Database(f"sqlite:///{tmp_path / 'w.db'}")
    db.migrate()
    ids = []
    row = [{"t": 1.0, "x": 0.0, "y": 0.0, "phi": 0.0, "covariance_json": None}]
    for i in range(12):
        with db.write() as s:
            session, _ = storage.create_session(s, "t", "car", f"s{i}", None, None, None, {})
            ids.append(session.session_id)
        db.write_grouped(
            lambda s, sid=ids[-1]: storage.append_batch(s, sid, "poses", "a", "d", row)
        )
    with db.read() as s:
        since = storage.session_by_id(s, ids[0]).dirty_since
    fresh = since + 1.0
    with db.write() as s:  # three live worker processes, one per shard
        for i in range(3):
            storage.beat(s, f"p{i}", (i, 3), fresh, 5.0)
    with db.read() as s:
        got = [storage.dirty_sessions(s, "w", fresh, 64, shard=(i, 3)) for i in range(3)]
        assert sorted(sum(got, [])) == sorted(ids)  # every session in exactly one shard
        for i, part in enumerate(got):
            assert part and all(storage.shard_of(sid, 3) == i for sid in part)
        # waiting longer than steal_after_s: any shard takes it, oldest first
        stale = storage.dirty_sessions(s, "w", since + 60.0, 64, shard=(0, 3), steal_after_s=30.0)
        assert stale == storage.dirty_sessions(s, "w", since + 60.0, 64)
        assert len(storage.dirty_sessions(s, "w", fresh, 2, shard=(1, 3))) == 2  # the limit holds
    db.dispose()


def test_a_silent_shard_is_taken_over_and_held_leases_are_renewed(tmp_path) -> None:
    db = Database(f"sqlite:///{tmp_path / 'w.db'}")
    db.migrate()
    row = [{"t": 1.0, "x": 0.0, "y": 0.0, "phi": 0.0, "covariance_json": None}]
    ids = []
    for i in range(8):
        with db.write() as s:
            ids.append(storage.create_session(s, "t", "car", f"s{i}", None, None, None, {})[0])
        sid = ids[-1].session_id
        db.write_grouped(lambda s, sid=sid: storage.append_batch(s, sid, "poses", "a", "d", row))
    ids = [x.session_id for x in ids]
    now = 1.0e9
    with db.write() as s:
        storage.beat(s, "p0", (0, 2), now, 5.0)
        storage.beat(s, "p1", (1, 2), now - 10.0, 5.0)  # shard 1's process stopped beating
    with db.read() as s:
        taken = storage.dirty_sessions(s, "p0:0", now, 64, shard=(0, 2), dead_after_s=3.0)
        assert sorted(taken) == sorted(ids)  # its own shard and the silent one's
        alive = storage.dirty_sessions(s, "p0:0", now, 64, shard=(0, 2), dead_after_s=30.0)
        assert alive and all(storage.shard_of(x, 2) == 0 for x in alive)
    with db.write() as s:
        assert storage.claim_session(s, ids[0], "p0:0", now, 5.0)
        storage.beat(s, "p0", (0, 2), now + 4.0, 5.0, [(ids[0], "p0:0")])
    with db.write() as s:  # renewed to now + 9: still held at now + 8 against another owner
        assert not storage.claim_session(s, ids[0], "p1:0", now + 8.0, 5.0)
        assert storage.claim_session(s, ids[0], "p1:0", now + 9.5, 5.0)  # expired: reclaimed
    db.dispose()
