//! `vision_pose` recordings → the boards as recorded (`environment.json` `landmarks`), the
//! nominal camera mount (`/tf_static` `base_link` → `camera_optical_frame`), the robot's
//! recorded start per segment (`/ground_truth/pose`), and the compressed images of each start
//! with the camera_info in force.

use std::collections::BTreeMap;

use fieldcal_ingest::msgs::{
    CameraInfo, CompressedImage, PoseStamped, RosMessage, StringMsg, TfMessage,
};
use fieldcal_ingest::recording::Recording;
use fieldcal_ingest::trial::{pair_segments, topics, Environment, TrialEvent};
use nalgebra::{Isometry3, Quaternion, Translation3, UnitQuaternion};

use crate::marker::camera::Camera;
use crate::sim::chessboard::Board;
use crate::{AnalysisError, Result};

/// The trial kind of chessboard start recordings (the domain is named after it).
pub const KIND: &str = "vision_pose";

/// One start (segment): the robot's recorded `base_link` pose.
#[derive(Debug, Clone)]
pub struct StartRec {
    pub segment: u32,
    pub map_from_base: Isometry3<f64>,
    /// The protocol label a simulator (or rig script) wrote, when present.
    pub back_off_m: Option<f64>,
}

/// One image with its start and the camera_info in force.
#[derive(Debug, Clone)]
pub struct ImageRec {
    /// Index into [`BoardTrial::starts`].
    pub start: usize,
    pub stamp_ns: u64,
    pub format: String,
    pub data: Vec<u8>,
    pub camera: Option<Camera>,
}

/// A `vision_pose` recording, decoded (images still compressed).
#[derive(Debug, Clone)]
pub struct BoardTrial {
    pub source: String,
    pub robot: String,
    pub trial_id: String,
    pub boards: Vec<Board>,
    pub base_from_camera: Isometry3<f64>,
    pub starts: Vec<StartRec>,
    pub images: Vec<ImageRec>,
    /// Messages, segments or images that could not be used, and why.
    pub skipped: Vec<String>,
    pub messages: BTreeMap<String, u64>,
}

fn iso(p: [f64; 3], q: [f64; 4], what: &str) -> std::result::Result<Isometry3<f64>, String> {
    let quat = Quaternion::new(q[3], q[0], q[1], q[2]);
    if !p.iter().chain(q.iter()).all(|v| v.is_finite()) || !(0.5..1.5).contains(&quat.norm()) {
        return Err(format!(
            "{what}: not a valid pose (finite position, unit quaternion)"
        ));
    }
    Ok(Isometry3::from_parts(
        Translation3::new(p[0], p[1], p[2]),
        UnitQuaternion::from_quaternion(quat),
    ))
}

/// The boards of `environment.json` `landmarks` (errors name the landmark and field).
pub fn boards_of(env: &Environment) -> std::result::Result<Vec<Board>, String> {
    let list = env
        .extra
        .get("landmarks")
        .and_then(|v| v.as_array())
        .ok_or("environment.json has no `landmarks` array (the chessboards and their poses)")?;
    let mut out = Vec::new();
    for (k, l) in list.iter().enumerate() {
        let at = |f: &str| format!("environment.json landmarks[{k}].{f}");
        if l.get("type").and_then(|t| t.as_str()) != Some("chessboard") {
            continue;
        }
        let int = |f: &str| {
            l.get(f)
                .and_then(|v| v.as_u64())
                .filter(|v| (2..=40).contains(v))
                .map(|v| v as u32)
                .ok_or_else(|| format!("{} must be an integer 2–40 (inner corners)", at(f)))
        };
        let nums = |f: &str, n: usize| -> std::result::Result<Vec<f64>, String> {
            let v: Vec<f64> = l
                .get(f)
                .and_then(|v| v.as_array())
                .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
                .unwrap_or_default();
            if v.len() != n || v.iter().any(|x| !x.is_finite()) {
                return Err(format!("{} must be {n} finite numbers", at(f)));
            }
            Ok(v)
        };
        let square_m = l
            .get("square_m")
            .and_then(|v| v.as_f64())
            .filter(|v| v.is_finite() && *v > 0.0 && *v < 1.0)
            .ok_or_else(|| format!("{} must be a positive size below 1 m", at("square_m")))?;
        let p = nums("position_m", 3)?;
        let q = nums("orientation_xyzw", 4)?;
        out.push(Board {
            id: l
                .get("id")
                .and_then(|v| v.as_str())
                .map_or_else(|| format!("board{k}"), str::to_string),
            cols: int("cols")?,
            rows: int("rows")?,
            square_m,
            map_from_board: iso([p[0], p[1], p[2]], [q[0], q[1], q[2], q[3]], &at("pose"))?,
        });
    }
    if out.is_empty() {
        return Err("environment.json `landmarks` has no chessboard".into());
    }
    Ok(out)
}

/// Decode a `vision_pose` recording (every image's compressed bytes kept: a start has a few
/// images, a trial some dozens).
pub fn load(rec: &Recording, kind: &str) -> Result<BoardTrial> {
    let path = rec.path.as_path();
    let origin = path.display().to_string();
    let mut events: Vec<(u64, TrialEvent)> = Vec::new();
    let mut truths: Vec<(u64, PoseStamped)> = Vec::new();
    let mut images: Vec<(u64, CompressedImage)> = Vec::new();
    let mut infos: Vec<(u64, std::result::Result<Camera, String>)> = Vec::new();
    let mut mount: Option<std::result::Result<Isometry3<f64>, String>> = None;
    let mut skipped = Vec::new();
    let mut messages = BTreeMap::new();
    let contents = rec.read(|m| {
        crate::report::count_message(&mut messages, &m.channel.topic);
        let t = m.stamp_ns();
        let topic = m.channel.topic.as_str();
        let r = match topic {
            topics::IMAGE => CompressedImage::from_cdr(m.data, topic)
                .map(|i| images.push((i.header.stamp.to_ns(), i))),
            topics::CAMERA_INFO => CameraInfo::from_cdr(m.data, topic)
                .map(|c| infos.push((c.header.stamp.to_ns(), Camera::from_info(&c)))),
            topics::GROUND_TRUTH => PoseStamped::from_cdr(m.data, topic)
                .map(|p| truths.push((p.header.stamp.to_ns(), p))),
            topics::TF_STATIC => TfMessage::from_cdr(m.data, topic).map(|tf| {
                for x in tf.transforms {
                    if x.header.frame_id == "base_link"
                        && x.child_frame_id == "camera_optical_frame"
                    {
                        let (v, q) = (x.transform.translation, x.transform.rotation);
                        mount = Some(iso(
                            [v.x, v.y, v.z],
                            [q.x, q.y, q.z, q.w],
                            "/tf_static base_link → camera_optical_frame",
                        ));
                    }
                }
            }),
            topics::EVENTS => StringMsg::from_cdr(m.data, topic)
                .and_then(|s| TrialEvent::from_json(&s.data).map(|e| events.push((t, e)))),
            _ => Ok(()),
        };
        if let Err(e) = r {
            skipped.push(e.to_string());
        }
    })?;
    let md = crate::report::trial_metadata_of_kind(&contents, path, kind)?;
    let bad = |reason: String| AnalysisError::Data {
        origin: origin.clone(),
        reason,
    };
    let env = crate::report::environment_of(&contents, path, "the boards' poses")?;
    let boards = boards_of(&env).map_err(bad)?;
    let base_from_camera = match mount {
        Some(Ok(m)) => m,
        Some(Err(e)) => return Err(bad(e)),
        None => {
            return Err(bad(
                "no /tf_static transform base_link → camera_optical_frame (the camera mount)"
                    .into(),
            ))
        }
    };
    truths.sort_by_key(|p| p.0);
    infos.sort_by_key(|p| p.0);
    images.sort_by_key(|p| p.0);
    let (paired, problems) = pair_segments(&mut events);
    skipped.extend(problems.into_iter().map(|p| p.message));
    let mut starts = Vec::new();
    let mut ranges = Vec::new();
    for s in &paired {
        let Some((start_ns, end_ns)) = s.range_ns() else {
            continue;
        };
        let extra = match &s.start {
            TrialEvent::SegmentStart { extra, .. } => extra,
            TrialEvent::SegmentEnd { .. } => continue,
        };
        let Some((_, p)) = truths.iter().find(|(t, _)| *t >= start_ns && *t <= end_ns) else {
            skipped.push(format!(
                "segment {}: no /ground_truth/pose inside",
                s.segment
            ));
            continue;
        };
        let (v, o) = (&p.pose.position, &p.pose.orientation);
        match iso([v.x, v.y, v.z], [o.x, o.y, o.z, o.w], "/ground_truth/pose") {
            Ok(m) => {
                starts.push(StartRec {
                    segment: s.segment,
                    map_from_base: m,
                    back_off_m: extra.get("back_off_m").and_then(|v| v.as_f64()),
                });
                ranges.push((start_ns, end_ns));
            }
            Err(e) => skipped.push(format!("segment {}: {e}", s.segment)),
        }
    }
    let out_images =
        crate::marker::extract::images_in_segments(images, &infos, &ranges, &mut skipped)
            .into_iter()
            .map(|(start, stamp_ns, img, camera)| ImageRec {
                start,
                stamp_ns,
                format: img.format,
                data: img.data,
                camera,
            })
            .collect();
    Ok(BoardTrial {
        source: origin,
        robot: md.robot.clone(),
        trial_id: md.trial_id.clone(),
        boards,
        base_from_camera,
        starts,
        images: out_images,
        skipped,
        messages,
    })
}
