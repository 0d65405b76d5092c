//! Writes the generated part of the seed corpora under fuzz/corpus/ (small files: a short
//! simulated trial of each recording kind, whole and cut, messages of every type, bridge
//! frames, trial metadata and events). The published tables and scenarios are copied from
//! datasets/. Run from the repository root: `make fuzz-seeds`.
//! The outputs are deterministic (seeded simulations), so re-running changes nothing.

use std::path::Path;

use fieldcal_analysis::domain::Registry;
use fieldcal_analysis::sim::odometry::RunSpec;
use fieldcal_analysis::sim::Scenario;
use fieldcal_ingest::frame::{encode, Frame};
use fieldcal_ingest::msgs::*;
use fieldcal_ingest::trial::{Direction, Environment, TrialEvent, TrialKind, TrialMetadata};
use fieldcal_ingest::write::{write_items, WriterOptions};

fn put(target: &str, name: &str, bytes: &[u8]) {
    let dir = Path::new("fuzz/corpus").join(target);
    std::fs::create_dir_all(&dir).unwrap();
    std::fs::write(dir.join(name), bytes).unwrap();
}

fn small_scenario(kind: &str) -> Scenario {
    let mut sc = Scenario::new(TrialKind::new(kind).unwrap(), 7);
    sc.trial_id = Some(format!("seed-{kind}"));
    sc.laser.scans_per_pose = 1;
    sc.laser.sweep_scans_per_heading = 1;
    sc.odometry.rate_hz = 5.0;
    sc.odometry.rest_s = 0.5;
    sc.odometry.runs = vec![RunSpec::straight(Direction::Forward, 1.0, 1)];
    sc
}

fn main() {
    let reg = Registry::builtin();
    let tmp = tempfile::tempdir().unwrap();
    for kind in ["odometry_runs", "laser_box"] {
        let items = reg.simulate(&small_scenario(kind)).unwrap();
        let path = tmp.path().join("seed.mcap");
        write_items(&path, items, &WriterOptions::default()).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        for target in ["mcap_reader", "upload_validation"] {
            put(target, &format!("{kind}.mcap"), &bytes);
            put(
                target,
                &format!("{kind}_cut.mcap"),
                &bytes[..bytes.len() * 2 / 3],
            );
        }
    }

    let scan = LaserScan {
        ranges: vec![1.0, 2.0, f32::NAN, 4.0],
        intensities: vec![0.5; 4],
        ..Default::default()
    };
    let mut tf = TfMessage::default();
    tf.transforms.push(TransformStamped::default());
    let payloads: [(u8, Vec<u8>); 8] = [
        (0, scan.to_cdr()),
        (1, Imu::default().to_cdr()),
        (
            2,
            CompressedImage {
                format: "png".into(),
                data: vec![0x89, b'P', b'N', b'G'],
                ..Default::default()
            }
            .to_cdr(),
        ),
        (3, CameraInfo::default().to_cdr()),
        (4, Odometry::default().to_cdr()),
        (5, PoseStamped::default().to_cdr()),
        (6, tf.to_cdr()),
        (
            7,
            StringMsg {
                data: TrialEvent::start(1).to_json(),
            }
            .to_cdr(),
        ),
    ];
    for (pick, payload) in &payloads {
        let mut seed = vec![*pick];
        seed.extend_from_slice(payload);
        put("cdr_messages", &format!("type{pick}.bin"), &seed);
    }

    let md = TrialMetadata::new(
        TrialKind::new("odometry_runs").unwrap(),
        "r1",
        "t1",
        std::time::UNIX_EPOCH,
    );
    let mut stream = vec![128u8];
    for f in [
        Frame::Metadata {
            name: "fieldcal.trial".into(),
            map: md.to_map(),
        },
        Frame::Attachment {
            name: "environment.json".into(),
            media_type: "application/json".into(),
            data: Environment::square_box(1.8).to_json(),
        },
        Frame::Message {
            topic: "/odom".into(),
            type_name: Odometry::TYPE_NAME.into(),
            stamp_ns: 1_000,
            data: Odometry::default().to_cdr(),
        },
        Frame::End,
    ] {
        stream.extend_from_slice(&encode(&f));
    }
    put("bridge_frames", "session.bin", &stream);

    let mut text = String::new();
    for (k, v) in md.to_map() {
        text.push_str(&format!("{k}={v}\n"));
    }
    for e in [TrialEvent::start(1), TrialEvent::start(2)] {
        text.push_str(&e.to_json());
        text.push('\n');
    }
    put("trial_metadata", "metadata_and_events.txt", text.as_bytes());
    put(
        "environment_json",
        "square_box.json",
        &Environment::square_box(1.8).to_json(),
    );

    for entry in std::fs::read_dir("datasets/measured").unwrap() {
        let p = entry.unwrap().path();
        if p.extension().is_some_and(|e| e == "csv") {
            put(
                "measured_csv",
                p.file_name().unwrap().to_str().unwrap(),
                &std::fs::read(&p).unwrap(),
            );
        }
    }
    for entry in std::fs::read_dir("datasets/scenarios").unwrap() {
        let p = entry.unwrap().path();
        put(
            "scenario_toml",
            p.file_name().unwrap().to_str().unwrap(),
            &std::fs::read(&p).unwrap(),
        );
    }
    println!("seed corpora written under fuzz/corpus/");
}
