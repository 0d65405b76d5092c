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
const JOB_COLS: &str =
    "id, request, status, progress, stage, attempts, result, error, created_at, updated_at";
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

    /// After a restart: jobs that were running are queued again (and will be retried).
    pub async fn requeue_interrupted(&self) -> Result<u64> {
        let r = sqlx::query("UPDATE jobs SET status = 'queued', stage = 'requeued after a restart', updated_at = $1 WHERE status = 'running'").bind(now()).execute(&self.pool).await?;
        Ok(r.rows_affected())
    }

    /// Claim the oldest queued job (atomically: only one worker wins it).
    pub async fn claim_job(&self) -> Result<Option<JobRow>> {
        loop {
            let Some(r) = sqlx::query(
                "SELECT id FROM jobs WHERE status = 'queued' ORDER BY created_at, id LIMIT 1",
            )
            .fetch_optional(&self.pool)
            .await?
            else {
                return Ok(None);
            };
            let id: String = r.try_get("id")?;
            let done = sqlx::query("UPDATE jobs SET status = 'running', attempts = attempts + 1, stage = 'starting', updated_at = $1 WHERE id = $2 AND status = 'queued'").bind(now()).bind(&id).execute(&self.pool).await?;
            if done.rows_affected() == 1 {
                return self.job(&id).await;
            }
        }
    }

    pub async fn job_progress(&self, id: &str, progress: f64, stage: &str) -> Result<()> {
        sqlx::query("UPDATE jobs SET progress = $1, stage = $2, updated_at = $3 WHERE id = $4")
            .bind(progress)
            .bind(stage)
            .bind(now())
            .bind(id)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    pub async fn finish_job(
        &self,
        id: &str,
        status: &str,
        result: &serde_json::Value,
        error: Option<&str>,
    ) -> Result<()> {
        sqlx::query("UPDATE jobs SET status = $1, progress = 1, stage = $2, result = $3, error = $4, updated_at = $5 WHERE id = $6")
            .bind(status)
            .bind(status)
            .bind(result.to_string())
            .bind(error)
            .bind(now())
            .bind(id)
            .persistent(false)
            .execute(&self.pool)
            .await?;
        Ok(())
    }

    /// Store one analysis document with its findings; returns its id.
    pub async fn insert_analysis(
        &self,
        job_id: &str,
        robot: &str,
        kind: &str,
        doc: &serde_json::Value,
        tables: &serde_json::Value,
    ) -> Result<String> {
        let id = format!("{job_id}-{robot}-{kind}");
        let t = now();
        let mut tx = self.pool.begin().await?;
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
    /// the version in force (or there is none). Returns the new version, if any.
    pub async fn offer_constant(
        &self,
        robot: &str,
        c: &Constant,
        provenance: &serde_json::Value,
        job_id: &str,
    ) -> Result<Option<i64>> {
        let (name, value, ci95, valid_for) = (c.name.as_str(), c.value, c.ci95, &c.valid_for);
        let t = now();
        let current = self.constant_at(robot, name, None).await?;
        // A new version when the value leaves the interval in force, or its status changes
        // (a hypothesis confirmed as a finding, or a finding no longer supported).
        let moved = current
            .as_ref()
            .is_none_or(|k| value < k.ci95[0] || value > k.ci95[1] || k.status != c.status);
        let new_version = moved.then(|| current.as_ref().map_or(1, |c| c.version + 1));
        let mut tx = self.pool.begin().await?;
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
        sqlx::query("DELETE FROM drift WHERE robot = $1 AND name = $2 AND job_id = $3")
            .bind(robot)
            .bind(name)
            .bind(job_id)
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

    pub async fn robots(&self) -> Result<Vec<String>> {
        let rows = sqlx::query("SELECT DISTINCT robot FROM recordings ORDER BY robot")
            .fetch_all(&self.pool)
            .await?;
        rows.iter().map(|r| Ok(r.try_get("robot")?)).collect()
    }
}

pub(crate) fn redact(url: &str) -> String {
    match (url.find("://"), url.find('@')) {
        (Some(a), Some(b)) if b > a => format!("{}://…@{}", &url[..a], &url[b + 1..]),
        _ => url.to_string(),
    }
}
