//! The job queue shared by many workers (issue 16): claims, leases and their expiry, the
//! fence on every write of a job, cancellation, constants offered once per job, and the
//! per-robot scheduled run. Each test runs on SQLite and on PostgreSQL (the server `make
//! test` starts; `FIELDCAL_TEST_PG_URL`), whose claim takes another path (`FOR UPDATE SKIP
//! LOCKED`).

use std::time::Duration;

use fieldcal_analysis::domain::Constant;

use super::store::{is_lease_lost, RecordingRow, Store};

const LONG: Duration = Duration::from_secs(60);

/// A fresh database of each backend, dropped (PostgreSQL) when the guard goes.
struct Backends {
    _dir: tempfile::TempDir,
    stores: Vec<Store>,
    pg: Option<(String, String)>,
}

async fn backends() -> Backends {
    let dir = tempfile::tempdir().unwrap();
    let mut stores = vec![Store::open(None, dir.path()).await.unwrap()];
    let admin = std::env::var("FIELDCAL_TEST_PG_URL").expect(
        "FIELDCAL_TEST_PG_URL is not set: `make test` (and .ci/run) start a local PostgreSQL server and set it",
    );
    let name = format!(
        "fieldcal_lease_{}_{}",
        std::process::id(),
        super::jobs::random_id()
    );
    sqlx::any::install_default_drivers();
    let pool = sqlx::AnyPool::connect(&admin).await.unwrap();
    sqlx::query(&format!("CREATE DATABASE {name}"))
        .execute(&pool)
        .await
        .unwrap();
    pool.close().await;
    let url = format!("{}/{name}", &admin[..admin.rfind('/').unwrap()]);
    stores.push(Store::open(Some(&url), dir.path()).await.unwrap());
    Backends {
        _dir: dir,
        stores,
        pg: Some((admin, name)),
    }
}

impl Backends {
    async fn drop_pg(self) {
        for s in &self.stores {
            s.pool.close().await;
        }
        if let Some((admin, name)) = &self.pg {
            let pool = sqlx::AnyPool::connect(admin).await.unwrap();
            let _ = sqlx::query(&format!("DROP DATABASE IF EXISTS {name} WITH (FORCE)"))
                .execute(&pool)
                .await;
        }
    }
}

fn rt() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap()
}

fn constant(value: f64) -> Constant {
    Constant {
        name: "toy.bias.offset_m".into(),
        value,
        ci95: [value - 0.01, value + 0.01],
        unit: "m".into(),
        valid_for: serde_json::json!({}),
        status: "finding".into(),
        evidence: String::new(),
    }
}

#[test]
fn a_job_is_held_by_one_worker_until_its_lease_runs_out_and_the_old_holder_can_write_nothing() {
    rt().block_on(async {
        let b = backends().await;
        for store in &b.stores {
            let be = store.backend;
            store
                .create_job("job-a", &serde_json::json!({ "all": true }))
                .await
                .unwrap();
            let short = Duration::from_secs(1);
            let a = store
                .claim_job("h:1:a", short)
                .await
                .unwrap()
                .expect("queued");
            assert_eq!((a.job.as_str(), a.attempt), ("job-a", 1), "{be}");
            assert!(
                store.claim_job("h:2:b", LONG).await.unwrap().is_none(),
                "{be}: a held job was claimed twice"
            );
            assert!(store.renew(&a).await.unwrap(), "{be}");
            // The holder writes while it holds the job.
            assert_eq!(
                store
                    .offer_constant(&a, ("toy", "r1"), &constant(1.0), &serde_json::json!({}))
                    .await
                    .unwrap(),
                Some(1),
                "{be}"
            );
            tokio::time::sleep(short + Duration::from_millis(100)).await;
            let b2 = store
                .claim_job("h:2:b", LONG)
                .await
                .unwrap()
                .expect("the lease ran out");
            assert_eq!((b2.job.as_str(), b2.attempt), ("job-a", 2), "{be}");
            // The old holder is fenced off: no renewal, no write, no end.
            assert!(!store.renew(&a).await.unwrap(), "{be}");
            let e = store
                .offer_constant(&a, ("toy", "r1"), &constant(5.0), &serde_json::json!({}))
                .await
                .unwrap_err();
            assert!(is_lease_lost(&e), "{be}: {e:#}");
            let e = store
                .insert_analysis(
                    &a,
                    "r1",
                    "toy",
                    &serde_json::json!({}),
                    &serde_json::json!({}),
                )
                .await
                .unwrap_err();
            assert!(is_lease_lost(&e), "{be}: {e:#}");
            let e = store
                .finish_job(&a, "done", &serde_json::json!({}), None)
                .await
                .unwrap_err();
            assert!(is_lease_lost(&e), "{be}: {e:#}");
            // The new holder re-offers the constant the first attempt offered: that offer
            // stands (once per job), even with another value.
            assert_eq!(
                store
                    .offer_constant(&b2, ("toy", "r1"), &constant(9.0), &serde_json::json!({}))
                    .await
                    .unwrap(),
                Some(1),
                "{be}"
            );
            let history = store
                .constant_history("r1", "toy.bias.offset_m")
                .await
                .unwrap();
            assert_eq!(history.len(), 1, "{be}: {history:?}");
            assert_eq!(history[0].value, 1.0, "{be}");
            store
                .finish_job(&b2, "done", &serde_json::json!({}), None)
                .await
                .unwrap();
            let j = store.job("job-a").await.unwrap().unwrap();
            assert_eq!(
                (j.status.as_str(), j.attempts, j.worker.as_deref()),
                ("done", 2, Some("h:2:b")),
                "{be}"
            );
            // A later job of the same constant moves it (outside the interval): version 2.
            store
                .create_job("job-b", &serde_json::json!({ "all": true }))
                .await
                .unwrap();
            let c = store.claim_job("h:1:c", LONG).await.unwrap().unwrap();
            assert_eq!(
                store
                    .offer_constant(&c, ("toy", "r1"), &constant(2.0), &serde_json::json!({}))
                    .await
                    .unwrap(),
                Some(2),
                "{be}"
            );
            // Another group of that job offers the same constant (a sensor constant two
            // domains estimate): it is its own offer, and once too.
            for _ in 0..2 {
                assert_eq!(
                    store
                        .offer_constant(&c, ("other", "r1"), &constant(3.0), &serde_json::json!({}))
                        .await
                        .unwrap(),
                    Some(3),
                    "{be}"
                );
            }
        }
        b.drop_pg().await;
    });
}

#[test]
fn a_cancelled_job_is_not_claimed_and_its_worker_writes_nothing_more() {
    rt().block_on(async {
        let b = backends().await;
        for store in &b.stores {
            let be = store.backend;
            for id in ["job-1", "job-2", "job-3"] {
                store
                    .create_job(id, &serde_json::json!({ "all": true }))
                    .await
                    .unwrap();
            }
            let (j, changed) = store.cancel_job("job-1").await.unwrap().unwrap();
            assert!(changed && j.status == "cancelled", "{be}: {j:?}");
            let running = store.claim_job("h:1:a", LONG).await.unwrap().unwrap();
            assert_eq!(running.job, "job-2", "{be}: the cancelled job was claimed");
            let (j, changed) = store.cancel_job("job-2").await.unwrap().unwrap();
            assert!(changed && j.status == "cancelled", "{be}: {j:?}");
            assert!(!store.renew(&running).await.unwrap(), "{be}");
            store
                .job_progress(&running, 0.5, "still going")
                .await
                .unwrap();
            assert_eq!(
                store.job("job-2").await.unwrap().unwrap().stage,
                "cancelled",
                "{be}: a cancelled job's progress was overwritten"
            );
            let e = store
                .finish_job(&running, "done", &serde_json::json!({}), None)
                .await
                .unwrap_err();
            assert!(is_lease_lost(&e), "{be}");
            assert_eq!(
                store.job("job-2").await.unwrap().unwrap().status,
                "cancelled",
                "{be}"
            );
            // An ended job is not cancelled again; an unknown one is not there.
            let (j, changed) = store.cancel_job("job-1").await.unwrap().unwrap();
            assert!(!changed && j.status == "cancelled", "{be}");
            assert!(
                store.cancel_job("job-none").await.unwrap().is_none(),
                "{be}"
            );
            let next = store.claim_job("h:1:a", LONG).await.unwrap().unwrap();
            assert_eq!(next.job, "job-3", "{be}");
            assert!(
                store.claim_job("h:1:a", LONG).await.unwrap().is_none(),
                "{be}"
            );
        }
        b.drop_pg().await;
    });
}

#[test]
fn jobs_of_a_stopped_worker_of_this_machine_are_given_back_at_once_and_others_keep_their_lease() {
    rt().block_on(async {
        let b = backends().await;
        for store in &b.stores {
            let be = store.backend;
            let me = super::store::worker_name();
            let host = me.split(':').next().unwrap().to_string();
            // No process has pid 4194304 (above the kernel's largest pid).
            let dead_here = format!("{host}:4194304:dead");
            let alive_here = format!("{host}:{}:alive", std::process::id());
            let elsewhere = "another-machine:1:x".to_string();
            let mut leases = Vec::new();
            for (id, w) in [
                ("j-dead", &dead_here),
                ("j-alive", &alive_here),
                ("j-far", &elsewhere),
            ] {
                store
                    .create_job(id, &serde_json::json!({ "all": true }))
                    .await
                    .unwrap();
                let l = store.claim_job(w, LONG).await.unwrap().unwrap();
                assert_eq!(l.job, id, "{be}");
                leases.push(l);
            }
            assert_eq!(store.release_dead_local(&me).await.unwrap(), 1, "{be}");
            let l = store
                .claim_job(&me, LONG)
                .await
                .unwrap()
                .expect("given back");
            assert_eq!((l.job.as_str(), l.attempt), ("j-dead", 2), "{be}");
            assert!(store.claim_job(&me, LONG).await.unwrap().is_none(), "{be}");
            // A worker that stops gives its job back itself.
            assert_eq!(store.give_back(&elsewhere).await.unwrap(), 1, "{be}");
            assert!(
                !store.renew(&leases[2]).await.unwrap(),
                "{be}: a job given back was renewed by its old worker"
            );
            let l = store
                .claim_job(&me, LONG)
                .await
                .unwrap()
                .expect("given back");
            // Given back is not an attempt used up.
            assert_eq!((l.job.as_str(), l.attempt), ("j-far", 1), "{be}");
        }
        b.drop_pg().await;
    });
}

fn recording(id: &str, robot: &str, at: &str) -> RecordingRow {
    recording_of(id, robot, "odometry_runs", at)
}

fn recording_of(id: &str, robot: &str, kind: &str, at: &str) -> RecordingRow {
    RecordingRow {
        id: id.into(),
        robot: robot.into(),
        kind: kind.into(),
        trial_id: id.into(),
        start_ns: None,
        end_ns: None,
        size_bytes: 1,
        status: "valid".into(),
        path: format!("recordings/{id}.mcap"),
        uploaded_at: at.into(),
    }
}

#[test]
fn the_schedule_enqueues_one_job_per_group_with_new_recordings_once_however_many_processes_run_it()
{
    use chrono::TimeZone;
    rt().block_on(async {
        let b = backends().await;
        for store in &b.stores {
            let be = store.backend;
            let none = serde_json::json!({});
            for (id, robot, kind) in [
                ("a1", "alpha", "odometry_runs"),
                ("a2", "alpha", "laser_box"),
                ("b1", "beta", "odometry_runs"),
                ("c1", "gamma", "odometry_runs"),
            ] {
                let t = super::store::now();
                assert!(store
                    .insert_recording(&recording_of(id, robot, kind, &t), &none)
                    .await
                    .unwrap());
            }
            let night1 = chrono::Utc.with_ymd_and_hms(2026, 12, 18, 2, 0, 0).unwrap();
            let mut ids = super::enqueue_scheduled(store, night1).await.unwrap();
            ids.sort();
            // One job per group: alpha's two kinds are two jobs, for two workers at once.
            assert_eq!(
                ids,
                [
                    "nightly-20261218T020000Z-alpha-laser_box",
                    "nightly-20261218T020000Z-alpha-odometry_runs",
                    "nightly-20261218T020000Z-beta-odometry_runs",
                    "nightly-20261218T020000Z-gamma-odometry_runs"
                ],
                "{be}"
            );
            let j = store
                .job("nightly-20261218T020000Z-alpha-laser_box")
                .await
                .unwrap()
                .unwrap();
            assert_eq!(
                (j.request["robot"].as_str(), j.request["kind"].as_str()),
                (Some("alpha"), Some("laser_box")),
                "{be}"
            );
            // A second API process with the same schedule enqueues nothing more.
            assert!(
                super::enqueue_scheduled(store, night1)
                    .await
                    .unwrap()
                    .is_empty(),
                "{be}"
            );
            // The jobs run (a job's result names the engine that ran it).
            let ran = serde_json::json!({ "engine_version": env!("CARGO_PKG_VERSION") });
            while let Some(l) = store.claim_job("h:1:a", LONG).await.unwrap() {
                store.finish_job(&l, "done", &ran, None).await.unwrap();
            }
            // Next night: only the groups with a new recording (alpha's laser, not its odometry).
            tokio::time::sleep(Duration::from_millis(5)).await;
            let t = super::store::now();
            assert!(store
                .insert_recording(&recording("b2", "beta", &t), &none)
                .await
                .unwrap());
            assert!(store
                .insert_recording(&recording_of("a3", "alpha", "laser_box", &t), &none)
                .await
                .unwrap());
            let night2 = chrono::Utc.with_ymd_and_hms(2026, 12, 19, 2, 0, 0).unwrap();
            let mut ids = super::enqueue_scheduled(store, night2).await.unwrap();
            ids.sort();
            assert_eq!(
                ids,
                [
                    "nightly-20261219T020000Z-alpha-laser_box",
                    "nightly-20261219T020000Z-beta-odometry_runs"
                ],
                "{be}"
            );
            let j = store
                .job("nightly-20261219T020000Z-beta-odometry_runs")
                .await
                .unwrap()
                .unwrap();
            assert_eq!(j.request["robot"], "beta", "{be}");
            // While that job waits, a newer recording of beta gets it no second job.
            tokio::time::sleep(Duration::from_millis(5)).await;
            let t = super::store::now();
            assert!(store
                .insert_recording(&recording("b3", "beta", &t), &none)
                .await
                .unwrap());
            // Nor does a group whose robot has a job of all its groups queued.
            assert!(store
                .insert_recording(&recording("c2", "gamma", &t), &none)
                .await
                .unwrap());
            store
                .create_job("manual-gamma", &serde_json::json!({ "robot": "gamma" }))
                .await
                .unwrap();
            let night3 = chrono::Utc.with_ymd_and_hms(2026, 12, 20, 2, 0, 0).unwrap();
            assert!(
                super::enqueue_scheduled(store, night3)
                    .await
                    .unwrap()
                    .is_empty(),
                "{be}: a group with a queued job got another"
            );
        }
        b.drop_pg().await;
    });
}

/// PostgreSQL: a worker paused inside one of its job's write transactions (the fence locks
/// the job's row) does not keep the job from the others once its lease has run out: the
/// server ends the idle transaction (`Store::open`), the row lock goes with it, and
/// `FOR UPDATE SKIP LOCKED` sees the job again. The paused worker's transaction is lost.
#[test]
fn a_worker_paused_inside_a_write_transaction_loses_its_job_when_its_lease_runs_out() {
    rt().block_on(async {
        let b = backends().await;
        let store = b.stores.iter().find(|s| s.backend == "postgres").unwrap();
        store
            .create_job("job-1", &serde_json::json!({ "all": true }))
            .await
            .unwrap();
        let paused = store
            .claim_job("h:1:paused", Duration::from_secs(1))
            .await
            .unwrap()
            .unwrap();
        // The fence's statement, then nothing: the worker stops here.
        let mut tx = store.pool.begin().await.unwrap();
        sqlx::query("UPDATE jobs SET updated_at = updated_at WHERE id = $1 AND worker = $2")
            .bind(&paused.job)
            .bind(&paused.worker)
            .execute(&mut *tx)
            .await
            .unwrap();
        let t = std::time::Instant::now();
        let taken = loop {
            if let Some(l) = store.claim_job("h:2:other", LONG).await.unwrap() {
                break l;
            }
            assert!(
                t.elapsed() < Duration::from_secs(20),
                "the job stayed locked by the paused worker's transaction"
            );
            tokio::time::sleep(Duration::from_millis(100)).await;
        };
        assert_eq!((taken.job.as_str(), taken.attempt), ("job-1", 2));
        assert!(
            tx.commit().await.is_err(),
            "the paused worker's transaction outlived the takeover"
        );
        assert!(!store.renew(&paused).await.unwrap());
        assert!(store.renew(&taken).await.unwrap());
        b.drop_pg().await;
    });
}

/// A parent's children as `fan_out` takes them: one per group.
fn children_of(parent: &str, kinds: &[&str]) -> Vec<(String, serde_json::Value)> {
    kinds
        .iter()
        .enumerate()
        .map(|(i, kind)| {
            (
                format!("{parent}-g{}", i + 1),
                serde_json::json!({ "recordings": [format!("rec-{kind}")], "group": { "robot": "r1", "kind": kind }, "covers_group": true, "parent": parent }),
            )
        })
        .collect()
}

fn analysed(kind: &str) -> serde_json::Value {
    serde_json::json!({ "groups": [{ "robot": "r1", "kind": kind, "status": "analysed" }], "failed_recordings": [] })
}

#[test]
fn a_job_of_many_groups_waits_for_its_children_and_the_last_to_end_ends_it() {
    rt().block_on(async {
        let b = backends().await;
        for store in &b.stores {
            let be = store.backend;
            store
                .create_job("job-p", &serde_json::json!({ "robot": "r1" }))
                .await
                .unwrap();
            store
                .create_job("job-later", &serde_json::json!({ "all": true }))
                .await
                .unwrap();
            let parent = store.claim_job("h:1:a", LONG).await.unwrap().unwrap();
            assert_eq!(parent.job, "job-p", "{be}");
            let so_far = serde_json::json!({ "failed_recordings": [{ "id": "rec-bad", "error": "damaged" }], "children": ["job-p-g1", "job-p-g2", "job-p-g3"] });
            store
                .fan_out(
                    &parent,
                    &children_of("job-p", &["laser_box", "odometry", "marker"]),
                    &so_far,
                )
                .await
                .unwrap();
            let p = store.job("job-p").await.unwrap().unwrap();
            assert_eq!((p.status.as_str(), p.lease_until.as_deref()), ("waiting", None), "{be}");
            // A waiting job is unfinished for the schedule and `--drain`, and keeps its scope.
            assert_eq!(store.unfinished_jobs().await.unwrap(), 5, "{be}");
            let scopes = store.scopes_with_unfinished_jobs().await.unwrap();
            assert!(scopes.contains(&("r1".to_string(), String::new())), "{be}: {scopes:?}");
            assert!(scopes.contains(&("r1".to_string(), "odometry".to_string())), "{be}: {scopes:?}");
            // The children come before the later job (they carry their parent's creation
            // time), and the parent is not claimed again.
            let c1 = store.claim_job("h:1:a", LONG).await.unwrap().unwrap();
            let c2 = store.claim_job("h:2:b", LONG).await.unwrap().unwrap();
            let c3 = store.claim_job("h:3:c", LONG).await.unwrap().unwrap();
            assert_eq!([c1.job.as_str(), c2.job.as_str(), c3.job.as_str()], ["job-p-g1", "job-p-g2", "job-p-g3"], "{be}");
            assert_eq!(
                store.claim_job("h:4:d", LONG).await.unwrap().unwrap().job,
                "job-later",
                "{be}"
            );
            // A parent's write is refused once it waits (its lease is gone).
            let e = store
                .finish_job(&parent, "done", &serde_json::json!({}), None)
                .await
                .unwrap_err();
            assert!(is_lease_lost(&e), "{be}");
            store.finish_job(&c2, "done", &analysed("odometry"), None).await.unwrap();
            let p = store.job("job-p").await.unwrap().unwrap();
            assert_eq!(p.status, "waiting", "{be}");
            assert!((p.progress - (0.05 + 0.9 / 3.0)).abs() < 1e-9, "{be}: {p:?}");
            assert!(p.stage.starts_with("1 of 3 groups ended"), "{be}: {}", p.stage);
            // A child cancelled by itself counts as ended; its group says so.
            let (_, changed) = store.cancel_job("job-p-g3").await.unwrap().unwrap();
            assert!(changed, "{be}");
            assert_eq!(store.job("job-p").await.unwrap().unwrap().status, "waiting", "{be}");
            store
                .finish_job(&c1, "failed", &serde_json::json!({ "groups": [{ "robot": "r1", "kind": "laser_box", "status": "failed", "error": "no scans" }], "failed_recordings": [{ "id": "rec-x", "error": "gone" }] }), Some("no group could be analysed"))
                .await
                .unwrap();
            let p = store.job("job-p").await.unwrap().unwrap();
            assert_eq!((p.status.as_str(), p.progress, p.error.as_deref()), ("done", 1.0, None), "{be}: {p:?}");
            let r = p.result.unwrap();
            let groups: Vec<(String, String, String)> = r["groups"]
                .as_array()
                .unwrap()
                .iter()
                .map(|g| (g["kind"].as_str().unwrap().to_string(), g["status"].as_str().unwrap().to_string(), g["job"].as_str().unwrap().to_string()))
                .collect();
            assert_eq!(
                groups,
                [
                    ("laser_box".into(), "failed".into(), "job-p-g1".into()),
                    ("odometry".into(), "analysed".into(), "job-p-g2".into()),
                    ("marker".into(), "cancelled".into(), "job-p-g3".into()),
                ],
                "{be}"
            );
            let failed: Vec<&str> = r["failed_recordings"].as_array().unwrap().iter().map(|f| f["id"].as_str().unwrap()).collect();
            assert_eq!(failed, ["rec-bad", "rec-x"], "{be}");
            assert_eq!(r["children"].as_array().unwrap().len(), 3, "{be}");
            // The last runs: each child of its group, the parent of its robot.
            let last = store.last_runs().await.unwrap();
            assert!(last.contains_key(&("r1".to_string(), "odometry".to_string())), "{be}: {last:?}");
            assert!(last.contains_key(&("r1".to_string(), String::new())), "{be}: {last:?}");
            assert!(!last.contains_key(&("r1".to_string(), "laser_box".to_string())), "{be}: a failed child is no last run");

            // Nothing analysed in any child: the parent fails.
            store.create_job("job-q", &serde_json::json!({ "all": true })).await.unwrap();
            let q = store.claim_job("h:1:a", LONG).await.unwrap().unwrap();
            assert_eq!(q.job, "job-q", "{be}");
            store.fan_out(&q, &children_of("job-q", &["laser_box", "odometry"]), &serde_json::json!({})).await.unwrap();
            for _ in 0..2 {
                let c = store.claim_job("h:1:a", LONG).await.unwrap().unwrap();
                store.finish_job(&c, "failed", &serde_json::json!({ "groups": [] }), Some("internal error; see the worker's log")).await.unwrap();
            }
            let q = store.job("job-q").await.unwrap().unwrap();
            assert_eq!(
                (q.status.as_str(), q.error.as_deref()),
                ("failed", Some("no group could be analysed (every group: internal error; see the worker's log)")),
                "{be}"
            );
            let statuses: Vec<&str> = q.result.as_ref().unwrap()["groups"].as_array().unwrap().iter().map(|g| g["status"].as_str().unwrap()).collect();
            assert_eq!(statuses, ["failed", "failed"], "{be}");

            // Every child cancelled one by one: the parent ends cancelled, not failed; one
            // cancelled and one failed: failed.
            for (id, second_fails) in [("job-r", false), ("job-s", true)] {
                store.create_job(id, &serde_json::json!({ "all": true })).await.unwrap();
                let r = store.claim_job("h:1:a", LONG).await.unwrap().unwrap();
                assert_eq!(r.job, id, "{be}");
                store.fan_out(&r, &children_of(id, &["laser_box", "odometry"]), &serde_json::json!({})).await.unwrap();
                let (_, changed) = store.cancel_job(&format!("{id}-g1")).await.unwrap().unwrap();
                assert!(changed, "{be}");
                assert_eq!(store.job(id).await.unwrap().unwrap().status, "waiting", "{be}");
                if second_fails {
                    let c = store.claim_job("h:1:a", LONG).await.unwrap().unwrap();
                    store.finish_job(&c, "failed", &serde_json::json!({ "groups": [] }), Some("no scans")).await.unwrap();
                } else {
                    store.cancel_job(&format!("{id}-g2")).await.unwrap().unwrap();
                }
                let r = store.job(id).await.unwrap().unwrap();
                let expected = if second_fails {
                    ("failed", Some("no group could be analysed"))
                } else {
                    ("cancelled", Some("every group's job was cancelled"))
                };
                assert_eq!((r.status.as_str(), r.error.as_deref()), expected, "{be}: {id}");
                assert_eq!(r.progress, 1.0, "{be}: {id}");
            }
        }
        b.drop_pg().await;
    });
}

#[test]
fn cancelling_a_waiting_job_cancels_its_children_and_children_ending_at_once_end_it_once() {
    rt().block_on(async {
        let b = backends().await;
        for store in &b.stores {
            let be = store.backend;
            store
                .create_job("job-c", &serde_json::json!({ "robot": "r1" }))
                .await
                .unwrap();
            let parent = store.claim_job("h:1:a", LONG).await.unwrap().unwrap();
            store
                .fan_out(
                    &parent,
                    &children_of("job-c", &["laser_box", "odometry", "marker"]),
                    &serde_json::json!({}),
                )
                .await
                .unwrap();
            let running = store.claim_job("h:2:b", LONG).await.unwrap().unwrap();
            let ended = store.claim_job("h:3:c", LONG).await.unwrap().unwrap();
            store
                .finish_job(&ended, "done", &analysed("odometry"), None)
                .await
                .unwrap();
            let (j, changed) = store.cancel_job("job-c").await.unwrap().unwrap();
            assert!(changed && j.status == "cancelled", "{be}: {j:?}");
            let statuses: Vec<String> = futures_util::future::join_all(
                ["job-c-g1", "job-c-g2", "job-c-g3"].map(|id| store.job(id)),
            )
            .await
            .into_iter()
            .map(|j| j.unwrap().unwrap().status)
            .collect();
            assert_eq!(statuses, ["cancelled", "done", "cancelled"], "{be}");
            // The running child's worker writes nothing more; nothing is left to claim.
            let e = store
                .finish_job(&running, "done", &analysed("laser_box"), None)
                .await
                .unwrap_err();
            assert!(is_lease_lost(&e), "{be}");
            assert!(
                store.claim_job("h:1:a", LONG).await.unwrap().is_none(),
                "{be}"
            );
            assert_eq!(store.unfinished_jobs().await.unwrap(), 0, "{be}");

            // Children ending at the same moment: exactly one of them ends the parent, with
            // every child's group in it.
            for round in 0..12 {
                let id = format!("job-race-{round:02}");
                store
                    .create_job(&id, &serde_json::json!({ "all": true }))
                    .await
                    .unwrap();
                let p = store.claim_job("h:1:a", LONG).await.unwrap().unwrap();
                assert_eq!(p.job, id, "{be}");
                store
                    .fan_out(
                        &p,
                        &children_of(&id, &["laser_box", "odometry", "marker"]),
                        &serde_json::json!({}),
                    )
                    .await
                    .unwrap();
                let mut kids = Vec::new();
                for w in ["h:1:a", "h:2:b", "h:3:c"] {
                    kids.push(store.claim_job(w, LONG).await.unwrap().unwrap());
                }
                let go = std::sync::Arc::new(tokio::sync::Barrier::new(kids.len()));
                let tasks: Vec<_> = kids
                    .into_iter()
                    .zip(["laser_box", "odometry", "marker"])
                    .map(|(lease, kind)| {
                        let (store, go) = (store.clone(), go.clone());
                        tokio::spawn(async move {
                            go.wait().await;
                            store
                                .finish_job(&lease, "done", &analysed(kind), None)
                                .await
                        })
                    })
                    .collect();
                for t in tasks {
                    t.await.unwrap().unwrap();
                }
                let j = store.job(&id).await.unwrap().unwrap();
                assert_eq!(j.status, "done", "{be}, round {round}: {j:?}");
                let kinds: Vec<&str> = j.result.as_ref().unwrap()["groups"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .map(|g| g["kind"].as_str().unwrap())
                    .collect();
                assert_eq!(
                    kinds,
                    ["laser_box", "odometry", "marker"],
                    "{be}, round {round}"
                );
            }
            assert_eq!(store.unfinished_jobs().await.unwrap(), 0, "{be}");
        }
        b.drop_pg().await;
    });
}
