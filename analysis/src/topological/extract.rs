//! `topological` recordings → the map's nodes (`environment.json` `nodes`), the panorama
//! snapshots of each mapped node (`panorama` segments), and each run (`route`, `spin` and
//! `sweep` segments) with its odometry, reference poses and images (still compressed).

use std::collections::BTreeMap;

use fieldcal_ingest::msgs::{
    CameraInfo, CompressedImage, Odometry, PoseStamped, RosMessage, StringMsg,
};
use fieldcal_ingest::recording::Recording;
use fieldcal_ingest::trial::{pair_segments, topics, Environment, PathType, TrialEvent};

use super::markov::Node;
use crate::marker::camera::Camera;
use crate::{AnalysisError, Result};

/// The trial kind of topological localization recordings (the domain is named after it).
pub const KIND: &str = "topological";

/// A planar pose at a stamp (map or odometry frame, rad CCW).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stamped {
    pub stamp_ns: u64,
    pub x_m: f64,
    pub y_m: f64,
    pub yaw_rad: f64,
}

/// A compressed image.
#[derive(Debug, Clone)]
pub struct ImageRec {
    pub stamp_ns: u64,
    pub format: String,
    pub data: Vec<u8>,
}

/// One mapped node: its snapshots in order (a clockwise turn).
#[derive(Debug, Clone)]
pub struct PanoramaRec {
    pub segment: u32,
    /// Index into [`TopoTrial::nodes`].
    pub node: usize,
    pub images: Vec<ImageRec>,
}

/// One run segment.
#[derive(Debug, Clone)]
pub struct RunRec {
    pub segment: u32,
    pub path: PathType,
    /// The route label (`lab_loop`, …, `spin`) as the rig wrote it.
    pub route: String,
    /// How far beside the node centres the route was driven, when stated.
    pub off_centre_m: Option<f64>,
    /// The node of a `spin` or `sweep` (index into [`TopoTrial::nodes`]) and a sweep's view
    /// direction (map, degrees CCW), when stated.
    pub node: Option<usize>,
    pub heading_deg: Option<f64>,
    pub images: Vec<ImageRec>,
    pub odometry: Vec<Stamped>,
    pub truth: Vec<Stamped>,
}

/// A `topological` recording, decoded (images still compressed).
#[derive(Debug, Clone)]
pub struct TopoTrial {
    pub source: String,
    pub robot: String,
    pub trial_id: String,
    pub nodes: Vec<Node>,
    /// The nodes' areas (`lab`, `corridor`, …) when given.
    pub areas: Vec<String>,
    /// The walls of `environment.json` (a → b, m), for the scene depth ahead.
    pub walls: Vec<([f64; 2], [f64; 2])>,
    /// The doors: walls whose id `environment.json` lists in `floor_plan.doors` (or a
    /// top-level `doors`), in that list's order (the `door_state_change` index).
    pub doors: Vec<(String, [f64; 2], [f64; 2])>,
    /// The camera of the first camera_info (every image must have its size).
    pub camera: Option<Camera>,
    pub panoramas: Vec<PanoramaRec>,
    pub runs: Vec<RunRec>,
    /// Messages, segments or images that could not be used, and why.
    pub skipped: Vec<String>,
    pub messages: BTreeMap<String, u64>,
}

/// The nodes of `environment.json` (errors name the node and field).
pub fn nodes_of(env: &Environment) -> std::result::Result<(Vec<Node>, Vec<String>), String> {
    let list = env
        .extra
        .get("nodes")
        .and_then(|v| v.as_array())
        .ok_or("environment.json has no `nodes` array (the topological map)")?;
    let mut nodes = Vec::new();
    let mut areas = Vec::new();
    for (k, n) in list.iter().enumerate() {
        let at = |f: &str| format!("environment.json nodes[{k}].{f}");
        let id = match n.get("id") {
            Some(serde_json::Value::String(s)) => s.clone(),
            Some(serde_json::Value::Number(v)) => v.to_string(),
            _ => return Err(format!("{} must be a string or number", at("id"))),
        };
        let num = |f: &str| {
            n.get(f)
                .and_then(|v| v.as_f64())
                .filter(|v| v.is_finite())
                .ok_or_else(|| format!("{} must be a finite number (m)", at(f)))
        };
        if nodes.iter().any(|o: &Node| o.id == id) {
            return Err(format!("{}: node {id} is given twice", at("id")));
        }
        nodes.push(Node {
            id,
            x_m: num("x")?,
            y_m: num("y")?,
        });
        areas.push(
            n.get("area")
                .and_then(|a| a.as_str())
                .unwrap_or("")
                .to_string(),
        );
    }
    if nodes.is_empty() {
        return Err("environment.json `nodes` is empty".into());
    }
    Ok((nodes, areas))
}

/// The door walls of `environment.json` (ids in `floor_plan.doors` or `doors`).
fn doors_of(env: &Environment) -> Vec<(String, [f64; 2], [f64; 2])> {
    let ids = env
        .extra
        .get("doors")
        .or_else(|| env.extra.get("floor_plan").and_then(|f| f.get("doors")))
        .and_then(|d| d.as_array())
        .cloned()
        .unwrap_or_default();
    ids.iter()
        .filter_map(|id| id.as_str())
        .filter_map(|id| {
            env.walls
                .iter()
                .find(|w| w.id == id)
                .map(|w| (w.id.clone(), w.a, w.b))
        })
        .collect()
}

fn planar(p: &fieldcal_ingest::msgs::Pose, stamp_ns: u64) -> Stamped {
    Stamped {
        stamp_ns,
        x_m: p.position.x,
        y_m: p.position.y,
        yaw_rad: p.orientation.yaw_rad(),
    }
}

fn node_id(v: Option<&serde_json::Value>) -> Option<String> {
    match v? {
        serde_json::Value::String(s) => Some(s.clone()),
        serde_json::Value::Number(n) => Some(n.to_string()),
        _ => None,
    }
}

/// Decode a `topological` recording.
pub fn load(rec: &Recording, kind: &str) -> Result<TopoTrial> {
    let path = rec.path.as_path();
    let origin = path.display().to_string();
    let mut events: Vec<(u64, TrialEvent)> = Vec::new();
    let mut truths: Vec<Stamped> = Vec::new();
    let mut odom: Vec<Stamped> = Vec::new();
    let mut images: Vec<ImageRec> = Vec::new();
    let mut camera: Option<std::result::Result<Camera, String>> = None;
    let mut skipped = Vec::new();
    let mut messages = BTreeMap::new();
    let contents = rec.read(|m| {
        crate::report::count_message(&mut messages, &m.channel.topic);
        let t = m.stamp_ns();
        let topic = m.channel.topic.as_str();
        let r = match topic {
            topics::IMAGE => CompressedImage::from_cdr(m.data, topic).map(|i| {
                images.push(ImageRec {
                    stamp_ns: i.header.stamp.to_ns(),
                    format: i.format,
                    data: i.data,
                })
            }),
            topics::CAMERA_INFO => CameraInfo::from_cdr(m.data, topic).map(|c| {
                if camera.is_none() {
                    camera = Some(Camera::from_info(&c));
                }
            }),
            topics::GROUND_TRUTH => PoseStamped::from_cdr(m.data, topic)
                .map(|p| truths.push(planar(&p.pose, p.header.stamp.to_ns()))),
            topics::ODOM => Odometry::from_cdr(m.data, topic)
                .map(|o| odom.push(planar(&o.pose.pose, o.header.stamp.to_ns()))),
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
    let env = crate::report::environment_of(&contents, path, "the map's nodes")?;
    let (nodes, areas) = nodes_of(&env).map_err(bad)?;
    let camera = match camera {
        Some(Ok(c)) => Some(c),
        Some(Err(e)) => return Err(bad(format!("/camera/camera_info: {e}"))),
        None => None,
    };
    images.sort_by_key(|i| i.stamp_ns);
    truths.sort_by_key(|p| p.stamp_ns);
    odom.sort_by_key(|p| p.stamp_ns);
    let (paired, problems) = pair_segments(&mut events);
    skipped.extend(problems.into_iter().map(|p| p.message));
    let within = |t: u64, r: (u64, u64)| t >= r.0 && t <= r.1;
    let mut panoramas = Vec::new();
    let mut runs = Vec::new();
    for s in &paired {
        let Some(range) = s.range_ns() else { continue };
        let TrialEvent::SegmentStart { path, extra, .. } = &s.start else {
            continue;
        };
        let imgs: Vec<ImageRec> = images
            .iter()
            .filter(|i| within(i.stamp_ns, range))
            .cloned()
            .collect();
        match path {
            Some(PathType::Panorama) => {
                let Some(id) = node_id(extra.get("node")) else {
                    skipped.push(format!(
                        "segment {}: a panorama segment without `node`",
                        s.segment
                    ));
                    continue;
                };
                let Some(node) = nodes.iter().position(|n| n.id == id) else {
                    skipped.push(format!(
                        "segment {}: panorama of node {id}, which environment.json `nodes` does not list",
                        s.segment
                    ));
                    continue;
                };
                panoramas.push(PanoramaRec {
                    segment: s.segment,
                    node,
                    images: imgs,
                });
            }
            Some(p @ (PathType::Route | PathType::Spin | PathType::Sweep)) => {
                let node = node_id(extra.get("node"))
                    .and_then(|id| nodes.iter().position(|n| n.id == id));
                if *p == PathType::Sweep && node.is_none() {
                    skipped.push(format!(
                        "segment {}: a sweep without a `node` that environment.json lists",
                        s.segment
                    ));
                    continue;
                }
                runs.push(RunRec {
                segment: s.segment,
                path: *p,
                route: extra
                    .get("route")
                    .and_then(|v| v.as_str())
                    .unwrap_or(match p {
                        PathType::Spin => "spin",
                        PathType::Sweep => "sweep",
                        _ => "route",
                    })
                    .to_string(),
                off_centre_m: extra.get("off_centre_m").and_then(|v| v.as_f64()),
                node,
                heading_deg: extra.get("heading_deg").and_then(|v| v.as_f64()),
                images: imgs,
                odometry: odom
                    .iter()
                    .filter(|o| within(o.stamp_ns, range))
                    .copied()
                    .collect(),
                truth: truths
                    .iter()
                    .filter(|o| within(o.stamp_ns, range))
                    .copied()
                    .collect(),
            })
            }
            other => skipped.push(format!(
                "segment {}: path {:?} is not a topological segment (panorama, route, spin or sweep)",
                s.segment, other
            )),
        }
    }
    Ok(TopoTrial {
        source: origin,
        robot: md.robot.clone(),
        trial_id: md.trial_id.clone(),
        nodes,
        areas,
        walls: env.walls.iter().map(|w| (w.a, w.b)).collect(),
        doors: doors_of(&env),
        camera,
        panoramas,
        runs,
        skipped,
        messages,
    })
}
