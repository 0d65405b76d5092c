//! The trial format's metadata, environment and segment events (see `docs/trial-format.md`).

use std::collections::BTreeMap;
use std::fmt;
use std::str::FromStr;
use std::time::SystemTime;

use serde::{Deserialize, Serialize};

use crate::{IngestError, Result};

/// Name of the MCAP Metadata record holding the trial metadata.
pub const METADATA_NAME: &str = "fieldcal.trial";
/// Value of the `format` key.
pub const FORMAT_V1: &str = "fieldcal.trial/1";
/// Name of the environment attachment.
pub const ENVIRONMENT_ATTACHMENT: &str = "environment.json";

/// Topic names fixed by the trial format.
pub mod topics {
    pub const SCAN: &str = "/scan";
    pub const IMU: &str = "/imu";
    pub const ODOM: &str = "/odom";
    pub const IMAGE: &str = "/camera/image/compressed";
    pub const CAMERA_INFO: &str = "/camera/camera_info";
    pub const TF_STATIC: &str = "/tf_static";
    pub const GROUND_TRUTH: &str = "/ground_truth/pose";
    pub const EVENTS: &str = "/trial/events";
}

/// A trial kind: a lowercase identifier (`[a-z][a-z0-9_]*`, at most 64 bytes). Parse, don't
/// validate: a malformed kind is an error here. Which kinds fieldcal *analyses* is not the
/// format's business: the analysis registry (`fieldcal_analysis::domain::Registry`) owns the
/// list and refuses a kind no domain declares, naming the known ones.
#[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub struct TrialKind(String);

impl TrialKind {
    /// Longest accepted kind, in bytes.
    pub const MAX_LEN: usize = 64;

    pub fn new(s: &str) -> Result<Self> {
        let ok = !s.is_empty()
            && s.len() <= Self::MAX_LEN
            && s.as_bytes()[0].is_ascii_lowercase()
            && s.bytes()
                .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_');
        if ok {
            Ok(TrialKind(s.to_string()))
        } else {
            Err(IngestError::UnknownKind(
                s.chars().take(Self::MAX_LEN).collect(),
            ))
        }
    }

    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl TryFrom<String> for TrialKind {
    type Error = IngestError;
    fn try_from(s: String) -> Result<Self> {
        TrialKind::new(&s)
    }
}

impl From<TrialKind> for String {
    fn from(k: TrialKind) -> String {
        k.0
    }
}

impl fmt::Display for TrialKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl FromStr for TrialKind {
    type Err = IngestError;
    fn from_str(s: &str) -> Result<Self> {
        TrialKind::new(s)
    }
}

/// Is `s` a name fieldcal can use in paths and URLs (robots): ASCII letters, digits, `.`, `_`
/// and `-`, 1 to 200 bytes, not starting with `.`?
pub fn is_safe_name(s: &str) -> bool {
    (1..=200).contains(&s.len())
        && !s.starts_with('.')
        && s.bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"._-".contains(&b))
}

/// The `fieldcal.trial` metadata, parsed. Invariant: `started_at` is valid RFC 3339.
#[derive(Debug, Clone, PartialEq)]
pub struct TrialMetadata {
    pub kind: TrialKind,
    pub robot: String,
    pub trial_id: String,
    pub started_at: SystemTime,
    pub laser_powered_at: Option<SystemTime>,
    pub site: Option<String>,
    pub operator: Option<String>,
    pub notes: Option<String>,
}

fn parse_time(field: &str, value: &str) -> Result<SystemTime> {
    humantime::parse_rfc3339_weak(value).map_err(|e| IngestError::Metadata {
        field: field.to_string(),
        reason: format!("`{value}` is not RFC 3339: {e}"),
    })
}

/// RFC 3339 with nanoseconds, UTC.
pub fn format_time(t: SystemTime) -> String {
    humantime::format_rfc3339_nanos(t).to_string()
}

impl TrialMetadata {
    pub fn new(kind: TrialKind, robot: &str, trial_id: &str, started_at: SystemTime) -> Self {
        TrialMetadata {
            kind,
            robot: robot.to_string(),
            trial_id: trial_id.to_string(),
            started_at,
            laser_powered_at: None,
            site: None,
            operator: None,
            notes: None,
        }
    }

    /// The string map stored in the MCAP Metadata record.
    pub fn to_map(&self) -> BTreeMap<String, String> {
        let mut m = BTreeMap::new();
        m.insert("format".into(), FORMAT_V1.into());
        m.insert("kind".into(), self.kind.as_str().into());
        m.insert("robot".into(), self.robot.clone());
        m.insert("trial_id".into(), self.trial_id.clone());
        m.insert("started_at".into(), format_time(self.started_at));
        if let Some(t) = self.laser_powered_at {
            m.insert("laser_powered_at".into(), format_time(t));
        }
        for (k, v) in [
            ("site", &self.site),
            ("operator", &self.operator),
            ("notes", &self.notes),
        ] {
            if let Some(v) = v {
                m.insert(k.into(), v.clone());
            }
        }
        m
    }

    /// Parse the metadata map; errors name the offending key.
    pub fn from_map(m: &BTreeMap<String, String>) -> Result<Self> {
        let get = |k: &str| {
            m.get(k)
                .filter(|v| !v.is_empty())
                .ok_or_else(|| IngestError::Metadata {
                    field: k.into(),
                    reason: "required key is missing or empty".into(),
                })
        };
        let format = get("format")?;
        if format != FORMAT_V1 {
            return Err(IngestError::Metadata {
                field: "format".into(),
                reason: format!("`{format}` is not `{FORMAT_V1}`"),
            });
        }
        let kind: TrialKind = get("kind")?.parse()?;
        Ok(TrialMetadata {
            kind,
            robot: get("robot")?.clone(),
            trial_id: get("trial_id")?.clone(),
            started_at: parse_time("started_at", get("started_at")?)?,
            laser_powered_at: m
                .get("laser_powered_at")
                .map(|v| parse_time("laser_powered_at", v))
                .transpose()?,
            site: m.get("site").cloned(),
            operator: m.get("operator").cloned(),
            notes: m.get("notes").cloned(),
        })
    }
}

/// A wall segment of the environment, metres in `map`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Wall {
    pub id: String,
    pub a: [f64; 2],
    pub b: [f64; 2],
}

/// `environment.json`: the known surroundings in the `map` frame. Later kinds add `markers`
/// and `nodes`; unknown keys are kept in `extra`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Environment {
    pub frame: String,
    #[serde(default)]
    pub walls: Vec<Wall>,
    #[serde(flatten)]
    pub extra: BTreeMap<String, serde_json::Value>,
}

impl Environment {
    /// Parse and check: frame is `map`, every wall has finite end points and non-zero length.
    pub fn from_json(bytes: &[u8]) -> Result<Self> {
        let env: Environment =
            serde_json::from_slice(bytes).map_err(|e| IngestError::Environment(e.to_string()))?;
        if env.frame != "map" {
            return Err(IngestError::Environment(format!(
                "field `frame` is `{}`, expected `map`",
                env.frame
            )));
        }
        for (i, w) in env.walls.iter().enumerate() {
            let finite = w.a.iter().chain(w.b.iter()).all(|v| v.is_finite());
            let len = ((w.a[0] - w.b[0]).powi(2) + (w.a[1] - w.b[1]).powi(2)).sqrt();
            if !finite || len < 1e-9 {
                return Err(IngestError::Environment(format!(
                    "walls[{i}] (`{}`): end points must be finite and distinct",
                    w.id
                )));
            }
        }
        Ok(env)
    }

    pub fn to_json(&self) -> Vec<u8> {
        // A struct of strings, numbers and JSON values always serialises.
        serde_json::to_vec_pretty(self).expect("environment serialises")
    }

    /// The 1.80 m square box of the DTU laser protocol, corner at the origin.
    pub fn square_box(edge_m: f64) -> Self {
        let e = edge_m;
        let wall = |id: &str, a: [f64; 2], b: [f64; 2]| Wall {
            id: id.into(),
            a,
            b,
        };
        Environment {
            frame: "map".into(),
            walls: vec![
                wall("south", [0.0, 0.0], [e, 0.0]),
                wall("east", [e, 0.0], [e, e]),
                wall("north", [e, e], [0.0, e]),
                wall("west", [0.0, e], [0.0, 0.0]),
            ],
            extra: BTreeMap::new(),
        }
    }
}

/// Direction of an odometry run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Direction {
    Forward,
    Backward,
}

/// Path of a segment: an odometry run (`straight`, `square_cw`, `square_ccw`) or a
/// `topological` segment (`panorama`: snapshots turning clockwise on a node; `route`: a drive
/// among the nodes; `spin`: turns in place on a node; `sweep`: a straight drive through a node
/// facing one way, the digital-zoom test of seed 003's figs. 14 and 15).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PathType {
    Straight,
    SquareCw,
    SquareCcw,
    Panorama,
    Route,
    Spin,
    Sweep,
}

impl PathType {
    /// An odometry run's path (what an `odometry_runs` segment may carry).
    pub fn is_odometry_run(self) -> bool {
        matches!(
            self,
            PathType::Straight | PathType::SquareCw | PathType::SquareCcw
        )
    }
}

/// One JSON object on `/trial/events`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
pub enum TrialEvent {
    SegmentStart {
        segment: u32,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        direction: Option<Direction>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        commanded_m: Option<f64>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        compensation_pct: Option<f64>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        path: Option<PathType>,
        #[serde(default, skip_serializing_if = "Option::is_none")]
        side_m: Option<f64>,
        /// Free-form extra fields (e.g. a pose label), kept as written.
        #[serde(flatten)]
        extra: BTreeMap<String, serde_json::Value>,
    },
    SegmentEnd {
        segment: u32,
    },
}

impl TrialEvent {
    pub fn start(segment: u32) -> Self {
        TrialEvent::SegmentStart {
            segment,
            direction: None,
            commanded_m: None,
            compensation_pct: None,
            path: None,
            side_m: None,
            extra: BTreeMap::new(),
        }
    }
    pub fn segment(&self) -> u32 {
        match self {
            TrialEvent::SegmentStart { segment, .. } | TrialEvent::SegmentEnd { segment } => {
                *segment
            }
        }
    }
    /// The fields of a `segment_start` (typed ones and extras alike) by key; empty for an end.
    pub fn fields(&self) -> BTreeMap<String, serde_json::Value> {
        let TrialEvent::SegmentStart {
            direction,
            commanded_m,
            compensation_pct,
            path,
            side_m,
            extra,
            ..
        } = self
        else {
            return BTreeMap::new();
        };
        let mut fields = extra.clone();
        let mut put = |k: &str, v: Option<serde_json::Value>| {
            if let Some(v) = v {
                fields.insert(k.to_string(), v);
            }
        };
        put("direction", direction.map(|d| serde_json::json!(d)));
        put("commanded_m", commanded_m.map(|d| serde_json::json!(d)));
        put(
            "compensation_pct",
            compensation_pct.map(|d| serde_json::json!(d)),
        );
        put("path", path.map(|d| serde_json::json!(d)));
        put("side_m", side_m.map(|d| serde_json::json!(d)));
        fields
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string(self).expect("event serialises")
    }
    pub fn from_json(s: &str) -> Result<Self> {
        serde_json::from_str(s).map_err(|e| IngestError::Event(format!("`{s}`: {e}")))
    }
}

/// A segment as `/trial/events` declares it: where it starts and ends (message stamps) and the
/// `segment_start` event with its fields. `end_ns` is `None` for a segment that never ends.
#[derive(Debug, Clone, PartialEq)]
pub struct Segment {
    pub segment: u32,
    pub start_ns: u64,
    pub end_ns: Option<u64>,
    pub start: TrialEvent,
}

impl Segment {
    /// The closed range `[start_ns, end_ns]`, for a segment that ended.
    pub fn range_ns(&self) -> Option<(u64, u64)> {
        self.end_ns.map(|e| (self.start_ns, e))
    }
}

/// A problem with the events, with the field of the event it is about (`segment`, `event`).
#[derive(Debug, Clone, PartialEq)]
pub struct SegmentProblem {
    pub field: &'static str,
    pub message: String,
}

/// Pair `segment_start` and `segment_end` events (sorted here by stamp) into segments, with one
/// set of checks for every reader: a start while another segment is open, an end that matches
/// no open segment, a segment that never ends. Every start gives a segment, in order.
pub fn pair_segments(events: &mut [(u64, TrialEvent)]) -> (Vec<Segment>, Vec<SegmentProblem>) {
    events.sort_by_key(|(t, _)| *t);
    let mut segments: Vec<Segment> = Vec::new();
    let mut problems = Vec::new();
    let mut open: Option<usize> = None;
    for (t, e) in events.iter() {
        match e {
            TrialEvent::SegmentStart { segment, .. } => {
                if let Some(i) = open {
                    problems.push(SegmentProblem {
                        field: "event",
                        message: format!(
                            "segment {} starts before segment {} ended",
                            segment, segments[i].segment
                        ),
                    });
                }
                segments.push(Segment {
                    segment: *segment,
                    start_ns: *t,
                    end_ns: None,
                    start: e.clone(),
                });
                open = Some(segments.len() - 1);
            }
            TrialEvent::SegmentEnd { segment } => match open {
                Some(i) if segments[i].segment == *segment => {
                    segments[i].end_ns = Some(*t);
                    open = None;
                }
                _ => problems.push(SegmentProblem {
                    field: "segment",
                    message: format!("segment_end for segment {segment}, which is not open"),
                }),
            },
        }
    }
    for s in segments.iter().filter(|s| s.end_ns.is_none()) {
        problems.push(SegmentProblem {
            field: "segment",
            message: format!("segment {} never ends", s.segment),
        });
    }
    (segments, problems)
}

/// The items of `sorted` (ascending by `stamp_ns`) stamped inside `[a, b]`.
pub fn within<T>(sorted: &[T], stamp_ns: impl Fn(&T) -> u64, a: u64, b: u64) -> &[T] {
    let lo = sorted.partition_point(|x| stamp_ns(x) < a);
    let hi = sorted.partition_point(|x| stamp_ns(x) <= b);
    &sorted[lo..hi.max(lo)]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn metadata_round_trips_and_names_bad_fields() {
        let mut md = TrialMetadata::new(
            TrialKind::new("some_kind").unwrap(),
            "dtu-field-1",
            "t1",
            SystemTime::UNIX_EPOCH,
        );
        md.site = Some("DTU".into());
        let back = TrialMetadata::from_map(&md.to_map()).unwrap();
        assert_eq!(back, md);
        let mut m = md.to_map();
        m.insert("kind".into(), "Juggling!".into());
        assert!(
            matches!(TrialMetadata::from_map(&m), Err(IngestError::UnknownKind(k)) if k == "Juggling!")
        );
        for bad in ["", "9lives", "a-b", "laser box", &"k".repeat(65)] {
            assert!(TrialKind::new(bad).is_err(), "{bad:?}");
        }
        assert_eq!(
            TrialKind::new("marker_sphere2").unwrap().as_str(),
            "marker_sphere2"
        );
        let mut m = md.to_map();
        m.remove("robot");
        assert!(
            matches!(TrialMetadata::from_map(&m), Err(IngestError::Metadata { field, .. }) if field == "robot")
        );
        let mut m = md.to_map();
        m.insert("started_at".into(), "yesterday".into());
        assert!(
            matches!(TrialMetadata::from_map(&m), Err(IngestError::Metadata { field, .. }) if field == "started_at")
        );
    }

    #[test]
    fn events_parse_as_the_format_writes_them() {
        let e = TrialEvent::from_json(r#"{"event": "segment_start", "segment": 3, "direction": "forward", "commanded_m": 7.0, "path": "straight", "label": "p1"}"#).unwrap();
        match &e {
            TrialEvent::SegmentStart {
                segment,
                direction,
                commanded_m,
                path,
                extra,
                ..
            } => {
                assert_eq!(
                    (*segment, *direction, *commanded_m, *path),
                    (
                        3,
                        Some(Direction::Forward),
                        Some(7.0),
                        Some(PathType::Straight)
                    )
                );
                assert_eq!(extra["label"], "p1");
            }
            _ => panic!("wrong variant"),
        }
        assert_eq!(TrialEvent::from_json(&e.to_json()).unwrap(), e);
        assert!(TrialEvent::from_json(r#"{"event": "segment_explode", "segment": 1}"#).is_err());
    }

    #[test]
    fn environment_rejects_wrong_frame_and_degenerate_walls() {
        let env = Environment::square_box(1.8);
        assert_eq!(Environment::from_json(&env.to_json()).unwrap(), env);
        assert!(Environment::from_json(br#"{"frame": "odom", "walls": []}"#).is_err());
        assert!(Environment::from_json(
            br#"{"frame": "map", "walls": [{"id": "w", "a": [1, 1], "b": [1, 1]}]}"#
        )
        .is_err());
    }

    #[test]
    fn segments_pair_once_with_every_problem_named() {
        let start = |n| TrialEvent::start(n);
        let end = |n| TrialEvent::SegmentEnd { segment: n };
        let mut ev = vec![
            (50, end(2)),
            (10, start(1)),
            (20, end(1)),
            (30, start(2)),
            (40, start(3)),
            (60, end(9)),
        ];
        let (segs, problems) = pair_segments(&mut ev);
        let got: Vec<(u32, u64, Option<u64>)> = segs
            .iter()
            .map(|s| (s.segment, s.start_ns, s.end_ns))
            .collect();
        assert_eq!(got, [(1, 10, Some(20)), (2, 30, None), (3, 40, None)]);
        let msgs: Vec<&str> = problems.iter().map(|p| p.message.as_str()).collect();
        assert_eq!(
            msgs,
            [
                "segment 3 starts before segment 2 ended",
                "segment_end for segment 2, which is not open",
                "segment_end for segment 9, which is not open",
                "segment 2 never ends",
                "segment 3 never ends"
            ]
        );
        assert_eq!(problems[0].field, "event");
        let stamps = [5u64, 10, 15, 20, 25];
        assert_eq!(within(&stamps, |s| *s, 10, 20), &[10, 15, 20]);
        assert!(within(&stamps, |s| *s, 21, 22).is_empty());
        assert!(within(&stamps, |s| *s, 30, 10).is_empty());
    }
}
