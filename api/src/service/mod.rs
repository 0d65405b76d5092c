//! The service: store, HTTP API, background jobs and the nightly reanalysis.

pub mod http;
pub mod jobs;
pub mod openapi;
pub mod report;
pub mod store;

use fieldcal_analysis::domain::Registry;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::Arc;

use anyhow::{bail, Context, Result};
use serde::Deserialize;

use store::Store;

/// Service settings: a TOML file (`--config`), then flags, then `DATABASE_URL` and
/// `FIELDCAL_TOKEN` from the environment.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    pub listen: String,
    pub data_dir: PathBuf,
    /// `sqlite://…` or `postgres://…`; default SQLite in the data directory.
    pub database_url: Option<String>,
    /// Reanalysis schedule, cron with seconds (`sec min hour day month weekday`, UTC);
    /// empty disables it.
    pub schedule: String,
    pub max_upload_mb: u64,
    pub token: Option<String>,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            listen: "127.0.0.1:8080".into(),
            data_dir: "fieldcal-data".into(),
            database_url: None,
            schedule: "0 0 2 * * *".into(),
            max_upload_mb: 4096,
            token: None,
        }
    }
}

impl Config {
    pub fn load(path: Option<&Path>) -> Result<Config> {
        let mut c = match path {
            Some(p) => toml::from_str(
                &std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?,
            )
            .with_context(|| format!("{}", p.display()))?,
            None => Config::default(),
        };
        if let Ok(url) = std::env::var("DATABASE_URL") {
            if !url.is_empty() {
                c.database_url = Some(url);
            }
        }
        if let Ok(t) = std::env::var("FIELDCAL_TOKEN") {
            if !t.is_empty() {
                c.token = Some(t);
            }
        }
        Ok(c)
    }

    pub async fn store(&self) -> Result<Store> {
        Store::open(self.database_url.as_deref(), &self.data_dir).await
    }

    /// The configured token, else the one saved in the data directory, else a new one
    /// (saved, and printed once).
    pub fn token(&self) -> Result<String> {
        if let Some(t) = &self.token {
            return Ok(t.clone());
        }
        let path = self.data_dir.join("token");
        if let Ok(t) = std::fs::read_to_string(&path) {
            if !t.trim().is_empty() {
                return Ok(t.trim().to_string());
            }
        }
        std::fs::create_dir_all(&self.data_dir)?;
        let t = format!(
            "{}{}{}{}",
            jobs::random_id(),
            jobs::random_id(),
            jobs::random_id(),
            jobs::random_id()
        );
        std::fs::write(&path, format!("{t}\n"))
            .with_context(|| format!("writing {}", path.display()))?;
        #[cfg(unix)]
        {
            use std::os::unix::fs::PermissionsExt;
            let _ = std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600));
        }
        eprintln!(
            "generated an API token for write endpoints (saved in {}):\n  {t}",
            path.display()
        );
        Ok(t)
    }
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?)
}

/// `fieldcal serve`.
pub fn serve(cfg: Config, reg: Arc<Registry>) -> Result<std::process::ExitCode> {
    runtime()?.block_on(async move {
        let store = cfg.store().await?;
        let token = cfg.token()?;
        let swept = jobs::sweep_incoming(&cfg.data_dir);
        if swept > 0 {
            eprintln!(
                "removed {swept} unfinished upload(s) from {}",
                cfg.data_dir.join("incoming").display()
            );
        }
        let requeued = store.requeue_interrupted().await?;
        if requeued > 0 {
            eprintln!(
                "{requeued} job(s) were running when the service stopped; they will be retried"
            );
        }
        let wake = Arc::new(tokio::sync::Notify::new());
        tokio::spawn(jobs::worker(
            store.clone(),
            reg.clone(),
            cfg.data_dir.clone(),
            wake.clone(),
        ));
        if !cfg.schedule.trim().is_empty() {
            let schedule = cron::Schedule::from_str(&cfg.schedule).with_context(|| {
                format!(
                    "schedule `{}` (cron with seconds: sec min hour day month weekday)",
                    cfg.schedule
                )
            })?;
            tokio::spawn(nightly(store.clone(), schedule, wake.clone()));
        }
        let state = Arc::new(http::AppState {
            store: store.clone(),
            registry: reg,
            data_dir: cfg.data_dir.clone(),
            token,
            max_upload_bytes: cfg.max_upload_mb * 1024 * 1024,
            wake,
        });
        let listener = tokio::net::TcpListener::bind(&cfg.listen)
            .await
            .with_context(|| format!("listening on {}", cfg.listen))?;
        let addr = listener.local_addr()?;
        eprintln!(
            "fieldcal service on http://{addr} ({} store, data in {})",
            store.backend,
            cfg.data_dir.display()
        );
        eprintln!("  report:      http://{addr}/report");
        eprintln!("  API:         http://{addr}/v1/openapi.json");
        eprintln!("  calibration: http://{addr}/v1/robots/ROBOT/calibration");
        if !cfg.schedule.trim().is_empty() {
            eprintln!("  reanalysis:  `{}` (UTC)", cfg.schedule);
        }
        axum::serve(listener, http::router(state))
            .with_graceful_shutdown(async {
                let _ = tokio::signal::ctrl_c().await;
                eprintln!("stopping");
            })
            .await?;
        Ok(std::process::ExitCode::SUCCESS)
    })
}

async fn nightly(store: Store, schedule: cron::Schedule, wake: Arc<tokio::sync::Notify>) {
    loop {
        let Some(next) = schedule.upcoming(chrono::Utc).next() else {
            return;
        };
        let wait = (next - chrono::Utc::now()).to_std().unwrap_or_default();
        tokio::time::sleep(wait).await;
        let id = jobs::new_job_id();
        match store
            .create_job(
                &id,
                &serde_json::json!({ "all": true, "reason": "scheduled reanalysis" }),
            )
            .await
        {
            Ok(()) => {
                eprintln!("scheduled reanalysis: job {id}");
                wake.notify_one();
            }
            Err(e) => eprintln!("scheduled reanalysis: {e:#}"),
        }
        tokio::time::sleep(std::time::Duration::from_secs(1)).await;
    }
}

fn bar(len: u64, what: &str) -> indicatif::ProgressBar {
    let b = indicatif::ProgressBar::new(len);
    b.set_style(
        indicatif::ProgressStyle::with_template(
            "{prefix} [{bar:30}] {pos}/{len} {msg} ({elapsed})",
        )
        .expect("template")
        .progress_chars("=> "),
    );
    b.set_prefix(what.to_string());
    b
}

/// A line above the progress bar, or on stderr when there is no terminal to draw it on (a
/// hidden bar drops its lines).
fn say(pb: &indicatif::ProgressBar, line: String) {
    if pb.is_hidden() {
        eprintln!("{line}");
    } else {
        pb.println(line);
    }
}

/// `fieldcal ingest`: admit local recordings into the store (as an upload would).
pub fn ingest(
    cfg: Config,
    reg: &Registry,
    files: &[PathBuf],
    given: Option<&fieldcal_ingest::recording::Given>,
) -> Result<std::process::ExitCode> {
    runtime()?.block_on(async move {
        let store = cfg.store().await?;
        let pb = bar(files.len() as u64, "ingesting");
        let mut refused = 0;
        for f in files {
            pb.set_message(f.display().to_string());
            match jobs::admit_local(&store, reg, &cfg.data_dir, f, given).await? {
                Ok((row, new)) => say(
                    &pb,
                    format!(
                        "{} {} → {} ({} {})",
                        if new { "stored" } else { "already stored" },
                        f.display(),
                        &row.id[..12],
                        row.kind,
                        row.robot
                    ),
                ),
                Err(rej) => {
                    refused += 1;
                    say(&pb, format!("REFUSED {}: {rej}", f.display()));
                }
            }
            pb.inc(1);
        }
        pb.finish_and_clear();
        Ok(if refused > 0 {
            std::process::ExitCode::from(2)
        } else {
            std::process::ExitCode::SUCCESS
        })
    })
}

/// `fieldcal reanalyze`: recompute everything (or one robot) now, as the schedule does,
/// with a progress bar; for external schedulers (cron, systemd timers).
pub fn reanalyze(
    cfg: Config,
    reg: Arc<Registry>,
    robot: Option<String>,
) -> Result<std::process::ExitCode> {
    runtime()?.block_on(async move {
        let store = cfg.store().await?;
        if store.recordings(robot.as_deref()).await?.is_empty() {
            bail!("nothing to reanalyse: no recordings{} in the store", robot.as_ref().map(|r| format!(" of {r}")).unwrap_or_default());
        }
        let id = jobs::new_job_id();
        let req = match &robot {
            Some(r) => serde_json::json!({ "robot": r, "reason": "fieldcal reanalyze" }),
            None => serde_json::json!({ "all": true, "reason": "fieldcal reanalyze" }),
        };
        store.create_job(&id, &req).await?;
        // Claim exactly this job (a running service may be draining the queue as well).
        sqlx::query("UPDATE jobs SET status = 'running', attempts = attempts + 1, updated_at = $1 WHERE id = $2 AND status = 'queued'").bind(store::now()).bind(&id).execute(&store.pool).await?;
        let job = store.job(&id).await?.context("job vanished")?;
        let pb = bar(1000, "reanalysing");
        let p = pb.clone();
        let progress: jobs::Progress = Arc::new(move |f, stage| {
            p.set_position((f * 1000.0) as u64);
            p.set_message(stage.to_string());
        });
        jobs::run_job(&store, &reg, &cfg.data_dir, &job, Some(progress)).await?;
        pb.finish_and_clear();
        let job = store.job(&id).await?.context("job vanished")?;
        println!("{}", serde_json::to_string_pretty(&serde_json::json!({ "job": job }))?);
        Ok(if job.status == "done" { std::process::ExitCode::SUCCESS } else { std::process::ExitCode::from(1) })
    })
}

#[cfg(test)]
mod seam_tests;
