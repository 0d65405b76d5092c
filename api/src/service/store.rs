//! The store: SQLite by default (a file under the data directory, WAL mode), PostgreSQL when
//! the database URL says so; one set of migrations (`migrations/`) through sqlx `Any`.
//!
//! Queries number their placeholders in order of appearance (`$1, $2, …`), which both
//! backends read the same way. Queries that bind optional values are not cached as prepared
//! statements (see `insert_recording`).

use std::path::Path;

use anyhow::{Context, Result};
use fieldcal_analysis::domain::Constant;
use serde::Serialize;
use sqlx::any::{AnyPoolOptions, AnyRow};
use sqlx::{AnyPool, Executor, Row};

pub fn now() -> String {
    humantime::format_rfc3339_nanos(std::time::SystemTime::now()).to_string()
}

/// Canonical text form of a time, as stored (so stored times compare as text).
pub fn canonical_time(t: std::time::SystemTime) -> String {
    humantime::format_rfc3339_nanos(t).to_string()
}

#[derive(Clone)]
pub struct Store {
    pub pool: AnyPool,
    pub backend: &'static str,
}

#[derive(Debug, Clone, Serialize)]
pub struct RecordingRow {
    pub id: String,
    pub robot: String,
    pub kind: String,
    pub trial_id: String,
    pub start_ns: Option<i64>,
    pub end_ns: Option<i64>,
    pub size_bytes: i64,
    pub status: String,
    pub path: String,
    pub uploaded_at: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct JobRow {
    pub id: String,
    pub request: serde_json::Value,
    pub status: String,
    pub progress: f64,
    pub stage: String,
    pub attempts: i64,
    pub result: Option<serde_json::Value>,
    pub error: Option<String>,
    pub created_at: String,
    pub updated_at: String,
    /// The worker holding (or that last held) the job: `host~pidns:pid:nonce`.
    pub worker: Option<String>,
    /// Until when that worker holds a running job (it renews the lease while it works).
    pub lease_until: Option<String>,
    /// The job this one is a group of (see [`Store::fan_out`]).
    pub parent: Option<String>,
}

/// A worker's hold on one running job: the fencing token (worker, attempt) that every write
/// of the job checks inside its transaction, so a worker whose lease ran out (and was taken
/// over) or whose job was cancelled writes nothing more.
#[derive(Debug, Clone)]
pub struct Lease {
    pub job: String,
    pub worker: String,
    pub attempt: i64,
    pub duration: std::time::Duration,
}

impl Lease {
    /// The error of a write this lease no longer may make.
    pub fn lost(&self) -> LeaseLost {
        LeaseLost {
            job: self.job.clone(),
            worker: self.worker.clone(),
        }
    }

    /// Ok when the fenced statement changed the job's row (the lease still holds it).
    fn held(&self, rows_affected: u64) -> Result<()> {
        if rows_affected == 1 {
            Ok(())
        } else {
            Err(self.lost().into())
        }
    }
}

/// A write refused because the writer no longer holds the job's lease.
#[derive(Debug, thiserror::Error)]
#[error("job {job}: worker {worker} no longer holds the job (cancelled, or its lease ran out and another worker took it over)")]
pub struct LeaseLost {
    pub job: String,
    pub worker: String,
}

/// Whether an error is (or wraps) [`LeaseLost`].
pub fn is_lease_lost(e: &anyhow::Error) -> bool {
    e.downcast_ref::<LeaseLost>().is_some()
}

/// Whose recordings a job's request covers: its robot and kind (`""`: every kind of it), or
/// `("", "")` for everything (`{"all": true}`); a child job's group; None for a request of
/// named recordings.
fn request_scope(req: &serde_json::Value) -> Option<Scope> {
    // A child job of one whole group, of a robot's or everything's job (see
    // `Store::fan_out`); a child of named recordings, like its parent, covers no scope.
    if let (Some(robot), Some(kind), Some(true)) = (
        req["group"]["robot"].as_str(),
        req["group"]["kind"].as_str(),
        req["covers_group"].as_bool(),
    ) {
        return Some((robot.to_string(), kind.to_string()));
    }
    match (req["robot"].as_str(), req["all"].as_bool()) {
        (Some(robot), _) => Some((
            robot.to_string(),
            req["kind"].as_str().unwrap_or("").to_string(),
        )),
        (None, Some(true)) => Some(Default::default()),
        _ => None,
    }
}

/// What a job analyses, as the schedule sees it: (robot, kind); `""` for every robot or
/// every kind.
pub type Scope = (String, String);

/// This process's worker name: `host~pidns:pid:nonce` (the pid namespace's inode beside the
/// host name; the nonce tells apart two workers of one process, and a pid reused later).
pub fn worker_name() -> String {
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .map(|h| h.trim().to_string())
        .ok()
        .filter(|h| !h.is_empty() && !h.contains(':'))
        .unwrap_or_else(|| "localhost".into());
    // Two containers may share a host name but not a pid namespace: both are in the name,
    // so a worker never takes another namespace's pid for its own.
    let ns: String = std::fs::read_link("/proc/self/ns/pid")
        .map(|l| {
            l.to_string_lossy()
                .chars()
                .filter(char::is_ascii_digit)
                .collect()
        })
        .unwrap_or_default();
    format!(
        "{host}~{ns}:{}:{}",
        std::process::id(),
        &super::jobs::random_id()[..6]
    )
}

/// Whether process `pid` of this host is gone (no such process, or a zombie).
fn process_gone(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Ok(stat) => stat
            .rsplit_once(')')
            .is_some_and(|(_, rest)| rest.trim_start().starts_with('Z')),
        Err(_) => true,
    }
}

fn later(d: std::time::Duration) -> String {
    canonical_time(std::time::SystemTime::now() + d)
}

#[derive(Debug, Clone, Serialize)]
pub struct ConstantRow {
    pub robot: String,
    pub name: String,
    pub version: i64,
    pub value: f64,
    pub ci95: [f64; 2],
    pub valid_from: String,
    pub valid_for: serde_json::Value,
    pub provenance: serde_json::Value,
    /// Unit of the value (empty for a version stored before units were recorded).
    pub unit: String,
    /// `finding` (an engine finding) or `hypothesis` (served with evidence short of one).
    pub status: String,
    pub evidence: String,
}

fn json(s: &str) -> serde_json::Value {
    serde_json::from_str(s).unwrap_or(serde_json::Value::String(s.to_string()))
}

fn recording(r: &AnyRow) -> Result<RecordingRow> {
    Ok(RecordingRow {
        id: r.try_get("id")?,
        robot: r.try_get("robot")?,
        kind: r.try_get("kind")?,
        trial_id: r.try_get("trial_id")?,
        start_ns: r.try_get("start_ns")?,
        end_ns: r.try_get("end_ns")?,
        size_bytes: r.try_get("size_bytes")?,
        status: r.try_get("status")?,
        path: r.try_get("path")?,
        uploaded_at: r.try_get("uploaded_at")?,
    })
}

fn job(r: &AnyRow) -> Result<JobRow> {
    Ok(JobRow {
        id: r.try_get("id")?,
        request: json(&r.try_get::<String, _>("request")?),
        status: r.try_get("status")?,
        progress: r.try_get("progress")?,
        stage: r.try_get("stage")?,
        attempts: r.try_get("attempts")?,
        result: r.try_get::<Option<String>, _>("result")?.map(|s| json(&s)),
        error: r.try_get("error")?,
        created_at: r.try_get("created_at")?,
        updated_at: r.try_get("updated_at")?,
        worker: r.try_get("worker")?,
        lease_until: r.try_get("lease_until")?,
        parent: r.try_get("parent")?,
    })
}

fn constant(r: &AnyRow) -> Result<ConstantRow> {
    Ok(ConstantRow {
        robot: r.try_get("robot")?,
        name: r.try_get("name")?,
        version: r.try_get("version")?,
        value: r.try_get("value")?,
        ci95: [r.try_get("ci95_low")?, r.try_get("ci95_high")?],
        valid_from: r.try_get("valid_from")?,
        valid_for: json(&r.try_get::<String, _>("valid_for")?),
        provenance: json(&r.try_get::<String, _>("provenance")?),
        unit: r.try_get("unit")?,
        status: r.try_get("status")?,
        evidence: r.try_get("evidence")?,
    })
}

const RECORDING_COLS: &str =
    "id, robot, kind, trial_id, start_ns, end_ns, size_bytes, status, path, uploaded_at";
const JOB_COLS: &str = "id, request, status, progress, stage, attempts, result, error, created_at, updated_at, worker, lease_until, parent";
/// The statuses of a job that has not ended (`waiting`: its groups run as child jobs).
const UNFINISHED: &str = "('queued', 'running', 'waiting')";
/// A job a worker may claim at time `$1`: queued, or running on a lease that has run out
/// (none: a job that was running when the lease columns came, or was given back).
const CLAIMABLE: &str =
    "(status = 'queued' OR (status = 'running' AND (lease_until IS NULL OR lease_until < $1)))";
/// How long PostgreSQL lets a connection sit idle inside a transaction before it ends it (ms);
/// below the shortest lease in use (the default is 30 s), so a paused worker's locks never
/// outlive its lease by much.
const IDLE_IN_TRANSACTION_MS: u64 = 3_000;
const CONSTANT_COLS: &str =
    "robot, name, version, value, ci95_low, ci95_high, valid_from, valid_for, provenance, unit, status, evidence";

impl Store {
    /// Open (creating if needed) and migrate. `url` None: SQLite `fieldcal.sqlite` in `data_dir`.
    pub async fn open(url: Option<&str>, data_dir: &Path) -> Result<Store> {
        sqlx::any::install_default_drivers();
        let url = match url {
            Some(u) => u.to_string(),
            None => {
                std::fs::create_dir_all(data_dir)
                    .with_context(|| format!("creating {}", data_dir.display()))?;
                format!(
                    "sqlite://{}?mode=rwc",
                    data_dir.join("fieldcal.sqlite").display()
                )
            }
        };
        let backend = if url.starts_with("postgres") {
            "postgres"
        } else if url.starts_with("sqlite") {
            "sqlite"
        } else {
            anyhow::bail!("DATABASE_URL `{url}`: only sqlite:// and postgres:// are supported")
        };
        let sqlite = backend == "sqlite";
        if sqlite {
            // WAL mode is a property of the file: set it once, before the pool exists.
            let pool = AnyPoolOptions::new()
                .max_connections(1)
                .connect(&url)
                .await
                .with_context(|| format!("opening {url}"))?;
            pool.execute("PRAGMA journal_mode=WAL").await?;
            pool.close().await;
        }
        let pool = AnyPoolOptions::new()
            .max_connections(if sqlite { 4 } else { 8 })
            .after_connect(move |conn, _| {
                Box::pin(async move {
                    if sqlite {
                        conn.execute("PRAGMA busy_timeout = 10000").await?;
                        conn.execute("PRAGMA foreign_keys = ON").await?;
                    } else {
                        // A job's write transaction locks its row (the fence) until it ends;
                        // a worker paused inside one (SIGSTOP, a suspended VM) would keep that
                        // lock, and `FOR UPDATE SKIP LOCKED` would never hand the job to
                        // another worker. The server ends such a transaction after
                        // IDLE_IN_TRANSACTION; fieldcal's transactions hold no work between
                        // their statements, so none of them comes near it.
                        conn.execute(
                            format!("SET idle_in_transaction_session_timeout = {IDLE_IN_TRANSACTION_MS}").as_str(),
                        )
                        .await?;
                    }
                    Ok(())
                })
            })
            .connect(&url)
            .await
            .with_context(|| format!("connecting to {}", redact(&url)))?;
        sqlx::migrate!("../migrations")
            .run(&pool)
            .await
            .context("applying migrations")?;
        Ok(Store { pool, backend })
    }

    pub async fn recording(&self, id: &str) -> Result<Option<RecordingRow>> {
        let r = sqlx::query(&format!(
            "SELECT {RECORDING_COLS} FROM recordings WHERE id = $1"
        ))
        .bind(id)
        .fetch_optional(&self.pool)
        .await?;
        r.as_ref().map(recording).transpose()
    }

    pub async fn recordings(&self, robot: Option<&str>) -> Result<Vec<RecordingRow>> {
        let rows = match robot {
            Some(robot) => {
                sqlx::query(&format!(
                "SELECT {RECORDING_COLS} FROM recordings WHERE robot = $1 ORDER BY uploaded_at, id"
            ))
                .bind(robot)
                .fetch_all(&self.pool)
                .await?
            }
            None => {
                sqlx::query(&format!(
                    "SELECT {RECORDING_COLS} FROM recordings ORDER BY uploaded_at, id"
                ))
                .fetch_all(&self.pool)
                .await?
            }
        };
        rows.iter().map(recording).collect()
    }

    /// The stored paths every recording and table row names.
    pub async fn recording_paths(&self) -> Result<std::collections::HashSet<String>> {
        let rows = sqlx::query("SELECT path FROM recordings")
            .fetch_all(&self.pool)
            .await?;
        rows.iter().map(|r| Ok(r.try_get("path")?)).collect()
    }

    pub async fn validation(&self, id: &str) -> Result<Option<serde_json::Value>> {
        let r = sqlx::query("SELECT validation FROM recordings WHERE id = $1")
            .bind(id)
            .fetch_optional(&self.pool)
            .await?;
        Ok(r.map(|r| json(&r.get::<String, _>("validation"))))
    }

    /// Insert a recording; false when that content hash is already stored.
    pub async fn insert_recording(
        &self,
        r: &RecordingRow,
        validation: &serde_json::Value,
    ) -> Result<bool> {
        if self.recording(&r.id).await?.is_some() {
            return Ok(false);
        }
        let q = sqlx::query("INSERT INTO recordings (id, robot, kind, trial_id, start_ns, end_ns, size_bytes, status, validation, path, uploaded_at) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11)")
            .bind(&r.id)
            .bind(&r.robot)
            .bind(&r.kind)
            .bind(&r.trial_id)
            .bind(r.start_ns)
            .bind(r.end_ns)
            .bind(r.size_bytes)
            .bind(&r.status)
            .bind(validation.to_string())
            .bind(&r.path)
            .bind(&r.uploaded_at)
            // Statements that bind optional values are not cached: with `Any`, a NULL bound on
            // first use would fix the parameter's type for later non-NULL values (PostgreSQL).
            .persistent(false);
        match q.execute(&self.pool).await {
            Ok(_) => Ok(true),
            // Two uploads of the same file at once: the other one won.
            Err(_) if self.recording(&r.id).await?.is_some() => Ok(false),
            Err(e) => Err(e.into()),
        }
    }

    pub async fn create_job(&self, id: &str, request: &serde_json::Value) -> Result<()> {
        let t = now();
        sqlx::query("INSERT INTO jobs (id, request, status, progress, stage, attempts, created_at, updated_at) VALUES ($1, $2, 'queued', 0, 'queued', 0, $3, $3)")
            .bind(id)
            .bind(request.to_string())
            .bind(&t)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    pub async fn job(&self, id: &str) -> Result<Option<JobRow>> {
        let r = sqlx::query(&format!("SELECT {JOB_COLS} FROM jobs WHERE id = $1"))
            .bind(id)
            .fetch_optional(&self.pool)
            .await?;
        r.as_ref().map(job).transpose()
    }

    pub async fn jobs(&self) -> Result<Vec<JobRow>> {
        let rows = sqlx::query(&format!(
            "SELECT {JOB_COLS} FROM jobs ORDER BY created_at DESC, id LIMIT 200"
        ))
        .fetch_all(&self.pool)
        .await?;
        rows.iter().map(job).collect()
    }

    /// Insert a job unless one with this id exists (the schedule names its jobs by the
    /// scheduled time, so many API processes enqueue each scheduled job once). True when new.
    pub async fn create_job_once(&self, id: &str, request: &serde_json::Value) -> Result<bool> {
        let t = now();
        let r = sqlx::query("INSERT INTO jobs (id, request, status, progress, stage, attempts, created_at, updated_at) VALUES ($1, $2, 'queued', 0, 'queued', 0, $3, $3) ON CONFLICT (id) DO NOTHING")
            .bind(id)
            .bind(request.to_string())
            .bind(&t)
            .execute(&self.pool)
            .await?;
        Ok(r.rows_affected() == 1)
    }

    /// Give back at once the jobs held by workers of `host` whose process is gone (a service
    /// or worker that died and was restarted on the same machine): their leases end now
    /// instead of when they run out. Workers on other machines are only known dead by their
    /// leases. Returns the number of jobs given back.
    pub async fn release_dead_local(&self, own: &str) -> Result<u64> {
        let host = own.split(':').next().unwrap_or_default();
        let rows = sqlx::query("SELECT id, worker FROM jobs WHERE status = 'running'")
            .fetch_all(&self.pool)
            .await?;
        let mut n = 0;
        for r in &rows {
            let (id, worker): (String, Option<String>) = (r.try_get("id")?, r.try_get("worker")?);
            let Some(worker) = worker else { continue };
            let mut parts = worker.split(':');
            let (Some(h), Some(pid)) = (parts.next(), parts.next().and_then(|p| p.parse().ok()))
            else {
                continue;
            };
            if h == host && worker != own && process_gone(pid) {
                n += sqlx::query("UPDATE jobs SET lease_until = NULL, stage = 'its worker stopped; waiting for a worker' WHERE id = $1 AND worker = $2 AND status = 'running'")
                    .bind(&id)
                    .bind(&worker)
                    .execute(&self.pool)
                    .await?
                    .rows_affected();
            }
        }
        Ok(n)
    }

    /// Claim the oldest job that is queued or whose lease has run out, for `worker`, with a
    /// lease of `duration`. Atomic: one worker wins each job (PostgreSQL: `FOR UPDATE SKIP
    /// LOCKED`, so workers do not wait on each other; SQLite: a compare-and-set on the
    /// attempt count).
    pub async fn claim_job(
        &self,
        worker: &str,
        duration: std::time::Duration,
    ) -> Result<Option<Lease>> {
        let t = now();
        let until = later(duration);
        let claimed: Option<(String, i64)> = if self.backend == "postgres" {
            let r = sqlx::query(&format!("UPDATE jobs SET updated_at = $1, status = 'running', attempts = attempts + 1, stage = 'starting', worker = $2, lease_until = $3 \
                 WHERE id = (SELECT id FROM jobs WHERE {CLAIMABLE} ORDER BY created_at, id LIMIT 1 FOR UPDATE SKIP LOCKED) RETURNING id, attempts"))
                .bind(&t)
                .bind(worker)
                .bind(&until)
                .fetch_optional(&self.pool)
                .await?;
            r.map(|r| Ok::<_, sqlx::Error>((r.try_get("id")?, r.try_get("attempts")?)))
                .transpose()?
        } else {
            loop {
                let Some(r) = sqlx::query(&format!(
                    "SELECT id, attempts FROM jobs WHERE {CLAIMABLE} ORDER BY created_at, id LIMIT 1"
                ))
                .bind(&t)
                .fetch_optional(&self.pool)
                .await?
                else {
                    break None;
                };
                let (id, seen): (String, i64) = (r.try_get("id")?, r.try_get("attempts")?);
                let done = sqlx::query(&format!("UPDATE jobs SET updated_at = $1, status = 'running', attempts = attempts + 1, stage = 'starting', worker = $2, lease_until = $3 WHERE id = $4 AND attempts = $5 AND {CLAIMABLE}"))
                    .bind(&t)
                    .bind(worker)
                    .bind(&until)
                    .bind(&id)
                    .bind(seen)
                    .execute(&self.pool)
                    .await?;
                if done.rows_affected() == 1 {
                    break Some((id, seen + 1));
                }
            }
        };
        Ok(claimed.map(|(job, attempt)| Lease {
            job,
            worker: worker.to_string(),
            attempt,
            duration,
        }))
    }

    /// Claim one given queued job (`fieldcal reanalyze` runs the job it created).
    pub async fn claim_this_job(
        &self,
        id: &str,
        worker: &str,
        duration: std::time::Duration,
    ) -> Result<Option<Lease>> {
        let r = sqlx::query("UPDATE jobs SET status = 'running', attempts = attempts + 1, stage = 'starting', worker = $1, lease_until = $2, updated_at = $3 WHERE id = $4 AND status = 'queued'")
            .bind(worker)
            .bind(later(duration))
            .bind(now())
            .bind(id)
            .execute(&self.pool)
            .await?;
        if r.rows_affected() == 0 {
            return Ok(None);
        }
        let job = self.job(id).await?.context("the job vanished")?;
        Ok(Some(Lease {
            job: id.to_string(),
            worker: worker.to_string(),
            attempt: job.attempts,
            duration,
        }))
    }

    /// Extend the lease by its duration from now; false when the worker no longer holds
    /// the job (cancelled, or taken over after its lease ran out).
    pub async fn renew(&self, lease: &Lease) -> Result<bool> {
        // A job given back (lease NULL) stays given back.
        let r = sqlx::query("UPDATE jobs SET lease_until = $1 WHERE id = $2 AND worker = $3 AND attempts = $4 AND status = 'running' AND lease_until IS NOT NULL")
            .bind(later(lease.duration))
            .bind(&lease.job)
            .bind(&lease.worker)
            .bind(lease.attempt)
            .execute(&self.pool)
            .await?;
        Ok(r.rows_affected() == 1)
    }

    /// The fence, as the first statement of a job's write transaction: fails with
    /// [`LeaseLost`] unless `lease` still holds the job. On both backends the update locks
    /// the job's row until the transaction ends, so writes of one job never interleave.
    async fn fence(tx: &mut sqlx::Transaction<'_, sqlx::Any>, lease: &Lease) -> Result<()> {
        let r = sqlx::query("UPDATE jobs SET updated_at = $1 WHERE id = $2 AND worker = $3 AND attempts = $4 AND status = 'running'")
            .bind(now())
            .bind(&lease.job)
            .bind(&lease.worker)
            .bind(lease.attempt)
            .execute(&mut **tx)
            .await?;
        lease.held(r.rows_affected())
    }

    pub async fn job_progress(&self, lease: &Lease, progress: f64, stage: &str) -> Result<()> {
        sqlx::query("UPDATE jobs SET progress = $1, stage = $2, updated_at = $3 WHERE id = $4 AND worker = $5 AND attempts = $6 AND status = 'running'")
            .bind(progress)
            .bind(stage)
            .bind(now())
            .bind(&lease.job)
            .bind(&lease.worker)
            .bind(lease.attempt)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// End a job held by `lease` (fails with [`LeaseLost`] when it is no longer held). The
    /// last child of a job to end ends its parent too ([`Store::settle_parent`]).
    pub async fn finish_job(
        &self,
        lease: &Lease,
        status: &str,
        result: &serde_json::Value,
        error: Option<&str>,
    ) -> Result<()> {
        let mut tx = self.pool.begin().await?;
        let parent_waits = Self::lock_parent(&mut tx, &lease.job).await?;
        let r = sqlx::query("UPDATE jobs SET status = $1, progress = 1, stage = $2, result = $3, error = $4, updated_at = $5, lease_until = NULL WHERE id = $6 AND worker = $7 AND attempts = $8 AND status = 'running'")
            .bind(status)
            .bind(status)
            .bind(result.to_string())
            .bind(error)
            .bind(now())
            .bind(&lease.job)
            .bind(&lease.worker)
            .bind(lease.attempt)
            .persistent(false)
            .execute(&mut *tx)
            .await?;
        lease.held(r.rows_affected())?;
        if parent_waits {
            Self::settle_parent(&mut tx, &lease.job).await?;
        }
        tx.commit().await?;
        Ok(())
    }

    /// Hand a job's groups to workers: queue one child job per `(id, request)` (named by the
    /// parent in `parent`, with the parent's creation time, so they are claimed before later
    /// jobs) and set the parent `waiting`, with no lease and `result` so far, in one fenced
    /// transaction. The parent ends when its last child ends.
    pub async fn fan_out(
        &self,
        lease: &Lease,
        children: &[(String, serde_json::Value)],
        result: &serde_json::Value,
    ) -> Result<()> {
        let mut tx = self.pool.begin().await?;
        Self::fence(&mut tx, lease).await?;
        let t = now();
        let created: String = sqlx::query("SELECT created_at FROM jobs WHERE id = $1")
            .bind(&lease.job)
            .fetch_one(&mut *tx)
            .await?
            .try_get("created_at")?;
        for (id, request) in children {
            sqlx::query("INSERT INTO jobs (id, request, status, progress, stage, attempts, created_at, updated_at, parent) VALUES ($1, $2, 'queued', 0, 'queued', 0, $3, $4, $5)")
                .bind(id)
                .bind(request.to_string())
                .bind(&created)
                .bind(&t)
                .bind(&lease.job)
                .execute(&mut *tx)
                .await?;
        }
        sqlx::query("UPDATE jobs SET status = 'waiting', stage = $1, progress = 0.05, result = $2, lease_until = NULL, updated_at = $3 WHERE id = $4")
            .bind(format!("0 of {} groups ended (each a job of its own)", children.len()))
            .bind(result.to_string())
            .bind(&t)
            .bind(&lease.job)
            .persistent(false)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(())
    }

    /// The first statement of a transaction that ends or cancels the job `child`: lock its
    /// parent's row (an update), when it has one that is waiting. Every transaction that
    /// touches a parent and its children takes the parent first ([`Store::fan_out`] by its
    /// fence, [`Store::cancel_job`] before the children), so none of them deadlock, a cancel
    /// waits for a fan-out to commit and then sees its children, and of two children ending
    /// at once the second waits for the first and sees it ended. One write statement, so an
    /// SQLite transaction starts as a write. True when a waiting parent was locked.
    async fn lock_parent(tx: &mut sqlx::Transaction<'_, sqlx::Any>, child: &str) -> Result<bool> {
        let r = sqlx::query("UPDATE jobs SET updated_at = $1 WHERE id = (SELECT parent FROM jobs WHERE id = $2) AND status = 'waiting'")
            .bind(now())
            .bind(child)
            .execute(&mut **tx)
            .await?;
        Ok(r.rows_affected() == 1)
    }

    /// After the job `child` has ended, inside the transaction that ended it and locked its
    /// waiting parent ([`Store::lock_parent`]): count the parent's children that have ended
    /// into its progress, and when all have, end the parent with their results gathered
    /// ([`gather_children`]): exactly one child's transaction ends the parent.
    async fn settle_parent(tx: &mut sqlx::Transaction<'_, sqlx::Any>, child: &str) -> Result<()> {
        let parent: Option<String> = sqlx::query("SELECT parent FROM jobs WHERE id = $1")
            .bind(child)
            .fetch_one(&mut **tx)
            .await?
            .try_get("parent")?;
        let Some(parent) = parent else {
            return Ok(());
        };
        // Children in the order they were made (`-g2` before `-g10`).
        let rows = sqlx::query(&format!(
            "SELECT {JOB_COLS} FROM jobs WHERE parent = $1 ORDER BY LENGTH(id), id"
        ))
        .bind(&parent)
        .fetch_all(&mut **tx)
        .await?;
        let kids = rows.iter().map(job).collect::<Result<Vec<_>>>()?;
        let ended = kids
            .iter()
            .filter(|k| !["queued", "running", "waiting"].contains(&k.status.as_str()))
            .count();
        if ended < kids.len() {
            sqlx::query("UPDATE jobs SET progress = $1, stage = $2 WHERE id = $3")
                .bind(0.05 + 0.9 * ended as f64 / kids.len() as f64)
                .bind(format!(
                    "{ended} of {} groups ended (each a job of its own)",
                    kids.len()
                ))
                .bind(&parent)
                .execute(&mut **tx)
                .await?;
            return Ok(());
        }
        let so_far: serde_json::Value = sqlx::query("SELECT result FROM jobs WHERE id = $1")
            .bind(&parent)
            .fetch_one(&mut **tx)
            .await?
            .try_get::<Option<String>, _>("result")?
            .map(|s| json(&s))
            .unwrap_or_else(|| serde_json::json!({}));
        let (status, result, error) = gather_children(so_far, &kids);
        sqlx::query("UPDATE jobs SET status = $1, progress = 1, stage = $2, result = $3, error = $4 WHERE id = $5")
            .bind(status)
            .bind(status)
            .bind(result.to_string())
            .bind(error)
            .bind(&parent)
            .persistent(false)
            .execute(&mut **tx)
            .await?;
        Ok(())
    }

    /// Cancel a job that has not ended. `Ok(None)`: no such job; `Ok(Some((job, false)))`:
    /// it had already ended. A running job's worker stops at its next step, and writes
    /// nothing more (every write of a job checks that it is still running). A waiting job's
    /// children that have not ended are cancelled with it; a cancelled child counts as ended
    /// for its parent.
    pub async fn cancel_job(&self, id: &str) -> Result<Option<(JobRow, bool)>> {
        let t = now();
        let mut tx = self.pool.begin().await?;
        // Parent first, then the job, then its children (see `lock_parent`).
        let parent_waits = Self::lock_parent(&mut tx, id).await?;
        let r = sqlx::query(&format!("UPDATE jobs SET status = 'cancelled', stage = 'cancelled', lease_until = NULL, updated_at = $1 WHERE id = $2 AND status IN {UNFINISHED}"))
            .bind(&t)
            .bind(id)
            .execute(&mut *tx)
            .await?;
        let cancelled = r.rows_affected() == 1;
        sqlx::query("UPDATE jobs SET status = 'cancelled', stage = 'cancelled with its parent', lease_until = NULL, updated_at = $1 WHERE parent = $2 AND status IN ('queued', 'running')")
            .bind(&t)
            .bind(id)
            .execute(&mut *tx)
            .await?;
        if cancelled && parent_waits {
            Self::settle_parent(&mut tx, id).await?;
        }
        tx.commit().await?;
        Ok(self.job(id).await?.map(|j| (j, cancelled)))
    }

    /// Store one analysis document with its findings; returns its id.
    pub async fn insert_analysis(
        &self,
        lease: &Lease,
        robot: &str,
        kind: &str,
        doc: &serde_json::Value,
        tables: &serde_json::Value,
    ) -> Result<String> {
        let job_id = lease.job.as_str();
        let id = format!("{job_id}-{robot}-{kind}");
        let t = now();
        let mut tx = self.pool.begin().await?;
        Self::fence(&mut tx, lease).await?;
        sqlx::query("DELETE FROM findings WHERE analysis_id = $1")
            .bind(&id)
            .execute(&mut *tx)
            .await?;
        sqlx::query("DELETE FROM analyses WHERE id = $1")
            .bind(&id)
            .execute(&mut *tx)
            .await?;
        sqlx::query("INSERT INTO analyses (id, job_id, robot, kind, document, tables, created_at) VALUES ($1, $2, $3, $4, $5, $6, $7)")
            .bind(&id)
            .bind(job_id)
            .bind(robot)
            .bind(kind)
            .bind(doc.to_string())
            .bind(tables.to_string())
            .bind(&t)
            .execute(&mut *tx)
            .await?;
        for f in doc["findings"].as_array().into_iter().flatten() {
            sqlx::query("INSERT INTO findings (analysis_id, effect, job_id, robot, kind, parameters, ci95, gain_pct, cause, evidence, created_at) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11)")
                .bind(&id)
                .bind(f["effect"].as_str().unwrap_or(""))
                .bind(job_id)
                .bind(robot)
                .bind(kind)
                .bind(f["parameters"].to_string())
                .bind(f["ci95"].to_string())
                .bind(f["gain_pct"].as_f64().unwrap_or(f64::NAN))
                .bind(f["cause"].as_str().unwrap_or(""))
                .bind(f["evidence"].as_str().unwrap_or(""))
                .bind(&t)
                .execute(&mut *tx)
                .await?;
        }
        tx.commit().await?;
        Ok(id)
    }

    /// The newest analysis document of each (robot, kind), with its tables.
    pub async fn latest_analyses(
        &self,
    ) -> Result<Vec<(String, String, serde_json::Value, serde_json::Value)>> {
        let rows = sqlx::query("SELECT a.robot, a.kind, a.document, a.tables FROM analyses a WHERE a.created_at = (SELECT MAX(b.created_at) FROM analyses b WHERE b.robot = a.robot AND b.kind = a.kind) ORDER BY a.robot, a.kind")
            .fetch_all(&self.pool)
            .await?;
        rows.iter()
            .map(|r| {
                Ok((
                    r.try_get("robot")?,
                    r.try_get("kind")?,
                    json(&r.try_get::<String, _>("document")?),
                    json(&r.try_get::<String, _>("tables")?),
                ))
            })
            .collect()
    }

    /// Findings of the newest analysis of each (robot, kind), optionally one robot's.
    pub async fn findings(&self, robot: Option<&str>) -> Result<Vec<serde_json::Value>> {
        let sql = "SELECT f.robot, f.kind, f.effect, f.parameters, f.ci95, f.gain_pct, f.cause, f.evidence, f.job_id, f.created_at FROM findings f JOIN analyses a ON a.id = f.analysis_id \
                   WHERE a.created_at = (SELECT MAX(b.created_at) FROM analyses b WHERE b.robot = a.robot AND b.kind = a.kind)";
        let rows = match robot {
            Some(r) => {
                sqlx::query(&format!(
                    "{sql} AND f.robot = $1 ORDER BY f.robot, f.kind, f.effect"
                ))
                .bind(r)
                .fetch_all(&self.pool)
                .await?
            }
            None => {
                sqlx::query(&format!("{sql} ORDER BY f.robot, f.kind, f.effect"))
                    .fetch_all(&self.pool)
                    .await?
            }
        };
        rows.iter()
            .map(|r| {
                Ok(serde_json::json!({
                    "robot": r.try_get::<String, _>("robot")?, "kind": r.try_get::<String, _>("kind")?, "effect": r.try_get::<String, _>("effect")?,
                    "parameters": json(&r.try_get::<String, _>("parameters")?), "ci95": json(&r.try_get::<String, _>("ci95")?),
                    "gain_pct": r.try_get::<f64, _>("gain_pct")?, "cause": r.try_get::<String, _>("cause")?, "evidence": r.try_get::<String, _>("evidence")?,
                    "job_id": r.try_get::<String, _>("job_id")?, "created_at": r.try_get::<String, _>("created_at")?,
                }))
            })
            .collect()
    }

    /// The version of `name` in force at `at` (canonical time text), or the newest.
    pub async fn constant_at(
        &self,
        robot: &str,
        name: &str,
        at: Option<&str>,
    ) -> Result<Option<ConstantRow>> {
        let r = match at {
            Some(at) => sqlx::query(&format!("SELECT {CONSTANT_COLS} FROM constant_versions WHERE robot = $1 AND name = $2 AND valid_from <= $3 ORDER BY version DESC LIMIT 1")).bind(robot).bind(name).bind(at).fetch_optional(&self.pool).await?,
            None => sqlx::query(&format!("SELECT {CONSTANT_COLS} FROM constant_versions WHERE robot = $1 AND name = $2 ORDER BY version DESC LIMIT 1")).bind(robot).bind(name).fetch_optional(&self.pool).await?,
        };
        r.as_ref().map(constant).transpose()
    }

    pub async fn constant_history(&self, robot: &str, name: &str) -> Result<Vec<ConstantRow>> {
        let rows = sqlx::query(&format!("SELECT {CONSTANT_COLS} FROM constant_versions WHERE robot = $1 AND name = $2 ORDER BY version")).bind(robot).bind(name).fetch_all(&self.pool).await?;
        rows.iter().map(constant).collect()
    }

    /// Every constant of a robot in its newest version.
    pub async fn constants_in_force(&self, robot: &str) -> Result<Vec<ConstantRow>> {
        let rows = sqlx::query(&format!("SELECT {CONSTANT_COLS} FROM constant_versions c WHERE robot = $1 AND version = (SELECT MAX(d.version) FROM constant_versions d WHERE d.robot = c.robot AND d.name = c.name) ORDER BY name"))
            .bind(robot)
            .fetch_all(&self.pool)
            .await?;
        rows.iter().map(constant).collect()
    }

    pub async fn drift(&self, robot: &str, name: &str) -> Result<Vec<serde_json::Value>> {
        let rows = sqlx::query("SELECT job_id, previous_version, previous_value, new_value, new_ci95_low, new_ci95_high, moved, new_version, at FROM drift WHERE robot = $1 AND name = $2 ORDER BY at").bind(robot).bind(name).fetch_all(&self.pool).await?;
        rows.iter()
            .map(|r| {
                Ok(serde_json::json!({
                    "job_id": r.try_get::<String, _>("job_id")?, "previous_version": r.try_get::<Option<i64>, _>("previous_version")?,
                    "previous_value": r.try_get::<Option<f64>, _>("previous_value")?, "new_value": r.try_get::<f64, _>("new_value")?,
                    "new_ci95": [r.try_get::<f64, _>("new_ci95_low")?, r.try_get::<f64, _>("new_ci95_high")?],
                    "moved_beyond_interval": r.try_get::<i64, _>("moved")? == 1, "new_version": r.try_get::<Option<i64>, _>("new_version")?, "at": r.try_get::<String, _>("at")?,
                }))
            })
            .collect()
    }

    /// Record a re-estimate; write a new version only when it moved beyond the interval of
    /// the version in force (or there is none). Returns the new version, if any. Once per job,
    /// group (kind, robot) and constant: when an earlier attempt of the job (a worker that
    /// died after offering it) already offered this group's constant, that offer stands and
    /// its version is returned.
    pub async fn offer_constant(
        &self,
        lease: &Lease,
        group: (&str, &str),
        c: &Constant,
        provenance: &serde_json::Value,
    ) -> Result<Option<i64>> {
        // Two jobs offering the same constant at once may both read version k and both
        // write k + 1 (PostgreSQL, read committed): the second fails on the key and looks again.
        let mut tries = 0;
        loop {
            match self.offer_constant_once(lease, group, c, provenance).await {
                Err(e) if tries < 8 && is_unique_violation(&e) => tries += 1,
                r => return r,
            }
        }
    }

    async fn offer_constant_once(
        &self,
        lease: &Lease,
        (kind, robot): (&str, &str),
        c: &Constant,
        provenance: &serde_json::Value,
    ) -> Result<Option<i64>> {
        let (name, value, ci95, valid_for) = (c.name.as_str(), c.value, c.ci95, &c.valid_for);
        let job_id = lease.job.as_str();
        let t = now();
        let mut tx = self.pool.begin().await?;
        Self::fence(&mut tx, lease).await?;
        if let Some(r) = sqlx::query(
            "SELECT new_version FROM job_offers WHERE job_id = $1 AND kind = $2 AND robot = $3 AND name = $4",
        )
        .bind(job_id)
        .bind(kind)
        .bind(robot)
        .bind(name)
        .fetch_optional(&mut *tx)
        .await?
        {
            tx.commit().await?;
            return Ok(r.try_get("new_version")?);
        }
        let current = sqlx::query(&format!("SELECT {CONSTANT_COLS} FROM constant_versions WHERE robot = $1 AND name = $2 ORDER BY version DESC LIMIT 1"))
            .bind(robot)
            .bind(name)
            .fetch_optional(&mut *tx)
            .await?
            .as_ref()
            .map(constant)
            .transpose()?;
        // A new version when the value leaves the interval in force, or its status changes
        // (a hypothesis confirmed as a finding, or a finding no longer supported).
        let moved = current
            .as_ref()
            .is_none_or(|k| value < k.ci95[0] || value > k.ci95[1] || k.status != c.status);
        let new_version = moved.then(|| current.as_ref().map_or(1, |c| c.version + 1));
        if let Some(v) = new_version {
            sqlx::query("INSERT INTO constant_versions (robot, name, version, value, ci95_low, ci95_high, valid_from, valid_for, provenance, unit, status, evidence) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11, $12)")
                .bind(robot)
                .bind(name)
                .bind(v)
                .bind(value)
                .bind(ci95[0])
                .bind(ci95[1])
                .bind(&t)
                .bind(valid_for.to_string())
                .bind(provenance.to_string())
                .bind(&c.unit)
                .bind(&c.status)
                .bind(&c.evidence)
                .execute(&mut *tx)
                .await?;
        }
        // One drift row per job and constant: the job's last group's re-estimate.
        sqlx::query("DELETE FROM drift WHERE robot = $1 AND name = $2 AND job_id = $3")
            .bind(robot)
            .bind(name)
            .bind(job_id)
            .execute(&mut *tx)
            .await?;
        sqlx::query("INSERT INTO job_offers (job_id, kind, robot, name, new_version) VALUES ($1, $2, $3, $4, $5)")
            .bind(job_id)
            .bind(kind)
            .bind(robot)
            .bind(name)
            .bind(new_version)
            .persistent(false)
            .execute(&mut *tx)
            .await?;
        sqlx::query("INSERT INTO drift (robot, name, job_id, previous_version, previous_value, new_value, new_ci95_low, new_ci95_high, moved, new_version, at) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10, $11)")
            .bind(robot)
            .bind(name)
            .bind(job_id)
            .bind(current.as_ref().map(|c| c.version))
            .bind(current.as_ref().map(|c| c.value))
            .bind(value)
            .bind(ci95[0])
            .bind(ci95[1])
            .bind(i64::from(moved))
            .bind(new_version)
            .bind(&t)
            .persistent(false)
            .execute(&mut *tx)
            .await?;
        tx.commit().await?;
        Ok(new_version)
    }

    /// The last finished run of each robot: robot → (creation time, engine version that ran
    /// it) of the newest `done` job of that robot; the key `""` holds the newest job of
    /// everything.
    pub async fn last_runs(
        &self,
    ) -> Result<std::collections::HashMap<Scope, (String, Option<String>)>> {
        let rows = sqlx::query(
            "SELECT request, result, created_at FROM jobs WHERE status = 'done' ORDER BY created_at",
        )
        .fetch_all(&self.pool)
        .await?;
        let mut last = std::collections::HashMap::new();
        for r in &rows {
            let Some(key) = request_scope(&json(&r.try_get::<String, _>("request")?)) else {
                continue;
            };
            let result = json(
                &r.try_get::<Option<String>, _>("result")?
                    .unwrap_or_default(),
            );
            let engine = result["engine_version"].as_str().map(str::to_string);
            last.insert(key, (r.try_get("created_at")?, engine));
        }
        Ok(last)
    }

    /// The scopes of the jobs that have not ended (`("", "")`: a job of everything).
    pub async fn scopes_with_unfinished_jobs(&self) -> Result<std::collections::HashSet<Scope>> {
        let rows = sqlx::query(&format!(
            "SELECT request FROM jobs WHERE status IN {UNFINISHED}"
        ))
        .fetch_all(&self.pool)
        .await?;
        let mut out = std::collections::HashSet::new();
        for r in &rows {
            out.extend(request_scope(&json(&r.try_get::<String, _>("request")?)));
        }
        Ok(out)
    }

    /// How many jobs are queued, running or waiting for their groups.
    pub async fn unfinished_jobs(&self) -> Result<i64> {
        let r = sqlx::query(&format!(
            "SELECT COUNT(*) AS n FROM jobs WHERE status IN {UNFINISHED}"
        ))
        .fetch_one(&self.pool)
        .await?;
        Ok(r.try_get("n")?)
    }

    /// A stopping worker's running jobs go back to the queue at once.
    pub async fn give_back(&self, worker: &str) -> Result<u64> {
        // Not counted as an attempt (the fencing token stays unique: the next holder is
        // another worker).
        let r = sqlx::query("UPDATE jobs SET lease_until = NULL, attempts = attempts - 1, stage = 'given back by its worker (stopped)' WHERE worker = $1 AND status = 'running'")
            .bind(worker)
            .execute(&self.pool)
            .await?;
        Ok(r.rows_affected())
    }

    /// Each (robot, kind) with recordings or tables, and its newest upload's time.
    pub async fn groups_last_upload(&self) -> Result<Vec<(Scope, String)>> {
        let rows = sqlx::query(
            "SELECT robot, kind, MAX(uploaded_at) AS newest FROM recordings GROUP BY robot, kind ORDER BY robot, kind",
        )
        .fetch_all(&self.pool)
        .await?;
        rows.iter()
            .map(|r| {
                Ok((
                    (r.try_get("robot")?, r.try_get("kind")?),
                    r.try_get("newest")?,
                ))
            })
            .collect()
    }

    pub async fn robots(&self) -> Result<Vec<String>> {
        let rows = sqlx::query("SELECT DISTINCT robot FROM recordings ORDER BY robot")
            .fetch_all(&self.pool)
            .await?;
        rows.iter().map(|r| Ok(r.try_get("robot")?)).collect()
    }
}

/// A parent job's end from its children's: its result so far (the recordings that could not
/// be read, tables superseded, the children's ids) with every child's groups (each naming the
/// child job that ran it; a child that ended without groups, cancelled or failed before
/// analysing, gives its group with that status), the children's unreadable recordings, and
/// the children's object-store reads added to the parent's. Done when some group was
/// analysed, cancelled when every child was cancelled, else failed (with the children's one
/// error when they all failed alike).
fn gather_children(
    mut result: serde_json::Value,
    kids: &[JobRow],
) -> (&'static str, serde_json::Value, Option<String>) {
    let mut groups = Vec::new();
    let mut failed: Vec<serde_json::Value> = result["failed_recordings"]
        .as_array()
        .cloned()
        .unwrap_or_default();
    // The parent's own reads (each recording's summary) plus its children's; the bytes
    // recorded are the parent's count.
    let mut reads = [
        result["object_store_reads"]["requests"]
            .as_i64()
            .unwrap_or(0),
        result["object_store_reads"]["bytes"].as_i64().unwrap_or(0),
    ];
    for k in kids {
        let r = k.result.clone().unwrap_or_else(|| serde_json::json!({}));
        match r["groups"].as_array() {
            Some(gs) if !gs.is_empty() => groups.extend(gs.iter().map(|g| {
                let mut g = g.clone();
                g["job"] = k.id.clone().into();
                g
            })),
            _ => {
                let mut g = serde_json::json!({ "robot": k.request["group"]["robot"], "kind": k.request["group"]["kind"], "recordings": k.request["recordings"], "status": k.status, "job": k.id });
                if let Some(e) = &k.error {
                    g["error"] = e.clone().into();
                }
                groups.push(g);
            }
        }
        failed.extend(
            r["failed_recordings"]
                .as_array()
                .cloned()
                .unwrap_or_default(),
        );
        for (slot, key) in reads.iter_mut().zip(["requests", "bytes"]) {
            *slot += r["object_store_reads"][key].as_i64().unwrap_or(0);
        }
    }
    let analysed = groups.iter().any(|g| g["status"] == "analysed");
    result["groups"] = groups.into();
    result["failed_recordings"] = failed.into();
    if let Some(o) = result.get_mut("object_store_reads") {
        o["requests"] = reads[0].into();
        o["bytes"] = reads[1].into();
    }
    if analysed {
        ("done", result, None)
    } else if !kids.is_empty() && kids.iter().all(|k| k.status == "cancelled") {
        // Every group was cancelled (one by one, or before any ran): nothing failed.
        (
            "cancelled",
            result,
            Some("every group's job was cancelled".into()),
        )
    } else {
        // When every group failed for the same reason (all gave up, say), the parent says it.
        let errors: std::collections::BTreeSet<&str> =
            kids.iter().filter_map(|k| k.error.as_deref()).collect();
        let error = match errors.iter().next() {
            Some(e) if errors.len() == 1 && kids.iter().all(|k| k.error.is_some()) => {
                format!("no group could be analysed (every group: {e})")
            }
            _ => "no group could be analysed".into(),
        };
        ("failed", result, Some(error))
    }
}

fn is_unique_violation(e: &anyhow::Error) -> bool {
    matches!(e.downcast_ref::<sqlx::Error>(), Some(sqlx::Error::Database(d)) if d.is_unique_violation())
}

pub(crate) fn redact(url: &str) -> String {
    match (url.find("://"), url.find('@')) {
        (Some(a), Some(b)) if b > a => format!("{}://…@{}", &url[..a], &url[b + 1..]),
        _ => url.to_string(),
    }
}
