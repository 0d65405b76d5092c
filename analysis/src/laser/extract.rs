//! `laser_box` recordings → a tidy beam table: one row per valid beam of every scan, with the
//! range expected by ray casting from the recorded reference pose against `environment.json`.

use std::path::Path;

use fieldcal_ingest::msgs::{LaserScan, PoseStamped, RosMessage, StringMsg, TfMessage};
use fieldcal_ingest::recording::Recording;
use fieldcal_ingest::trial::{pair_segments, topics, within, Environment, TrialEvent};
use nalgebra::{Isometry2, Point2, Vector2};
use rayon::prelude::*;

use crate::sim::world::{Hit, World};
use crate::{AnalysisError, Result};

/// One scan as recorded.
#[derive(Debug, Clone)]
pub struct ScanRec {
    pub stamp_ns: u64,
    pub angle_min_rad: f64,
    pub angle_increment_rad: f64,
    pub range_min_m: f32,
    pub range_max_m: f32,
    pub ranges_m: Vec<f32>,
}

/// One static pose of the trial with its scans.
#[derive(Debug, Clone)]
pub struct SegmentRec {
    pub segment: u32,
    pub label: String,
    pub protocol: String,
    /// Recorded reference pose of `base_link` in `map`.
    pub map_from_base: Isometry2<f64>,
    pub scans: Vec<ScanRec>,
}

/// A `laser_box` recording, decoded.
#[derive(Debug, Clone)]
pub struct LaserTrial {
    pub source: String,
    pub robot: String,
    pub trial_id: String,
    pub env: Environment,
    /// Nominal mounting from `/tf_static` (identity when absent).
    pub base_from_laser: Isometry2<f64>,
    pub powered_at_ns: u64,
    pub segments: Vec<SegmentRec>,
    /// Segments or messages that could not be used, and why.
    pub skipped: Vec<String>,
    pub messages_decoded: u64,
    /// Messages read, per topic.
    pub messages: std::collections::BTreeMap<String, u64>,
}

fn bad(path: &Path, reason: impl Into<String>) -> AnalysisError {
    AnalysisError::Data {
        origin: path.display().to_string(),
        reason: reason.into(),
    }
}

/// Decode a `laser_box` recording (with the metadata given for it, if any).
pub fn load(rec: &Recording) -> Result<LaserTrial> {
    let path = rec.path.as_path();
    let mut events: Vec<(u64, TrialEvent)> = Vec::new();
    let mut poses: Vec<(u64, PoseStamped)> = Vec::new();
    let mut scans: Vec<ScanRec> = Vec::new();
    let mut tf: Option<TfMessage> = None;
    let mut skipped = Vec::new();
    let mut decoded = 0u64;
    let mut messages = std::collections::BTreeMap::new();
    let contents = rec.read(|m| {
        crate::report::count_message(&mut messages, &m.channel.topic);
        let t = m.stamp_ns();
        let topic = m.channel.topic.as_str();
        let r = match topic {
            topics::SCAN => LaserScan::from_cdr(m.data, topic).map(|s| {
                scans.push(ScanRec {
                    stamp_ns: s.header.stamp.to_ns(),
                    angle_min_rad: s.angle_min as f64,
                    angle_increment_rad: s.angle_increment as f64,
                    range_min_m: s.range_min,
                    range_max_m: s.range_max,
                    ranges_m: s.ranges,
                })
            }),
            topics::GROUND_TRUTH => PoseStamped::from_cdr(m.data, topic)
                .map(|p| poses.push((p.header.stamp.to_ns(), p))),
            topics::TF_STATIC => TfMessage::from_cdr(m.data, topic).map(|x| tf = Some(x)),
            topics::EVENTS => StringMsg::from_cdr(m.data, topic)
                .and_then(|s| TrialEvent::from_json(&s.data).map(|e| events.push((t, e)))),
            _ => Ok(()),
        };
        match r {
            Ok(()) => decoded += 1,
            Err(e) => skipped.push(e.to_string()),
        }
    })?;
    let md = crate::report::trial_metadata_of_kind(&contents, path, super::KIND)?;
    let env = crate::report::environment_of(&contents, path, "the box's walls")?;
    let base_from_laser = tf
        .and_then(|t| {
            t.transforms
                .into_iter()
                .find(|x| x.header.frame_id == "base_link" && x.child_frame_id == "laser")
        })
        .map(|x| {
            Isometry2::new(
                Vector2::new(x.transform.translation.x, x.transform.translation.y),
                x.transform.rotation.yaw_rad(),
            )
        })
        .unwrap_or_else(Isometry2::identity);
    scans.sort_by_key(|s| s.stamp_ns);
    poses.sort_by_key(|p| p.0);
    let powered_at_ns = md
        .laser_powered_at
        .map(|t| {
            t.duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_nanos() as u64)
                .unwrap_or(0)
        })
        .or(scans.first().map(|s| s.stamp_ns))
        .unwrap_or(0);
    let (paired, problems) = pair_segments(&mut events);
    skipped.extend(problems.into_iter().map(|p| p.message));
    let mut segments = Vec::new();
    for seg in &paired {
        let Some((t0, t1)) = seg.range_ns() else {
            continue;
        };
        let (s, fields) = (seg.segment, seg.start.fields());
        let text = |k: &str| fields.get(k).and_then(|v| v.as_str()).map(str::to_string);
        let label = text("pose").unwrap_or_else(|| format!("segment{s}"));
        let protocol = text("protocol").unwrap_or_default();
        let in_seg = within(&poses, |p| p.0, t0, t1);
        if in_seg.len() != 1 {
            skipped.push(format!(
                "segment {s} ({label}): {} reference poses, need 1",
                in_seg.len()
            ));
            continue;
        }
        let p = &in_seg[0].1.pose;
        let map_from_base = Isometry2::new(
            Vector2::new(p.position.x, p.position.y),
            p.orientation.yaw_rad(),
        );
        let seg_scans: Vec<ScanRec> = within(&scans, |x| x.stamp_ns, t0, t1).to_vec();
        if seg_scans.is_empty() {
            skipped.push(format!("segment {s} ({label}): no scans"));
            continue;
        }
        segments.push(SegmentRec {
            segment: s,
            label,
            protocol,
            map_from_base,
            scans: seg_scans,
        });
    }
    if segments.is_empty() {
        return Err(bad(
            path,
            "no usable segment (each needs one reference pose and scans)",
        ));
    }
    Ok(LaserTrial {
        source: path.display().to_string(),
        robot: md.robot,
        trial_id: md.trial_id,
        env,
        base_from_laser,
        powered_at_ns,
        segments,
        skipped,
        messages_decoded: decoded,
        messages,
    })
}

/// Apply the macro `$apply` to the column names of [`BeamTable`] (all of equal length).
macro_rules! beam_columns {
    ($apply:ident) => {
        $apply!(
            trial,
            group,
            segment,
            scan,
            beam,
            angle_rad,
            range_m,
            expected_m,
            wall,
            incidence_rad,
            t_powered_s,
            laser_x_m,
            laser_y_m,
            laser_yaw_rad
        )
    };
}

/// The tidy beam table, one row per valid beam (column vectors of equal length).
#[derive(Debug, Clone, Default)]
pub struct BeamTable {
    pub trial: Vec<u32>,
    /// Pose group over all trials (trial, segment), in `0..n_groups`.
    pub group: Vec<u32>,
    pub segment: Vec<u32>,
    pub scan: Vec<u32>,
    pub beam: Vec<u32>,
    pub angle_rad: Vec<f64>,
    pub range_m: Vec<f64>,
    pub expected_m: Vec<f64>,
    pub wall: Vec<u32>,
    pub incidence_rad: Vec<f64>,
    pub t_powered_s: Vec<f64>,
    /// Recorded laser pose in `map` for the row's scan.
    pub laser_x_m: Vec<f64>,
    pub laser_y_m: Vec<f64>,
    pub laser_yaw_rad: Vec<f64>,
    /// Group labels: (trial index, segment label, protocol).
    pub groups: Vec<(u32, String, String)>,
}

impl BeamTable {
    pub fn len(&self) -> usize {
        self.range_m.len()
    }
    pub fn is_empty(&self) -> bool {
        self.range_m.is_empty()
    }
    fn reserve(&mut self, rows: usize) {
        macro_rules! reserve { ($($f:ident),*) => { $( self.$f.reserve(rows); )* } }
        beam_columns!(reserve);
    }
    fn extend(&mut self, o: BeamTable) {
        macro_rules! ext { ($($f:ident),*) => { $( self.$f.extend(o.$f); )* } }
        beam_columns!(ext);
    }
}

/// Build the beam table of several trials (segments in parallel).
pub fn beam_table(trials: &[LaserTrial]) -> BeamTable {
    let mut jobs = Vec::new();
    let mut groups = Vec::new();
    for (ti, t) in trials.iter().enumerate() {
        for s in &t.segments {
            jobs.push((ti, s, groups.len() as u32));
            groups.push((ti as u32, s.label.clone(), s.protocol.clone()));
        }
    }
    let worlds: Vec<World> = trials.iter().map(|t| World::new(&t.env)).collect();
    let parts: Vec<BeamTable> = jobs
        .par_iter()
        .map(|&(ti, seg, g)| {
            let trial = &trials[ti];
            let map_from_laser = seg.map_from_base * trial.base_from_laser;
            let origin = Point2::from(map_from_laser.translation.vector);
            let yaw = map_from_laser.rotation.angle();
            let mut out = BeamTable::default();
            out.reserve(seg.scans.iter().map(|s| s.ranges_m.len()).sum());
            // The segment has one reference pose, so a beam angle has one expected hit:
            // cast once per beam, again only if a scan's beam angles differ.
            let mut hits: Vec<Option<Hit>> = Vec::new();
            let mut hits_for = None;
            for (k, scan) in seg.scans.iter().enumerate() {
                let t_s = scan.stamp_ns.saturating_sub(trial.powered_at_ns) as f64 * 1e-9;
                let angles = (
                    scan.angle_min_rad.to_bits(),
                    scan.angle_increment_rad.to_bits(),
                    scan.ranges_m.len(),
                );
                if hits_for != Some(angles) {
                    hits = (0..scan.ranges_m.len())
                        .map(|i| {
                            let theta = scan.angle_min_rad + i as f64 * scan.angle_increment_rad;
                            worlds[ti].cast(origin, yaw + theta)
                        })
                        .collect();
                    hits_for = Some(angles);
                }
                for (i, &r) in scan.ranges_m.iter().enumerate() {
                    if !(r.is_finite() && r >= scan.range_min_m && r <= scan.range_max_m) {
                        continue;
                    }
                    let theta = scan.angle_min_rad + i as f64 * scan.angle_increment_rad;
                    let Some(hit) = hits[i] else {
                        continue;
                    };
                    out.trial.push(ti as u32);
                    out.group.push(g);
                    out.segment.push(seg.segment);
                    out.scan.push(k as u32);
                    out.beam.push(i as u32);
                    out.angle_rad.push(theta);
                    out.range_m.push(r as f64);
                    out.expected_m.push(hit.range_m);
                    out.wall.push(hit.wall as u32);
                    out.incidence_rad.push(hit.incidence_rad);
                    out.t_powered_s.push(t_s);
                    out.laser_x_m.push(origin.x);
                    out.laser_y_m.push(origin.y);
                    out.laser_yaw_rad.push(yaw);
                }
            }
            out
        })
        .collect();
    let mut table = BeamTable {
        groups,
        ..Default::default()
    };
    table.reserve(parts.iter().map(BeamTable::len).sum());
    for p in parts {
        table.extend(p);
    }
    table
}
