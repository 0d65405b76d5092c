//! `fieldcal bench replay`: the bridge path, `fieldcal publish` → TCP → `fieldcal record
//! --once`, against the Python `mcap` writer copying the same recording file to file, measured
//! in one run on one laser-scan recording.
//!
//! Both sides run as separate processes, as a user runs them. The bridge side is timed by the
//! wall clock from starting `publish` to the recorder's exit (reading the file, framing,
//! TCP, the queue, chunking, zstd, the summary and the final sync included). The Python side is
//! timed inside its script, from opening the source to closing the copy (interpreter start-up
//! excluded), so the ratio errs against fieldcal.

use std::path::{Path, PathBuf};
use std::process::{Command, ExitCode, Stdio};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use fieldcal_ingest::msgs::{LaserScan, RosMessage};
use fieldcal_ingest::record::{self, Envelope, Item, ItemSource, RecorderOptions};
use fieldcal_ingest::trial::{topics, TrialKind, TrialMetadata};
use fieldcal_ingest::write::{
    default_compression_threads, ChunkCompression, TrialWriter, WriterOptions,
};

/// The bridge's goal: this many times the Python copy's message rate.
const GOAL_RATIO: f64 = 3.0;

/// The Python copy: every message of SRC into DST with the `mcap` package's writer (its default
/// chunking and zstd), schemas and channels registered as they first appear. Prints the
/// message count and the seconds it took.
const PY_COPY: &str = r#"
import sys, time
from mcap.reader import make_reader
from mcap.writer import Writer
src, dst = sys.argv[1], sys.argv[2]
t = time.perf_counter()
n = 0
with open(src, "rb") as f, open(dst, "wb") as o:
    reader = make_reader(f)
    writer = Writer(o)
    writer.start()
    schemas, channels = {}, {}
    for schema, channel, message in reader.iter_messages(log_time_order=False):
        if channel.id not in channels:
            sid = 0
            if schema is not None:
                if schema.id not in schemas:
                    schemas[schema.id] = writer.register_schema(schema.name, schema.encoding, schema.data)
                sid = schemas[schema.id]
            channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding, sid, channel.metadata)
        writer.add_message(channels[channel.id], message.log_time, message.data, message.publish_time, message.sequence)
        n += 1
    writer.finish()
    o.flush()
    import os
    os.fsync(o.fileno())
print(n, time.perf_counter() - t)
"#;

/// 512-beam scans at 10 Hz with ranges that vary as a real scan's do (a wall at a few metres
/// plus millimetre noise), so zstd finds what it finds in real scans, not a repeated pattern.
fn scan_items(scans: u64) -> impl Iterator<Item = Item> + Send {
    let t0 = 1_767_600_000_000_000_000u64;
    let mut noise = 0x2545_F491u32;
    (0..scans).map(move |k| {
        let ts = t0 + k * 100_000_000;
        let ranges = (0..512u32)
            .map(|i| {
                noise ^= noise << 13;
                noise ^= noise >> 17;
                noise ^= noise << 5;
                let angle = -std::f32::consts::FRAC_PI_2 + i as f32 * 0.006137;
                2.0 / angle.cos().abs().max(0.3) + (noise % 16) as f32 * 1e-3
            })
            .collect();
        Item::Message(Envelope {
            topic: topics::SCAN.into(),
            type_name: LaserScan::TYPE_NAME.into(),
            stamp_ns: ts,
            data: crate::bench::bench_scan(ts, ranges).to_cdr(),
        })
    })
}

/// Messages in a recording, as fieldcal's reader sees them (the check that a copy is whole).
fn count_messages(path: &Path) -> Result<u64> {
    let mut n = 0u64;
    let contents = fieldcal_ingest::read::read_file(path, |_| n += 1)
        .with_context(|| format!("reading {}", path.display()))?;
    if !contents.report.damage.is_empty() {
        bail!(
            "{} is damaged: {:?}",
            path.display(),
            contents.report.damage
        );
    }
    Ok(n)
}

/// A Python that imports `mcap`: `FIELDCAL_PYTHON`, the project's `.venv`, then `python3`.
fn python_with_mcap() -> Option<PathBuf> {
    let candidates = std::env::var_os("FIELDCAL_PYTHON")
        .map(PathBuf::from)
        .into_iter()
        .chain([PathBuf::from(".venv/bin/python"), PathBuf::from("python3")]);
    for py in candidates {
        let ok = Command::new(&py)
            .args(["-c", "import mcap.writer, zstandard"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        if ok {
            return Some(py);
        }
    }
    None
}

/// A free TCP port on 127.0.0.1 (bound and released; the recorder binds it right after).
fn free_port() -> Result<u16> {
    Ok(std::net::TcpListener::bind("127.0.0.1:0")?
        .local_addr()?
        .port())
}

/// One bridge replay of `src`: seconds from starting `publish` to the recorder's exit.
fn replay_once(exe: &Path, src: &Path, out: &Path, recorder_args: &[&str]) -> Result<f64> {
    let port = free_port()?;
    let addr = format!("tcp:127.0.0.1:{port}");
    let mut recorder = Command::new(exe)
        .args(["record", "--source", &addr, "--once", "--kind"])
        .arg(fieldcal_analysis::laser::KIND)
        .args(["--robot", "bench", "--trial-id", "replay", "--out"])
        .arg(out)
        .args(recorder_args)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .context("starting `fieldcal record`")?;
    // The recorder listens before `publish` connects: publish retries for 10 s.
    let start = Instant::now();
    let publish = Command::new(exe)
        .arg("publish")
        .arg(src)
        .args(["--to", &addr])
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .output()
        .context("running `fieldcal publish`")?;
    if !publish.status.success() {
        recorder.kill().ok();
        bail!(
            "`fieldcal publish` failed: {}",
            String::from_utf8_lossy(&publish.stderr).trim()
        );
    }
    let rec = recorder
        .wait_with_output()
        .context("waiting for `fieldcal record`")?;
    let seconds = start.elapsed().as_secs_f64();
    if !rec.status.success() {
        bail!(
            "`fieldcal record` failed: {}",
            String::from_utf8_lossy(&rec.stderr).trim()
        );
    }
    Ok(seconds)
}

/// Children's resident-set high-water mark (the largest of them), MB.
fn children_peak_rss_mb() -> f64 {
    // SAFETY: getrusage writes one rusage struct into the zeroed value we pass.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    let rc = unsafe { libc::getrusage(libc::RUSAGE_CHILDREN, &mut usage) };
    if rc == 0 {
        usage.ru_maxrss as f64 / 1024.0
    } else {
        f64::NAN
    }
}

/// Every message of `path` as (topic, type, log time, payload), for the writer-alone runs.
type Loaded = Vec<(String, String, u64, Vec<u8>)>;

fn load_messages(path: &Path) -> Result<Loaded> {
    let mut out = Vec::new();
    fieldcal_ingest::read::read_file(path, |m| {
        out.push((
            m.channel.topic.clone(),
            m.channel.type_name.clone(),
            m.log_time_ns,
            m.data.to_vec(),
        ))
    })
    .with_context(|| format!("reading {}", path.display()))?;
    Ok(out)
}

/// Seconds the recorder's writer alone takes to write `messages` into memory (no process,
/// socket, queue or disk): what compression leaves of the bridge's time.
fn writer_alone_s(messages: &Loaded, compression: ChunkCompression, threads: usize) -> Result<f64> {
    let mut options = WriterOptions::uniform(compression);
    options.compression_threads = threads;
    let t = Instant::now();
    let mut w = TrialWriter::new(std::io::Cursor::new(Vec::new()), &options)?;
    for (topic, type_name, log_time_ns, data) in messages {
        let id = w.channel(topic, type_name)?;
        w.write_raw(id, *log_time_ns, *log_time_ns, data)?;
    }
    std::hint::black_box(w.finish()?);
    Ok(t.elapsed().as_secs_f64())
}

pub fn bench_replay(scans: u64, runs: usize, json: bool) -> Result<ExitCode> {
    if scans == 0 || runs == 0 {
        bail!("--scans and --runs must be at least 1");
    }
    let exe = std::env::current_exe().context("finding the fieldcal executable")?;
    let dir = std::env::temp_dir().join(format!("fieldcal-bench-replay-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let result = run_in(&dir, &exe, scans, runs, json);
    std::fs::remove_dir_all(&dir).ok();
    result
}

fn run_in(dir: &Path, exe: &Path, scans: u64, runs: usize, json: bool) -> Result<ExitCode> {
    // The source recording, written by the recorder as a trial would be.
    let src = dir.join("source.mcap");
    let mut opts = RecorderOptions::new(&src);
    opts.metadata = Some(TrialMetadata::new(
        TrialKind::new(fieldcal_analysis::laser::KIND)?,
        "bench",
        "replay",
        std::time::SystemTime::now(),
    ));
    eprintln!("bench replay: writing {scans} laser scans (512 beams, 10 Hz) ...");
    record::record(
        Box::new(ItemSource {
            name: "bench".into(),
            items: scan_items(scans),
            speed: 0.0,
        }),
        &opts,
        Arc::new(AtomicBool::new(false)),
        |_| {},
    )?;
    let src_mb = std::fs::metadata(&src)?.len() as f64 / 1e6;
    let messages = count_messages(&src)?;

    // The bridge, `runs` times: the best run counts (as the Python side's best run). Then the
    // same with chunks stored uncompressed, for scale: what the bridge costs without zstd.
    let mut bridge_s = Vec::new();
    let mut uncompressed_s = Vec::new();
    for k in 0..runs {
        for (args, times) in [
            (&[][..], &mut bridge_s),
            (&["--compression", "*=none"][..], &mut uncompressed_s),
        ] {
            let out = dir.join(format!("replayed_{k}.mcap"));
            times.push(replay_once(exe, &src, &out, args)?);
            let n = count_messages(&out)?;
            if n != messages {
                bail!("the replayed recording holds {n} messages, the source {messages}");
            }
            std::fs::remove_file(&out).ok();
        }
    }
    let uncompressed_best = uncompressed_s.iter().copied().fold(f64::INFINITY, f64::min);
    // The recorder's writer alone, in memory, best of `runs`: zstd on one thread, on as many
    // as the recorder uses by default, and no compression.
    let loaded = load_messages(&src)?;
    let threads = default_compression_threads();
    let writer_best = |c, n| -> Result<f64> {
        let mut best = f64::INFINITY;
        for _ in 0..runs {
            best = best.min(writer_alone_s(&loaded, c, n)?);
        }
        Ok(best)
    };
    let writer_zstd_1_s = writer_best(ChunkCompression::Zstd, 1)?;
    let writer_zstd_n_s = writer_best(ChunkCompression::Zstd, threads)?;
    let writer_none_s = writer_best(ChunkCompression::None, 1)?;
    drop(loaded);
    let bridge_best = bridge_s.iter().copied().fold(f64::INFINITY, f64::min);
    let children_rss_mb = children_peak_rss_mb();

    // The Python copy of the same file.
    let python = python_with_mcap();
    let mut python_s = Vec::new();
    if let Some(py) = &python {
        for k in 0..runs {
            let out = dir.join(format!("python_{k}.mcap"));
            let o = Command::new(py)
                .args(["-c", PY_COPY])
                .arg(&src)
                .arg(&out)
                .output()
                .context("running the Python copy")?;
            if !o.status.success() {
                bail!(
                    "the Python copy failed: {}",
                    String::from_utf8_lossy(&o.stderr).trim()
                );
            }
            let text = String::from_utf8_lossy(&o.stdout);
            let mut it = text.split_whitespace();
            let (n, s): (u64, f64) = match (it.next(), it.next()) {
                (Some(n), Some(s)) => (n.parse()?, s.parse()?),
                _ => bail!("the Python copy printed `{}`", text.trim()),
            };
            if n != messages || count_messages(&out)? != messages {
                bail!("the Python copy holds {n} messages, the source {messages}");
            }
            python_s.push(s);
            std::fs::remove_file(&out).ok();
        }
    }
    let python_best = python_s.iter().copied().fold(f64::INFINITY, f64::min);
    let bridge_rate = messages as f64 / bridge_best;
    let python_rate = (!python_s.is_empty()).then(|| messages as f64 / python_best);
    let ratio = python_rate.map(|p| bridge_rate / p);
    let result = serde_json::json!({
        "messages": messages,
        "source_mb": src_mb,
        "runs": runs,
        "bridge_seconds": bridge_s,
        "bridge_msg_per_s": bridge_rate,
        "bridge_mb_per_s": src_mb / bridge_best,
        "python_seconds": python_s,
        "python_msg_per_s": python_rate,
        "ratio": ratio,
        "goal_ratio": GOAL_RATIO,
        "bridge_uncompressed_seconds": uncompressed_s,
        "writer_alone_zstd_1_thread_s": writer_zstd_1_s,
        "writer_alone_zstd_threads": threads,
        "writer_alone_zstd_s": writer_zstd_n_s,
        "writer_alone_uncompressed_s": writer_none_s,
        "children_peak_rss_mb": children_rss_mb,
    });
    if json {
        println!("{}", serde_json::to_string_pretty(&result)?);
    } else {
        println!("bench replay: {messages} laser scans ({src_mb:.1} MB), best of {runs} run(s)");
        println!(
            "  fieldcal publish -> TCP -> record --once: {bridge_rate:.0} msg/s ({:.2} s, {:.1} MB/s; runs {})",
            bridge_best,
            src_mb / bridge_best,
            bridge_s.iter().map(|s| format!("{s:.2}")).collect::<Vec<_>>().join(", ")
        );
        match (python_rate, ratio) {
            (Some(p), Some(r)) => {
                println!(
                    "  Python mcap writer copying the file: {p:.0} msg/s ({python_best:.2} s; runs {})",
                    python_s.iter().map(|s| format!("{s:.2}")).collect::<Vec<_>>().join(", ")
                );
                println!(
                    "  ratio {r:.2}x (goal {GOAL_RATIO:.0}x: {})",
                    if r >= GOAL_RATIO { "met" } else { "not met" }
                );
            }
            _ => println!(
                "  no Python with the `mcap` and `zstandard` packages (FIELDCAL_PYTHON, .venv, python3): the comparison is skipped"
            ),
        }
        let scale = |s: f64| match python_best.is_finite() {
            true => format!(", {:.2}x the Python copy", python_best / s),
            false => String::new(),
        };
        println!(
            "  the same with chunks stored uncompressed (--compression '*=none'): {:.0} msg/s ({uncompressed_best:.2} s{})",
            messages as f64 / uncompressed_best,
            scale(uncompressed_best)
        );
        println!(
            "  the recorder's writer alone, in memory: zstd {writer_zstd_1_s:.2} s on 1 thread, {writer_zstd_n_s:.2} s on {threads}; uncompressed {writer_none_s:.2} s"
        );
        println!("  peak resident set of the largest child process: {children_rss_mb:.0} MB");
    }
    Ok(ExitCode::SUCCESS)
}
