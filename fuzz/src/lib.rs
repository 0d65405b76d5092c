//! The fuzz targets' entry points: one function per input fieldcal reads from outside. Each
//! takes arbitrary bytes and must return without panicking, whatever they are; where a reader
//! promises more (a read report that stays inside the file, frames that do not depend on how
//! the stream was split), the entry point asserts it, so a broken promise is a crash too.
//!
//! `cargo fuzz run NAME` (`make fuzz`) drives them with libFuzzer (fuzz_targets/NAME.rs are
//! one line each); `cargo test` replays every file under `corpus/NAME/` and
//! `regressions/NAME/` through the same functions on the stable toolchain (tests/replay.rs).

use std::collections::BTreeMap;

use fieldcal_analysis::domain::{Input, Registry};
use fieldcal_analysis::measured::Table;
use fieldcal_analysis::sim::Scenario;
use fieldcal_ingest::frame::{Frame, FrameDecoder};
use fieldcal_ingest::inspect::inspect_bytes;
use fieldcal_ingest::msgs::*;
use fieldcal_ingest::read::read_bytes;
use fieldcal_ingest::trial::{pair_segments, Environment, TrialEvent, TrialMetadata};

/// A fuzz target's entry point.
pub type Entry = fn(&[u8]);

/// Every target: its name (the fuzz_targets/ file and the corpus folder) and entry point.
pub const TARGETS: &[(&str, Entry)] = &[
    ("mcap_reader", mcap_reader),
    ("cdr_messages", cdr_messages),
    ("bridge_frames", bridge_frames),
    ("measured_csv", measured_csv),
    ("trial_metadata", trial_metadata),
    ("environment_json", environment_json),
    ("scenario_toml", scenario_toml),
    ("upload_validation", upload_validation),
];

/// The MCAP reader, indexed and linear (recovery) paths, and CDR decoding of what it yields.
pub fn mcap_reader(data: &[u8]) {
    let mut handed_out = 0u64;
    let mut unverified = 0u64;
    let Ok(contents) = read_bytes(data, |m| {
        handed_out += 1;
        unverified += u64::from(!m.verified);
        // Decoded as the type its channel declares, as the validator does.
        let _ = check_decodes(&m.channel.type_name, m.data, &m.channel.topic);
    }) else {
        return;
    };
    let r = &contents.report;
    assert_eq!(
        r.messages_read, handed_out,
        "report counts what was handed out"
    );
    assert_eq!(r.unverified_messages, unverified);
    assert_eq!(r.file_bytes, data.len() as u64);
    for d in &r.damage {
        assert!(
            d.offset <= data.len() as u64,
            "damage at {} is outside the file",
            d.offset
        );
    }
    for a in &contents.attachments {
        assert!(
            a.data.len() <= data.len(),
            "an attachment larger than the file"
        );
    }
}

/// CDR decoding of every message type: the first byte picks the type, the rest is the
/// payload. A payload that decodes must encode again.
pub fn cdr_messages(data: &[u8]) {
    let Some((&pick, payload)) = data.split_first() else {
        return;
    };
    fn check<M: RosMessage>(payload: &[u8]) {
        if let Ok(m) = M::from_cdr(payload, "/fuzz") {
            let _ = m.to_cdr();
        }
    }
    match pick % 8 {
        0 => check::<LaserScan>(payload),
        1 => check::<Imu>(payload),
        2 => check::<CompressedImage>(payload),
        3 => check::<CameraInfo>(payload),
        4 => check::<Odometry>(payload),
        5 => check::<PoseStamped>(payload),
        6 => check::<TfMessage>(payload),
        _ => check::<StringMsg>(payload),
    }
}

fn frames_of(parts: &[&[u8]]) -> Vec<Frame> {
    let mut dec = FrameDecoder::new();
    let mut frames = Vec::new();
    for part in parts {
        dec.push(part);
        while let Some(f) = dec.next_frame() {
            if let Ok(f) = f {
                frames.push(f);
            }
        }
    }
    frames
}

/// The bridge frame decoder: the frames decoded from a stream do not depend on where it was
/// split (the first byte picks the split point).
pub fn bridge_frames(data: &[u8]) {
    let Some((&pick, stream)) = data.split_first() else {
        return;
    };
    let whole = frames_of(&[stream]);
    let at = if stream.is_empty() {
        0
    } else {
        pick as usize * stream.len() / 256
    };
    let (a, b) = stream.split_at(at);
    assert_eq!(
        whole,
        frames_of(&[a, b]),
        "split at {at} changed the frames"
    );
}

/// The measured-CSV reader and, for a table some domain recognises, its check and analysis
/// (what `fieldcal analyze TABLE.csv` and `POST /v1/tables` run).
pub fn measured_csv(data: &[u8]) {
    let Ok(table) = Table::from_csv_bytes("fuzz.csv", data) else {
        return;
    };
    let _ = table.to_json_rows();
    let reg = Registry::builtin();
    let Some(spec) = reg.table_spec(&table) else {
        return;
    };
    let Ok((_, domain)) = reg.domain_of(spec.kind) else {
        return;
    };
    let name = std::path::PathBuf::from("fuzz.csv");
    if domain.check_table(spec.kind, &name, &table).is_ok() && table.df.height() > 0 {
        let tables = [(name, table)];
        let _ = domain.analyze(spec.kind, "fuzz_robot", &Input::Tables(&tables));
    }
}

/// The `fieldcal.trial` metadata map (lines `key=value`) and `/trial/events` JSON (the lines
/// that start with `{`), paired into segments.
pub fn trial_metadata(data: &[u8]) {
    let text = String::from_utf8_lossy(data);
    let mut map = BTreeMap::new();
    let mut events = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.starts_with('{') {
            if let Ok(e) = TrialEvent::from_json(line) {
                events.push((i as u64 * 1_000, e));
            }
        } else if let Some((k, v)) = line.split_once('=') {
            map.insert(k.to_string(), v.to_string());
        }
    }
    if let Ok(md) = TrialMetadata::from_map(&map) {
        let again = TrialMetadata::from_map(&md.to_map()).expect("written metadata reads back");
        assert_eq!(again.to_map(), md.to_map());
    }
    let (segments, _problems) = pair_segments(&mut events);
    for s in &segments {
        if let Some((a, b)) = s.range_ns() {
            assert!(a <= b, "segment {a}..{b} ends before it starts");
        }
    }
}

/// `environment.json`: a value that parses writes back to one that parses the same.
pub fn environment_json(data: &[u8]) {
    if let Ok(env) = Environment::from_json(data) {
        let again = Environment::from_json(&env.to_json()).expect("written environment reads back");
        assert_eq!(again.to_json(), env.to_json());
    }
}

/// A scenario TOML, as `fieldcal simulate` and `record --source sim:` read it, with the
/// protocol checks the recorder runs before it simulates anything.
pub fn scenario_toml(data: &[u8]) {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    if let Ok(sc) = Scenario::from_toml(text, "fuzz.toml") {
        let _ = sc.check_protocols();
    }
}

/// The upload validation path: the inspection `POST /v1/recordings` runs with every kind's
/// rules, and for a recording it accepts, the analysis of its group.
pub fn upload_validation(data: &[u8]) {
    let reg = Registry::builtin();
    let rules = reg.inspect_rules();
    let Ok(ins) = inspect_bytes("upload.mcap", data, &rules) else {
        return;
    };
    if !ins.is_valid() {
        return;
    }
    let Some(kind) = ins.metadata.get("kind").cloned() else {
        return;
    };
    let dir = tempfile::tempdir().expect("a temporary directory");
    let path = dir.path().join("upload.mcap");
    std::fs::write(&path, data).expect("write the upload");
    let recs = [fieldcal_ingest::recording::Recording::file(&path)];
    let _ = fieldcal_analysis::domain::run_group(
        &reg,
        &kind,
        "fuzz_robot",
        Input::Recordings(&recs),
        &dir.path().join("out"),
        fieldcal_analysis::domain::CsvTables::Small,
    );
}
