//! `fieldcal bench day`: the nightly reanalysis of one robot's trial day, timed.
//!
//! The day is the demo's: one trial of every recorded kind (`datasets/scenarios/demo_*.toml`,
//! their hidden effects included), simulated into a temporary directory, then analysed group
//! by group through the same `run_group` the nightly job and `fieldcal analyze` run.

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Instant;

use anyhow::{Context, Result};
use fieldcal_analysis::domain::{group_inputs, human_bytes, run_group, CsvTables, Input, Registry};
use fieldcal_analysis::sim::Scenario;

/// The goal of issue 15: a robot-day in under a minute on 2 cores.
const GOAL_S: f64 = 60.0;

/// The day's trials, in the order the demo records them.
const DAY: &[&str] = &[
    "demo_laser_box",
    "demo_odometry_runs",
    "demo_marker_sphere",
    "demo_vision_pose",
    "demo_topological",
];

pub fn bench_day(scenarios: &Path, threads: Option<usize>, json: bool) -> Result<ExitCode> {
    let threads = threads.unwrap_or_else(rayon::current_num_threads).max(1);
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()?;
    pool.install(|| day(scenarios, threads, json))
}

fn day(scenarios: &Path, threads: usize, json: bool) -> Result<ExitCode> {
    let reg = Registry::builtin();
    let dir = std::env::temp_dir().join(format!("fieldcal-bench-day-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let result = measure(&reg, scenarios, &dir, threads, json);
    std::fs::remove_dir_all(&dir).ok();
    result
}

/// Simulate the day's trials into `dir` (as `NAME.mcap`, or `ROBOT-NAME.mcap` for
/// `robot = Some((name, seed offset))`: that robot's day, its seeds moved by the offset).
/// Kinds without a domain in this build are left out, with a line on stderr.
pub(crate) fn simulate_day(
    reg: &Registry,
    scenarios: &Path,
    dir: &Path,
    robot: Option<(&str, u64)>,
) -> Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = Vec::new();
    for name in DAY {
        let path = scenarios.join(format!("{name}.toml"));
        let text = std::fs::read_to_string(&path)
            .with_context(|| format!("reading the day's scenario {}", path.display()))?;
        let mut sc = Scenario::from_toml(&text, &path.display().to_string())?;
        if reg.domain_of(sc.kind.as_str()).is_err() {
            eprintln!(
                "{}: trial kind {} has no domain in this build, left out of the day",
                path.display(),
                sc.kind
            );
            continue;
        }
        let file = match robot {
            Some((r, offset)) => {
                sc.robot = r.to_string();
                sc.seed = sc.seed.wrapping_add(offset);
                format!("{r}-{name}.mcap")
            }
            None => format!("{name}.mcap"),
        };
        let out = dir.join(file);
        let summary =
            fieldcal_ingest::write::write_items(&out, reg.simulate(&sc)?, &Default::default())?;
        eprintln!(
            "simulated {} ({} messages)",
            out.file_name().unwrap_or_default().to_string_lossy(),
            summary.messages
        );
        files.push(out);
    }
    Ok(files)
}

fn measure(
    reg: &Registry,
    scenarios: &Path,
    dir: &Path,
    threads: usize,
    json: bool,
) -> Result<ExitCode> {
    // Simulating the day is not part of the nightly run: timed apart.
    let started = Instant::now();
    let files = simulate_day(reg, scenarios, dir, None)?;
    let simulate_s = started.elapsed().as_secs_f64();
    let recorded: u64 = files
        .iter()
        .map(|f| std::fs::metadata(f).map_or(0, |m| m.len()))
        .sum();

    let peak0 = crate::bench::reset_peak_rss();
    let cpu0 = crate::bench::cpu_seconds();
    let started = Instant::now();
    let groups = group_inputs(reg, &files, None)?;
    let out = dir.join("analysis");
    let mut rows = Vec::new();
    for ((kind, robot), paths) in &groups.recordings {
        let t = Instant::now();
        let g = run_group(
            reg,
            kind,
            robot,
            Input::Recordings(paths),
            &out,
            CsvTables::Small,
        )?;
        rows.push(serde_json::json!({
            "kind": kind,
            "domain": g.domain,
            "seconds": t.elapsed().as_secs_f64(),
            "findings": g.header.findings.len(),
            "constants": g.constants.len(),
            "bytes_written": g.bytes_written,
        }));
    }
    let total_s = started.elapsed().as_secs_f64();
    let cpu_s = crate::bench::cpu_seconds() - cpu0;
    let peak_mb = crate::bench::peak_rss_mb();
    let result = serde_json::json!({
        "threads": threads,
        "trials": files.len(),
        "recorded_mb": recorded as f64 / 1e6,
        "simulate_s": simulate_s,
        "analysis_s": total_s,
        "cpu_s": cpu_s,
        "goal_s": GOAL_S,
        "peak_rss_mb": peak_mb,
        "rss_before_mb": peak0,
        "groups": rows,
    });
    if json {
        return crate::bench::print_json(&result);
    }
    for r in &rows {
        println!(
            "{:<16} {:>6.1} s  {} finding(s), {} constant(s), {} written",
            r["kind"].as_str().unwrap_or("?"),
            r["seconds"].as_f64().unwrap_or(f64::NAN),
            r["findings"],
            r["constants"],
            human_bytes(r["bytes_written"].as_u64().unwrap_or(0))
        );
    }
    println!(
        "robot-day reanalysis: {} trial(s), {:.1} MB recorded, analysed in {total_s:.1} s on {threads} thread(s) ({cpu_s:.1} CPU-s; goal under {GOAL_S:.0} s on 2 cores: {}); simulating the day took {simulate_s:.1} s apart; peak resident set {peak_mb:.0} MB",
        files.len(),
        recorded as f64 / 1e6,
        if total_s < GOAL_S { "met" } else { "missed" },
    );
    Ok(ExitCode::SUCCESS)
}
