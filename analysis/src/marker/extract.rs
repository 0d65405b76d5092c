//! `marker_sphere` recordings → poses (segments) with the marker's true sphere centres and the
//! nominal camera pose, and the compressed images of each pose with the camera_info in force.
//! Images stay compressed here; [`super::detect`] decodes them one at a time.

use std::collections::BTreeMap;

use fieldcal_ingest::msgs::{CameraInfo, CompressedImage, PoseStamped, RosMessage, StringMsg};
use fieldcal_ingest::recording::Recording;
use fieldcal_ingest::trial::{
    pair_segments, topics, Environment, TrialEvent, ENVIRONMENT_ATTACHMENT,
};
use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion};

use super::camera::Camera;
use crate::Result;

/// The marker of one pose, in `map` (from its `segment_start`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MarkerTruth {
    pub orange_centre_m: Point3<f64>,
    pub blue_centre_m: Point3<f64>,
    pub orange_radius_m: f64,
    pub blue_radius_m: f64,
}

/// One pose of the trial.
#[derive(Debug, Clone)]
pub struct PoseRec {
    pub segment: u32,
    pub marker: MarkerTruth,
    /// The recorded (nominal) camera optical frame in `map`.
    pub map_from_camera: Isometry3<f64>,
    /// Protocol labels the simulator (or a rig script) wrote, when present.
    pub distance_mm: Option<f64>,
    pub camera_angle_deg: Option<f64>,
    pub marker_yaw_deg: Option<f64>,
    pub lighting: Option<f64>,
}

/// One image with the pose it belongs to and the camera_info in force when it was taken.
#[derive(Debug, Clone)]
pub struct ImageRec {
    /// Index into [`MarkerTrial::poses`].
    pub pose: usize,
    pub stamp_ns: u64,
    pub format: String,
    pub data: Vec<u8>,
    pub camera: Option<Camera>,
}

/// A `marker_sphere` recording, decoded (images still compressed).
#[derive(Debug, Clone)]
pub struct MarkerTrial {
    pub source: String,
    pub robot: String,
    pub trial_id: String,
    pub poses: Vec<PoseRec>,
    pub images: Vec<ImageRec>,
    /// Messages, segments or images that could not be used, and why.
    pub skipped: Vec<String>,
    pub messages: BTreeMap<String, u64>,
}

fn vec3(v: &serde_json::Value, key: &str) -> std::result::Result<Point3<f64>, String> {
    let a = v
        .get(key)
        .and_then(|x| x.as_array())
        .ok_or_else(|| format!("`marker.{key}` missing or not an array"))?;
    let f: Vec<f64> = a.iter().filter_map(|x| x.as_f64()).collect();
    if f.len() != 3 || f.iter().any(|x| !x.is_finite()) {
        return Err(format!("`marker.{key}` must be 3 finite numbers"));
    }
    Ok(Point3::new(f[0], f[1], f[2]))
}

fn marker_of(
    extra: &BTreeMap<String, serde_json::Value>,
) -> std::result::Result<MarkerTruth, String> {
    let m = extra
        .get("marker")
        .ok_or("segment_start has no `marker` (sphere centres in map)")?;
    let r = |k: &str| {
        m.get(k)
            .and_then(|x| x.as_f64())
            .filter(|x| x.is_finite() && *x > 0.0)
            .ok_or_else(|| format!("`marker.{k}` missing or not a positive number"))
    };
    Ok(MarkerTruth {
        orange_centre_m: vec3(m, "orange_center_m")?,
        blue_centre_m: vec3(m, "blue_center_m")?,
        orange_radius_m: r("orange_radius_m")?,
        blue_radius_m: r("blue_radius_m")?,
    })
}

/// Decode a `marker_sphere` recording, every image's compressed bytes in memory.
pub fn load(rec: &Recording) -> Result<MarkerTrial> {
    load_with(rec, true)
}

/// Decode a `marker_sphere` recording without keeping the images' bytes (`data` empty): the
/// index [`super::detect::detect_recording`] streams the images against.
pub fn load_index(rec: &Recording) -> Result<MarkerTrial> {
    load_with(rec, false)
}

fn load_with(rec: &Recording, keep_data: bool) -> Result<MarkerTrial> {
    let path = rec.path.as_path();
    let mut events: Vec<(u64, TrialEvent)> = Vec::new();
    let mut truths: Vec<(u64, PoseStamped)> = Vec::new();
    // Images and camera infos in file order: (stamp, image) and (stamp, camera or error).
    let mut images: Vec<(u64, CompressedImage)> = Vec::new();
    let mut infos: Vec<(u64, std::result::Result<Camera, String>)> = Vec::new();
    let mut skipped = Vec::new();
    let mut messages = BTreeMap::new();
    let contents = rec.read(|m| {
        crate::report::count_message(&mut messages, &m.channel.topic);
        let t = m.stamp_ns();
        let topic = m.channel.topic.as_str();
        let r = match topic {
            topics::IMAGE => CompressedImage::from_cdr(m.data, topic).map(|mut i| {
                if !keep_data {
                    i.data = Vec::new();
                }
                images.push((i.header.stamp.to_ns(), i))
            }),
            topics::CAMERA_INFO => CameraInfo::from_cdr(m.data, topic)
                .map(|c| infos.push((c.header.stamp.to_ns(), Camera::from_info(&c)))),
            topics::GROUND_TRUTH => PoseStamped::from_cdr(m.data, topic)
                .map(|p| truths.push((p.header.stamp.to_ns(), p))),
            topics::EVENTS => StringMsg::from_cdr(m.data, topic)
                .and_then(|s| TrialEvent::from_json(&s.data).map(|e| events.push((t, e)))),
            _ => Ok(()),
        };
        if let Err(e) = r {
            skipped.push(e.to_string());
        }
    })?;
    let md = crate::report::trial_metadata_of_kind(&contents, path, super::KIND)?;
    if let Some(env) = contents.attachment_named(ENVIRONMENT_ATTACHMENT) {
        let env = Environment::from_json(&env.data)?;
        if !env.extra.contains_key("markers") {
            skipped.push(
                "environment.json has no `markers`; the segment_start markers are used".into(),
            );
        }
    }
    truths.sort_by_key(|p| p.0);
    infos.sort_by_key(|p| p.0);
    images.sort_by_key(|p| p.0);
    let (paired, problems) = pair_segments(&mut events);
    skipped.extend(problems.into_iter().map(|p| p.message));
    let mut poses = Vec::new();
    let mut ranges = Vec::new();
    for s in &paired {
        let Some((start_ns, end_ns)) = s.range_ns() else {
            continue; // named in `problems`
        };
        let extra = match &s.start {
            TrialEvent::SegmentStart { extra, .. } => extra,
            TrialEvent::SegmentEnd { .. } => continue,
        };
        let marker = match marker_of(extra) {
            Ok(m) => m,
            Err(e) => {
                skipped.push(format!("segment {}: {e}", s.segment));
                continue;
            }
        };
        let inside: Vec<&PoseStamped> = truths
            .iter()
            .filter(|(t, _)| *t >= start_ns && *t <= end_ns)
            .map(|(_, p)| p)
            .collect();
        let Some(p) = inside.first() else {
            skipped.push(format!(
                "segment {}: no /ground_truth/pose inside",
                s.segment
            ));
            continue;
        };
        let o = &p.pose.orientation;
        let q = Quaternion::new(o.w, o.x, o.y, o.z);
        if q.norm() <= 0.5
            || q.norm() >= 1.5
            || ![p.pose.position.x, p.pose.position.y, p.pose.position.z]
                .iter()
                .all(|v| v.is_finite())
        {
            skipped.push(format!(
                "segment {}: /ground_truth/pose is not a valid pose",
                s.segment
            ));
            continue;
        }
        let num = |k: &str| extra.get(k).and_then(|v| v.as_f64());
        poses.push(PoseRec {
            segment: s.segment,
            marker,
            map_from_camera: Isometry3::from_parts(
                Translation3::new(p.pose.position.x, p.pose.position.y, p.pose.position.z),
                UnitQuaternion::from_quaternion(q),
            ),
            distance_mm: num("distance_mm"),
            camera_angle_deg: num("camera_angle_deg"),
            marker_yaw_deg: num("marker_yaw_deg"),
            lighting: num("lighting"),
        });
        ranges.push((start_ns, end_ns));
    }
    let out_images = images_in_segments(images, &infos, &ranges, &mut skipped)
        .into_iter()
        .map(|(pose, stamp_ns, img, camera)| ImageRec {
            pose,
            stamp_ns,
            format: img.format,
            data: img.data,
            camera,
        })
        .collect();
    Ok(MarkerTrial {
        source: path.display().to_string(),
        robot: md.robot.clone(),
        trial_id: md.trial_id.clone(),
        poses,
        images: out_images,
        skipped,
        messages,
    })
}

/// The images inside segments (`ranges`, inclusive), each with the segment's index and the
/// camera_info in force (the last one stamped before it). Images outside every segment are
/// counted, an unusable camera_info named, in `skipped`. All inputs sorted by stamp.
pub(crate) fn images_in_segments(
    images: Vec<(u64, CompressedImage)>,
    infos: &[(u64, std::result::Result<Camera, String>)],
    ranges: &[(u64, u64)],
    skipped: &mut Vec<String>,
) -> Vec<(usize, u64, CompressedImage, Option<Camera>)> {
    let mut out = Vec::new();
    let mut outside = 0usize;
    let mut info_i = 0usize;
    let mut current: Option<&std::result::Result<Camera, String>> = None;
    for (t, img) in images {
        while info_i < infos.len() && infos[info_i].0 <= t {
            current = Some(&infos[info_i].1);
            info_i += 1;
        }
        let Some(k) = ranges.iter().position(|(a, b)| t >= *a && t <= *b) else {
            outside += 1;
            continue;
        };
        let camera = match current {
            Some(Ok(c)) => Some(*c),
            Some(Err(e)) => {
                skipped.push(format!("image at {t} ns: its camera_info is unusable: {e}"));
                None
            }
            None => None,
        };
        out.push((k, t, img, camera));
    }
    if outside > 0 {
        skipped.push(format!("{outside} image(s) outside every segment"));
    }
    out
}
