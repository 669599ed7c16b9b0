//! The store's test suite, run against both backends (`sqlite::NAME` on a real SQLite file,
//! `postgres::NAME` in a fresh database of the PostgreSQL that `SHEARFLOW_TEST_POSTGRES`
//! names; `support/mod.rs`): one claim per run under contention, also from two stores on one
//! database, fenced writes (also concurrent, under one lease, while the reaper ends it), the
//! reaper (two at once reap a lease once), idempotency keys, the storage wait, and the other
//! aggregates: tokens, sweeps, the worker registry (with a calibration round trip). Which of these
//! fail when PostgreSQL's row locks are removed: docs/service.md, "The PostgreSQL store's
//! tests". Then the SQLite-only checks: pragmas on every connection, group commit's
//! shared transactions, a full database.

mod support;

use std::sync::Arc;
use std::time::Duration;

use shearflow_protocol::{
    LogEvent, ProgressSample, RunEvent, RunOutcome, RunState, StorageWait, SweepWindow,
    WorkerCapacity,
};
use shearflow_server::store::{
    Finish, NewMember, NewRun, NewSweep, Principal, Role, Store, StoreError, SweepRequeue,
    WorkerCounts, WorkerSeen,
};
use support::TestStore;

on_both_backends!(
    concurrent_claims_take_each_run_once,
    two_stores_on_one_database_claim_each_run_once,
    simultaneous_claims_each_get_a_run,
    a_cancel_pending_when_the_lease_expires_is_the_users,
    expired_leases_are_requeued_then_failed_and_stale_tokens_change_nothing,
    fencing_holds_across_stores_on_one_database,
    concurrent_fenced_writes_and_the_reaper_keep_the_fence,
    two_reapers_reap_a_lease_once,
    a_storage_wait_is_recorded_by_heartbeats_and_cleared,
    concurrent_writes_keep_their_own_outcomes,
    checkpoints_are_kept_newest_first_and_artifacts_listed_by_name,
    an_extension_inherits_the_checkpoints_before_the_end_and_names_its_run,
    tokens_are_found_by_hash_listed_and_revoked,
    a_sweep_is_stored_whole_once_per_key_then_cancelled_and_resumed_whole,
    workers_are_live_while_seen_or_polling_with_their_capacity_and_lease,
);

/// Now, in ms since the Unix epoch.
fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap()
        .as_millis() as i64
}

async fn store() -> (tempfile::TempDir, Store) {
    let dir = tempfile::tempdir().unwrap();
    let store = Store::open(&dir.path().join("t.db")).await.unwrap();
    (dir, store)
}

fn sample(step: u64) -> ProgressSample {
    ProgressSample {
        sample: shearflow_protocol::Sample {
            t: step as f64 * 0.1,
            step,
            min_eig_b: 1.0,
            ..Default::default()
        },
        ..Default::default()
    }
}

async fn submit(store: &Store, n: usize) -> Vec<i64> {
    let mut ids = Vec::new();
    for i in 0..n {
        let hash = format!("h{i}");
        let new = NewRun {
            owner: "u",
            name: None,
            case_json: "{}",
            case_hash: &hash,
            request_hash: &hash,
            idempotency_key: None,
            memory_bytes: None,
        };
        ids.push(store.submit(&new).await.unwrap().0.id);
    }
    ids
}

#[tokio::test]
async fn pragmas_are_set_on_the_connections() {
    let (_dir, store) = store().await;
    assert_eq!(store.pragma("journal_mode").await.unwrap(), "wal");
    assert_eq!(store.pragma("foreign_keys").await.unwrap(), "1");
    assert_eq!(store.pragma("synchronous").await.unwrap(), "2", "FULL");
    assert_eq!(store.pragma("busy_timeout").await.unwrap(), "10000");
}

async fn concurrent_claims_take_each_run_once(t: &TestStore) {
    let store = &t.store;
    let ids = submit(store, 30).await;
    assert_eq!(drain(std::slice::from_ref(store), 6).await, ids);
}

/// `claimers` tasks claim at once until the queue is empty, claimer `w` through
/// `stores[w % stores.len()]`: every run id claimed, sorted (a run claimed twice is there
/// twice).
async fn drain(stores: &[Store], claimers: usize) -> Vec<i64> {
    let mut tasks = Vec::new();
    for w in 0..claimers {
        let store = stores[w % stores.len()].clone();
        tasks.push(tokio::spawn(async move {
            let mut got = Vec::new();
            while let Some(claim) = store
                .claim(&format!("w{w}"), "h", None, Duration::from_secs(30))
                .await
                .unwrap()
            {
                got.push(claim.run_id);
            }
            got
        }));
    }
    let mut all = Vec::new();
    for task in tasks {
        all.extend(task.await.unwrap());
    }
    all.sort();
    all
}

/// As many claimers as queued runs, released at once by a barrier, through two stores on one
/// database, in 12 rounds: every claim gets a run. A claim never answers "the queue is empty"
/// while runs wait just because another claim holds the row it looked at. In PostgreSQL that
/// is the claim's `FOR UPDATE SKIP LOCKED`: without it, two claims read the same oldest run,
/// the loser's `UPDATE` waits for the winner's row lock, re-checks `state = 'queued'`, finds
/// the run taken and returns nothing (the run is still leased once, by the outer condition,
/// but a worker is told to wait on a non-empty queue).
async fn simultaneous_claims_each_get_a_run(t: &TestStore) {
    const CLAIMERS: usize = 6;
    let other = t.reopen().await;
    for round in 0..12 {
        let ids = submit(&t.store, CLAIMERS).await;
        let barrier = Arc::new(tokio::sync::Barrier::new(CLAIMERS));
        let mut tasks = Vec::new();
        for w in 0..CLAIMERS {
            let store = if w % 2 == 0 {
                t.store.clone()
            } else {
                other.clone()
            };
            let barrier = barrier.clone();
            tasks.push(tokio::spawn(async move {
                barrier.wait().await;
                store
                    .claim(&format!("r{round}w{w}"), "h", None, Duration::from_secs(30))
                    .await
                    .unwrap()
                    .map(|claim| claim.run_id)
            }));
        }
        let mut got = Vec::new();
        for task in tasks {
            got.push(task.await.unwrap());
        }
        assert!(
            got.iter().all(Option::is_some),
            "round {round}: a claim found no run while {CLAIMERS} were queued: {got:?}"
        );
        let mut got: Vec<i64> = got.into_iter().flatten().collect();
        got.sort_unstable();
        assert_eq!(got, ids, "round {round}: each run once");
    }
    other.close().await;
}

/// Polls the reaper until it reaps run `id` (its lease is past its expiry).
async fn reap_when_expired(store: &Store, id: i64) {
    let deadline = std::time::Instant::now() + Duration::from_secs(5);
    loop {
        let reaped = store.reap().await.unwrap();
        if reaped.runs == [id] {
            return;
        }
        assert!(std::time::Instant::now() < deadline);
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
}

/// The user's cancel of a running run whose worker then vanished is the user's (it was
/// recorded as `by: lease_expired`): the reaper only ends the attempt.
async fn a_cancel_pending_when_the_lease_expires_is_the_users(t: &TestStore) {
    let store = &t.store;
    let id = submit(store, 1).await[0];
    let ttl = Duration::from_millis(50);
    store.claim("w", "h", None, ttl).await.unwrap().unwrap();
    let flagged = store.cancel(id).await.unwrap();
    assert!(flagged.cancel_requested && flagged.state == RunState::Running);
    reap_when_expired(store, id).await;
    let run = store.run(id).await.unwrap().unwrap();
    assert_eq!(run.state, RunState::Cancelled);
    let by_user = RunOutcome::Cancelled { by: "user".into() };
    assert_eq!(run.outcome, Some(by_user.clone()));
    let log = store.events_after(id, 0, 100).await.unwrap();
    let end = log.last().unwrap();
    assert!(
        matches!(&end.event, LogEvent::Run(RunEvent::End(e)) if e.outcome == by_user),
        "{:?}",
        end.event
    );
    let attempts = store.attempts(id).await.unwrap();
    assert_eq!(attempts[0].exit.as_deref(), Some("lease_expired"));
}

async fn expired_leases_are_requeued_then_failed_and_stale_tokens_change_nothing(t: &TestStore) {
    let store = &t.store;
    let id = submit(store, 1).await[0];
    let ttl = Duration::from_millis(50);
    let mut tokens = Vec::new();
    for attempt in 1..=3 {
        let claim = store.claim("w", "h", None, ttl).await.unwrap().unwrap();
        assert_eq!((claim.run_id, claim.attempt), (id, attempt));
        tokens.push(claim.lease_token);
        reap_when_expired(store, id).await;
    }
    let run = store.run(id).await.unwrap().unwrap();
    assert_eq!(run.state, RunState::Failed);
    assert_eq!(run.lost_leases, 3);
    let sample = ProgressSample {
        sample: shearflow_protocol::Sample {
            t: 1.0,
            step: 1,
            wall_shear_stress: 0.0,
            n1: 0.0,
            max_divergence: 0.0,
            min_eig_b: 1.0,
        },
        ..Default::default()
    };
    for token in &tokens {
        assert!(matches!(
            store.heartbeat(id, token, ttl).await,
            Err(StoreError::StaleLease { .. })
        ));
        assert!(matches!(
            store.progress(id, token, &[sample]).await,
            Err(StoreError::StaleLease { .. })
        ));
        assert!(matches!(
            store.finish(id, token, Finish::Release).await,
            Err(StoreError::StaleLease { .. })
        ));
    }
    assert!(store.run(id).await.unwrap().unwrap().progress.is_none());
    assert!(matches!(
        store.heartbeat(999, "x", ttl).await,
        Err(StoreError::NotFound)
    ));
}

/// A worker's wait for storage (issue 19): recorded by a heartbeat that reports it (dated on
/// the server's clock, the error cut to its first 500 characters), left alone by the renewal
/// of a fenced write, cleared by a heartbeat without it and by a new lease.
async fn a_storage_wait_is_recorded_by_heartbeats_and_cleared(t: &TestStore) {
    let store = &t.store;
    let id = submit(store, 1).await[0];
    let ttl = Duration::from_secs(30);
    let claim = store.claim("w", "h", None, ttl).await.unwrap().unwrap();
    let token = claim.lease_token.as_str();
    assert!(store.run(id).await.unwrap().unwrap().storage.is_none());

    let report = StorageWait {
        pending_uploads: 2,
        last_error: format!("507 storage-full {}", "x".repeat(1000)),
        waiting_ms: 60_000,
    };
    let before = now_ms();
    store
        .worker_heartbeat(id, token, ttl, Some(&report))
        .await
        .unwrap();
    let after = now_ms();
    let wait = store.run(id).await.unwrap().unwrap().storage.unwrap();
    assert_eq!(wait.pending_uploads, 2);
    assert_eq!(wait.last_error.chars().count(), 500);
    assert!(wait.last_error.starts_with("507 storage-full x"));
    assert!(before <= wait.reported_ms && wait.reported_ms <= after);
    assert_eq!(wait.since_ms, wait.reported_ms - 60_000);

    // A fenced write's renewal (an upload, a completion) leaves it as it is.
    store.heartbeat(id, token, ttl).await.unwrap();
    assert_eq!(store.run(id).await.unwrap().unwrap().storage, Some(wait));

    // An absurd wait is dated at the epoch at the earliest, never a panic.
    let absurd = StorageWait {
        waiting_ms: u64::MAX,
        ..report.clone()
    };
    store
        .worker_heartbeat(id, token, ttl, Some(&absurd))
        .await
        .unwrap();
    let wait = store.run(id).await.unwrap().unwrap().storage.unwrap();
    assert_eq!(wait.since_ms, 0);

    store.worker_heartbeat(id, token, ttl, None).await.unwrap();
    assert!(store.run(id).await.unwrap().unwrap().storage.is_none());

    // Still waiting when the lease is lost: the next lease starts without it.
    let short = Duration::from_millis(50);
    store
        .worker_heartbeat(id, token, short, Some(&report))
        .await
        .unwrap();
    reap_when_expired(store, id).await;
    assert!(store.run(id).await.unwrap().unwrap().storage.is_some());
    store.claim("w2", "h", None, ttl).await.unwrap().unwrap();
    assert!(store.run(id).await.unwrap().unwrap().storage.is_none());
}

/// Many concurrent writes each get their own answer (new run, the same run again for a
/// repeated idempotency key, a refusal for a reused key with another body or a stale lease),
/// a refusal changes nothing, the event log of every run is numbered from 1 without gaps, and
/// everything acknowledged is in the database when it is opened again. In SQLite the writes
/// share transactions (group commit: fewer transactions than writes, none failed); in
/// PostgreSQL each is its own.
async fn concurrent_writes_keep_their_own_outcomes(t: &TestStore) {
    let store = &t.store;
    let keyed = |hash: &'static str| NewRun {
        owner: "u",
        name: None,
        case_json: "{}",
        case_hash: hash,
        request_hash: hash,
        idempotency_key: Some("k"),
        memory_bytes: None,
    };
    let (first, created) = store.submit(&keyed("a")).await.unwrap();
    assert!(created);
    let queued = submit(store, 1).await[0];
    let claim = store
        .claim("w", "h", None, Duration::from_secs(30))
        .await
        .unwrap()
        .unwrap();
    assert_eq!(claim.run_id, first.id, "the oldest queued run");
    let before = store.write_batches();
    let first_id = first.id;

    let mut tasks = Vec::new();
    for i in 0..150usize {
        let store = store.clone();
        tasks.push(tokio::spawn(async move {
            match i % 5 {
                // Same key, same body: the first run back.
                0 => {
                    let (row, created) = store.submit(&keyed("a")).await.unwrap();
                    (i, Ok((row.id, created)))
                }
                // Same key, other body: refused.
                1 => (i, store.submit(&keyed("b")).await.map(|(r, c)| (r.id, c))),
                // A stale lease token: refused, nothing written.
                2 => {
                    let sample = ProgressSample::default();
                    let r = store.progress(first_id, "not-the-token", &[sample]).await;
                    (i, r.map(|_| (first_id, false)))
                }
                // New runs.
                _ => {
                    let hash = format!("n{i}");
                    let new = NewRun {
                        owner: "u",
                        name: None,
                        case_json: "{}",
                        case_hash: &hash,
                        request_hash: &hash,
                        idempotency_key: None,
                        memory_bytes: None,
                    };
                    (i, store.submit(&new).await.map(|(r, c)| (r.id, c)))
                }
            }
        }));
    }
    let mut new_ids = Vec::new();
    for t in tasks {
        let (i, result) = t.await.unwrap();
        match i % 5 {
            0 => assert_eq!(result.unwrap(), (first.id, false)),
            1 => assert!(
                matches!(result, Err(StoreError::IdempotencyMismatch)),
                "{result:?}"
            ),
            2 => assert!(
                matches!(result, Err(StoreError::StaleLease { .. })),
                "{result:?}"
            ),
            _ => {
                let (id, created) = result.unwrap();
                assert!(created);
                new_ids.push(id);
            }
        }
    }
    let after = store.write_batches();
    if store.backend_name() == "sqlite" {
        assert_eq!(after.writes - before.writes, 150);
        assert!(
            after.batches - before.batches < 150,
            "150 concurrent writes in {} transactions",
            after.batches - before.batches
        );
        assert_eq!(after.failed, 0);
    }
    new_ids.sort();
    new_ids.dedup();
    assert_eq!(new_ids.len(), 60, "every new run has its own id");
    for id in &new_ids {
        let events = store.events_after(*id, 0, 10).await.unwrap();
        assert_eq!(
            events.iter().map(|e| e.seq).collect::<Vec<_>>(),
            [1],
            "one `queued` event"
        );
    }
    // The refused progress writes left the run as it was.
    assert!(
        store
            .run(first.id)
            .await
            .unwrap()
            .unwrap()
            .progress
            .is_none()
    );
    store.close().await;

    let reopened = t.reopen().await;
    for id in new_ids.iter().chain([&first.id, &queued]) {
        assert!(reopened.run(*id).await.unwrap().is_some(), "run {id}");
    }
    let all = reopened
        .list(&shearflow_server::store::RunFilter {
            limit: 100,
            ..Default::default()
        })
        .await
        .unwrap();
    assert_eq!(all.len(), 62);
    reopened.close().await;
}

/// Issue 19: a full disk is told apart from other failures. SQLite reports `SQLITE_FULL` when
/// the database cannot grow (here: `max_page_count` pinned at its size, as a full disk would);
/// the store answers [`StoreError::Full`] (the API's 507), stores nothing of the refused write,
/// keeps every earlier run, and writes again once the database may grow.
#[tokio::test]
async fn a_full_database_refuses_writes_as_full_and_keeps_what_it_had() {
    let (_dir, store) = store().await;
    let before = submit(&store, 3).await;
    let pages = store.pragma("page_count").await.unwrap();
    store
        .pragma(&format!("max_page_count = {pages}"))
        .await
        .unwrap();
    let big = "x".repeat(64 * 1024);
    let mut refused = None;
    for i in 0..64 {
        let hash = format!("full{i}");
        let new = NewRun {
            owner: "u",
            name: None,
            case_json: &big,
            case_hash: &hash,
            request_hash: &hash,
            idempotency_key: None,
            memory_bytes: None,
        };
        if let Err(e) = store.submit(&new).await {
            refused = Some(e);
            break;
        }
    }
    let e = refused.expect("the pinned database filled up");
    assert!(matches!(e, StoreError::Full(_)), "{e:?}");
    for id in &before {
        assert_eq!(
            store.run(*id).await.unwrap().unwrap().state,
            RunState::Queued
        );
    }
    // The failed batch replaced its connection, which has no page limit: like a disk with
    // space again, the next write is stored.
    let after = submit(&store, 1).await;
    assert!(after[0] > *before.last().unwrap());
}

/// Two stores on one database (two servers, or a server and the CLI) and six claimers on
/// each: every run is leased exactly once.
async fn two_stores_on_one_database_claim_each_run_once(t: &TestStore) {
    let other = t.reopen().await;
    let ids = submit(&t.store, 24).await;
    let all = drain(&[t.store.clone(), other.clone()], 12).await;
    assert_eq!(all, ids, "each run once");
    for id in &ids {
        let attempts = t.store.attempts(*id).await.unwrap();
        assert_eq!(attempts.len(), 1, "run {id}: one attempt");
    }
    other.close().await;
}

/// Fencing across stores: a lease granted through one store and reaped through the other is
/// stale on both, every worker write of its token is refused and changes nothing, and the
/// new lease (granted through the second) is honoured by the first.
async fn fencing_holds_across_stores_on_one_database(t: &TestStore) {
    let (a, b) = (&t.store, &t.reopen().await);
    let id = submit(a, 1).await[0];
    let short = Duration::from_millis(50);
    let old = a.claim("w1", "h", None, short).await.unwrap().unwrap();
    reap_when_expired(b, id).await;
    let new = b
        .claim("w2", "h", None, Duration::from_secs(30))
        .await
        .unwrap()
        .unwrap();
    assert_eq!((new.run_id, new.attempt), (id, 2));
    let log_before = a.events_after(id, 0, 1000).await.unwrap().len();
    for store in [a, b] {
        let token = old.lease_token.as_str();
        let ttl = Duration::from_secs(30);
        assert!(matches!(
            store.heartbeat(id, token, ttl).await,
            Err(StoreError::StaleLease { .. })
        ));
        assert!(matches!(
            store.progress(id, token, &[sample(1)]).await,
            Err(StoreError::StaleLease { .. })
        ));
        assert!(matches!(
            store.finish(id, token, Finish::Release).await,
            Err(StoreError::StaleLease { .. })
        ));
    }
    assert_eq!(
        a.events_after(id, 0, 1000).await.unwrap().len(),
        log_before,
        "the refused writes appended nothing"
    );
    let run = b.run(id).await.unwrap().unwrap();
    assert_eq!(run.state, RunState::Running);
    assert_eq!(run.lease_worker.as_deref(), Some("w2"));
    assert!(run.progress.is_none());
    // The live lease is the database's, not a server's: the first store accepts it.
    a.progress(id, &new.lease_token, &[sample(2)])
        .await
        .unwrap();
    let lease = a
        .finish(
            id,
            &new.lease_token,
            Finish::Terminal(RunState::Succeeded, RunOutcome::Completed),
        )
        .await
        .unwrap();
    assert_eq!(lease.state, RunState::Succeeded);
    assert_eq!(b.run(id).await.unwrap().unwrap().state, RunState::Succeeded);
    b.close().await;
}

/// Fenced writes under one live lease from two stores at once (a worker's progress posts
/// and uploads through two servers), while a reaper waits for the lease to expire: every
/// write is answered `Ok` or `StaleLease`, never another error; each acknowledged write is in
/// the log once and before the reaper's `lease_expired`, nothing of the lease after it, and
/// the log stays dense. In PostgreSQL this is the fence's `FOR UPDATE` (without it, two
/// writes read the same `MAX(seq)` and one fails on the duplicate key, and a write that read
/// the lease live just before the reaper ended it appends after the `lease_expired`).
async fn concurrent_fenced_writes_and_the_reaper_keep_the_fence(t: &TestStore) {
    let other = t.reopen().await;
    let id = submit(&t.store, 1).await[0];
    let claim = t
        .store
        .claim("w", "h", None, Duration::from_millis(300))
        .await
        .unwrap()
        .unwrap();
    let mut writers = Vec::new();
    for w in 0..8u64 {
        let store = if w % 2 == 0 {
            t.store.clone()
        } else {
            other.clone()
        };
        let token = claim.lease_token.clone();
        writers.push(tokio::spawn(async move {
            let started = std::time::Instant::now();
            let mut acked = Vec::new();
            // Each write's step names it: writer w's k-th is w·10⁶ + k.
            for k in 1.. {
                let step = w * 1_000_000 + k;
                match store.progress(id, &token, &[sample(step)]).await {
                    Ok(_) => acked.push(step),
                    Err(StoreError::StaleLease { .. }) => break,
                    Err(e) => panic!("writer {w}, write {k}: {e:?}"),
                }
                assert!(
                    started.elapsed() < Duration::from_secs(20),
                    "the lease never ended"
                );
            }
            acked
        }));
    }
    reap_when_expired(&other, id).await;
    let mut acked = Vec::new();
    for w in writers {
        acked.extend(w.await.unwrap());
    }
    assert!(!acked.is_empty(), "some writes were made under the lease");

    let log = t.store.events_after(id, 0, u32::MAX).await.unwrap();
    let seqs: Vec<i64> = log.iter().map(|e| e.seq).collect();
    assert_eq!(seqs, (1..=log.len() as i64).collect::<Vec<_>>(), "dense");
    let expired = log
        .iter()
        .position(|e| {
            matches!(&e.event, LogEvent::Run(RunEvent::State(s)) if s.reason == "lease_expired")
        })
        .expect("the reaper's state change");
    let steps = |events: &[shearflow_server::store::StoredEvent]| -> Vec<u64> {
        events
            .iter()
            .filter_map(|e| match &e.event {
                LogEvent::Run(RunEvent::Progress(s)) => Some(s.sample.step),
                _ => None,
            })
            .collect()
    };
    assert_eq!(
        steps(&log[expired..]),
        Vec::<u64>::new(),
        "progress after the lease_expired"
    );
    let mut stored = steps(&log[..expired]);
    stored.sort_unstable();
    acked.sort_unstable();
    assert_eq!(
        stored, acked,
        "each acknowledged write stored once, no other"
    );
    let run = t.store.run(id).await.unwrap().unwrap();
    assert_eq!((run.state, run.lost_leases), (RunState::Queued, 1));
    eprintln!(
        "{} fenced writes acknowledged before the lease expired ({})",
        acked.len(),
        t.store.backend_name()
    );
    other.close().await;
}

/// Two reapers at once (two servers) over the same expired leases: each lease is reaped once
/// (one lost lease, one `lease_expired` event per run), and the event logs stay dense.
async fn two_reapers_reap_a_lease_once(t: &TestStore) {
    let other = t.reopen().await;
    let ids = submit(&t.store, 8).await;
    for _ in &ids {
        t.store
            .claim("w", "h", None, Duration::from_millis(1))
            .await
            .unwrap()
            .unwrap();
    }
    tokio::time::sleep(Duration::from_millis(20)).await;
    let (ra, rb) = tokio::join!(t.store.reap(), other.reap());
    let (ra, rb) = (ra.unwrap(), rb.unwrap());
    let mut reaped: Vec<i64> = ra.runs.iter().chain(&rb.runs).copied().collect();
    reaped.sort();
    assert_eq!(reaped, ids, "each lease reaped once: {ra:?} {rb:?}");
    for id in &ids {
        let run = t.store.run(*id).await.unwrap().unwrap();
        assert_eq!((run.state, run.lost_leases), (RunState::Queued, 1));
        let seqs: Vec<i64> = t
            .store
            .events_after(*id, 0, 100)
            .await
            .unwrap()
            .iter()
            .map(|e| e.seq)
            .collect();
        assert_eq!(seqs, [1, 2, 3], "submitted, leased, lease_expired");
    }
    other.close().await;
}

/// Checkpoints are kept newest (highest step) first, only the newest few; artifacts are listed
/// by name, bytewise; a blob another record still names is not reported unreferenced.
async fn checkpoints_are_kept_newest_first_and_artifacts_listed_by_name(t: &TestStore) {
    use shearflow_protocol::ArtifactKind;
    use shearflow_server::store::ArtifactRow;
    let store = &t.store;
    let id = submit(store, 1).await[0];
    let claim = store
        .claim("w", "h", None, Duration::from_secs(30))
        .await
        .unwrap()
        .unwrap();
    let token = claim.lease_token.as_str();
    let artifact = |name: &str, kind: ArtifactKind, step: Option<u64>| ArtifactRow {
        name: name.into(),
        kind,
        step,
        t: step.map(|s| s as f64 * 0.5),
        attempt: 1,
        bytes: 3,
        blake3: format!("b3-{name}"),
        stored_as: format!("blobs/{name}"),
    };
    let mut unreferenced = Vec::new();
    for step in [10u64, 30, 20, 40] {
        let a = artifact(
            &format!("ckpt-{step:012}.sfck"),
            ArtifactKind::Checkpoint,
            Some(step),
        );
        unreferenced.extend(
            store
                .register_artifact(id, token, &a, 2, None)
                .await
                .unwrap()
                .unreferenced,
        );
    }
    let kept: Vec<u64> = store
        .checkpoints(id)
        .await
        .unwrap()
        .iter()
        .map(|c| c.step)
        .collect();
    assert_eq!(kept, [40, 30]);
    assert_eq!(
        unreferenced,
        [
            "blobs/ckpt-000000000010.sfck",
            "blobs/ckpt-000000000020.sfck"
        ]
    );
    for name in ["series.csv", "Zeta.csv", "provenance.json", "_x"] {
        store
            .register_artifact(
                id,
                token,
                &artifact(name, ArtifactKind::Output, None),
                2,
                None,
            )
            .await
            .unwrap();
    }
    let names: Vec<String> = store
        .artifacts(id)
        .await
        .unwrap()
        .into_iter()
        .map(|a| a.name)
        .collect();
    assert_eq!(
        names,
        [
            "Zeta.csv",
            "_x",
            "ckpt-000000000030.sfck",
            "ckpt-000000000040.sfck",
            "provenance.json",
            "series.csv"
        ],
        "bytewise order"
    );
    assert!(store.blob_referenced("blobs/series.csv").await.unwrap());
    assert!(
        !store
            .blob_referenced("blobs/ckpt-000000000010.sfck")
            .await
            .unwrap()
    );
}

async fn an_extension_inherits_the_checkpoints_before_the_end_and_names_its_run(t: &TestStore) {
    use shearflow_protocol::ArtifactKind;
    use shearflow_server::store::ArtifactRow;
    let store = &t.store;
    let parent = submit(store, 1).await[0];
    let extension = |key: Option<&'static str>| NewRun {
        owner: "u",
        name: Some("longer"),
        case_json: "{}",
        case_hash: "longer-case",
        request_hash: "extend-request",
        idempotency_key: key,
        memory_bytes: None,
    };
    // queued, then running: not extendable
    let refused = |r: Result<_, StoreError>| {
        matches!(
            r,
            Err(StoreError::Conflict {
                kind: "not-extendable",
                ..
            })
        )
    };
    assert!(refused(
        store.extend(parent, "h0", 40, &extension(None)).await
    ));
    let token = store
        .claim("w", "h", None, Duration::from_secs(30))
        .await
        .unwrap()
        .unwrap()
        .lease_token;
    assert!(refused(
        store.extend(parent, "h0", 40, &extension(None)).await
    ));
    for step in [20u64, 30, 40] {
        let name = format!("ckpt-{step:012}.sfck");
        let a = ArtifactRow {
            name: name.clone(),
            kind: ArtifactKind::Checkpoint,
            step: Some(step),
            t: Some(step as f64 * 0.5),
            attempt: 1,
            bytes: 3,
            blake3: format!("b3-{name}"),
            stored_as: format!("blobs/{name}"),
        };
        store
            .register_artifact(parent, &token, &a, 3, None)
            .await
            .unwrap();
    }
    store
        .finish(
            parent,
            &token,
            Finish::Terminal(RunState::Succeeded, RunOutcome::Completed),
        )
        .await
        .unwrap();
    // no checkpoint before step 20: nothing to continue from
    assert!(matches!(
        store.extend(parent, "h0", 20, &extension(None)).await,
        Err(StoreError::Conflict {
            kind: "no-checkpoint",
            ..
        })
    ));
    let (child, created) = store
        .extend(parent, "h0", 40, &extension(Some("k")))
        .await
        .unwrap();
    assert!(created);
    assert_eq!(child.state, RunState::Queued);
    assert_eq!(child.extends, Some(parent));
    assert_eq!(child.case_hash, "longer-case");
    // the same key and request: the same run, nothing more stored
    let (again, created) = store
        .extend(parent, "h0", 40, &extension(Some("k")))
        .await
        .unwrap();
    assert_eq!((again.id, created), (child.id, false));
    // the checkpoints before step 40, the same blobs, newest first
    let inherited: Vec<(u64, String)> = store
        .checkpoints(child.id)
        .await
        .unwrap()
        .into_iter()
        .map(|c| (c.step, c.blake3))
        .collect();
    assert_eq!(
        inherited,
        [
            (30, "b3-ckpt-000000000030.sfck".to_string()),
            (20, "b3-ckpt-000000000020.sfck".to_string())
        ]
    );
    assert_eq!(store.checkpoints(parent).await.unwrap().len(), 3);
    // its grant carries the parent's case hash; the parent's is unchanged
    let claim = store
        .claim("w", "h", None, Duration::from_secs(30))
        .await
        .unwrap()
        .unwrap();
    assert_eq!(claim.run_id, child.id);
    assert_eq!(claim.continues.as_deref(), Some("h0"));
    assert_eq!(claim.checkpoints.len(), 2);
    assert_eq!(store.run(parent).await.unwrap().unwrap().extends, None);
}

/// A URL names the backend; anything else is refused by name, with no password shown.
#[tokio::test]
async fn a_database_url_names_its_backend() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("u.db");
    let store = Store::open_url(&format!("sqlite://{}", path.display()))
        .await
        .unwrap();
    assert_eq!(store.backend_name(), "sqlite");
    assert_eq!(store.pragma("journal_mode").await.unwrap(), "wal");
    store.close().await;
    let e = Store::open_url("mysql://me:hunter2@db/x")
        .await
        .unwrap_err();
    assert!(matches!(e, StoreError::Unsupported(_)), "{e:?}");
    assert!(!e.to_string().contains("hunter2"), "{e}");
}

/// Tokens by their hash: found while active, listed oldest first, revoked one by one or all of
/// a principal's role at once; a revoked token speaks for nobody.
async fn tokens_are_found_by_hash_listed_and_revoked(t: &TestStore) {
    let store = &t.store;
    assert!(!store.any_active_token().await.unwrap());
    store
        .insert_token("alice", Role::User, "hash-a")
        .await
        .unwrap();
    store
        .insert_token("bob", Role::Worker, "hash-b1")
        .await
        .unwrap();
    store
        .insert_token("bob", Role::Worker, "hash-b2")
        .await
        .unwrap();
    store
        .insert_token("bob", Role::Admin, "hash-b3")
        .await
        .unwrap();
    assert!(store.any_active_token().await.unwrap());
    let alice = Principal {
        name: "alice".into(),
        role: Role::User,
    };
    assert_eq!(store.principal_for("hash-a").await.unwrap(), Some(alice));
    assert_eq!(store.principal_for("hash-none").await.unwrap(), None);

    let tokens = store.tokens().await.unwrap();
    let listed: Vec<_> = tokens
        .iter()
        .map(|t| (t.principal.as_str(), t.role, t.revoked_at.is_some()))
        .collect();
    assert_eq!(
        listed,
        [
            ("alice", Role::User, false),
            ("bob", Role::Worker, false),
            ("bob", Role::Worker, false),
            ("bob", Role::Admin, false),
        ]
    );
    assert!(tokens.windows(2).all(|w| w[0].id < w[1].id), "oldest first");

    assert!(store.revoke_token(tokens[0].id).await.unwrap());
    assert!(
        !store.revoke_token(tokens[0].id).await.unwrap(),
        "revoked already"
    );
    assert!(matches!(
        store.revoke_token(tokens[3].id + 1000).await,
        Err(StoreError::NotFound)
    ));
    assert_eq!(store.principal_for("hash-a").await.unwrap(), None);
    assert!(store.tokens().await.unwrap()[0].revoked_at.is_some());

    // Both of bob's worker tokens, not his admin token.
    assert_eq!(store.revoke_tokens("bob", Role::Worker).await.unwrap(), 2);
    assert_eq!(store.principal_for("hash-b1").await.unwrap(), None);
    assert_eq!(store.principal_for("hash-b2").await.unwrap(), None);
    assert_eq!(
        store
            .principal_for("hash-b3")
            .await
            .unwrap()
            .map(|p| p.role),
        Some(Role::Admin)
    );
    assert!(store.any_active_token().await.unwrap());
    assert_eq!(store.revoke_tokens("bob", Role::Admin).await.unwrap(), 1);
    assert!(!store.any_active_token().await.unwrap());
}

fn new_sweep(owner: &str, key: Option<&str>, request_hash: &str, members: usize) -> NewSweep {
    NewSweep {
        owner: owner.into(),
        name: Some("de-scan".into()),
        request_json: "{}".into(),
        request_hash: request_hash.into(),
        parameters_json: r#"["/fluid/deborah"]"#.into(),
        window_json: r#"{"last_fraction":0.5}"#.into(),
        idempotency_key: key.map(Into::into),
        members: (0..members)
            .map(|i| NewMember {
                name: Some(format!("de-scan-{i}")),
                case_json: "{}".into(),
                case_hash: format!("{request_hash}-case{i}"),
                request_hash: format!("{request_hash}-member{i}"),
                memory_bytes: 1 << 20,
                params_json: format!(r#"{{"/fluid/deborah":{i}}}"#),
            })
            .collect(),
    }
}

/// A sweep and its members are stored in one transaction; the same idempotency key gives the
/// same sweep back without new members (another request under it is refused); its members
/// are ordinary runs, by index, cancelled and put back in the queue together.
async fn a_sweep_is_stored_whole_once_per_key_then_cancelled_and_resumed_whole(t: &TestStore) {
    let store = &t.store;
    let (sweep, created) = store
        .submit_sweep(new_sweep("u", Some("k1"), "req1", 3))
        .await
        .unwrap();
    assert!(created);
    assert_eq!(sweep.member_count, 3);
    assert_eq!(sweep.parameters, ["/fluid/deborah"]);
    assert_eq!(
        sweep.window,
        SweepWindow {
            t_from: None,
            last_fraction: Some(0.5)
        }
    );
    let (again, created) = store
        .submit_sweep(new_sweep("u", Some("k1"), "req1", 3))
        .await
        .unwrap();
    assert!(!created);
    assert_eq!(again, sweep);
    assert!(matches!(
        store
            .submit_sweep(new_sweep("u", Some("k1"), "req2", 3))
            .await,
        Err(StoreError::IdempotencyMismatch)
    ));
    // The same key of another owner is another sweep.
    let (other, created) = store
        .submit_sweep(new_sweep("v", Some("k1"), "req1", 1))
        .await
        .unwrap();
    assert!(created && other.id != sweep.id);

    let members = store.sweep_members(sweep.id).await.unwrap();
    assert_eq!(
        members.iter().map(|m| m.index).collect::<Vec<_>>(),
        [0, 1, 2]
    );
    for m in &members {
        let s = m.run.sweep.as_ref().expect("a member names its sweep");
        assert_eq!((s.id, s.index), (sweep.id, m.index));
        assert_eq!(s.params["/fluid/deborah"], m.index);
        assert_eq!(m.run.state, RunState::Queued);
        assert_eq!(m.run.owner, "u");
    }
    assert_eq!(
        store.sweep_counts(sweep.id).await.unwrap(),
        [(RunState::Queued, 3)]
    );
    let mine: Vec<_> = store.sweeps(Some("u"), None, 10).await.unwrap();
    assert_eq!(mine, std::slice::from_ref(&sweep));
    let all: Vec<_> = store.sweeps(None, None, 10).await.unwrap();
    assert_eq!(
        all.iter().map(|s| s.id).collect::<Vec<_>>(),
        [other.id, sweep.id]
    );
    assert_eq!(
        store.sweeps(None, Some(other.id), 10).await.unwrap(),
        std::slice::from_ref(&sweep)
    );

    // One member running: the cancel asks its worker to stop, the queued ones end at once.
    let claim = store
        .claim("w", "h", None, Duration::from_secs(30))
        .await
        .unwrap()
        .expect("a member is claimed");
    assert_eq!(claim.run_id, members[0].run.id);
    let ids: Vec<i64> = members.iter().map(|m| m.run.id).collect();
    assert_eq!(store.cancel_sweep(sweep.id).await.unwrap(), ids);
    let counts = store.sweep_counts(sweep.id).await.unwrap();
    assert!(
        counts.contains(&(RunState::Cancelled, 2)) && counts.contains(&(RunState::Running, 1)),
        "{counts:?}"
    );
    assert!(
        store.sweep_members(sweep.id).await.unwrap()[0]
            .run
            .cancel_requested
    );
    assert_eq!(
        store.cancel_sweep(sweep.id).await.unwrap(),
        Vec::<i64>::new()
    );
    // Nothing failed; the cancelled members go back to the queue, from t = 0 (no checkpoint).
    assert_eq!(
        store
            .requeue_sweep(sweep.id, SweepRequeue::RetryFailed)
            .await
            .unwrap(),
        Vec::<i64>::new()
    );
    assert_eq!(
        store
            .requeue_sweep(sweep.id, SweepRequeue::Resume)
            .await
            .unwrap(),
        ids[1..]
    );
    let counts = store.sweep_counts(sweep.id).await.unwrap();
    assert!(counts.contains(&(RunState::Queued, 2)), "{counts:?}");
    assert_eq!(store.sweep(sweep.id).await.unwrap(), Some(sweep));
    assert_eq!(store.sweep(other.id + 1000).await.unwrap(), None);
}

fn capacity(cores: u32, gib: u64, calibrated: bool) -> WorkerCapacity {
    WorkerCapacity {
        cores,
        memory_bytes: gib << 30,
        calibration: calibrated.then(|| support::calibration(cores)),
    }
}

/// The worker registry: a worker is live while seen within the window or while its long poll
/// is open; its capacity (with the calibration it announced) is stored as sent and replaced by
/// a later request or an update; a live lease shows as its run.
async fn workers_are_live_while_seen_or_polling_with_their_capacity_and_lease(t: &TestStore) {
    let store = &t.store;
    let short = Duration::from_millis(100);
    let long = Duration::from_secs(600);
    store
        .register_worker(WorkerSeen {
            id: "w1".into(),
            host: "h1".into(),
            capacity: Some(capacity(2, 4, true)),
            info: None,
            polling_until: now_ms() + 60_000,
        })
        .await
        .unwrap();
    store
        .register_worker(WorkerSeen {
            id: "w2".into(),
            host: "h2".into(),
            capacity: None,
            info: None,
            polling_until: 0,
        })
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(300)).await;

    // w1 polls, w2 was seen longer ago than the short window.
    let rows = store.workers(short, 10).await.unwrap();
    let live: Vec<_> = rows.iter().map(|w| (w.id.as_str(), w.live)).collect();
    assert_eq!(live, [("w1", true), ("w2", false)]);
    assert_eq!(rows[0].capacity, Some(capacity(2, 4, true)), "round trip");
    assert_eq!(rows[1].capacity, None);
    assert_eq!(
        store.worker_counts(short).await.unwrap(),
        WorkerCounts { live: 1, total: 2 }
    );
    assert_eq!(
        store.worker_counts(long).await.unwrap(),
        WorkerCounts { live: 2, total: 2 }
    );
    let caps = store.live_capacities(long).await.unwrap();
    let caps: Vec<_> = caps
        .iter()
        .map(|c| (c.id.as_str(), c.memory_bytes))
        .collect();
    assert_eq!(caps, [("w1", Some(4 << 30)), ("w2", None)]);
    assert_eq!(store.workers(long, 1).await.unwrap().len(), 1, "the limit");

    // An update replaces w2's capacity and counts as seen; a new request replaces w1's.
    store
        .update_capacity("w2", capacity(1, 1, false))
        .await
        .unwrap();
    let first_seen = rows[0].first_seen;
    store
        .register_worker(WorkerSeen {
            id: "w1".into(),
            host: "h1b".into(),
            capacity: Some(capacity(2, 3, false)),
            info: None,
            polling_until: 0,
        })
        .await
        .unwrap();
    let caps = store.live_capacities(short).await.unwrap();
    let caps: Vec<_> = caps
        .iter()
        .map(|c| (c.id.as_str(), c.memory_bytes))
        .collect();
    assert_eq!(caps, [("w1", Some(3 << 30)), ("w2", Some(1 << 30))]);
    let w1 = store
        .workers(long, 10)
        .await
        .unwrap()
        .into_iter()
        .find(|w| w.id == "w1")
        .unwrap();
    assert_eq!((w1.host.as_str(), w1.first_seen), ("h1b", first_seen));
    assert_eq!(w1.capacity, Some(capacity(2, 3, false)));
    assert_eq!(w1.run_id, None);

    // A live lease is shown as the worker's run.
    let id = submit(store, 1).await[0];
    let claim = store
        .claim("w1", "h1b", None, Duration::from_secs(30))
        .await
        .unwrap()
        .unwrap();
    assert_eq!(claim.run_id, id);
    let rows = store.workers(long, 10).await.unwrap();
    let runs: Vec<_> = rows.iter().map(|w| (w.id.as_str(), w.run_id)).collect();
    assert!(
        runs.contains(&("w1", Some(id))) && runs.contains(&("w2", None)),
        "{runs:?}"
    );
}
