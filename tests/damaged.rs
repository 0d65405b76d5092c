//! Damaged and wrong input through `fieldcal inspect`: truncated and bit-flipped files are
//! recovered and reported, a non-MCAP file is a clear error naming the file.

use fieldcal_tests::*;
use rand::{Rng, SeedableRng};

fn inspect_json(path: &std::path::Path) -> (i32, serde_json::Value) {
    let (code, out, err) = run_fieldcal(&["inspect", "--json", path.to_str().unwrap()]);
    assert!(code == 0 || code == 2, "inspect failed ({code}): {err}");
    (
        code,
        serde_json::from_str::<serde_json::Value>(&out).unwrap()["recordings"][0].clone(),
    )
}

#[test]
fn truncated_and_bit_flipped_recordings_are_recovered_and_reported() {
    let dir = tempdir();
    let src = dir.path().join("odo.mcap");
    let (code, _, err) = run_fieldcal(&[
        "simulate",
        "odometry_runs",
        "--seed",
        "4",
        "--out",
        src.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let bytes = std::fs::read(&src).unwrap();
    let (code, full) = inspect_json(&src);
    assert_eq!(code, 0, "{full}");
    let total = full["recovery"]["messages_read"].as_u64().unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    for _ in 0..6 {
        let cut = rng.gen_range(bytes.len() / 4..bytes.len() - 100);
        let p = dir.path().join("cut.mcap");
        std::fs::write(&p, &bytes[..cut]).unwrap();
        let (code, ins) = inspect_json(&p);
        let got = ins["recovery"]["messages_read"].as_u64().unwrap();
        assert_eq!(ins["recovery"]["mode"], "linear");
        assert!(got > 0 && got < total, "cut at {cut}: {got} of {total}");
        assert_eq!(code, 2, "a damaged file is reported as invalid");
        let damage = ins["recovery"]["damage"].as_array().unwrap();
        assert!(
            damage
                .iter()
                .any(|d| d["reason"].as_str().unwrap().contains("truncated")),
            "{damage:?}"
        );
    }
    for _ in 0..6 {
        let mut b = bytes.clone();
        let at = rng.gen_range(1000..b.len() / 2);
        b[at] ^= 0x10;
        let p = dir.path().join("flip.mcap");
        std::fs::write(&p, &b).unwrap();
        let (_, ins) = inspect_json(&p);
        let got = ins["recovery"]["messages_read"].as_u64().unwrap();
        let dropped = !ins["recovery"]["damage"].as_array().unwrap().is_empty();
        assert!(
            got == total || dropped,
            "flip at {at}: {got} of {total} messages and no damage reported"
        );
        assert!(
            got >= total / 2,
            "flip at {at}: recovered only {got} of {total}"
        );
    }
}

#[test]
fn a_file_that_is_not_mcap_is_a_clear_error_naming_it() {
    let dir = tempdir();
    let p = dir.path().join("notes.mcap");
    std::fs::write(&p, "robot went left\n").unwrap();
    let (code, _, err) = run_fieldcal(&["inspect", p.to_str().unwrap()]);
    assert_eq!(code, 1);
    assert!(
        err.contains("notes.mcap") && err.contains("not an MCAP file"),
        "{err}"
    );
}

#[test]
fn unknown_trial_kind_and_bad_effects_are_refused_with_the_reason() {
    let (code, _, err) = run_fieldcal(&["simulate", "juggling", "--out", "/dev/null"]);
    assert_eq!(code, 1);
    assert!(err.contains("unknown trial kind `juggling`"), "{err}");
    let (code, _, err) = run_fieldcal(&[
        "simulate",
        "laser_box",
        "--out",
        "/dev/null",
        "--effect",
        "mount_yaw:yaw=1",
    ]);
    assert_eq!(code, 1);
    assert!(err.contains("yaw_deg"), "{err}");
}

#[test]
fn inspect_names_topic_and_field_of_format_violations() {
    use fieldcal_ingest::msgs::*;
    use fieldcal_ingest::trial::*;
    use fieldcal_ingest::write::{TrialWriter, WriterOptions};
    let dir = tempdir();
    let p = dir.path().join("bad.mcap");
    let mut w = TrialWriter::create(&p, &WriterOptions::default()).unwrap();
    let mut md = TrialMetadata::new(
        TrialKind::new("laser_box").unwrap(),
        "r",
        "t",
        std::time::SystemTime::UNIX_EPOCH,
    )
    .to_map();
    md.remove("robot");
    w.write_metadata(METADATA_NAME, md).unwrap();
    w.write(
        "/scan",
        10,
        &LaserScan {
            header: Header::new(10, "lidar"),
            angle_min: -1.0,
            angle_max: 1.0,
            angle_increment: 0.5,
            range_min: 0.1,
            range_max: 5.0,
            ranges: vec![1.0, f32::NAN, 1.0],
            ..Default::default()
        },
    )
    .unwrap();
    w.write(
        "/odom",
        10,
        &StringMsg {
            data: "oops".into(),
        },
    )
    .unwrap();
    w.write(
        "/trial/events",
        11,
        &StringMsg {
            data: "{\"event\":\"segment_start\",\"segment\":1}".into(),
        },
    )
    .unwrap();
    w.finish().unwrap();
    let (code, ins) = inspect_json(&p);
    assert_eq!(code, 2);
    let all: Vec<&serde_json::Value> = ins["errors"]
        .as_array()
        .unwrap()
        .iter()
        .chain(ins["warnings"].as_array().unwrap())
        .collect();
    let has = |topic: Option<&str>, field: &str, text: &str| {
        all.iter().any(|f| {
            f["topic"].as_str() == topic
                && f["field"].as_str() == Some(field)
                && f["message"].as_str().unwrap().contains(text)
        })
    };
    assert!(has(None, "fieldcal.trial.robot", "missing"), "{all:?}");
    assert!(
        has(Some("/odom"), "schema.name", "nav_msgs/msg/Odometry"),
        "{all:?}"
    );
    assert!(has(Some("/scan"), "angle_max", "not angle_max"), "{all:?}");
    assert!(has(Some("/scan"), "header.frame_id", "lidar"), "{all:?}");
    assert!(
        has(Some("/scan"), "ranges", "1 of 3 beams invalid"),
        "{all:?}"
    );
    assert!(
        has(Some("/trial/events"), "segment", "segment 1 never ends"),
        "{all:?}"
    );
}

/// A recording re-written by the Python `mcap` writer (one chunk per MiB, lz4 or zstd) and cut
/// inside its last chunk: the complete records of the cut chunk are salvaged, reported as
/// unverified, and `fieldcal analyze` runs on what was kept.
#[test]
fn cut_large_chunks_of_another_writer_give_up_their_complete_records() {
    let dir = tempdir();
    let src = dir.path().join("odo.mcap");
    simulate("odometry_runs", 11, &[], &src);
    let (code, full) = inspect_json(&src);
    assert_eq!(code, 0, "{full}");
    let total = full["recovery"]["messages_read"].as_u64().unwrap();
    for compression in ["lz4", "zstd"] {
        let big = dir.path().join(format!("big_{compression}.mcap"));
        let out = std::process::Command::new(python())
            .arg(workspace_root().join("tests/interop/rewrite.py"))
            .args([&src, &big])
            .arg(compression)
            .output()
            .unwrap();
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let (code, whole) = inspect_json(&big);
        assert_eq!(code, 0, "{compression}: {whole}");
        assert_eq!(whole["recovery"]["messages_read"], total, "{compression}");
        assert_eq!(whole["recovery"]["unverified_messages"], 0, "{compression}");
        // Cut where the last chunk is about half read: the summary is at most a few kB.
        let bytes = std::fs::read(&big).unwrap();
        let cut = dir.path().join(format!("cut_{compression}.mcap"));
        let at = bytes.len() - bytes.len() / 6;
        std::fs::write(&cut, &bytes[..at]).unwrap();
        let (_, ins) = inspect_json(&cut);
        let got = ins["recovery"]["messages_read"].as_u64().unwrap();
        let unverified = ins["recovery"]["unverified_messages"].as_u64().unwrap();
        assert!(
            unverified > 0 && got < total,
            "{compression}: {got} of {total} read, {unverified} unverified"
        );
        let warned = ins["warnings"].as_array().unwrap().iter().any(|w| {
            w["message"]
                .as_str()
                .unwrap_or("")
                .contains(&format!("{unverified} messages were salvaged"))
        });
        assert!(warned, "{compression}: {ins}");
        let (code, _, err) = run_fieldcal(&[
            "analyze",
            cut.to_str().unwrap(),
            "--out",
            dir.path()
                .join(format!("analysis_{compression}"))
                .to_str()
                .unwrap(),
        ]);
        assert_eq!(code, 0, "{compression}: analyze of the cut file: {err}");
        eprintln!(
            "{compression}: {} bytes, cut at {at}: {got} of {total} messages kept, {unverified} of them salvaged unverified",
            bytes.len()
        );
    }
}
