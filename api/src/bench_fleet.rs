//! `fieldcal bench fleet` (`make bench-fleet`): the scheduled reanalysis of a simulated fleet
//! on one PostgreSQL store, by 1, 2, 4… `fieldcal worker` processes on this machine.
//!
//! Every robot records the demo's trial day (`bench day`'s five trials, its seeds moved per
//! robot); the recordings are ingested once per worker count into a fresh database (timed
//! apart), the schedule queues one job per analysis group ([`crate::service::enqueue_scheduled`]:
//! five a robot-day), and W worker processes drain the queue. With `FIELDCAL_STORAGE` set
//! (an S3 endpoint in the `AWS_*` variables), the recordings go to that object store and the
//! workers read them from it. Timed: from starting the workers to the last
//! one's exit; CPU is the workers' (user + system, `getrusage` of the children).

use std::path::Path;
use std::process::{Command, ExitCode, Stdio};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use fieldcal_analysis::domain::Registry;
use sqlx::Row;

use crate::service::{self, store::Store};

pub fn bench_fleet(
    robots: usize,
    workers: &[usize],
    admin_url: Option<String>,
    scenarios: &Path,
    json: bool,
) -> Result<ExitCode> {
    if robots == 0 || workers.is_empty() || workers.contains(&0) {
        bail!("--robots and every --workers count must be at least 1");
    }
    let admin = admin_url
        .or_else(|| std::env::var("FIELDCAL_TEST_PG_URL").ok())
        .or_else(|| std::env::var("DATABASE_URL").ok())
        .filter(|u| u.starts_with("postgres"))
        .context("the fleet benchmark needs a PostgreSQL server: --database-url postgres://USER:PASS@HOST/postgres (a role that may create databases; `make bench-fleet` starts a local one)")?;
    let exe = std::env::current_exe().context("finding the fieldcal executable")?;
    let reg = Registry::builtin();
    let dir = std::env::temp_dir().join(format!("fieldcal-bench-fleet-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let result = run(&reg, &exe, robots, workers, &admin, scenarios, &dir, json);
    std::fs::remove_dir_all(&dir).ok();
    result
}

#[allow(clippy::too_many_arguments)]
fn run(
    reg: &Registry,
    exe: &Path,
    robots: usize,
    workers: &[usize],
    admin: &str,
    scenarios: &Path,
    dir: &Path,
    json: bool,
) -> Result<ExitCode> {
    let started = Instant::now();
    let days = dir.join("days");
    std::fs::create_dir_all(&days)?;
    let mut files = Vec::new();
    for i in 0..robots {
        let robot = format!("fleet-{i:03}");
        files.extend(crate::bench_day::simulate_day(
            reg,
            scenarios,
            &days,
            Some((&robot, 1000 * i as u64)),
        )?);
    }
    let simulate_s = started.elapsed().as_secs_f64();
    let recorded: u64 = files
        .iter()
        .map(|f| std::fs::metadata(f).map_or(0, |m| m.len()))
        .sum();
    eprintln!(
        "simulated {robots} robot-day(s): {} recordings, {:.1} MB, in {simulate_s:.1} s",
        files.len(),
        recorded as f64 / 1e6
    );
    let rt = service::runtime()?;
    let mut rows = Vec::new();
    for &w in workers {
        let db = format!("fieldcal_bench_fleet_{}_{w}", std::process::id());
        let url = format!("{}/{db}", &admin[..admin.rfind('/').unwrap_or(admin.len())]);
        let data = dir.join(format!("data-{w}"));
        rt.block_on(admin_sql(admin, &format!("CREATE DATABASE {db}")))?;
        let row = rt.block_on(one_run(reg, exe, &files, &url, &data, w));
        rt.block_on(admin_sql(
            admin,
            &format!("DROP DATABASE IF EXISTS {db} WITH (FORCE)"),
        ))
        .ok();
        std::fs::remove_dir_all(&data).ok();
        let row = row?;
        eprintln!(
            "{w} worker(s): {} job(s) in {:.1} s, {:.1} CPU-s",
            row["jobs"],
            row["wall_s"].as_f64().unwrap_or(f64::NAN),
            row["cpu_s"].as_f64().unwrap_or(f64::NAN)
        );
        rows.push(row);
    }
    let base =
        rows[0]["wall_s"].as_f64().unwrap_or(f64::NAN) * rows[0]["workers"].as_f64().unwrap_or(1.0);
    for r in rows.iter_mut() {
        let wall = r["wall_s"].as_f64().unwrap_or(f64::NAN);
        r["speedup_vs_one"] = (base / wall).into();
        r["robots_per_hour"] = (robots as f64 * 3600.0 / wall).into();
    }
    let cpu_per_robot = rows
        .iter()
        .map(|r| r["cpu_s"].as_f64().unwrap_or(f64::NAN))
        .fold(f64::NAN, f64::min)
        / robots as f64;
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    let result = serde_json::json!({
        "robots": robots,
        "recordings": files.len(),
        "recorded_mb": recorded as f64 / 1e6,
        "simulate_s": simulate_s,
        "cores": cores,
        "cpu_s_per_robot_day": cpu_per_robot,
        "runs": rows,
    });
    if json {
        return crate::bench::print_json(&result);
    }
    println!(
        "fleet nightly: {robots} robot(s) × a trial day ({} recordings, {:.1} MB) on one PostgreSQL store, {cores} core(s)",
        files.len(),
        recorded as f64 / 1e6
    );
    println!("workers   wall s  speedup  robots/h   CPU-s  db rows written  ingest s");
    for r in &rows {
        println!(
            "{:>7} {:>8.1} {:>8.2} {:>9.0} {:>7.1} {:>16} {:>9.1}",
            r["workers"].as_u64().unwrap_or(0),
            r["wall_s"].as_f64().unwrap_or(f64::NAN),
            r["speedup_vs_one"].as_f64().unwrap_or(f64::NAN),
            r["robots_per_hour"].as_f64().unwrap_or(f64::NAN),
            r["cpu_s"].as_f64().unwrap_or(f64::NAN),
            r["rows_written"].as_i64().unwrap_or(0),
            r["ingest_s"].as_f64().unwrap_or(f64::NAN),
        );
    }
    if let Some(r) = rows
        .last()
        .filter(|r| r["object_store_requests"].as_u64() > Some(0))
    {
        println!(
            "recordings in {}: the jobs read {:.1} MB in {} ranged requests ({:.1} MB recorded)",
            r["storage"].as_str().unwrap_or("?"),
            r["object_store_mb_read"].as_f64().unwrap_or(f64::NAN),
            r["object_store_requests"],
            recorded as f64 / 1e6
        );
    }
    let mb_per_robot = recorded as f64 / 1e6 / robots as f64;
    let rows_per_robot = rows
        .last()
        .and_then(|r| r["rows_written"].as_f64())
        .unwrap_or(f64::NAN)
        / robots as f64;
    println!(
        "per robot-day: {cpu_per_robot:.1} CPU-s, {mb_per_robot:.1} MB read, {rows_per_robot:.0} database rows; \
         one worker keeps {:.1} of {cores} cores busy (rayon inside each analysis), so on this machine the \
         night is bound by its cores: {:.0} robot-days in 8 hours",
        rows[0]["cpu_s"].as_f64().unwrap_or(f64::NAN) / rows[0]["wall_s"].as_f64().unwrap_or(f64::NAN),
        8.0 * 3600.0 * cores as f64 / cpu_per_robot
    );
    Ok(ExitCode::SUCCESS)
}

async fn admin_sql(admin: &str, sql: &str) -> Result<()> {
    sqlx::any::install_default_drivers();
    let pool = sqlx::AnyPool::connect(admin)
        .await
        .with_context(|| format!("connecting to {}", service::store::redact(admin)))?;
    sqlx::query(sql)
        .execute(&pool)
        .await
        .with_context(|| sql.to_string())?;
    pool.close().await;
    Ok(())
}

/// Ingest the fleet's recordings into a fresh store, queue the schedule, and time `w`
/// workers draining it.
async fn one_run(
    reg: &Registry,
    exe: &Path,
    files: &[std::path::PathBuf],
    url: &str,
    data: &Path,
    w: usize,
) -> Result<serde_json::Value> {
    let store = Store::open(Some(url), data).await?;
    // The workers read FIELDCAL_STORAGE too: with it set, the fleet reads from that store.
    let storage = service::storage::Storage::from_env(data)?;
    let t = Instant::now();
    for f in files {
        if let Err(r) = service::jobs::admit_local(&store, reg, &storage, f, None).await? {
            bail!("{}: refused: {r}", f.display());
        }
    }
    let ingest_s = t.elapsed().as_secs_f64();
    let jobs = service::enqueue_scheduled(&store, chrono::Utc::now()).await?;
    let cpu0 = crate::bench::children_cpu_seconds();
    let t = Instant::now();
    let mut children = (0..w)
        .map(|_| {
            Command::new(exe)
                .args(["worker", "--drain", "--data"])
                .arg(data)
                .env("DATABASE_URL", url)
                .stdout(Stdio::null())
                .stderr(Stdio::null())
                .spawn()
                .context("starting `fieldcal worker`")
        })
        .collect::<Result<Vec<_>>>()?;
    for c in children.iter_mut() {
        let st = c.wait()?;
        if !st.success() {
            bail!("a worker exited with {st}");
        }
    }
    let wall_s = t.elapsed().as_secs_f64();
    let cpu_s = crate::bench::children_cpu_seconds() - cpu0;
    let (mut done, mut object_bytes, mut object_requests) = (0, 0u64, 0u64);
    for id in &jobs {
        let j = store.job(id).await?.context("a job vanished")?;
        if j.status != "done" {
            bail!("job {id} ended {}: {:?}", j.status, j.error);
        }
        done += 1;
        let reads = j
            .result
            .as_ref()
            .map(|r| r["object_store_reads"].clone())
            .unwrap_or_default();
        object_bytes += reads["bytes"].as_u64().unwrap_or(0);
        object_requests += reads["requests"].as_u64().unwrap_or(0);
    }
    let mut rows_written = 0i64;
    for table in ["analyses", "findings", "drift", "constant_versions", "jobs"] {
        let r = sqlx::query(&format!("SELECT COUNT(*) AS n FROM {table}"))
            .fetch_one(&store.pool)
            .await?;
        rows_written += r.try_get::<i64, _>("n")?;
    }
    store.pool.close().await;
    Ok(serde_json::json!({
        "workers": w,
        "jobs": done,
        "wall_s": wall_s,
        "cpu_s": cpu_s,
        "ingest_s": ingest_s,
        "rows_written": rows_written,
        "storage": storage.describe(),
        "object_store_mb_read": object_bytes as f64 / 1e6,
        "object_store_requests": object_requests,
    }))
}
