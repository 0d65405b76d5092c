//! The recorder as a field engineer runs it: killed at random moments, stopped with SIGINT,
//! fed over TCP by `fieldcal publish` and by a misbehaving bridge.

use std::io::{BufRead, BufReader, Write};
use std::net::TcpStream;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant, SystemTime};

use fieldcal_ingest::frame::{encode, Frame};
use fieldcal_ingest::msgs::{Odometry, RosMessage, StringMsg};
use fieldcal_ingest::read::{read_file, ReadMode};
use fieldcal_tests::*;
use rand::{Rng, SeedableRng};

fn now_ns() -> u64 {
    SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64
}

/// An odometry scenario long enough to be recording whenever it is killed.
fn write_scenario(dir: &Path) -> std::path::PathBuf {
    let p = dir.join("odo.toml");
    std::fs::write(&p, "kind = \"odometry_runs\"\nseed = 9\nrobot = \"kill-test\"\n[odometry]\nruns = [{ path = \"straight\", direction = \"forward\", length_m = 30.0, repeats = 4 }]\n").unwrap();
    p
}

fn spawn_record(args: &[&str]) -> Child {
    Command::new(fieldcal_bin())
        .arg("record")
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("spawn recorder")
}

#[test]
fn sigkill_at_random_moments_loses_at_most_one_second() {
    let dir = tempdir();
    let scenario = write_scenario(dir.path());
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(20261212);
    // The simulator as source (the TCP storm below covers bridges under load).
    for k in 0..8 {
        let out = dir.path().join(format!("kill_{k:02}.mcap"));
        let mut child = spawn_record(&[
            "--source",
            &format!("sim:{}", scenario.display()),
            "--out",
            out.to_str().unwrap(),
            "--speed",
            "1",
        ]);
        let wait_ms = rng.gen_range(1500..3500);
        std::thread::sleep(Duration::from_millis(wait_ms));
        let killed_at_ns = now_ns();
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        let mut last_log_ns = 0;
        let mut n = 0;
        let contents = read_file(&out, |m| {
            if m.channel.topic == "/odom" {
                Odometry::from_cdr(m.data, "/odom").expect("every recovered message decodes");
            }
            last_log_ns = last_log_ns.max(m.log_time_ns);
            n += 1;
        })
        .unwrap_or_else(|e| panic!("kill {k} after {wait_ms} ms: file unreadable: {e}"));
        assert_eq!(
            contents.report.mode,
            ReadMode::Linear,
            "a killed file has no footer"
        );
        assert!(
            contents.metadata_named("fieldcal.trial").is_some(),
            "kill {k}: trial metadata lost"
        );
        assert!(n > 0, "kill {k}: nothing recovered");
        let lost_s = (killed_at_ns.saturating_sub(last_log_ns)) as f64 * 1e-9;
        assert!(
            lost_s <= 1.0,
            "kill {k} after {wait_ms} ms: {lost_s:.3} s lost (> 1 s)"
        );
    }
}

/// One bridge: sends `frame(i)` as fast as `period` allows until the recorder dies, and
/// returns (stamp, wall time the write returned) of every frame it sent.
fn bridge(
    port: u16,
    period: Duration,
    frame: impl Fn(u64) -> Frame + Send + 'static,
) -> std::thread::JoinHandle<Vec<(u64, u64)>> {
    std::thread::spawn(move || {
        let mut sent = Vec::new();
        let Ok(mut s) = TcpStream::connect(("127.0.0.1", port)) else {
            return sent;
        };
        let start = Instant::now();
        for i in 0.. {
            let f = frame(i);
            let Frame::Message { stamp_ns, .. } = &f else {
                unreachable!("bridges send messages")
            };
            let stamp = *stamp_ns;
            if s.write_all(&encode(&f)).is_err() {
                break;
            }
            sent.push((stamp, now_ns()));
            let due = start + period * (i as u32 + 1);
            if let Some(wait) = due.checked_duration_since(Instant::now()) {
                std::thread::sleep(wait);
            }
        }
        sent
    })
}

/// The kill storm: `fieldcal record` fed over TCP by three bridges (odometry and IMU at
/// 200 Hz, camera images of 120 kB at 20 Hz: about 2.5 MB/s) and SIGKILLed at a random
/// moment, `FIELDCAL_KILLS` times (30 in `make test`, 200 in `make soak`). Every file must open,
/// and every message a bridge sent more than 1 s before the kill must be in it.
#[test]
fn sigkill_storm_under_tcp_load_keeps_everything_older_than_one_second() {
    use fieldcal_ingest::msgs::{CompressedImage, Imu};
    use fieldcal_ingest::trial::topics;
    let kills: usize = std::env::var("FIELDCAL_KILLS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(30);
    let dir = tempdir();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(20261216);
    let (mut sent_total, mut kept_total, mut lost_young, mut bytes_total) =
        (0usize, 0usize, 0usize, 0u64);
    let mut worst_lost_age_s = 0.0f64;
    // (sent, kept) of odometry, IMU and camera.
    let mut per_topic = [(0usize, 0usize); 3];
    for k in 0..kills {
        let out = dir.path().join(format!("storm_{k:03}.mcap"));
        let (mut child, port) = tcp_recorder(
            &out,
            &[
                "--kind",
                "odometry_runs",
                "--robot",
                "storm",
                "--trial-id",
                &format!("kill-{k}"),
            ],
        );
        let odom = bridge(port, Duration::from_millis(5), |i| Frame::Message {
            topic: topics::ODOM.into(),
            type_name: Odometry::TYPE_NAME.into(),
            stamp_ns: 1_000_000 + i,
            data: Odometry::default().to_cdr(),
        });
        let imu = bridge(port, Duration::from_millis(5), |i| Frame::Message {
            topic: topics::IMU.into(),
            type_name: Imu::TYPE_NAME.into(),
            stamp_ns: 2_000_000 + i,
            data: Imu::default().to_cdr(),
        });
        // Incompressible images, a new one each frame (JPEG bytes look random to zstd).
        let camera = bridge(port, Duration::from_millis(50), move |i| {
            let mut pixels = rand_chacha::ChaCha8Rng::seed_from_u64(i);
            Frame::Message {
                topic: topics::IMAGE.into(),
                type_name: CompressedImage::TYPE_NAME.into(),
                stamp_ns: 3_000_000 + i,
                data: CompressedImage {
                    format: "jpeg".into(),
                    data: (0..120_000).map(|_| pixels.gen()).collect(),
                    ..Default::default()
                }
                .to_cdr(),
            }
        });
        std::thread::sleep(Duration::from_millis(rng.gen_range(300..1800)));
        let killed_at_ns = now_ns();
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        let sent: Vec<(u64, u64)> = [odom, imu, camera]
            .into_iter()
            .flat_map(|b| b.join().unwrap())
            .collect();
        let mut kept = std::collections::HashSet::new();
        let contents = read_file(&out, |m| {
            kept.insert(m.stamp_ns());
        })
        .unwrap_or_else(|e| panic!("kill {k}: the file does not open: {e}"));
        assert!(
            contents.metadata_named("fieldcal.trial").is_some(),
            "kill {k}: trial metadata lost"
        );
        for &(stamp, sent_at_ns) in &sent {
            if kept.contains(&stamp) {
                continue;
            }
            let age_s = killed_at_ns.saturating_sub(sent_at_ns) as f64 * 1e-9;
            worst_lost_age_s = worst_lost_age_s.max(age_s);
            lost_young += 1;
            assert!(
                age_s <= 1.0,
                "kill {k}: message {stamp} sent {age_s:.3} s before the kill is lost"
            );
        }
        for &(stamp, _) in &sent {
            let t = (stamp / 1_000_000 - 1) as usize;
            per_topic[t].0 += 1;
            per_topic[t].1 += usize::from(kept.contains(&stamp));
        }
        sent_total += sent.len();
        kept_total += kept.len();
        bytes_total += contents.report.file_bytes;
    }
    eprintln!(
        "kill storm: {kills} SIGKILLs, every file opened; {sent_total} messages sent, {kept_total} kept, \
         {lost_young} lost (all younger than 1 s; the oldest lost was sent {worst_lost_age_s:.3} s \
         before its kill); {:.1} MB recorded",
        bytes_total as f64 / 1e6
    );
    eprintln!(
        "  sent/kept: odometry {}/{}, imu {}/{}, camera {}/{}",
        per_topic[0].0,
        per_topic[0].1,
        per_topic[1].0,
        per_topic[1].1,
        per_topic[2].0,
        per_topic[2].1
    );
}

#[test]
fn sigint_closes_the_file_cleanly_with_its_summary() {
    let dir = tempdir();
    let scenario = write_scenario(dir.path());
    let out = dir.path().join("int.mcap");
    let child = spawn_record(&[
        "--source",
        &format!("sim:{}", scenario.display()),
        "--out",
        out.to_str().unwrap(),
        "--speed",
        "1",
    ]);
    std::thread::sleep(Duration::from_millis(1500));
    let status = Command::new("kill")
        .args(["-INT", &child.id().to_string()])
        .status()
        .unwrap();
    assert!(status.success());
    let output = child.wait_with_output().unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        stderr.contains("recorded") && stderr.contains("dropped 0"),
        "{stderr}"
    );
    let mut n = 0;
    let contents = read_file(&out, |_| n += 1).unwrap();
    assert_eq!(
        contents.report.mode,
        ReadMode::Indexed,
        "a cleanly closed file has its index"
    );
    assert!(
        contents.report.is_intact() && n > 100,
        "{:?}",
        contents.report
    );
}

/// Start `fieldcal record --source tcp:127.0.0.1:0 --once --json` and return it with its port.
fn tcp_recorder(out: &Path, extra: &[&str]) -> (Child, u16) {
    let mut args = vec![
        "--source",
        "tcp:127.0.0.1:0",
        "--out",
        out.to_str().unwrap(),
        "--once",
        "--json",
    ];
    args.extend_from_slice(extra);
    let mut child = spawn_record(&args);
    let stderr = child.stderr.take().unwrap();
    let mut lines = BufReader::new(stderr).lines();
    let deadline = Instant::now() + Duration::from_secs(20);
    let port = loop {
        let line = lines.next().expect("recorder printed its address").unwrap();
        if let Some(rest) = line.strip_prefix("listening on tcp:") {
            let addr = rest.split_whitespace().next().unwrap();
            break addr.rsplit(':').next().unwrap().parse::<u16>().unwrap();
        }
        assert!(Instant::now() < deadline, "no listening line");
    };
    // Keep draining stderr so the recorder never blocks on a full pipe.
    std::thread::spawn(move || for _ in lines {});
    (child, port)
}

#[test]
fn publish_into_a_tcp_recorder_reproduces_the_recording() {
    let dir = tempdir();
    let src = dir.path().join("src.mcap");
    let (code, _, err) = run_fieldcal(&[
        "simulate",
        "laser_box",
        "--seed",
        "2",
        "--out",
        src.to_str().unwrap(),
        "--effect",
        "range_offset:offset_m=0.01",
    ]);
    assert_eq!(code, 0, "{err}");
    let out = dir.path().join("via_tcp.mcap");
    let (child, port) = tcp_recorder(&out, &[]);
    let (code, _, err) = run_fieldcal(&[
        "publish",
        src.to_str().unwrap(),
        "--to",
        &format!("tcp:127.0.0.1:{port}"),
    ]);
    assert_eq!(code, 0, "{err}");
    let output = child.wait_with_output().unwrap();
    assert!(output.status.success());
    let status: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    assert_eq!(status["frame_errors"], 0);
    let collect = |p: &Path| {
        let mut v = Vec::new();
        let c = read_file(p, |m| {
            v.push((
                m.channel.topic.clone(),
                m.channel.type_name.clone(),
                m.publish_time_ns,
                m.data.to_vec(),
            ))
        })
        .unwrap();
        (v, c)
    };
    let (a, ca) = collect(&src);
    let (b, cb) = collect(&out);
    assert_eq!(a.len(), b.len());
    assert!(a == b, "messages differ after the TCP round trip");
    assert_eq!(
        ca.metadata_named("fieldcal.trial"),
        cb.metadata_named("fieldcal.trial")
    );
    assert_eq!(
        ca.attachment_named("environment.json").unwrap().data,
        cb.attachment_named("environment.json").unwrap().data
    );
}

#[test]
fn bad_tcp_frames_are_counted_and_never_lose_the_good_ones() {
    let dir = tempdir();
    let out = dir.path().join("bad_frames.mcap");
    let (child, port) = tcp_recorder(
        &out,
        &[
            "--kind",
            "odometry_runs",
            "--robot",
            "r1",
            "--trial-id",
            "bad-frames",
        ],
    );
    let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
    let good = |i: u64| Frame::Message {
        topic: "/trial/events".into(),
        type_name: StringMsg::TYPE_NAME.into(),
        stamp_ns: 1000 + i,
        data: StringMsg {
            data: format!("{i}"),
        }
        .to_cdr(),
    };
    let mut bytes = encode(&good(1));
    bytes.extend(b"\x00\x01garbage that is not a frame");
    let mut bad_crc = encode(&good(2));
    let n = bad_crc.len();
    bad_crc[n - 5] ^= 0x40;
    bytes.extend(bad_crc);
    bytes.extend(encode(&Frame::Message {
        topic: "/x".into(),
        type_name: "foo_msgs/msg/Bar".into(),
        stamp_ns: 5,
        data: vec![0, 1, 0, 0],
    }));
    bytes.extend(encode(&Frame::Message {
        topic: "/trial/events".into(),
        type_name: StringMsg::TYPE_NAME.into(),
        stamp_ns: 6,
        data: b"not cdr".to_vec(),
    }));
    let mut huge = encode(&good(3));
    huge[5..9].copy_from_slice(&u32::MAX.to_le_bytes());
    bytes.extend(&huge[..9]);
    bytes.extend(encode(&Frame::Message {
        topic: "no-slash".into(),
        type_name: StringMsg::TYPE_NAME.into(),
        stamp_ns: 7,
        data: StringMsg::default().to_cdr(),
    }));
    bytes.extend(encode(&good(4)));
    bytes.extend(encode(&Frame::End));
    // Send in awkward pieces.
    for piece in bytes.chunks(7) {
        s.write_all(piece).unwrap();
    }
    s.flush().unwrap();
    let output = child.wait_with_output().unwrap();
    assert!(output.status.success());
    let status: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    assert!(status["frame_errors"].as_u64().unwrap() >= 4, "{status}");
    assert_eq!(status["topics"]["/trial/events"]["written"], 2, "{status}");
    assert_eq!(status["topics"]["/trial/events"]["rejected"], 1, "{status}");
    assert_eq!(status["topics"]["/x"]["rejected"], 1, "{status}");
    let mut got = Vec::new();
    let contents = read_file(&out, |m| {
        got.push(StringMsg::from_cdr(m.data, "/trial/events").unwrap().data)
    })
    .unwrap();
    assert_eq!(got, vec!["1", "4"]);
    assert_eq!(
        contents.metadata_named("fieldcal.trial").unwrap()["trial_id"],
        "bad-frames"
    );
}

#[test]
fn split_by_duration_makes_parts_that_each_carry_the_trial_metadata() {
    let dir = tempdir();
    let scenario = write_scenario(dir.path());
    let out = dir.path().join("split.mcap");
    let child = spawn_record(&[
        "--source",
        &format!("sim:{}", scenario.display()),
        "--out",
        out.to_str().unwrap(),
        "--speed",
        "4",
        "--split-duration-s",
        "1",
    ]);
    std::thread::sleep(Duration::from_millis(3300));
    Command::new("kill")
        .args(["-TERM", &child.id().to_string()])
        .status()
        .unwrap();
    let output = child.wait_with_output().unwrap();
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let mut parts: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.to_string_lossy().contains("split_"))
        .collect();
    parts.sort();
    assert!(parts.len() >= 3, "{parts:?}");
    let mut last_end = 0;
    for p in &parts {
        let mut first = u64::MAX;
        let mut last = 0;
        let c = read_file(p, |m| {
            first = first.min(m.log_time_ns);
            last = last.max(m.log_time_ns);
        })
        .unwrap();
        assert!(c.report.is_intact(), "{}", p.display());
        assert!(
            c.metadata_named("fieldcal.trial").is_some(),
            "{} lacks the trial metadata",
            p.display()
        );
        if first != u64::MAX {
            assert!(first >= last_end, "parts overlap");
            last_end = last;
        }
    }
}

/// Disk full, as a file-size limit (`ulimit -f`): the recorder stops with an error naming the
/// cause and the file, and what it wrote before reads back.
#[test]
fn a_file_size_limit_stops_the_recorder_with_the_cause_and_a_readable_file() {
    let dir = tempdir();
    let out = dir.path().join("full.mcap");
    let scenario = workspace_root().join("datasets/scenarios/demo_odometry_runs.toml");
    let limit_kib = 1024;
    let output = Command::new("bash")
        .arg("-c")
        .arg(format!(
            "ulimit -f {limit_kib} && exec \"$0\" record --source sim:\"$1\" --speed 0 --out \"$2\""
        ))
        .arg(fieldcal_bin())
        .arg(&scenario)
        .arg(&out)
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&output.stderr);
    assert!(
        !output.status.success(),
        "the recorder kept going: {stderr}"
    );
    assert_eq!(
        output.status.code(),
        Some(1),
        "killed instead of stopping: {stderr}"
    );
    assert!(
        stderr.contains("file-size limit") && stderr.contains(out.to_str().unwrap()),
        "{stderr}"
    );
    let size = std::fs::metadata(&out).unwrap().len();
    assert!(size <= limit_kib * 1024, "{size} bytes");
    let mut n = 0;
    let contents = read_file(&out, |_| n += 1).unwrap();
    assert!(contents.metadata_named("fieldcal.trial").is_some());
    assert!(n > 1000, "only {n} messages kept of a {size}-byte file");
    eprintln!("file-size limit {limit_kib} KiB: recorder stopped at {size} bytes with {n} messages readable");
}

/// Per chunk record of an MCAP file, in file order: its `compression` field and the topics
/// of the message indexes that follow it (read with std only, not with fieldcal's reader).
fn chunks_by_compression(bytes: &[u8]) -> Vec<(String, Vec<String>)> {
    let u16_at = |p: usize| u16::from_le_bytes(bytes[p..p + 2].try_into().unwrap());
    let u32_at = |p: usize| u32::from_le_bytes(bytes[p..p + 4].try_into().unwrap()) as usize;
    let u64_at = |p: usize| u64::from_le_bytes(bytes[p..p + 8].try_into().unwrap()) as usize;
    let mut topics = std::collections::HashMap::new();
    let mut chunks: Vec<(String, Vec<String>)> = Vec::new();
    let mut pos = 8;
    while bytes[pos] != 0x0F {
        let body = pos + 9;
        match bytes[pos] {
            // Channel: id u16, schema id u16, topic string.
            0x04 => {
                let n = u32_at(body + 4);
                let topic = String::from_utf8(bytes[body + 8..body + 8 + n].to_vec()).unwrap();
                topics.insert(u16_at(body), topic);
            }
            // Chunk: start, end, uncompressed size (u64 each), CRC u32, compression string.
            0x06 => {
                let n = u32_at(body + 28);
                let name = String::from_utf8(bytes[body + 32..body + 32 + n].to_vec()).unwrap();
                chunks.push((name, Vec::new()));
            }
            // Message index: channel id u16 first.
            0x07 => chunks
                .last_mut()
                .unwrap()
                .1
                .push(topics[&u16_at(body)].clone()),
            _ => {}
        }
        pos = body + u64_at(pos + 1);
    }
    chunks
}

#[test]
fn record_compression_flag_sets_each_topics_chunk_compression_and_the_file_stays_clean() {
    let dir = tempdir();
    let scenario = dir.path().join("short.toml");
    std::fs::write(&scenario, "kind = \"odometry_runs\"\nseed = 3\nrobot = \"compress-test\"\n[odometry]\nruns = [{ path = \"straight\", direction = \"forward\", length_m = 4.0, repeats = 2 }]\n").unwrap();
    let out = dir.path().join("compressed.mcap");
    let (code, _, err) = run_fieldcal(&[
        "record",
        "--source",
        &format!("sim:{}", scenario.display()),
        "--out",
        out.to_str().unwrap(),
        "--speed",
        "0",
        "--compression",
        "/odom=lz4",
        "--compression",
        "/imu=none",
    ]);
    assert_eq!(code, 0, "{err}");
    let chunks = chunks_by_compression(&std::fs::read(&out).unwrap());
    let mut seen = std::collections::BTreeSet::new();
    for (compression, topics) in &chunks {
        for t in topics {
            let want = match t.as_str() {
                "/odom" => "lz4",
                "/imu" => "",
                _ => "zstd",
            };
            assert_eq!(compression, want, "chunk holding {t}: {chunks:?}");
            seen.insert(compression.clone());
        }
    }
    assert_eq!(seen.len(), 3, "{chunks:?}");
    let (code, stdout, err) = run_fieldcal(&["inspect", out.to_str().unwrap()]);
    assert_eq!(code, 0, "inspect finds problems: {stdout}{err}");
    // The independent decoder finds every message, topic by topic.
    let theirs = python_decode(&out, true);
    let mut ours: std::collections::BTreeMap<String, u64> = Default::default();
    let contents = read_file(&out, |m| {
        *ours.entry(m.channel.topic.clone()).or_default() += 1
    })
    .unwrap();
    assert_eq!(contents.report.mode, ReadMode::Indexed);
    assert!(ours["/odom"] > 100 && ours["/imu"] > 100, "{ours:?}");
    let theirs = theirs["topics"].as_object().unwrap();
    assert_eq!(theirs.len(), ours.len());
    for (topic, n) in &ours {
        assert_eq!(theirs[topic]["count"].as_u64(), Some(*n), "{topic}");
    }
}
