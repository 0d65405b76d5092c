//! The service: store, HTTP API, background jobs and the nightly reanalysis.

pub mod http;
pub mod jobs;
pub mod openapi;
pub mod report;
pub mod storage;
pub mod store;

use fieldcal_analysis::domain::Registry;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{bail, Context, Result};
use serde::Deserialize;

use store::Store;

/// Service settings: a TOML file (`--config`), then flags, then `DATABASE_URL` and
/// `FIELDCAL_TOKEN` from the environment.
#[derive(Clone, Deserialize)]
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
    /// The write token, configured (config file or `FIELDCAL_TOKEN`); without it the service
    /// uses `DATA/token` (generated at first start) and listens only on loopback addresses.
    pub token: Option<String>,
    /// Time a client has to send a request's headers, and on a kept-alive connection to
    /// start its next request; the connection is closed after it (`"10s"`, `"500ms"`).
    #[serde(deserialize_with = "duration_text")]
    pub header_read_timeout: Duration,
    /// Time a client has to send a JSON body in full, and the longest pause between two
    /// pieces of an upload's body; a 408 after it.
    #[serde(deserialize_with = "duration_text")]
    pub body_timeout: Duration,
    /// Whether `serve` runs a worker (false: API only, `fieldcal worker` processes run jobs).
    pub worker: bool,
    /// How long a worker holds a claimed job without renewing it (`"30s"`): a worker that
    /// dies gives its job back to the others after at most this long.
    #[serde(deserialize_with = "duration_text")]
    pub lease: Duration,
    /// Where recordings and tables are kept: `s3://BUCKET/PREFIX` (an S3-compatible object
    /// store; `AWS_*` variables give endpoint, region and credentials), or none for the data
    /// directory. `FIELDCAL_STORAGE` overrides it.
    pub storage: Option<String>,
}

/// The shortest token `serve` accepts when one is configured.
pub const MIN_TOKEN_LEN: usize = 16;

fn duration_text<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> std::result::Result<Duration, D::Error> {
    let s = String::deserialize(d)?;
    humantime::parse_duration(&s).map_err(|e| {
        serde::de::Error::custom(format!(
            "`{s}` is not a duration like \"10s\" or \"500ms\": {e}"
        ))
    })
}

/// Never the token, nor the database password.
impl std::fmt::Debug for Config {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Config")
            .field("listen", &self.listen)
            .field("data_dir", &self.data_dir)
            .field(
                "database_url",
                &self.database_url.as_deref().map(store::redact),
            )
            .field("schedule", &self.schedule)
            .field("max_upload_mb", &self.max_upload_mb)
            .field("token", &self.token.as_ref().map(|_| "(configured)"))
            .field("header_read_timeout", &self.header_read_timeout)
            .field("body_timeout", &self.body_timeout)
            .field("worker", &self.worker)
            .field("lease", &self.lease)
            .field("storage", &self.storage)
            .finish()
    }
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
            header_read_timeout: Duration::from_secs(30),
            body_timeout: Duration::from_secs(60),
            worker: true,
            lease: jobs::DEFAULT_LEASE,
            storage: None,
        }
    }
}

impl Config {
    pub fn load(path: Option<&Path>) -> Result<Config> {
        let mut c = match path {
            Some(p) => {
                let text = std::fs::read_to_string(p)
                    .with_context(|| format!("reading {}", p.display()))?;
                // The message and the line, not the quoted source: that line may hold the token.
                toml::from_str(&text).map_err(|e| {
                    let line = e
                        .span()
                        .map_or(0, |r| text[..r.start].lines().count().max(1));
                    anyhow::anyhow!(
                        "{} line {line}: {}",
                        p.display(),
                        e.message().trim().replace('\n', "; ")
                    )
                })?
            }
            None => Config::default(),
        };
        if let Ok(url) = std::env::var("DATABASE_URL") {
            if !url.is_empty() {
                c.database_url = Some(url);
            }
        }
        if let Ok(url) = std::env::var(storage::STORAGE_ENV) {
            if !url.is_empty() {
                c.storage = Some(url);
            }
        }
        if let Ok(t) = std::env::var("FIELDCAL_TOKEN") {
            if !t.is_empty() {
                c.token = Some(t);
            }
        }
        Ok(c)
    }

    /// What `serve` refuses before it touches anything: a configured token that is blank or
    /// short, a zero timeout, and an address other than loopback without a configured token
    /// (every address `listen` resolves to must be loopback then).
    pub async fn check_serve(&self) -> Result<()> {
        if let Some(t) = &self.token {
            if t.trim().chars().count() < MIN_TOKEN_LEN {
                bail!("the configured token (FIELDCAL_TOKEN or `token` in the config file) is shorter than {MIN_TOKEN_LEN} characters; use a long random one, e.g. `openssl rand -hex 32`");
            }
        }
        for (key, d) in [
            ("header_read_timeout", self.header_read_timeout),
            ("body_timeout", self.body_timeout),
            ("lease", self.lease),
        ] {
            if d.is_zero() {
                bail!("{key} is zero; give a duration like \"10s\"");
            }
        }
        if self.token.is_none() {
            let addrs: Vec<std::net::SocketAddr> = tokio::net::lookup_host(&self.listen)
                .await
                .with_context(|| format!("listen address {}", self.listen))?
                .collect();
            if let Some(a) = addrs.iter().find(|a| !a.ip().to_canonical().is_loopback()) {
                bail!(
                    "refusing to listen on {} ({}, not a loopback address) without a configured token: \
                     set FIELDCAL_TOKEN in the environment or `token = \"…\"` in the --config file \
                     (at least {MIN_TOKEN_LEN} characters); the generated DATA/token serves loopback addresses only",
                    self.listen,
                    a.ip()
                );
            }
        }
        Ok(())
    }

    pub async fn store(&self) -> Result<Store> {
        Store::open(self.database_url.as_deref(), &self.data_dir).await
    }

    /// Where recordings are kept (see [`storage::Storage`]).
    pub fn storage(&self) -> Result<storage::Storage> {
        storage::Storage::open(&self.data_dir, self.storage.as_deref())
    }

    /// The configured token, else the one saved in the data directory, else a new one
    /// (saved, and the file named on stderr; the token itself is never printed).
    pub fn token(&self) -> Result<String> {
        let (t, notice) = self.token_and_notice()?;
        if let Some(n) = notice {
            eprintln!("{n}");
        }
        Ok(t)
    }

    /// The token, and the line to print when it was generated now.
    fn token_and_notice(&self) -> Result<(String, Option<String>)> {
        if let Some(t) = &self.token {
            return Ok((t.trim().to_string(), None));
        }
        let path = self.token_path();
        if let Ok(t) = std::fs::read_to_string(&path) {
            if !t.trim().is_empty() {
                return Ok((t.trim().to_string(), None));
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
        let mut open = std::fs::OpenOptions::new();
        open.write(true).create(true).truncate(true);
        #[cfg(unix)]
        {
            use std::os::unix::fs::{OpenOptionsExt, PermissionsExt};
            open.mode(0o600);
            // An empty file left before keeps its mode through `open`.
            if path.exists() {
                let _ = std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600));
            }
        }
        std::io::Write::write_all(
            &mut open
                .open(&path)
                .with_context(|| format!("writing {}", path.display()))?,
            format!("{t}\n").as_bytes(),
        )
        .with_context(|| format!("writing {}", path.display()))?;
        Ok((t, Some(token_notice(&path))))
    }

    fn token_path(&self) -> PathBuf {
        self.data_dir.join("token")
    }
}

/// The first-start line about a generated token: where it is, never what it is.
fn token_notice(path: &Path) -> String {
    format!(
        "generated an API token for write endpoints; it is in {} (readable by this user only): \
         send it as `Authorization: Bearer TOKEN`, e.g. curl -H \"Authorization: Bearer $(cat {})\"",
        path.display(),
        path.display()
    )
}

/// The lines `serve` prints when it listens (the token's source, never its value).
fn startup_message(
    cfg: &Config,
    addr: std::net::SocketAddr,
    backend: &str,
    storage: &storage::Storage,
) -> String {
    let mut m = format!(
        "fieldcal service on http://{addr} ({backend} store, data in {})\n",
        cfg.data_dir.display()
    );
    if storage.is_object_store() {
        m += &format!("  recordings:  {}\n", storage.describe());
    }
    m += &format!("  report:      http://{addr}/report\n");
    m += &format!("  API:         http://{addr}/v1/openapi.json\n");
    m += &format!("  calibration: http://{addr}/v1/robots/ROBOT/calibration\n");
    m += &match &cfg.token {
        Some(_) => "  write token: configured (FIELDCAL_TOKEN or the config file)\n".to_string(),
        None => format!("  write token: in {}\n", cfg.token_path().display()),
    };
    if !cfg.schedule.trim().is_empty() {
        m += &format!("  reanalysis:  `{}` (UTC)\n", cfg.schedule);
    }
    if !cfg.worker {
        m += "  jobs:        no worker here (--no-worker): `fieldcal worker` processes run them\n";
    }
    m
}

pub(crate) fn runtime() -> Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?)
}

/// How old a stored upload without a row must be before `serve` removes it at start (see
/// [`storage::Storage::sweep_orphans`]).
const ORPHAN_AGE: std::time::Duration = std::time::Duration::from_secs(24 * 3600);

/// `fieldcal serve`.
pub fn serve(cfg: Config, reg: Arc<Registry>) -> Result<std::process::ExitCode> {
    runtime()?.block_on(async move {
        cfg.check_serve().await?;
        let store = cfg.store().await?;
        let storage = cfg.storage()?;
        storage.check().await?;
        let token = cfg.token()?;
        let swept = storage.sweep_incoming();
        if swept > 0 {
            eprintln!(
                "removed {swept} unfinished upload(s) from {}",
                cfg.data_dir.join("incoming").display()
            );
        }
        {
            // Uploads kept without their row (a service killed between the two), in the
            // background: a large bucket takes one listing request per thousand objects.
            let (store, storage) = (store.clone(), storage.clone());
            tokio::spawn(async move {
                match storage.sweep_orphans(&store, ORPHAN_AGE).await {
                    Ok(gone) if !gone.is_empty() => eprintln!(
                        "removed {} stored upload(s) without a row (older than {}): {}",
                        gone.len(),
                        humantime::format_duration(ORPHAN_AGE),
                        gone.join(", ")
                    ),
                    Ok(_) => {}
                    Err(e) => eprintln!("looking for stored uploads without a row: {e:#}"),
                }
            });
        }
        let wake = Arc::new(tokio::sync::Notify::new());
        let worker_name = cfg.worker.then(store::worker_name);
        if let Some(name) = &worker_name {
            let mut opts = jobs::WorkerOptions::new(cfg.lease);
            opts.name = name.clone();
            jobs::release_dead_local(&store, &opts.name).await?;
            tokio::spawn(jobs::worker(
                store.clone(),
                reg.clone(),
                storage.clone(),
                wake.clone(),
                opts,
            ));
        }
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
            storage: storage.clone(),
            token,
            max_upload_bytes: cfg.max_upload_mb * 1024 * 1024,
            body_timeout: cfg.body_timeout,
            wake,
        });
        let listener = tokio::net::TcpListener::bind(&cfg.listen)
            .await
            .with_context(|| format!("listening on {}", cfg.listen))?;
        let addr = listener.local_addr()?;
        eprint!("{}", startup_message(&cfg, addr, store.backend, &storage));
        http::serve(
            listener,
            http::router(state),
            cfg.header_read_timeout,
            async {
                stop_requested().await;
                eprintln!("stopping");
            },
        )
        .await?;
        if let Some(name) = &worker_name {
            give_back(&store, name).await;
            // Now, not after an analysis on a blocking thread has ended (see `work`).
            std::process::exit(0);
        }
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
        match enqueue_scheduled(&store, next).await {
            Ok(ids) if ids.is_empty() => {
                eprintln!("scheduled reanalysis: nothing new since the last run (or another API process enqueued it)")
            }
            Ok(ids) => {
                eprintln!(
                    "scheduled reanalysis: {} job(s), {}",
                    ids.len(),
                    ids.join(", ")
                );
                wake.notify_one();
            }
            Err(e) => eprintln!("scheduled reanalysis: {e:#}"),
        }
        tokio::time::sleep(std::time::Duration::from_secs(1)).await;
    }
}

/// The scheduled reanalysis at `at`: one job per analysis group, a robot's recordings (or
/// tables) of one kind, that has uploads since its last finished run (a job of that group, of
/// its robot, or of everything), or whose last run was made by another engine version, unless
/// a job that covers it is still queued or running. A robot's groups are jobs of their own so
/// that workers take them in parallel. Job ids name the scheduled time, the robot and the
/// kind, so any number of API processes with the same schedule enqueue each job once. Returns
/// the new jobs' ids.
pub async fn enqueue_scheduled(
    store: &Store,
    at: chrono::DateTime<chrono::Utc>,
) -> Result<Vec<String>> {
    let engine = env!("CARGO_PKG_VERSION");
    let last = store.last_runs().await?;
    // A group whose job is still queued or running gets none more (two jobs of one group
    // would race to be its newest analysis); the next night takes what it missed.
    let busy = store.scopes_with_unfinished_jobs().await?;
    let all = (String::new(), String::new());
    if busy.contains(&all) {
        return Ok(Vec::new());
    }
    let stamp = at.format("%Y%m%dT%H%M%SZ");
    let mut ids = Vec::new();
    for ((robot, kind), newest_upload) in store.groups_last_upload().await? {
        let robot_scope = (robot.clone(), String::new());
        let scope = (robot.clone(), kind.clone());
        if busy.contains(&robot_scope) || busy.contains(&scope) {
            continue;
        }
        let ran = [last.get(&scope), last.get(&robot_scope), last.get(&all)]
            .into_iter()
            .flatten()
            .max_by(|a, b| a.0.cmp(&b.0));
        if let Some((ran_at, ran_engine)) = ran {
            if newest_upload <= *ran_at && ran_engine.as_deref() == Some(engine) {
                continue;
            }
        }
        // Job ids are names the API accepts (at most 200 characters; a kind has at most 64).
        let tag = if robot.len() <= 100 {
            robot.clone()
        } else {
            jobs::hex(&<sha2::Sha256 as sha2::Digest>::digest(robot.as_bytes()))[..16].to_string()
        };
        let id = format!("nightly-{stamp}-{tag}-{kind}");
        let req =
            serde_json::json!({ "robot": robot, "kind": kind, "reason": "scheduled reanalysis" });
        if store.create_job_once(&id, &req).await? {
            ids.push(id);
        }
    }
    Ok(ids)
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
        let storage = cfg.storage()?;
        storage.check().await?;
        let pb = bar(files.len() as u64, "ingesting");
        let mut refused = 0;
        for f in files {
            pb.set_message(f.display().to_string());
            match jobs::admit_local(&store, reg, &storage, f, given).await? {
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
            bail!(
                "nothing to reanalyse: no recordings{} in the store",
                robot
                    .as_ref()
                    .map(|r| format!(" of {r}"))
                    .unwrap_or_default()
            );
        }
        let id = jobs::new_job_id();
        let req = match &robot {
            Some(r) => serde_json::json!({ "robot": r, "reason": "fieldcal reanalyze" }),
            None => serde_json::json!({ "all": true, "reason": "fieldcal reanalyze" }),
        };
        store.create_job(&id, &req).await?;
        // Claim exactly this job (workers may be draining the queue as well).
        let lease = store
            .claim_this_job(&id, &store::worker_name(), cfg.lease)
            .await?
            .context("a worker took the new job first; follow it with GET /v1/jobs/ID")?;
        let pb = bar(1000, "reanalysing");
        let p = pb.clone();
        let progress: jobs::Progress = Arc::new(move |f, stage| {
            p.set_position((f * 1000.0) as u64);
            p.set_message(stage.to_string());
        });
        jobs::run_job(&store, &reg, &cfg.storage()?, &lease, Some(progress), false).await?;
        pb.finish_and_clear();
        let job = store.job(&id).await?.context("job vanished")?;
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({ "job": job }))?
        );
        Ok(if job.status == "done" {
            std::process::ExitCode::SUCCESS
        } else {
            std::process::ExitCode::from(1)
        })
    })
}

/// `fieldcal worker`: run jobs from the store (shared with `serve` and other workers) until
/// Ctrl-C or SIGTERM, or until the queue is empty (`drain`). A job it holds when it is
/// stopped is given back at once.
/// `poll`: how often an idle worker looks for jobs (default [`jobs::WorkerOptions::new`]'s).
pub fn work(
    cfg: Config,
    reg: Arc<Registry>,
    drain: bool,
    poll: Option<Duration>,
) -> Result<std::process::ExitCode> {
    runtime()?.block_on(async move {
        if cfg.lease.is_zero() {
            bail!("lease is zero; give a duration like \"30s\"");
        }
        let store = cfg.store().await?;
        let storage = cfg.storage()?;
        storage.check().await?;
        let mut opts = jobs::WorkerOptions::new(cfg.lease);
        opts.drain = drain;
        if let Some(poll) = poll.filter(|p| !p.is_zero()) {
            opts.poll = poll;
        }
        let name = opts.name.clone();
        jobs::release_dead_local(&store, &name).await?;
        eprintln!(
            "fieldcal worker {name} ({} store, data in {}, recordings in {}, lease {})",
            store.backend,
            cfg.data_dir.display(),
            storage.describe(),
            humantime::format_duration(cfg.lease)
        );
        let run = jobs::worker(
            store.clone(),
            reg,
            storage,
            Arc::new(tokio::sync::Notify::new()),
            opts,
        );
        tokio::select! {
            ran = run => {
                eprintln!("worker {name}: the queue is empty; ran {ran} job(s)");
            }
            _ = stop_requested() => { give_back(&store, &name).await; }
        }
        // Now, not after the analysis running on a blocking thread has ended: the job is back
        // in the queue and nothing of it is written any more (an open transaction is rolled
        // back when the connection closes).
        std::process::exit(0)
    })
}

/// Returns at Ctrl-C or SIGTERM (at Ctrl-C only where SIGTERM cannot be handled).
async fn stop_requested() {
    match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
        Ok(mut term) => {
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = term.recv() => {}
            }
        }
        Err(_) => {
            let _ = tokio::signal::ctrl_c().await;
        }
    }
}

/// A stopped worker's job goes back to the queue now, not when its lease runs out.
async fn give_back(store: &Store, worker: &str) {
    match store.give_back(worker).await {
        Ok(0) => eprintln!("worker {worker}: stopping"),
        Ok(n) => eprintln!("worker {worker}: stopping; gave back {n} running job(s)"),
        Err(e) => eprintln!("worker {worker}: stopping; giving back its job: {e:#}"),
    }
}

#[cfg(test)]
mod lease_tests;
#[cfg(test)]
mod seam_tests;
#[cfg(test)]
mod security_tests;
