//! `fieldcal inspect`: what a recording holds, and a validation report against the trial
//! format (errors and warnings naming topic and field).

use std::collections::BTreeMap;
use std::path::Path;

use serde::Serialize;

use crate::msgs::{self, Imu, LaserScan, Odometry, PoseStamped, RosMessage, StringMsg};
use crate::read::{self, Contents, RawMessage, ReadReport};
use crate::trial::{
    pair_segments, topics, within, Environment, TrialEvent, TrialMetadata, ENVIRONMENT_ATTACHMENT,
    METADATA_NAME,
};
use crate::Result;

/// How bad a finding is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Severity {
    Error,
    Warning,
}

/// One validation finding. `topic` and `field` say where, when it is about one.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Finding {
    pub severity: Severity,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub topic: Option<String>,
    #[serde(skip_serializing_if = "Option::is_none")]
    pub field: Option<String>,
    pub message: String,
}

/// Per-topic statistics. Times are acquisition stamps (MCAP publish time; log time when a
/// writer left publish time at 0), so a recording made faster than real time keeps its rates.
#[derive(Debug, Clone, Serialize)]
pub struct TopicSummary {
    pub topic: String,
    pub type_name: String,
    pub count: u64,
    pub first_stamp_ns: u64,
    pub last_stamp_ns: u64,
    pub rate_hz: f64,
    pub bytes: u64,
}

/// Segment as the events declare it.
#[derive(Debug, Clone, Serialize)]
pub struct SegmentSummary {
    pub segment: u32,
    pub start_ns: u64,
    pub end_ns: Option<u64>,
    pub ground_truth_poses: usize,
    pub scans: usize,
    #[serde(skip_serializing_if = "BTreeMap::is_empty")]
    pub fields: BTreeMap<String, serde_json::Value>,
}

/// Everything `inspect` prints.
#[derive(Debug, Clone, Serialize)]
pub struct Inspection {
    pub file: String,
    pub metadata: BTreeMap<String, String>,
    pub topics: Vec<TopicSummary>,
    pub start_ns: Option<u64>,
    pub end_ns: Option<u64>,
    pub segments: Vec<SegmentSummary>,
    pub attachments: Vec<String>,
    pub recovery: ReadReport,
    pub errors: Vec<Finding>,
    pub warnings: Vec<Finding>,
}

impl Inspection {
    pub fn is_valid(&self) -> bool {
        self.errors.is_empty()
    }
}

/// What one trial kind requires of a recording. The analysis domain that owns the kind
/// declares it (ingest knows no kinds itself); `inspect` checks a recording against the
/// rules of its kind and refuses a kind that no rules name.
#[derive(Debug, Clone, Default)]
pub struct KindRules {
    pub kind: String,
    /// Topics that must have messages, and how bad it is when they have none.
    pub topics: Vec<(&'static str, Severity)>,
    /// Attachments that must be present: (name, what they hold).
    pub attachments: Vec<(&'static str, &'static str)>,
    /// Exactly this many `/ground_truth/pose` messages inside every segment.
    pub ground_truth_per_segment: Option<usize>,
    /// Keys every `segment_start` event must carry.
    pub segment_fields: Vec<&'static str>,
    /// Warn about segments with no `/scan` message inside.
    pub warn_segments_without_scans: bool,
}

/// Per-topic decode problems, reported once per (topic, field) with a count.
#[derive(Default)]
struct Tally {
    count: u64,
    example: String,
}

#[derive(Default)]
struct Validator {
    topics: BTreeMap<String, TopicSummary>,
    problems: BTreeMap<(Severity2, String, String), Tally>,
    events: Vec<(u64, TrialEvent)>,
    ground_truth_ns: Vec<u64>,
    scan_ns: Vec<u64>,
}

/// Ordering-friendly severity for the tally key.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
enum Severity2 {
    Error,
    Warning,
}

impl Validator {
    fn problem(&mut self, sev: Severity2, topic: &str, field: &str, example: String) {
        let t = self
            .problems
            .entry((sev, topic.to_string(), field.to_string()))
            .or_default();
        t.count += 1;
        if t.example.is_empty() {
            t.example = example;
        }
    }

    fn visit(&mut self, m: RawMessage<'_>) {
        let topic = m.channel.topic.as_str();
        let s = self
            .topics
            .entry(topic.to_string())
            .or_insert_with(|| TopicSummary {
                topic: topic.to_string(),
                type_name: m.channel.type_name.clone(),
                count: 0,
                first_stamp_ns: u64::MAX,
                last_stamp_ns: 0,
                rate_hz: 0.0,
                bytes: 0,
            });
        s.count += 1;
        s.bytes += m.data.len() as u64;
        let time_ns = m.stamp_ns();
        s.first_stamp_ns = s.first_stamp_ns.min(time_ns);
        s.last_stamp_ns = s.last_stamp_ns.max(time_ns);
        match m.channel.type_name.as_str() {
            LaserScan::TYPE_NAME => match LaserScan::from_cdr(m.data, topic) {
                Ok(scan) => {
                    self.check_scan(topic, &scan);
                    if topic == topics::SCAN {
                        self.scan_ns.push(scan.header.stamp.to_ns());
                    }
                }
                Err(e) => self.problem(Severity2::Error, topic, "", e.to_string()),
            },
            Imu::TYPE_NAME => match Imu::from_cdr(m.data, topic) {
                Ok(imu) => {
                    if imu.header.stamp.to_ns() == 0 {
                        self.problem(
                            Severity2::Warning,
                            topic,
                            "header.stamp",
                            "header.stamp is zero".into(),
                        );
                    }
                    if !imu.angular_velocity.z.is_finite() {
                        self.problem(
                            Severity2::Error,
                            topic,
                            "angular_velocity.z",
                            "not finite".into(),
                        );
                    }
                }
                Err(e) => self.problem(Severity2::Error, topic, "", e.to_string()),
            },
            Odometry::TYPE_NAME => match Odometry::from_cdr(m.data, topic) {
                Ok(o) => {
                    if topic == topics::ODOM
                        && (o.header.frame_id != "odom" || o.child_frame_id != "base_link")
                    {
                        self.problem(
                            Severity2::Warning,
                            topic,
                            "header.frame_id",
                            format!(
                                "expected odom → base_link, got {} → {}",
                                o.header.frame_id, o.child_frame_id
                            ),
                        );
                    }
                }
                Err(e) => self.problem(Severity2::Error, topic, "", e.to_string()),
            },
            PoseStamped::TYPE_NAME => match PoseStamped::from_cdr(m.data, topic) {
                Ok(p) => {
                    if topic == topics::GROUND_TRUTH {
                        if p.header.frame_id != "map" {
                            self.problem(
                                Severity2::Warning,
                                topic,
                                "header.frame_id",
                                format!("expected `map`, got `{}`", p.header.frame_id),
                            );
                        }
                        self.ground_truth_ns.push(p.header.stamp.to_ns());
                    }
                }
                Err(e) => self.problem(Severity2::Error, topic, "", e.to_string()),
            },
            StringMsg::TYPE_NAME => match StringMsg::from_cdr(m.data, topic) {
                Ok(s) if topic == topics::EVENTS => match TrialEvent::from_json(&s.data) {
                    Ok(e) => self.events.push((time_ns, e)),
                    Err(e) => self.problem(Severity2::Error, topic, "data", e.to_string()),
                },
                Ok(_) => {}
                Err(e) => self.problem(Severity2::Error, topic, "", e.to_string()),
            },
            other if msgs::KNOWN_TYPES.contains(&other) => {
                if let Err(e) = msgs::check_decodes(other, m.data, topic) {
                    self.problem(Severity2::Error, topic, "", e.to_string());
                }
            }
            _ => {}
        }
    }

    fn check_scan(&mut self, topic: &str, scan: &LaserScan) {
        if scan.header.frame_id != "laser" {
            self.problem(
                Severity2::Warning,
                topic,
                "header.frame_id",
                format!("expected `laser`, got `{}`", scan.header.frame_id),
            );
        }
        if scan.header.stamp.to_ns() == 0 {
            self.problem(
                Severity2::Warning,
                topic,
                "header.stamp",
                "header.stamp is zero".into(),
            );
        }
        if !(scan.angle_increment.is_finite() && scan.angle_increment > 0.0) {
            self.problem(
                Severity2::Error,
                topic,
                "angle_increment",
                format!("must be positive, is {}", scan.angle_increment),
            );
        } else if !scan.ranges.is_empty() {
            let last = scan.angle_min + scan.angle_increment * (scan.ranges.len() - 1) as f32;
            if (last - scan.angle_max).abs() > scan.angle_increment * 0.5 {
                self.problem(
                    Severity2::Error,
                    topic,
                    "angle_max",
                    format!(
                        "{} beams from angle_min {} by {} end at {last}, not angle_max {}",
                        scan.ranges.len(),
                        scan.angle_min,
                        scan.angle_increment,
                        scan.angle_max
                    ),
                );
            }
        }
        if scan.range_min.partial_cmp(&scan.range_max) != Some(std::cmp::Ordering::Less) {
            self.problem(
                Severity2::Error,
                topic,
                "range_min",
                format!(
                    "range_min {} is not below range_max {}",
                    scan.range_min, scan.range_max
                ),
            );
        }
        if scan.ranges.is_empty() {
            self.problem(
                Severity2::Error,
                topic,
                "ranges",
                "scan has no beams".into(),
            );
        }
        let invalid = scan
            .ranges
            .iter()
            .filter(|r| !scan.is_valid_range(**r))
            .count();
        if invalid > 0 {
            self.problem(
                Severity2::Warning,
                topic,
                "ranges",
                format!(
                    "{invalid} of {} beams invalid (NaN, inf or outside [range_min, range_max])",
                    scan.ranges.len()
                ),
            );
        }
        if !scan.intensities.is_empty() && scan.intensities.len() != scan.ranges.len() {
            self.problem(
                Severity2::Error,
                topic,
                "intensities",
                format!(
                    "{} intensities for {} ranges",
                    scan.intensities.len(),
                    scan.ranges.len()
                ),
            );
        }
    }
}

fn finding(
    severity: Severity,
    topic: Option<&str>,
    field: Option<&str>,
    message: impl Into<String>,
) -> Finding {
    Finding {
        severity,
        topic: topic.map(str::to_string),
        field: field.map(str::to_string),
        message: message.into(),
    }
}

/// Read and validate one recording against the rules of its kind (`rules` lists every kind
/// the caller knows; a kind not in it is an error naming the known ones).
pub fn inspect_file(path: &Path, rules: &[KindRules]) -> Result<Inspection> {
    inspect_recording(&crate::recording::Recording::file(path), rules)
}

/// [`inspect_file`] for a recording with the trial metadata given for it (a plain rosbag2
/// file): the report then says what the kind still needs.
pub fn inspect_recording(
    rec: &crate::recording::Recording,
    rules: &[KindRules],
) -> Result<Inspection> {
    let mut v = Validator::default();
    let contents = rec.read(|m| v.visit(m))?;
    Ok(finish(rec.path.display().to_string(), v, contents, rules))
}

/// Read and validate a recording held in memory.
pub fn inspect_bytes(name: &str, bytes: &[u8], rules: &[KindRules]) -> Result<Inspection> {
    let mut v = Validator::default();
    let contents = read::read_bytes(bytes, |m| v.visit(m))?;
    Ok(finish(name.to_string(), v, contents, rules))
}

/// Expected type of each topic the format names.
const TOPIC_TYPES: &[(&str, &str)] = &[
    (topics::SCAN, LaserScan::TYPE_NAME),
    (topics::IMU, Imu::TYPE_NAME),
    (topics::ODOM, Odometry::TYPE_NAME),
    (topics::IMAGE, msgs::CompressedImage::TYPE_NAME),
    (topics::CAMERA_INFO, msgs::CameraInfo::TYPE_NAME),
    (topics::TF_STATIC, msgs::TfMessage::TYPE_NAME),
    (topics::GROUND_TRUTH, PoseStamped::TYPE_NAME),
    (topics::EVENTS, StringMsg::TYPE_NAME),
];

fn finish(
    file: String,
    mut v: Validator,
    contents: Contents,
    all_rules: &[KindRules],
) -> Inspection {
    let mut out: Vec<Finding> = Vec::new();
    let report = &contents.report;
    if report.profile != "ros2" {
        out.push(finding(
            Severity::Error,
            None,
            Some("header.profile"),
            format!(
                "MCAP profile is `{}`, the trial format needs `ros2`",
                report.profile
            ),
        ));
    }
    for d in &report.damage {
        out.push(finding(
            Severity::Error,
            None,
            None,
            format!(
                "damaged file: {} bytes at offset {} dropped: {}",
                d.length, d.offset, d.reason
            ),
        ));
    }
    if !report.complete {
        out.push(finding(Severity::Warning, None, None, "file has no footer (recording was interrupted); read linearly, every complete chunk recovered"));
    }
    if report.unverified_messages > 0 {
        out.push(finding(
            Severity::Warning,
            None,
            None,
            format!(
                "{} messages were salvaged from the cut last chunk: complete records, but no CRC \
                 vouches for them (the chunk's checksum covers bytes that are not in the file); \
                 `fieldcal analyze` uses them",
                report.unverified_messages
            ),
        ));
    }
    if report.messages_without_channel > 0 {
        out.push(finding(
            Severity::Error,
            None,
            None,
            format!(
                "{} messages reference channels declared only in dropped chunks",
                report.messages_without_channel
            ),
        ));
    }
    for ch in contents.channels.values() {
        let t = Some(ch.topic.as_str());
        if ch.message_encoding != "cdr" {
            out.push(finding(
                Severity::Error,
                t,
                Some("message_encoding"),
                format!("`{}`, expected `cdr`", ch.message_encoding),
            ));
        }
        if !ch.type_name.is_empty() && ch.schema_encoding != "ros2msg" {
            out.push(finding(
                Severity::Error,
                t,
                Some("schema.encoding"),
                format!("`{}`, expected `ros2msg`", ch.schema_encoding),
            ));
        }
        if let Some((_, want)) = TOPIC_TYPES.iter().find(|(name, _)| *name == ch.topic) {
            if ch.type_name != *want {
                out.push(finding(
                    Severity::Error,
                    t,
                    Some("schema.name"),
                    format!("type `{}`, the trial format says `{want}`", ch.type_name),
                ));
            }
        }
    }
    // Metadata.
    let metadata = contents
        .metadata_named(METADATA_NAME)
        .cloned()
        .unwrap_or_default();
    let kind = match contents.metadata_named(METADATA_NAME) {
        None => {
            out.push(finding(
                Severity::Error,
                None,
                Some(METADATA_NAME),
                "no `fieldcal.trial` metadata record",
            ));
            None
        }
        Some(m) => match TrialMetadata::from_map(m) {
            Ok(md) => Some(md.kind),
            Err(e) => {
                let field = match &e {
                    crate::IngestError::Metadata { field, .. } => {
                        format!("{METADATA_NAME}.{field}")
                    }
                    _ => format!("{METADATA_NAME}.kind"),
                };
                out.push(finding(Severity::Error, None, Some(&field), e.to_string()));
                None
            }
        },
    };
    let rules = match &kind {
        Some(k) => match all_rules.iter().find(|r| r.kind == k.as_str()) {
            Some(r) => Some(r),
            None => {
                let known: Vec<&str> = all_rules.iter().map(|r| r.kind.as_str()).collect();
                out.push(finding(
                    Severity::Error,
                    None,
                    Some(&format!("{METADATA_NAME}.kind")),
                    format!("unknown trial kind `{k}`; known: {}", known.join(", ")),
                ));
                None
            }
        },
        None => None,
    };
    let kind_name = kind.as_ref().map(|k| k.as_str()).unwrap_or("");
    let env = contents.attachment_named(ENVIRONMENT_ATTACHMENT);
    if let Some(Err(e)) = env.map(|a| Environment::from_json(&a.data)) {
        out.push(finding(
            Severity::Error,
            None,
            Some(ENVIRONMENT_ATTACHMENT),
            e.to_string(),
        ));
    }
    for (name, what) in rules.map(|r| r.attachments.as_slice()).unwrap_or_default() {
        if contents.attachment_named(name).is_none() {
            out.push(finding(
                Severity::Error,
                None,
                Some(name),
                format!("{kind_name} trials need the {name} attachment ({what})"),
            ));
        }
    }
    let count = |t: &str| v.topics.get(t).map(|s| s.count).unwrap_or(0);
    for (t, sev) in rules.map(|r| r.topics.as_slice()).unwrap_or_default() {
        if count(t) == 0 {
            out.push(finding(
                *sev,
                Some(t),
                None,
                format!("no messages; {kind_name} trials need this topic"),
            ));
        }
    }
    // Segments: paired once (`trial::pair_segments`), as every extractor pairs them.
    v.ground_truth_ns.sort_unstable();
    v.scan_ns.sort_unstable();
    let (paired, problems) = pair_segments(&mut v.events);
    for p in problems {
        out.push(finding(
            Severity::Error,
            Some(topics::EVENTS),
            Some(p.field),
            p.message,
        ));
    }
    let mut segments: Vec<SegmentSummary> = Vec::new();
    for seg in &paired {
        let fields = seg.start.fields();
        for key in rules
            .map(|r| r.segment_fields.as_slice())
            .unwrap_or_default()
        {
            if !fields.contains_key(*key) {
                out.push(finding(
                    Severity::Error,
                    Some(topics::EVENTS),
                    Some(key),
                    format!("segment {}: {kind_name} trials need `{key}`", seg.segment),
                ));
            }
        }
        let mut s = SegmentSummary {
            segment: seg.segment,
            start_ns: seg.start_ns,
            end_ns: seg.end_ns,
            ground_truth_poses: 0,
            scans: 0,
            fields,
        };
        if let Some((a, b)) = seg.range_ns() {
            s.ground_truth_poses = within(&v.ground_truth_ns, |t| *t, a, b).len();
            s.scans = within(&v.scan_ns, |t| *t, a, b).len();
            if let Some(want) = rules.and_then(|r| r.ground_truth_per_segment) {
                if s.ground_truth_poses != want {
                    out.push(finding(
                        Severity::Error,
                        Some(topics::GROUND_TRUTH),
                        None,
                        format!(
                            "segment {}: {} ground-truth poses, {kind_name} trials need {want}",
                            s.segment, s.ground_truth_poses
                        ),
                    ));
                }
            }
            if rules.is_some_and(|r| r.warn_segments_without_scans) && s.scans == 0 {
                out.push(finding(
                    Severity::Warning,
                    Some(topics::SCAN),
                    None,
                    format!("segment {}: no scans inside the segment", s.segment),
                ));
            }
        }
        segments.push(s);
    }
    for ((sev, topic, field), t) in &v.problems {
        let severity = if *sev == Severity2::Error {
            Severity::Error
        } else {
            Severity::Warning
        };
        let msg = if t.count > 1 {
            format!("{} (in {} messages)", t.example, t.count)
        } else {
            t.example.clone()
        };
        out.push(finding(
            severity,
            Some(topic),
            (!field.is_empty()).then_some(field.as_str()),
            msg,
        ));
    }
    let mut topics: Vec<TopicSummary> = v.topics.into_values().collect();
    for t in &mut topics {
        let span_s = (t.last_stamp_ns.saturating_sub(t.first_stamp_ns)) as f64 * 1e-9;
        t.rate_hz = if t.count > 1 && span_s > 0.0 {
            (t.count - 1) as f64 / span_s
        } else {
            0.0
        };
    }
    let start_ns = topics.iter().map(|t| t.first_stamp_ns).min();
    let end_ns = topics.iter().map(|t| t.last_stamp_ns).max();
    let (errors, warnings) = out.into_iter().partition(|f| f.severity == Severity::Error);
    Inspection {
        file,
        metadata,
        topics,
        start_ns,
        end_ns,
        segments,
        attachments: contents
            .attachments
            .iter()
            .map(|a| format!("{} ({}, {} bytes)", a.name, a.media_type, a.data.len()))
            .collect(),
        recovery: contents.report,
        errors,
        warnings,
    }
}
