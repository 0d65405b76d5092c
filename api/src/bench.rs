//! `fieldcal bench record`: recorder throughput on a realistic sensor mix.

use std::process::ExitCode;
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::Instant;

use anyhow::Result;
use clap::Subcommand;
use fieldcal_ingest::msgs::{CompressedImage, Header, Imu, LaserScan, Odometry, RosMessage};
use fieldcal_ingest::record::{self, Envelope, Item, ItemSource, RecorderOptions};
use fieldcal_ingest::trial::{topics, TrialKind, TrialMetadata};

#[derive(Subcommand)]
pub enum BenchWhat {
    /// Recorder throughput: 512-beam scans at 10 Hz, odometry and gyro at 100 Hz and a camera
    /// (by default 1920x1080 JPEG at 30 Hz), recorded as fast as the machine allows through
    /// `record::record`, against this disk's sequential write rate measured in the same run.
    Record {
        /// Seconds of sensor data to record.
        #[arg(long, default_value_t = 60.0)]
        seconds: f64,
        /// The camera stream: 1920x1080 JPEG at 30 Hz, or 640x480 PNG at 10 Hz.
        #[arg(long, value_enum, default_value_t = BenchCamera::Jpeg1080)]
        camera: BenchCamera,
        /// Chunk compression of a topic, TOPIC=none|lz4|zstd (repeatable, `*=METHOD` for every
        /// topic not named), as `fieldcal record --compression`.
        #[arg(long = "compression", value_name = "TOPIC=METHOD")]
        compression: Vec<String>,
        /// Directory to record into (and to measure the disk in); default the temp directory.
        #[arg(long)]
        dir: Option<std::path::PathBuf>,
        /// Print the result as JSON.
        #[arg(long)]
        json: bool,
    },
    /// Analysis throughput, one core and all cores: laser (scans/s, with and without
    /// decoding), the camera marker (images/s decode + detect + pose, each pipeline alone) and
    /// the chessboard start pose (images/s decode + corners + poses) and topological
    /// localization (updates/s against map size: IMA with zoom against every panorama plus
    /// the Markov update, 72x58).
    Analyze {
        #[arg(long)]
        json: bool,
        /// Only this part (default: all of them).
        #[arg(long, value_enum)]
        only: Option<AnalyzePart>,
        /// Map sizes of the topological localization part (nodes, comma-separated).
        #[arg(long, value_delimiter = ',', default_value = "8,15,100,1000")]
        nodes: Vec<usize>,
    },
    /// The nightly reanalysis of one robot's trial day: the demo's laser-box, odometry,
    /// marker, chessboard start-pose and topological trials (simulated first, timed apart),
    /// analysed as the nightly job does; goal under 60 s on 2 cores.
    Day {
        /// Rayon threads (default: every core).
        #[arg(long)]
        threads: Option<usize>,
        /// Directory of the day's scenarios (`demo_KIND.toml`).
        #[arg(long, default_value = "datasets/scenarios")]
        scenarios: std::path::PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// The bridge: `publish` -> TCP -> `record --once` replaying a laser-scan recording,
    /// against the Python `mcap` writer copying the same file, in one run (goal 3x its rate).
    Replay {
        /// Laser scans in the recording (512 beams at 10 Hz).
        #[arg(long, default_value_t = 27_000)]
        scans: u64,
        /// Runs of each side (the best counts).
        #[arg(long, default_value_t = 3)]
        runs: usize,
        #[arg(long)]
        json: bool,
    },
    /// The scheduled reanalysis of a simulated fleet (every robot a trial day, as `bench
    /// day`) on one PostgreSQL store by 1, 2, 4… `fieldcal worker` processes: wall time,
    /// scaling, CPU per robot-day, database rows written.
    Fleet {
        /// Robots, each with the demo's trial day.
        #[arg(long, default_value_t = 4)]
        robots: usize,
        /// Worker counts to run, one after another (comma-separated).
        #[arg(long, value_delimiter = ',', default_value = "1,2,4")]
        workers: Vec<usize>,
        /// An admin URL of the PostgreSQL server (the benchmark creates and drops its own
        /// databases); default FIELDCAL_TEST_PG_URL, then DATABASE_URL.
        #[arg(long)]
        database_url: Option<String>,
        /// Directory of the day's scenarios (`demo_KIND.toml`).
        #[arg(long, default_value = "datasets/scenarios")]
        scenarios: std::path::PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// Detection limits and false-claim rate of the engine on each domain's standard design
    /// (`datasets/scenarios/demo_KIND.toml` without its effects), through the simulator.
    Power {
        /// Only this domain (default: every domain that offers a power study).
        #[arg(long)]
        domain: Option<String>,
        /// Seeds per magnitude (0: the false-claim rate only).
        #[arg(long, default_value_t = 50)]
        seeds: u64,
        /// Clean seeds for the false-claim rate.
        #[arg(long, default_value_t = 100)]
        null_seeds: u64,
        /// Write the tables into docs/effects.md and datasets/power/DOMAIN.json.
        #[arg(long)]
        write: bool,
    },
}

/// The camera stream of `bench record`.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum BenchCamera {
    /// 1920x1080 JPEG at 30 Hz (16 distinct frames of 200-400 KB).
    Jpeg1080,
    /// 640x480 PNG at 10 Hz.
    Png480,
}

/// The parts of `bench analyze`.
#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum AnalyzePart {
    Laser,
    Camera,
    Chessboard,
    Topological,
}

pub fn run(what: BenchWhat) -> Result<ExitCode> {
    match what {
        BenchWhat::Record {
            seconds,
            camera,
            compression,
            dir,
            json,
        } => bench_record(seconds, camera, &compression, dir, json),
        BenchWhat::Analyze { json, only, nodes } => bench_analyze(json, only, &nodes),
        BenchWhat::Day {
            threads,
            scenarios,
            json,
        } => crate::bench_day::bench_day(&scenarios, threads, json),
        BenchWhat::Fleet {
            robots,
            workers,
            database_url,
            scenarios,
            json,
        } => crate::bench_fleet::bench_fleet(robots, &workers, database_url, &scenarios, json),
        BenchWhat::Replay { scans, runs, json } => {
            crate::bench_replay::bench_replay(scans, runs, json)
        }
        BenchWhat::Power {
            domain,
            seeds,
            null_seeds,
            write,
        } => bench_power(domain.as_deref(), seeds, null_seeds, write),
    }
}

/// `fieldcal bench power`: one table per domain, printed as markdown; `--write` puts each
/// into `docs/effects.md` (between `<!-- power:DOMAIN -->` and `<!-- /power:DOMAIN -->`) and
/// `datasets/power/DOMAIN.json` (what the report serves).
fn bench_power(only: Option<&str>, seeds: u64, null_seeds: u64, write: bool) -> Result<ExitCode> {
    use anyhow::Context;
    use fieldcal_analysis::power::{self, PowerOptions};
    use fieldcal_analysis::sim::Scenario;
    let reg = fieldcal_analysis::domain::Registry::builtin();
    let opts = PowerOptions {
        seeds,
        null_seeds,
        ..Default::default()
    };
    let mut done = 0;
    for kind in reg.recording_kinds() {
        let (_, domain) = reg.domain_of(&kind)?;
        if only.is_some_and(|d| d != domain.name()) {
            continue;
        }
        let path = format!("datasets/scenarios/demo_{kind}.toml");
        let Ok(text) = std::fs::read_to_string(&path) else {
            eprintln!("{kind}: no standard design at {path}; skipped");
            continue;
        };
        let mut design = Scenario::from_toml_in(&text, &path, &reg)?;
        design.effects.clear();
        let started = Instant::now();
        let progress =
            |line: &str| eprintln!("  [{:>6.0} s] {line}", started.elapsed().as_secs_f64());
        eprintln!(
            "power study of {} on {path} ({seeds} seeds per magnitude, {null_seeds} clean)…",
            domain.name()
        );
        let table = match power::measure(&reg, &design, &path, &opts, &progress) {
            Ok(t) => t,
            Err(e) if only.is_none() => {
                eprintln!("  {}: {e}; skipped", domain.name());
                continue;
            }
            Err(e) => return Err(e.into()),
        };
        let md = power::markdown(&table);
        println!("## {}\n\n{md}", domain.name());
        if write {
            std::fs::create_dir_all("datasets/power")?;
            let json_path = format!("datasets/power/{}.json", domain.name());
            std::fs::write(&json_path, serde_json::to_string_pretty(&table)? + "\n")
                .with_context(|| json_path.clone())?;
            let docs = std::fs::read_to_string("docs/effects.md").context("docs/effects.md")?;
            let (open, close) = (
                format!("<!-- power:{} -->", domain.name()),
                format!("<!-- /power:{} -->", domain.name()),
            );
            let (Some(a), Some(b)) = (docs.find(&open), docs.find(&close)) else {
                anyhow::bail!("docs/effects.md has no {open} … {close} block for the table");
            };
            let new = format!("{}{open}\n{md}{}", &docs[..a], &docs[b..]);
            std::fs::write("docs/effects.md", new)?;
            eprintln!("  wrote {json_path} and the table in docs/effects.md");
        }
        done += 1;
    }
    if done == 0 {
        anyhow::bail!("no domain's power study ran (domain {only:?})");
    }
    Ok(ExitCode::SUCCESS)
}

/// `bench analyze`: every part, or `only` one, then one table (or JSON) of them all.
fn bench_analyze(json: bool, only: Option<AnalyzePart>, nodes: &[usize]) -> Result<ExitCode> {
    let dir = std::env::temp_dir().join(format!("fieldcal-bench-analyze-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let want = |part: AnalyzePart| only.is_none_or(|o| o == part);
    // Each part with the peak resident set it reached (its rows carry `peak_rss_mb`).
    let measured = |rows: Result<Vec<serde_json::Value>>| -> Result<Vec<serde_json::Value>> {
        let mut rows = rows?;
        let peak = peak_rss_mb();
        for r in &mut rows {
            if let Some(o) = r.as_object_mut() {
                o.insert("peak_rss_mb".into(), peak.into());
            }
        }
        Ok(rows)
    };
    let rows = if want(AnalyzePart::Laser) {
        reset_peak_rss();
        measured(bench_laser(&dir))?
    } else {
        Vec::new()
    };
    let camera = if want(AnalyzePart::Camera) {
        reset_peak_rss();
        measured(bench_camera(&dir))?
    } else {
        Vec::new()
    };
    let boards = if want(AnalyzePart::Chessboard) {
        reset_peak_rss();
        measured(bench_chessboard(&dir))?
    } else {
        Vec::new()
    };
    let topo = if want(AnalyzePart::Topological) {
        reset_peak_rss();
        measured(bench_topological(nodes))?
    } else {
        Vec::new()
    };
    std::fs::remove_dir_all(&dir).ok();
    print_analyze(json, &rows, &camera, &boards, &topo)
}

/// Laser analysis throughput on the full DTU protocol (27 poses x 10 scans + 19 headings x
/// 50 scans, simulated into `dir`), with and without MCAP decoding, on one core and on all
/// cores.
fn bench_laser(dir: &std::path::Path) -> Result<Vec<serde_json::Value>> {
    use fieldcal_analysis::laser::{self, extract, LaserOptions};
    use fieldcal_analysis::sim::{simulate, Scenario};
    let path = dir.join("laser.mcap");
    let mut sc = Scenario::new(TrialKind::new(laser::KIND)?, 1);
    sc.effects = vec![
        "incidence_bias:bias_at_60deg_m=0.012".into(),
        "side_asymmetry:left_minus_right_m=-0.01".into(),
    ];
    fieldcal_ingest::write::write_items(&path, simulate(&sc)?, &Default::default())?;
    let paths = [path.clone()];
    let mut rows = Vec::new();
    let all = rayon::current_num_threads();
    for threads in [1, all] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()?;
        let (decode_s, extract_s, full_s, scans, beams) = pool.install(|| -> Result<_> {
            let t = Instant::now();
            let trial = extract::load(&fieldcal_ingest::recording::Recording::file(&path))?;
            let decode_s = t.elapsed().as_secs_f64();
            let t = Instant::now();
            let table = extract::beam_table(std::slice::from_ref(&trial));
            let extract_s = t.elapsed().as_secs_f64();
            let recs: Vec<_> = paths
                .iter()
                .map(fieldcal_ingest::recording::Recording::file)
                .collect();
            // Best of three: this machine's speed drifts between runs.
            let mut full_s = f64::INFINITY;
            let mut analysis = None;
            for _ in 0..3 {
                let t = Instant::now();
                let (a, _) = laser::analyze(&recs, &LaserOptions::default())?;
                full_s = full_s.min(t.elapsed().as_secs_f64());
                analysis = Some(a);
            }
            let a = analysis.expect("three runs");
            Ok((
                decode_s,
                extract_s,
                full_s,
                a.header.recordings[0].scans,
                table.len(),
            ))
        })?;
        rows.push(serde_json::json!({
            "threads": threads, "scans": scans, "beams": beams,
            "decode_s": decode_s, "decode_scans_per_s": scans as f64 / decode_s,
            "beam_table_s": extract_s, "beam_table_scans_per_s": scans as f64 / extract_s,
            "full_analysis_s": full_s, "full_analysis_scans_per_s": scans as f64 / full_s,
        }));
    }
    Ok(rows)
}

fn print_analyze(
    json: bool,
    rows: &[serde_json::Value],
    camera: &[serde_json::Value],
    boards: &[serde_json::Value],
    topo: &[serde_json::Value],
) -> Result<ExitCode> {
    if json {
        println!(
            "{}",
            serde_json::to_string_pretty(
                &serde_json::json!({"laser": rows, "camera": camera, "chessboard": boards, "topological_localization": topo})
            )?
        );
    } else {
        for r in camera {
            println!(
                "camera marker, {} thread(s), {} images 1280x720 JPEG: decode + detect + pose, seed pipeline {:.1} images/s, improved {:.1} images/s, both {:.1} images/s",
                r["threads"], r["images"], r["seed_images_per_s"].as_f64().unwrap_or(0.0), r["improved_images_per_s"].as_f64().unwrap_or(0.0), r["both_images_per_s"].as_f64().unwrap_or(0.0)
            );
        }
        for r in boards {
            if let Some(range) = r["range"].as_array() {
                for x in range {
                    println!(
                        "chessboard range: start turned {}° off the corner, {:.2} m from it: {} board(s) found, heading error {}, position error {}",
                        x["turn_deg"], x["distance_to_corner_m"].as_f64().unwrap_or(f64::NAN), x["boards_found"],
                        x["heading_error_deg"].as_f64().map_or("—".into(), |v| format!("{v:+.3}°")),
                        x["position_error_mm"].as_f64().map_or("—".into(), |v| format!("{v:.1} mm"))
                    );
                }
                continue;
            }
            println!(
                "chessboard start pose, {} thread(s) (OpenCV's own loops on as many), {} images 1024x768 JPEG with two boards: decode + corners + EPnP/LM + IPPE + covariance {:.1} images/s (goal 15 on one core)",
                r["threads"], r["images"], r["images_per_s"].as_f64().unwrap_or(0.0)
            );
        }
        for r in topo {
            println!(
                "topological localization, {} thread(s), {} nodes (panoramas {} px wide, images 72x58): IMA with zoom against every panorama + Markov update {:.1} updates/s, best of 3 runs ({:.2} ms each, {:.0} µs per node; goals on one core: 200/s at 15 nodes, 5/s at 1000)",
                r["threads"], r["nodes"], r["panorama_px"], r["updates_per_s"].as_f64().unwrap_or(0.0), r["ms_per_update"].as_f64().unwrap_or(0.0), r["us_per_node_and_update"].as_f64().unwrap_or(0.0)
            );
        }
        // The growth with map size: time per update = fixed + per node × nodes, fitted over
        // the sizes measured on one core.
        let one_core: Vec<(f64, f64)> = topo
            .iter()
            .filter(|r| r["threads"] == 1)
            .filter_map(|r| Some((r["nodes"].as_f64()?, r["ms_per_update"].as_f64()?)))
            .collect();
        let distinct_sizes = one_core
            .iter()
            .map(|(x, _)| *x as u64)
            .collect::<std::collections::BTreeSet<_>>()
            .len();
        if distinct_sizes > 1 {
            let n = one_core.len() as f64;
            let (mx, my) = one_core
                .iter()
                .fold((0.0, 0.0), |(a, b), (x, y)| (a + x / n, b + y / n));
            let sxx: f64 = one_core.iter().map(|(x, _)| (x - mx).powi(2)).sum();
            let sxy: f64 = one_core.iter().map(|(x, y)| (x - mx) * (y - my)).sum();
            let per_node_ms = sxy / sxx;
            println!(
                "topological localization: growth with the map, one core: time per update ≈ {:.2} ms + {:.0} µs × nodes (least squares over {} sizes): linear in nodes × panorama width, every node compared in full (no index)",
                my - per_node_ms * mx,
                per_node_ms * 1e3,
                one_core.len()
            );
        }
        for r in rows {
            println!(
                "laser analysis, {} thread(s): {} scans; decode {:.0} scans/s; beam table (ray casting, no decoding) {:.0} scans/s; full analysis incl. decoding, discovery, compensations, RANSAC (best of 3) {:.2} s = {:.0} scans/s",
                r["threads"], r["scans"], r["decode_scans_per_s"].as_f64().unwrap_or(0.0), r["beam_table_scans_per_s"].as_f64().unwrap_or(0.0), r["full_analysis_s"].as_f64().unwrap_or(0.0), r["full_analysis_scans_per_s"].as_f64().unwrap_or(0.0)
            );
        }
        for (part, rows) in [
            ("camera marker", camera),
            ("chessboard start pose", boards),
            ("topological localization", topo),
            ("laser analysis", rows),
        ] {
            if let Some(peak) = rows.first().and_then(|r| r["peak_rss_mb"].as_f64()) {
                println!("{part}: peak resident set {peak:.0} MB");
            }
        }
    }
    Ok(ExitCode::SUCCESS)
}

/// Camera images/s: the demo marker design without effects, each pipeline alone and both,
/// on one thread and on all (decode, detection and the pose of each image; no engine).
#[cfg(feature = "vision")]
fn bench_camera(dir: &std::path::Path) -> Result<Vec<serde_json::Value>> {
    use fieldcal_analysis::marker::{
        detect::{detect_all, Settings},
        extract,
    };
    use fieldcal_analysis::sim::Scenario;
    let path = dir.join("marker.mcap");
    let mut sc = Scenario::from_file(std::path::Path::new(
        "datasets/scenarios/demo_marker_sphere.toml",
    ))?;
    sc.effects.clear();
    fieldcal_ingest::write::write_items(
        &path,
        fieldcal_analysis::sim::simulate(&sc)?,
        &Default::default(),
    )?;
    let trial = extract::load(&fieldcal_ingest::recording::Recording::file(&path))?;
    let n = trial.images.len() as f64;
    let mut rows = Vec::new();
    for threads in [1, rayon::current_num_threads()] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()?;
        let time = |s: Settings| {
            pool.install(|| {
                let t = Instant::now();
                let r = detect_all(&trial, &s);
                std::hint::black_box(r);
                n / t.elapsed().as_secs_f64()
            })
        };
        let base = Settings::default();
        rows.push(serde_json::json!({
            "threads": threads, "images": trial.images.len(),
            "seed_images_per_s": time(Settings { run_improved: false, ..base }),
            "improved_images_per_s": time(Settings { run_seed: false, ..base }),
            "both_images_per_s": time(base),
        }));
    }
    Ok(rows)
}

#[cfg(not(feature = "vision"))]
fn bench_camera(_dir: &std::path::Path) -> Result<Vec<serde_json::Value>> {
    Ok(Vec::new())
}

/// Chessboard images/s: the demo start-pose design without effects, on one thread (OpenCV
/// limited to one too) and on all (decode, both boards' corners, the poses; no engine).
#[cfg(feature = "vision")]
fn bench_chessboard(dir: &std::path::Path) -> Result<Vec<serde_json::Value>> {
    use fieldcal_analysis::vision_pose::{estimate, extract, set_opencv_threads, TRIAL_KIND};
    let path = dir.join("vision_pose.mcap");
    let mut sc = fieldcal_analysis::sim::Scenario::from_file(std::path::Path::new(
        "datasets/scenarios/demo_vision_pose.toml",
    ))?;
    sc.effects.clear();
    fieldcal_ingest::write::write_items(
        &path,
        fieldcal_analysis::sim::simulate(&sc)?,
        &Default::default(),
    )?;
    let trial = extract::load(
        &fieldcal_ingest::recording::Recording::file(&path),
        TRIAL_KIND,
    )?;
    let n = trial.images.len();
    let trials = [trial];
    let mut rows = Vec::new();
    for threads in [1, rayon::current_num_threads()] {
        set_opencv_threads(threads as i32)?;
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()?;
        let rate = pool.install(|| {
            let t = Instant::now();
            std::hint::black_box(estimate::analyse(&trials));
            n as f64 / t.elapsed().as_secs_f64()
        });
        rows.push(serde_json::json!({ "threads": threads, "images": n, "images_per_s": rate }));
    }
    set_opencv_threads(-1)?;
    // How far the corners are found: starts moved back along the diagonal (distance to the
    // corner) and turned off the corner (the boards towards the image edge, seen more
    // obliquely on one side).
    let mut range = Vec::new();
    for turn_deg in [0.0, 8.0] {
        let text = format!(
            "kind = \"{TRIAL_KIND}\"\nseed = 9\n[{TRIAL_KIND}]\nstarts = 8\nimages_per_start = 1\nstart_scatter_m = 0.0\nstart_scatter_deg = 0.0\nstart_heading_deg = {}\nback_offs_m = [0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5]\n",
            -135.0 + turn_deg
        );
        let sc = fieldcal_analysis::sim::Scenario::from_toml(&text, "bench")?;
        let p = dir.join("range.mcap");
        fieldcal_ingest::write::write_items(
            &p,
            fieldcal_analysis::sim::simulate(&sc)?,
            &Default::default(),
        )?;
        let t = extract::load(&fieldcal_ingest::recording::Recording::file(&p), TRIAL_KIND)?;
        let results = estimate::analyse(std::slice::from_ref(&t));
        for r in &results {
            let d = (r.truth.x_m.powi(2) + r.truth.y_m.powi(2)).sqrt();
            let err = r.pose.map(|p| p.minus(&r.truth));
            range.push(serde_json::json!({
                "turn_deg": turn_deg, "distance_to_corner_m": d, "boards_found": r.boards.len(),
                "heading_error_deg": err.map(|e| e[2]), "position_error_mm": err.map(|e| e[0].hypot(e[1]) * 1e3),
            }));
        }
    }
    rows.push(serde_json::json!({ "range": range }));
    Ok(rows)
}

/// Localization updates/s against map size (8, 15, 100 and 1000 nodes by default): the 15
/// rendered panoramas of seed 003's plan, and for larger maps each further node a rendered
/// panorama turned by its own number of columns (a distinct panorama per node, so the
/// spectra a real map streams from memory are not served from cache), run
/// images rendered beside the nodes; per update the table-2 IMA (plain, zoom in, zoom out)
/// against every panorama and the Markov update of table 3.
fn bench_topological(map_sizes: &[usize]) -> Result<Vec<serde_json::Value>> {
    use fieldcal_analysis::sim::floorplan::{bellotto_lab, render, Intrinsics, SceneState, View};
    use fieldcal_analysis::topological::ima::{self, Grey, Panorama, Zoomed};
    use fieldcal_analysis::topological::markov::{self, Displacement, Localizer, Observation};
    use fieldcal_analysis::topological::{build, Settings};
    let s = Settings::default();
    let plan = bellotto_lab(3);
    let cam = Intrinsics {
        w: 72,
        h: 58,
        hfov_deg: 45.0,
    };
    let state = SceneState {
        doors_open: vec![false; plan.doors.len()],
        chair_moves: vec![],
        people: vec![],
        gain: 1.0,
    };
    let grey = |x: f64, y: f64, yaw: f64| {
        let px = render(
            &plan,
            &state,
            &View {
                x_m: x,
                y_m: y,
                yaw_rad: yaw,
                height_m: 1.0,
            },
            &cam,
            2,
        );
        Grey {
            w: 72,
            h: 58,
            px: px.iter().map(|v| *v as f32).collect(),
        }
    };
    let mut real = Vec::new();
    for n in &plan.nodes {
        let snaps: Vec<Grey> = (0..12)
            .map(|k| grey(n.x_m, n.y_m, -(k as f64) * 30f64.to_radians()))
            .collect();
        let (img, _) =
            build(&snaps, &s).map_err(|e| anyhow::anyhow!("panorama of node {}: {e}", n.id))?;
        real.push(Panorama::new(img));
    }
    let width = real[0].width();
    let images: Vec<Grey> = plan
        .nodes
        .iter()
        .enumerate()
        .map(|(k, n)| grey(n.x_m + 0.2, n.y_m - 0.1, k as f64 * 0.7))
        .collect();
    // Every node its own panorama, as in a real map (the spectra of 1000 nodes, 0.3 GB, do
    // not stay in cache as 15 repeated ones would): beyond the rendered ones, a rendered
    // panorama turned by a node-dependent number of columns. Made once for every map size
    // and thread count.
    let largest = map_sizes.iter().copied().max().unwrap_or(0);
    let distinct: Vec<Panorama> = (real.len()..largest)
        .map(|k| {
            let p = real[k % real.len()].image();
            let turn = (k * 37) % p.w;
            let mut px = Vec::with_capacity(p.px.len());
            for row in p.px.chunks(p.w) {
                px.extend_from_slice(&row[turn..]);
                px.extend_from_slice(&row[..turn]);
            }
            Panorama::new(Grey { w: p.w, h: p.h, px })
        })
        .collect();
    let mut rows = Vec::new();
    for threads in [1, rayon::current_num_threads()] {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()?;
        for &nodes in map_sizes.iter().filter(|&&n| n > 0) {
            let panos: Vec<&Panorama> = real.iter().chain(&distinct).take(nodes).collect();
            let map: Vec<markov::Node> = (0..nodes)
                .map(|k| markov::Node {
                    id: k.to_string(),
                    x_m: (k % 40) as f64,
                    y_m: (k / 40) as f64,
                })
                .collect();
            let params = markov::Params {
                epsilon_m: s.epsilon_m,
                epsilon_phi: s.epsilon_phi,
                markov: true,
            };
            let updates = (2000 / nodes).clamp(3, 60);
            // The best of three runs of `updates` updates, each from a fresh localizer: this
            // machine's speed varies by tens of per cent within seconds.
            let mut dt = f64::INFINITY;
            for _run in 0..3 {
                let mut loc = Localizer::new(map.clone(), params, 0, 0.0);
                let t = Instant::now();
                pool.install(|| {
                    for u in 0..updates {
                        let z = Zoomed::new(&images[u % images.len()], s.zoom_rho);
                        let obs: Vec<Observation> = ima::ima_zoomed_all(&panos, &z, s.slots)
                            .into_iter()
                            .enumerate()
                            .map(|(node, parts)| {
                                let b = parts.best;
                                Observation {
                                    node,
                                    match_value: b.best_match,
                                    heading_rad: -(b.col as f64) / width as f64
                                        * std::f64::consts::TAU,
                                }
                            })
                            .collect();
                        let a = Displacement {
                            forward_m: 0.5,
                            left_m: 0.0,
                            dyaw_rad: 0.0,
                            odometry_heading_rad: 0.0,
                        };
                        std::hint::black_box(loc.update(&a, &obs));
                    }
                });
                dt = dt.min(t.elapsed().as_secs_f64());
            }
            rows.push(serde_json::json!({
                "threads": threads, "nodes": nodes, "panorama_px": width, "updates": updates,
                "updates_per_s": updates as f64 / dt, "ms_per_update": dt * 1e3 / updates as f64,
                "us_per_node_and_update": dt * 1e6 / (updates * nodes) as f64,
            }));
        }
    }
    Ok(rows)
}

#[cfg(not(feature = "vision"))]
fn bench_chessboard(_dir: &std::path::Path) -> Result<Vec<serde_json::Value>> {
    Ok(Vec::new())
}

/// A 640x480 grey PNG that compresses like a camera frame: smooth shading plus sensor noise.
fn camera_png(frame: u32) -> Vec<u8> {
    let (w, h) = (640u32, 480u32);
    let mut px = Vec::with_capacity((w * h * 3) as usize);
    let mut noise = 0x9E3779B9u32.wrapping_mul(frame + 1);
    for y in 0..h {
        for x in 0..w {
            noise ^= noise << 13;
            noise ^= noise >> 17;
            noise ^= noise << 5;
            let base = ((x + frame * 7) / 3 + y / 4) as u8;
            let n = (noise & 0x0f) as u8;
            // Wrapping, as the release build always computed it (same frames, same numbers).
            px.extend_from_slice(&[
                base.wrapping_add(n),
                base / 2 + n,
                (255 - base).wrapping_add(n / 2),
            ]);
        }
    }
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, w, h);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        // Encoding a fixed, valid RGB buffer into a Vec cannot fail.
        enc.write_header()
            .expect("png header")
            .write_image_data(&px)
            .expect("png data");
    }
    out
}

/// Resets this process's resident-set high-water mark (Linux `clear_refs` 5), so that
/// [`peak_rss_mb`] measures the benchmark that follows; returns the resident set now, MB.
pub(crate) fn reset_peak_rss() -> f64 {
    std::fs::write("/proc/self/clear_refs", "5").ok();
    proc_status_mb("VmRSS:")
}

/// The resident-set high-water mark since the last [`reset_peak_rss`], MB (`VmHWM`).
pub(crate) fn peak_rss_mb() -> f64 {
    proc_status_mb("VmHWM:")
}

fn proc_status_mb(key: &str) -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            let line = s.lines().find(|l| l.starts_with(key))?;
            let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
            Some(kb / 1024.0)
        })
        .unwrap_or(f64::NAN)
}

/// A benchmark's `--json` output: the result document on stdout.
pub(crate) fn print_json(result: &serde_json::Value) -> Result<ExitCode> {
    println!("{}", serde_json::to_string_pretty(result)?);
    Ok(ExitCode::SUCCESS)
}

/// User + system CPU seconds of the children waited for so far (`getrusage`).
pub(crate) fn children_cpu_seconds() -> f64 {
    // SAFETY: getrusage writes one rusage struct into the zeroed value we pass.
    let mut usage: libc::rusage = unsafe { std::mem::zeroed() };
    let rc = unsafe { libc::getrusage(libc::RUSAGE_CHILDREN, &mut usage) };
    let secs = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 / 1e6;
    if rc == 0 {
        secs(usage.ru_utime) + secs(usage.ru_stime)
    } else {
        f64::NAN
    }
}

pub(crate) fn cpu_seconds() -> f64 {
    // utime + stime of this process, from /proc (clock ticks, 100 per second on Linux).
    std::fs::read_to_string("/proc/self/stat")
        .ok()
        .and_then(|s| {
            let rest = s.rsplit_once(')')?.1;
            let f: Vec<&str> = rest.split_whitespace().collect();
            Some((f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?) / 100.0)
        })
        .unwrap_or(f64::NAN)
}

/// A 1920x1080 JPEG that costs what a camera frame costs: shading, texture and sensor noise,
/// at the highest quality (from 90 down) that keeps it within 400 KB.
fn camera_jpeg(frame: u32) -> Vec<u8> {
    let (w, h) = (1920u32, 1080u32);
    let mut px = Vec::with_capacity((w * h * 3) as usize);
    let mut noise = 0x2545F491u32.wrapping_mul(frame + 1);
    for y in 0..h {
        for x in 0..w {
            noise ^= noise << 13;
            noise ^= noise >> 17;
            noise ^= noise << 5;
            let n = (noise & 0x1f) as u8;
            let base = (((x + frame * 11) / 5 + y / 3) % 200) as u8;
            let stripe = if ((x / 24) + (y / 24) + frame).is_multiple_of(2) {
                40
            } else {
                0
            };
            px.extend_from_slice(&[
                base.wrapping_add(n).wrapping_add(stripe),
                (base / 2).wrapping_add(n),
                (200 - base).wrapping_add(n / 2),
            ]);
        }
    }
    let mut quality = 90u8;
    loop {
        let mut out = Vec::new();
        // Encoding a fixed, valid RGB buffer into a Vec cannot fail.
        jpeg_encoder::Encoder::new(&mut out, quality)
            .encode(&px, w as u16, h as u16, jpeg_encoder::ColorType::Rgb)
            .expect("jpeg encoding");
        if out.len() <= 400_000 || quality <= 30 {
            return out;
        }
        quality -= 10;
    }
}

/// The rig of `bench record`, generated lazily in stamp order (the input is not held in
/// memory): odometry and gyro at 100 Hz, 512-beam scans at 10 Hz, the camera at its rate.
fn rig_items(
    seconds: f64,
    frames: Vec<Vec<u8>>,
    format: &'static str,
    camera_hz: u64,
) -> impl Iterator<Item = Item> + Send {
    let t0 = 1_767_600_000_000_000_000u64;
    let steps = (seconds * 100.0) as u64;
    let mut next_frame = 0u64;
    let frames: Vec<Vec<u8>> = frames
        .into_iter()
        .map(|data| {
            CompressedImage {
                header: Header::new(t0, "camera"),
                format: format.into(),
                data,
            }
            .to_cdr()
        })
        .collect();
    // The stamp patch below writes where CDR puts header.stamp.
    let probe = |stamp: u64| CompressedImage {
        header: Header::new(stamp, "camera"),
        format: format.into(),
        data: Vec::new(),
    };
    let mut patched = probe(t0).to_cdr();
    let later = t0 + 1_033_333_333;
    patched[4..8].copy_from_slice(&((later / 1_000_000_000) as i32).to_le_bytes());
    patched[8..12].copy_from_slice(&((later % 1_000_000_000) as u32).to_le_bytes());
    assert_eq!(patched, probe(later).to_cdr(), "CDR layout of header.stamp");
    (0..steps).flat_map(move |k| {
        let ts = t0 + k * 10_000_000;
        let mut items = Vec::with_capacity(5);
        let mut odom = Odometry {
            header: Header::new(ts, "odom"),
            child_frame_id: "base_link".into(),
            ..Default::default()
        };
        odom.pose.pose.position.x = k as f64 * 0.005;
        let mut imu = Imu {
            header: Header::new(ts, "base_link"),
            ..Default::default()
        };
        imu.angular_velocity.z = 0.001 * (k % 7) as f64;
        items.push(env(topics::ODOM, ts, &odom));
        items.push(env(topics::IMU, ts, &imu));
        if k % 10 == 0 {
            let ranges = (0..512u64)
                .map(|i| 1.0 + ((i * 31 + k) % 997) as f32 * 1e-3)
                .collect();
            items.push(env(topics::SCAN, ts, &bench_scan(ts, ranges)));
        }
        // Every camera frame stamped inside this 10 ms step: the frame's CDR encoded once,
        // copied once with its stamp set, as a bridge hands the recorder received bytes.
        while next_frame * 1_000_000_000 / camera_hz < (k + 1) * 10_000_000 {
            let stamp = t0 + next_frame * 1_000_000_000 / camera_hz;
            let mut data = frames[next_frame as usize % frames.len()].clone();
            // After the 4-byte encapsulation header: header.stamp.sec (i32), .nanosec (u32).
            data[4..8].copy_from_slice(&((stamp / 1_000_000_000) as i32).to_le_bytes());
            data[8..12].copy_from_slice(&((stamp % 1_000_000_000) as u32).to_le_bytes());
            items.push(Item::Message(Envelope {
                topic: topics::IMAGE.into(),
                type_name: CompressedImage::TYPE_NAME.into(),
                stamp_ns: stamp,
                data,
            }));
            next_frame += 1;
        }
        items
    })
}

/// This disk's sequential write rate in `dir`, MB/s (measured before and after the recording;
/// the faster counts): `bytes` pseudo-random bytes through a
/// 1 MiB buffer in 1 MiB writes, handed to the OS every 500 ms (the recorder's default flush
/// interval) and synced at the end, as the benchmark syncs the recording; and the seconds of
/// that sync.
fn disk_write_mb_per_s(dir: &std::path::Path, bytes: u64) -> Result<(f64, f64)> {
    use std::io::Write;
    let mut block = vec![0u8; 1 << 20];
    let mut x = 0x9E3779B97F4A7C15u64;
    for b in block.chunks_mut(8) {
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        b.copy_from_slice(&x.to_le_bytes()[..b.len()]);
    }
    let path = dir.join("disk-rate.bin");
    let start = Instant::now();
    let file = std::fs::File::create(&path)?;
    let mut w = std::io::BufWriter::with_capacity(1 << 20, file);
    let mut written = 0u64;
    let mut last_flush = Instant::now();
    while written < bytes {
        let n = (bytes - written).min(block.len() as u64) as usize;
        w.write_all(&block[..n])?;
        written += n as u64;
        if last_flush.elapsed() >= std::time::Duration::from_millis(500) {
            w.flush()?;
            last_flush = Instant::now();
        }
    }
    let file = w.into_inner().map_err(|e| e.into_error())?;
    let write_s = start.elapsed().as_secs_f64();
    file.sync_all()?;
    let secs = start.elapsed().as_secs_f64();
    std::fs::remove_file(&path).ok();
    Ok((bytes as f64 / 1e6 / secs, secs - write_s))
}

fn bench_record(
    seconds: f64,
    camera: BenchCamera,
    compression: &[String],
    dir: Option<std::path::PathBuf>,
    json: bool,
) -> Result<ExitCode> {
    let (frames, format, camera_hz, camera_name) = match camera {
        BenchCamera::Jpeg1080 => (
            // 16 distinct frames (5.8 MB): more than a 4 MiB chunk holds, so zstd finds no
            // repeated frame inside a chunk (a camera never sends the same frame twice).
            (0..16).map(camera_jpeg).collect::<Vec<_>>(),
            "jpeg",
            30,
            "1920x1080 JPEG at 30 Hz",
        ),
        BenchCamera::Png480 => (
            (0..4).map(camera_png).collect(),
            "png",
            10,
            "640x480 PNG at 10 Hz",
        ),
    };
    let frame_kb: Vec<f64> = frames.iter().map(|f| f.len() as f64 / 1e3).collect();
    let dir = dir
        .unwrap_or_else(std::env::temp_dir)
        .join(format!("fieldcal-bench-{}", std::process::id()));
    std::fs::create_dir_all(&dir)?;
    let out = dir.join("bench.mcap");
    let mut opts = RecorderOptions::new(&out);
    for setting in compression {
        opts.writer.set_compression(setting)?;
    }
    opts.metadata = Some(TrialMetadata::new(
        TrialKind::new(fieldcal_analysis::odometry::KIND)?,
        "bench",
        "bench",
        std::time::SystemTime::now(),
    ));
    // The disk before the recording, as many bytes as the rig's payload.
    let expected_bytes: u64 = rig_items(seconds, frames.clone(), format, camera_hz)
        .map(|item| match item {
            Item::Message(e) => e.data.len() as u64,
            _ => 0,
        })
        .sum();
    let before = disk_write_mb_per_s(&dir, expected_bytes)?;
    let rss_before_mb = reset_peak_rss();
    let cpu0 = cpu_seconds();
    let start = Instant::now();
    let status = record::record(
        Box::new(ItemSource {
            name: "bench".into(),
            items: rig_items(seconds, frames, format, camera_hz),
            speed: 0.0,
        }),
        &opts,
        Arc::new(AtomicBool::new(false)),
        |_| {},
    )?;
    let record_s = start.elapsed().as_secs_f64();
    // To the disk, as the reference write below.
    std::fs::File::open(&out)?.sync_all()?;
    let wall = start.elapsed().as_secs_f64();
    let cpu = cpu_seconds() - cpu0;
    let peak_mb = peak_rss_mb();
    let file_bytes = std::fs::metadata(&out)?.len();
    std::fs::remove_file(&out).ok();
    // The disk once more after the recording (the first was before it, with the expected
    // size): the faster of the two, so the ratio errs against the recorder.
    let after = disk_write_mb_per_s(&dir, file_bytes)?;
    let (disk_mb_per_s, disk_sync_s) = if after.0 > before.0 { after } else { before };
    std::fs::remove_dir_all(&dir).ok();
    let messages = status.written();
    let payload: u64 = status.topics.values().map(|t| t.bytes).sum();
    let written_mb_per_s = file_bytes as f64 / 1e6 / wall;
    let result = serde_json::json!({
        "camera": camera_name,
        "camera_frame_kb": frame_kb,
        "compression": compression,
        "recorded_seconds": seconds,
        "messages": messages,
        "dropped": status.dropped(),
        "payload_mb": payload as f64 / 1e6,
        "file_mb": file_bytes as f64 / 1e6,
        "wall_s": wall,
        "sync_s": wall - record_s,
        "messages_per_s": messages as f64 / wall,
        "payload_mb_per_s": payload as f64 / 1e6 / wall,
        "written_mb_per_s": written_mb_per_s,
        "disk_write_mb_per_s": disk_mb_per_s,
        "disk_sync_s": disk_sync_s,
        "disk_ratio": written_mb_per_s / disk_mb_per_s,
        "cpu_s_per_recorded_s": cpu / seconds,
        "realtime_factor": seconds / wall,
        "peak_rss_mb": peak_mb,
        "recorder_rss_mb": peak_mb - rss_before_mb,
    });
    if json {
        println!("{}", serde_json::to_string_pretty(&result)?);
    } else {
        println!(
            "recorder ({camera_name}, frames {} KB): {} messages ({:.1} MB payload, {seconds:.0} s of data) in {wall:.2} s → {:.0} msg/s; file {:.1} MB written at {written_mb_per_s:.1} MB/s = {:.0} % of this disk's {disk_mb_per_s:.1} MB/s sequential write (same bytes, same flushes, synced); {:.3} CPU-s per recorded second ({:.1}x real time); dropped {}; peak resident set {peak_mb:.0} MB, {:.0} MB above the start",
            frame_kb.iter().map(|k| format!("{k:.0}")).collect::<Vec<_>>().join("/"),
            messages,
            payload as f64 / 1e6,
            messages as f64 / wall,
            file_bytes as f64 / 1e6,
            100.0 * written_mb_per_s / disk_mb_per_s,
            cpu / seconds,
            seconds / wall,
            status.dropped(),
            peak_mb - rss_before_mb
        );
    }
    Ok(ExitCode::SUCCESS)
}

/// The benchmarks' laser scan: 512 beams over 180 degrees at 10 Hz (the DTU rig's scanner).
pub(crate) fn bench_scan(ts: u64, ranges: Vec<f32>) -> LaserScan {
    LaserScan {
        header: Header::new(ts, "laser"),
        angle_min: -std::f32::consts::FRAC_PI_2,
        angle_max: 1.5647,
        angle_increment: 0.006137,
        scan_time: 0.1,
        range_min: 0.02,
        range_max: 5.6,
        ranges,
        ..Default::default()
    }
}

fn env<M: RosMessage>(topic: &str, ts: u64, m: &M) -> Item {
    Item::Message(Envelope {
        topic: topic.into(),
        type_name: M::TYPE_NAME.into(),
        stamp_ns: ts,
        data: m.to_cdr(),
    })
}
