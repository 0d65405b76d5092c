//! `fieldcal record` and `fieldcal publish`.

use std::collections::BTreeMap;
use std::io::{IsTerminal, Write};
use std::net::TcpStream;
use std::path::PathBuf;
use std::process::ExitCode;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use clap::Args;
use fieldcal_analysis::sim::Scenario;
use fieldcal_ingest::frame::{encode, encode_message_into, Frame};
use fieldcal_ingest::read::{read_file_in_log_time_order, read_file_summary};
use fieldcal_ingest::record::{self, ItemSource, RecorderOptions, Source, Status, TcpSource};
use fieldcal_ingest::trial::{TrialKind, TrialMetadata};

#[derive(Args)]
pub struct RecordArgs {
    /// `sim:SCENARIO.toml` (the simulator) or `tcp:HOST:PORT` (listen for bridges).
    #[arg(long)]
    source: String,
    /// Output file (with a split, parts are named OUT_000.mcap, OUT_001.mcap, ...).
    #[arg(long)]
    out: PathBuf,
    /// Replay speed of a sim source relative to real time; 0 = as fast as possible.
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// Trial metadata, for sources that do not send their own (tcp).
    #[arg(long)]
    kind: Option<String>,
    #[arg(long)]
    robot: Option<String>,
    #[arg(long)]
    trial_id: Option<String>,
    /// Start a new file when the current one reaches this size.
    #[arg(long)]
    split_size_mb: Option<f64>,
    /// Start a new file after this many seconds.
    #[arg(long)]
    split_duration_s: Option<f64>,
    /// Close a chunk and flush at least this often (at most 1000 ms: crash safety).
    #[arg(long, default_value_t = 500)]
    flush_interval_ms: u64,
    /// Queue length between source and writer (backpressure beyond it, then counted drops).
    #[arg(long, default_value_t = 4096)]
    queue: usize,
    /// Payload MiB the queue holds at most (camera frames reach it long before 4096
    /// items); backpressure beyond it as beyond `--queue`.
    #[arg(long, default_value_t = 256)]
    queue_mb: u64,
    /// Chunk compression of a topic, TOPIC=none|lz4|zstd (repeatable; `*=METHOD` for every
    /// topic not named). Default: none for sensor_msgs/msg/CompressedImage topics (JPEG and PNG
    /// bytes do not compress again), zstd for every other topic.
    #[arg(long = "compression", value_name = "TOPIC=METHOD")]
    compression: Vec<String>,
    /// Closed chunks compressed at once, each on a thread (more than one only when the
    /// stream is faster than one core compresses). Default: the cores available, at most 4.
    #[arg(long, value_name = "N")]
    compression_threads: Option<usize>,
    /// With a tcp source: stop when a bridge sends its end-of-stream frame.
    #[arg(long)]
    once: bool,
    /// Print the final summary as JSON on standard output.
    #[arg(long)]
    json: bool,
}

pub fn record(args: RecordArgs) -> Result<ExitCode> {
    let stop = Arc::new(AtomicBool::new(false));
    for sig in [signal_hook::consts::SIGINT, signal_hook::consts::SIGTERM] {
        signal_hook::flag::register(sig, stop.clone()).context("installing signal handlers")?;
    }
    let mut opts = RecorderOptions::new(&args.out);
    opts.flush_interval = Duration::from_millis(args.flush_interval_ms);
    opts.queue_capacity = args.queue;
    opts.queue_bytes = args.queue_mb.max(1) << 20;
    for setting in &args.compression {
        opts.writer.set_compression(setting)?;
    }
    if let Some(n) = args.compression_threads {
        if n == 0 {
            bail!("--compression-threads must be at least 1");
        }
        opts.writer.compression_threads = n;
    }
    opts.split_bytes = args.split_size_mb.map(|mb| (mb * 1e6) as u64);
    opts.split_duration = args.split_duration_s.map(Duration::from_secs_f64);
    let mut sim_outcome = None;
    let (source, metadata): (Box<dyn Source>, Option<TrialMetadata>) = match args
        .source
        .split_once(':')
    {
        Some(("sim", path)) => {
            let mut sc = Scenario::from_file(path.as_ref())?;
            if sc.started_at.is_none() {
                sc.started_at = Some("now".into()); // a live recording is stamped with the wall clock
            }
            let stream = Arc::new(fieldcal_analysis::domain::Registry::builtin())
                .simulate_stream(sc, 4096)?;
            sim_outcome = Some(stream.outcome());
            (
                Box::new(ItemSource {
                    name: format!("sim:{path}"),
                    items: stream,
                    speed: args.speed,
                }),
                None,
            )
        }
        Some(("tcp", addr)) => {
            let mut src = TcpSource::bind(addr)?;
            src.stop_after_end = args.once;
            eprintln!(
                "listening on tcp:{} for bridge frames (docs/bridge-protocol.md)",
                src.local_addr()
            );
            let md = match (&args.kind, &args.robot, &args.trial_id) {
                (Some(k), Some(r), Some(t)) => {
                    fieldcal_analysis::domain::Registry::builtin().domain_of(k).context("--kind")?;
                    Some(TrialMetadata::new(k.parse::<TrialKind>()?, r, t, std::time::SystemTime::now()))
                }
                (None, None, None) => None,
                _ => bail!("give all of --kind, --robot and --trial-id, or none (then the bridge must send fieldcal.trial metadata)"),
            };
            (Box::new(src), md)
        }
        _ => bail!(
            "--source `{}`: expected sim:SCENARIO.toml or tcp:HOST:PORT",
            args.source
        ),
    };
    opts.metadata = metadata;
    eprintln!("recording {} → {}", source.describe(), args.out.display());
    let tty = std::io::stderr().is_terminal();
    let mut printer = StatusPrinter::new(tty);
    let stopped = stop.clone();
    let status = record::record(source, &opts, stop, |s| printer.show(s))?;
    printer.done();
    eprintln!("{}", summary(&status));
    // A recording the operator stopped ends the simulation early on purpose; one that ended by
    // itself must have had the whole simulated trial.
    let asked_to_stop = stopped.load(std::sync::atomic::Ordering::SeqCst);
    if let Some(e) = sim_outcome
        .filter(|_| !asked_to_stop)
        .and_then(|o| o.lock().unwrap_or_else(|p| p.into_inner()).take())
    {
        bail!(
            "the simulator stopped early: {e} (the recording holds what was simulated until then)"
        );
    }
    if args.json {
        println!("{}", serde_json::to_string_pretty(&status)?);
    }
    Ok(ExitCode::SUCCESS)
}

fn summary(s: &Status) -> String {
    let mut out = format!(
        "recorded {} messages in {:.1} s, {:.2} MB in {} file(s); dropped {}, frame errors {}\n",
        s.written(),
        s.elapsed_s,
        s.bytes_written as f64 / 1e6,
        s.files.len(),
        s.dropped(),
        s.frame_errors
    );
    for (topic, t) in &s.topics {
        out.push_str(&format!(
            "  {topic:<28} {:<34} written {:>8}  dropped {:>5}  rejected {:>5}\n",
            t.type_name, t.written, t.dropped, t.rejected
        ));
    }
    if let Some(p) = &s.last_problem {
        out.push_str(&format!("  last problem: {p}\n"));
    }
    for f in &s.files {
        out.push_str(&format!("  file: {}\n", f.display()));
    }
    out
}

/// Live status line: redrawn in place on a terminal, a line every 10 s otherwise.
struct StatusPrinter {
    tty: bool,
    last: Option<(Instant, BTreeMap<String, u64>)>,
    calls: u64,
}

impl StatusPrinter {
    fn new(tty: bool) -> Self {
        StatusPrinter {
            tty,
            last: None,
            calls: 0,
        }
    }
    fn show(&mut self, s: &Status) {
        self.calls += 1;
        let now = Instant::now();
        let counts: BTreeMap<String, u64> = s
            .topics
            .iter()
            .map(|(k, v)| (k.clone(), v.written))
            .collect();
        let rates = match &self.last {
            Some((t, prev)) => {
                let dt = now.duration_since(*t).as_secs_f64().max(1e-3);
                counts
                    .iter()
                    .map(|(k, v)| {
                        (
                            k.clone(),
                            (v - prev.get(k).copied().unwrap_or(0)) as f64 / dt,
                        )
                    })
                    .collect()
            }
            None => BTreeMap::new(),
        };
        self.last = Some((now, counts));
        let line = s.line(&rates);
        if self.tty {
            eprint!("\r\x1b[K{line}");
            let _ = std::io::stderr().flush();
        } else if self.calls % 10 == 1 {
            eprintln!("{line}");
        }
    }
    fn done(&self) {
        if self.tty {
            eprintln!();
        }
    }
}

#[derive(Args)]
pub struct PublishArgs {
    /// Recording to replay.
    file: PathBuf,
    /// Recorder address: tcp:HOST:PORT.
    #[arg(long)]
    to: String,
    /// Replay speed relative to the recording; 0 = as fast as possible.
    #[arg(long, default_value_t = 0.0)]
    speed: f64,
}

pub fn publish(args: PublishArgs) -> Result<ExitCode> {
    let Some(addr) = args.to.strip_prefix("tcp:") else {
        bail!("--to `{}`: expected tcp:HOST:PORT", args.to)
    };
    // Metadata and attachments go first, from the summary (no chunk is read for them).
    let summary = read_file_summary(&args.file)
        .with_context(|| format!("reading {}", args.file.display()))?;
    let deadline = Instant::now() + Duration::from_secs(10);
    let stream = loop {
        match TcpStream::connect(addr) {
            Ok(s) => break s,
            Err(e) if Instant::now() < deadline => {
                let _ = e;
                std::thread::sleep(Duration::from_millis(100));
            }
            Err(e) => bail!("cannot connect to tcp:{addr}: {e}"),
        }
    };
    stream.set_nodelay(true).ok();
    let mut w = std::io::BufWriter::with_capacity(256 << 10, stream);
    for (name, map) in &summary.metadata {
        w.write_all(&encode(&Frame::Metadata {
            name: name.clone(),
            map: map.clone(),
        }))?;
    }
    for a in &summary.attachments {
        w.write_all(&encode(&Frame::Attachment {
            name: a.name.clone(),
            media_type: a.media_type.clone(),
            data: a.data.clone(),
        }))?;
    }
    drop(summary);
    // Then the messages in log-time order, each sent as it is read: a recording with a summary
    // is held about one chunk at a time, not whole (read_file_in_log_time_order).
    let start = Instant::now();
    // Pacing counts from the first message handed out (a recording read linearly hands out
    // nothing until it has been read whole).
    let mut first: Option<(u64, Instant)> = None;
    let mut frame = Vec::with_capacity(64 << 10);
    let mut sent = 0u64;
    let mut failed: Option<std::io::Error> = None;
    let contents = read_file_in_log_time_order(&args.file, |m| {
        if failed.is_some() {
            return;
        }
        let (t0, paced_from) = *first.get_or_insert_with(|| (m.log_time_ns, Instant::now()));
        if args.speed > 0.0 {
            let due = Duration::from_secs_f64(
                m.log_time_ns.saturating_sub(t0) as f64 * 1e-9 / args.speed,
            );
            if let Some(wait) = due.checked_sub(paced_from.elapsed()) {
                if let Err(e) = w.flush() {
                    failed = Some(e);
                    return;
                }
                std::thread::sleep(wait);
            }
        }
        frame.clear();
        encode_message_into(
            &mut frame,
            &m.channel.topic,
            &m.channel.type_name,
            m.stamp_ns(),
            m.data,
        );
        match w.write_all(&frame) {
            Ok(()) => sent += 1,
            Err(e) => failed = Some(e),
        }
    })
    .with_context(|| format!("reading {}", args.file.display()))?;
    if let Some(e) = failed {
        // `sent`: frames handed to the socket's buffer, not all of them delivered.
        bail!("sending to tcp:{addr} failed after at most {sent} messages: {e}");
    }
    if !contents.report.damage.is_empty() {
        eprintln!(
            "warning: {} is damaged; published what was recovered",
            args.file.display()
        );
    }
    w.write_all(&encode(&Frame::End))?;
    w.flush()?;
    eprintln!(
        "published {sent} messages from {} to tcp:{addr} in {:.2} s",
        args.file.display(),
        start.elapsed().as_secs_f64()
    );
    Ok(ExitCode::SUCCESS)
}
