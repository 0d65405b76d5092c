//! `fieldcal`: record, publish, inspect and simulate trial recordings; analyse them; the
//! service (store, HTTP API, jobs, nightly reanalysis, report); benchmarks.

mod bench;
mod bench_day;
mod bench_fleet;
mod bench_replay;
mod cli_analyze;
mod cli_record;
mod service;

use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::{bail, Context, Result};
use clap::{Parser, Subcommand};
use fieldcal_analysis::domain::{CsvTables, Registry};
use fieldcal_analysis::sim::Scenario;
use fieldcal_ingest::inspect::{self, Inspection};
use fieldcal_ingest::trial::TrialKind;
use fieldcal_ingest::write::{write_items, WriterOptions};

#[derive(Parser)]
#[command(
    name = "fieldcal",
    version,
    about = "Record robot sensor trials to MCAP and recompute what the sensors get wrong"
)]
struct Cli {
    // The domains and their kinds are listed after the commands (from the registry).
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Record a trial from a source into MCAP (Ctrl-C closes the file cleanly).
    Record(cli_record::RecordArgs),
    /// Replay a recording into a recorder over the bridge protocol.
    Publish(cli_record::PublishArgs),
    /// Show topics, counts, time range, trial metadata and a validation report.
    Inspect {
        /// Recordings to inspect.
        #[arg(required = true)]
        files: Vec<PathBuf>,
        #[command(flatten)]
        given: GivenArgs,
        /// Print one JSON document on standard output instead of text.
        #[arg(long)]
        json: bool,
    },
    /// Simulate a trial (deterministic for a given seed) and write it as a recording.
    Simulate {
        /// Trial kind (see the domains listed in `fieldcal --help`).
        kind: String,
        /// Seed of the simulation (default: the scenario's, else 1).
        #[arg(long)]
        seed: Option<u64>,
        #[arg(long)]
        out: PathBuf,
        /// Hidden effect, repeatable: `name:key=value,...` (see docs/effects.md).
        #[arg(long = "effect")]
        effects: Vec<String>,
        /// Scenario TOML with protocol overrides; --seed replaces its seed, --effect adds to its effects.
        #[arg(long)]
        scenario: Option<PathBuf>,
    },
    /// Analyse recordings: find what each sensor gets wrong, fit compensations, write tables.
    Analyze {
        #[arg(required = true)]
        files: Vec<PathBuf>,
        #[command(flatten)]
        given: GivenArgs,
        /// Directory for the tables (Parquet, and CSV for tables of at most 10,000 rows)
        /// and findings.json.
        #[arg(long, default_value = "out/analysis")]
        out: PathBuf,
        /// Print one JSON document `{"analyses": [...]}` on standard output.
        #[arg(long)]
        json: bool,
        /// Write every table as CSV too, the large ones included (e.g. the per-beam table).
        #[arg(long)]
        csv: bool,
    },
    /// Serve the HTTP API and report, run queued jobs and the scheduled reanalysis.
    Serve {
        #[command(flatten)]
        svc: ServiceArgs,
        /// Address to listen on (default 127.0.0.1:8080); one that is not loopback needs a
        /// configured token (FIELDCAL_TOKEN, or `token` in --config).
        #[arg(long)]
        listen: Option<String>,
        /// Reanalysis schedule, cron with seconds in UTC (default `0 0 2 * * *`, nightly 02:00); `off` disables it.
        #[arg(long)]
        schedule: Option<String>,
        /// Upload size limit in MiB (default 4096).
        #[arg(long)]
        max_upload_mb: Option<u64>,
        /// Serve the API only: run no jobs here (`fieldcal worker` processes run them).
        #[arg(long)]
        no_worker: bool,
    },
    /// Run jobs from the store shared with `serve` (PostgreSQL: any number of workers on any
    /// machines; each claimed job is leased, and given back if its worker dies).
    Worker {
        #[command(flatten)]
        svc: ServiceArgs,
        /// How long a claimed job is held without renewal (default 30s; renewed every third).
        #[arg(long, value_parser = humantime::parse_duration)]
        lease: Option<std::time::Duration>,
        /// Stop when no job is queued or running anywhere (a job whose worker died is waited
        /// for until its lease runs out, then run).
        #[arg(long)]
        drain: bool,
        /// How often an idle worker looks for a job another process queued (default 1s).
        #[arg(long, value_parser = humantime::parse_duration)]
        poll: Option<std::time::Duration>,
    },
    /// Store local recordings as an upload would (validated, by content hash).
    Ingest {
        #[command(flatten)]
        svc: ServiceArgs,
        #[arg(required = true)]
        files: Vec<PathBuf>,
        #[command(flatten)]
        given: GivenArgs,
    },
    /// Recompute everything now (or one robot), as the nightly schedule does.
    Reanalyze {
        #[command(flatten)]
        svc: ServiceArgs,
        #[arg(long)]
        robot: Option<String>,
    },
    /// Benchmarks.
    Bench {
        #[command(subcommand)]
        what: bench::BenchWhat,
    },
}

/// Trial metadata for plain rosbag2 recordings (`ros2 bag record -s mcap`) that carry none;
/// recordings with their own `fieldcal.trial` metadata keep it.
#[derive(clap::Args)]
struct GivenArgs {
    /// Trial kind of recordings without fieldcal.trial metadata (see the domains in --help).
    #[arg(long)]
    kind: Option<String>,
    /// Robot of recordings without fieldcal.trial metadata.
    #[arg(long)]
    robot: Option<String>,
    /// Trial id of recordings without fieldcal.trial metadata.
    #[arg(long)]
    trial_id: Option<String>,
    /// environment.json (walls in `map`) for recordings without that attachment.
    #[arg(long)]
    environment: Option<PathBuf>,
}

impl GivenArgs {
    fn given(&self, reg: &Registry) -> Result<Option<fieldcal_ingest::recording::Given>> {
        use fieldcal_ingest::recording::Given;
        match (&self.kind, &self.robot, &self.trial_id) {
            (None, None, None) => {
                if self.environment.is_some() {
                    bail!("--environment goes with --kind, --robot and --trial-id");
                }
                Ok(None)
            }
            (Some(k), Some(r), Some(t)) => {
                reg.domain_of(k).context("--kind")?;
                let env = self.environment.as_deref().map(Given::environment_file).transpose().context("--environment")?;
                Ok(Some(Given::new(k, r, t, env)?))
            }
            _ => bail!("give all of --kind, --robot and --trial-id (for recordings without fieldcal.trial metadata), or none"),
        }
    }
}

/// Where the service keeps its data.
#[derive(clap::Args)]
struct ServiceArgs {
    /// Service config (TOML: listen, data_dir, database_url, schedule, max_upload_mb, token,
    /// header_read_timeout, body_timeout, worker, lease, storage).
    #[arg(long)]
    config: Option<PathBuf>,
    /// Data directory (recordings, tables, the SQLite store, the token); default fieldcal-data.
    /// FIELDCAL_STORAGE=s3://BUCKET/PREFIX (AWS_* variables for endpoint and keys) keeps
    /// recordings and tables in an S3-compatible object store instead.
    #[arg(long)]
    data: Option<PathBuf>,
    /// Store URL (sqlite://… or postgres://…); also DATABASE_URL.
    #[arg(long)]
    database_url: Option<String>,
}

impl ServiceArgs {
    fn config(&self) -> Result<service::Config> {
        let mut c = service::Config::load(self.config.as_deref())?;
        if let Some(d) = &self.data {
            c.data_dir = d.clone();
        }
        if let Some(u) = &self.database_url {
            c.database_url = Some(u.clone());
        }
        Ok(c)
    }
}

fn main() -> ExitCode {
    use clap::CommandFactory;
    // A file-size limit (`ulimit -f`) would kill the process with SIGXFSZ before it could say
    // why; with the signal caught, the write fails with EFBIG: the recorder stops with an error
    // naming it and leaves a readable file, an upload gets 507 and stores nothing.
    if let Err(e) = signal_hook::flag::register(
        signal_hook::consts::SIGXFSZ,
        std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false)),
    ) {
        eprintln!("fieldcal: warning: cannot catch SIGXFSZ: {e}");
    }
    let registry = std::sync::Arc::new(Registry::builtin());
    let help = format!(
        "Analysis domains (kinds of recordings and tables):\n{}",
        registry.help()
    );
    let matches = Cli::command().after_help(help).get_matches();
    let cli = match <Cli as clap::FromArgMatches>::from_arg_matches(&matches) {
        Ok(c) => c,
        Err(e) => e.exit(),
    };
    let reg = registry.clone();
    let result = match cli.command {
        Command::Record(args) => cli_record::record(args),
        Command::Publish(args) => cli_record::publish(args),
        Command::Inspect { files, given, json } => given
            .given(&reg)
            .and_then(|g| inspect_files(&reg, &files, g.as_ref(), json)),
        Command::Simulate {
            kind,
            seed,
            out,
            effects,
            scenario,
        } => simulate(&reg, &kind, seed, &out, effects, scenario),
        Command::Analyze {
            files,
            given,
            out,
            json,
            csv,
        } => given.given(&reg).and_then(|g| {
            let csv = if csv {
                CsvTables::All
            } else {
                CsvTables::Small
            };
            cli_analyze::analyze(&reg, &files, g.as_ref(), &out, json, csv)
        }),
        Command::Serve {
            svc,
            listen,
            schedule,
            max_upload_mb,
            no_worker,
        } => svc.config().and_then(|mut c| {
            if let Some(l) = listen {
                c.listen = l;
            }
            if let Some(s) = schedule {
                c.schedule = if s == "off" { String::new() } else { s };
            }
            if let Some(m) = max_upload_mb {
                c.max_upload_mb = m;
            }
            if no_worker {
                c.worker = false;
            }
            service::serve(c, reg.clone())
        }),
        Command::Worker {
            svc,
            lease,
            drain,
            poll,
        } => svc.config().and_then(|mut c| {
            if let Some(l) = lease {
                c.lease = l;
            }
            service::work(c, reg.clone(), drain, poll)
        }),
        Command::Ingest { svc, files, given } => given.given(&reg).and_then(|g| {
            svc.config()
                .and_then(|c| service::ingest(c, &reg, &files, g.as_ref()))
        }),
        Command::Reanalyze { svc, robot } => svc
            .config()
            .and_then(|c| service::reanalyze(c, reg.clone(), robot)),
        Command::Bench { what } => bench::run(what),
    };
    match result {
        Ok(code) => code,
        Err(e) => {
            eprintln!("fieldcal: error: {}", error_chain(&e));
            ExitCode::from(1)
        }
    }
}

/// An error and its causes, each cause once: the crates' error messages already name their
/// source (`{path}: {source}`), so a cause whose text the message holds is not repeated.
fn error_chain(e: &anyhow::Error) -> String {
    let mut out = e.to_string();
    for cause in e.chain().skip(1) {
        let c = cause.to_string();
        if !out.contains(&c) {
            out.push_str(": ");
            out.push_str(&c);
        }
    }
    out
}

fn simulate(
    reg: &std::sync::Arc<Registry>,
    kind: &str,
    seed: Option<u64>,
    out: &std::path::Path,
    effects: Vec<String>,
    scenario: Option<PathBuf>,
) -> Result<ExitCode> {
    reg.domain_of(kind)?;
    let kind: TrialKind = kind.parse()?;
    let mut sc = match &scenario {
        Some(path) => {
            let sc = Scenario::from_file(path)?;
            if sc.kind != kind {
                bail!(
                    "{}: scenario is a {} trial, the command asks for {kind}",
                    path.display(),
                    sc.kind
                );
            }
            sc
        }
        None => Scenario::new(kind, seed.unwrap_or(1)),
    };
    if let Some(seed) = seed {
        sc.seed = seed;
    }
    sc.effects.extend(effects);
    // Streamed: the simulator runs ahead of the writer by at most 4096 items.
    let stream = reg.clone().simulate_stream(sc.clone(), 4096)?;
    let outcome = stream.outcome();
    let summary = write_items(out, stream, &WriterOptions::default())
        .with_context(|| format!("writing {}", out.display()))?;
    if let Some(e) = outcome.lock().unwrap_or_else(|p| p.into_inner()).take() {
        bail!(
            "simulating {}: {e} ({} is incomplete)",
            sc.kind,
            out.display()
        );
    }
    eprintln!(
        "simulated {} trial (seed {}, effects: {}) → {}: {} messages, {:.2} MB",
        sc.kind,
        sc.seed,
        if sc.effects.is_empty() {
            "none".to_string()
        } else {
            sc.effects.join("; ")
        },
        out.display(),
        summary.messages,
        summary.bytes as f64 / 1e6
    );
    Ok(ExitCode::SUCCESS)
}

fn inspect_files(
    reg: &Registry,
    files: &[PathBuf],
    given: Option<&fieldcal_ingest::recording::Given>,
    json: bool,
) -> Result<ExitCode> {
    let mut all = Vec::new();
    let rules = reg.inspect_rules();
    for f in files {
        use fieldcal_ingest::recording::Recording;
        // What was given applies to recordings without their own trial metadata.
        let rec = match given {
            Some(g)
                if !Recording::has_own_metadata(f)
                    .with_context(|| format!("inspecting {}", f.display()))? =>
            {
                Recording {
                    path: f.clone(),
                    given: Some(g.clone()),
                    source: None,
                }
            }
            _ => Recording::file(f),
        };
        let ins = inspect::inspect_recording(&rec, &rules)
            .with_context(|| format!("inspecting {}", f.display()))?;
        all.push(ins);
    }
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(&serde_json::json!({ "recordings": all }))?
        );
    } else {
        let colour = std::io::stdout().is_terminal();
        for ins in &all {
            print!("{}", render_inspection(ins, colour));
        }
    }
    Ok(if all.iter().all(Inspection::is_valid) {
        ExitCode::SUCCESS
    } else {
        ExitCode::from(2)
    })
}

fn fmt_time(ns: u64) -> String {
    fieldcal_ingest::trial::format_time(std::time::UNIX_EPOCH + std::time::Duration::from_nanos(ns))
}

fn render_inspection(ins: &Inspection, colour: bool) -> String {
    use std::fmt::Write;
    let (red, yellow, green, reset) = if colour {
        ("\x1b[31m", "\x1b[33m", "\x1b[32m", "\x1b[0m")
    } else {
        ("", "", "", "")
    };
    let mut s = String::new();
    let r = &ins.recovery;
    let _ = writeln!(s, "{}", ins.file);
    let _ = writeln!(
        s,
        "  read: {:?}, {} bytes, profile `{}`, library `{}`, {} chunks, {} messages{}{}",
        r.mode,
        r.file_bytes,
        r.profile,
        r.library,
        r.chunks_read,
        r.messages_read,
        if r.unverified_messages > 0 {
            format!(" ({} salvaged unverified)", r.unverified_messages)
        } else {
            String::new()
        },
        if r.complete { "" } else { " (no footer)" }
    );
    if !ins.metadata.is_empty() {
        let _ = writeln!(s, "  trial:");
        for (k, v) in &ins.metadata {
            let _ = writeln!(s, "    {k:<17} {v}");
        }
    }
    if let (Some(a), Some(b)) = (ins.start_ns, ins.end_ns) {
        let _ = writeln!(
            s,
            "  time: {} → {} ({:.1} s)",
            fmt_time(a),
            fmt_time(b),
            (b - a) as f64 * 1e-9
        );
    }
    let _ = writeln!(s, "  topics:");
    for t in &ins.topics {
        let _ = writeln!(
            s,
            "    {:<28} {:<34} {:>8} msgs {:>8.1} Hz {:>10.2} MB",
            t.topic,
            t.type_name,
            t.count,
            t.rate_hz,
            t.bytes as f64 / 1e6
        );
    }
    if !ins.attachments.is_empty() {
        let _ = writeln!(s, "  attachments: {}", ins.attachments.join(", "));
    }
    if !ins.segments.is_empty() {
        let closed = ins.segments.iter().filter(|x| x.end_ns.is_some()).count();
        let _ = writeln!(
            s,
            "  segments: {} ({} closed), ground-truth poses per segment: {}",
            ins.segments.len(),
            closed,
            summarize(ins.segments.iter().map(|x| x.ground_truth_poses))
        );
    }
    for d in &r.damage {
        let _ = writeln!(
            s,
            "  {red}dropped{reset} {} bytes at offset {}: {}",
            d.length, d.offset, d.reason
        );
    }
    for f in &ins.errors {
        let _ = writeln!(s, "  {red}error{reset}   {}", where_what(f));
    }
    for f in &ins.warnings {
        let _ = writeln!(s, "  {yellow}warning{reset} {}", where_what(f));
    }
    if ins.errors.is_empty() {
        let _ = writeln!(
            s,
            "  {green}valid{reset} fieldcal.trial/1 ({} warnings)",
            ins.warnings.len()
        );
    } else {
        let _ = writeln!(
            s,
            "  {red}invalid{reset}: {} errors, {} warnings",
            ins.errors.len(),
            ins.warnings.len()
        );
    }
    s
}

fn summarize(values: impl Iterator<Item = usize>) -> String {
    let mut counts = std::collections::BTreeMap::new();
    for v in values {
        *counts.entry(v).or_insert(0) += 1;
    }
    counts
        .iter()
        .map(|(v, n)| format!("{v} in {n}"))
        .collect::<Vec<_>>()
        .join(", ")
}

fn where_what(f: &inspect::Finding) -> String {
    match (&f.topic, &f.field) {
        (Some(t), Some(fl)) => format!("{t} {fl}: {}", f.message),
        (Some(t), None) => format!("{t}: {}", f.message),
        (None, Some(fl)) => format!("{fl}: {}", f.message),
        (None, None) => f.message.clone(),
    }
}

#[cfg(test)]
mod error_chain_tests {
    use super::error_chain;

    #[test]
    fn each_cause_is_printed_once() {
        let io = || std::io::Error::new(std::io::ErrorKind::NotFound, "No such file");
        // A crate error that names its source already: not repeated.
        let e = anyhow::Error::new(fieldcal_ingest::IngestError::Io {
            path: "/x.mcap".into(),
            source: io(),
        });
        assert_eq!(error_chain(&e), "/x.mcap: No such file");
        // Context that does not: the cause follows it.
        let e = anyhow::Error::new(io()).context("reading /y.csv");
        assert_eq!(error_chain(&e), "reading /y.csv: No such file");
    }
}
