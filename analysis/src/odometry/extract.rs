//! `odometry_runs` recordings → one row per run: direction, commanded and odometric
//! distance, true start and end pose, along-track and lateral error, heading change by gyro
//! and by odometry, duration, mean speed, path type; plus the odometric increments of each
//! run that the forward model integrates.

use fieldcal_ingest::msgs::{Imu, Odometry, PoseStamped, RosMessage, StringMsg};
use fieldcal_ingest::recording::Recording;
use fieldcal_ingest::trial::{pair_segments, topics, within, Direction, PathType, TrialEvent};

use crate::{AnalysisError, Result};

/// One odometry sample interval: distance travelled (unsigned), gyro rate, duration.
#[derive(Debug, Clone, Copy)]
pub struct OdoStep {
    pub ds_m: f64,
    pub gyro_rad_per_s: f64,
    pub dt_s: f64,
}

/// A planar pose (x, y in metres, yaw in radians).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct Pose2 {
    pub x_m: f64,
    pub y_m: f64,
    pub yaw_rad: f64,
}

/// One run, as recorded.
#[derive(Debug, Clone, serde::Serialize)]
pub struct Run {
    pub trial: u32,
    pub segment: u32,
    pub direction: Direction,
    pub path: PathType,
    pub commanded_m: f64,
    pub compensation_pct: f64,
    pub true_start: Pose2,
    pub true_end: Pose2,
    pub odometric_m: f64,
    /// True end in the true start frame: along-track (x) and lateral (y, left positive).
    pub true_along_m: f64,
    pub true_lateral_m: f64,
    /// Along-track error against the commanded distance (negative: fell short), signed in the
    /// direction of travel, and lateral error.
    pub along_error_m: f64,
    pub lateral_error_m: f64,
    pub true_heading_change_deg: f64,
    pub gyro_heading_change_deg: f64,
    pub odometry_heading_change_deg: f64,
    pub moving_s: f64,
    pub mean_speed_mps: f64,
    /// Mean gyro rate while the robot stood still inside the segment (bias + noise).
    pub rest_gyro_deg_per_s: f64,
    pub rest_samples: usize,
    #[serde(skip)]
    pub steps: Vec<OdoStep>,
}

fn wrap(a: f64) -> f64 {
    (a + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI
}

/// Decode an `odometry_runs` recording. Returns (robot, trial id, runs, problems skipped).
/// Also the messages read, per topic.
#[allow(clippy::type_complexity)]
pub fn load(
    rec: &Recording,
    trial: u32,
) -> Result<(
    String,
    String,
    Vec<Run>,
    Vec<String>,
    std::collections::BTreeMap<String, u64>,
)> {
    let path = rec.path.as_path();
    let bad = |reason: String| AnalysisError::Data {
        origin: path.display().to_string(),
        reason,
    };
    let mut events: Vec<(u64, TrialEvent)> = Vec::new();
    let mut gt: Vec<(u64, PoseStamped)> = Vec::new();
    let mut odom: Vec<(u64, Odometry)> = Vec::new();
    let mut imu: Vec<(u64, f64)> = Vec::new();
    let mut skipped = Vec::new();
    let mut messages = std::collections::BTreeMap::new();
    let contents = rec.read(|m| {
        crate::report::count_message(&mut messages, &m.channel.topic);
        let t = m.stamp_ns();
        let topic = m.channel.topic.as_str();
        let r =
            match topic {
                topics::ODOM => Odometry::from_cdr(m.data, topic)
                    .map(|o| odom.push((o.header.stamp.to_ns(), o))),
                topics::IMU => Imu::from_cdr(m.data, topic)
                    .map(|i| imu.push((i.header.stamp.to_ns(), i.angular_velocity.z))),
                topics::GROUND_TRUTH => PoseStamped::from_cdr(m.data, topic)
                    .map(|p| gt.push((p.header.stamp.to_ns(), p))),
                topics::EVENTS => StringMsg::from_cdr(m.data, topic)
                    .and_then(|s| TrialEvent::from_json(&s.data).map(|e| events.push((t, e)))),
                _ => Ok(()),
            };
        if let Err(e) = r {
            skipped.push(e.to_string());
        }
    })?;
    let md = crate::report::trial_metadata_of_kind(&contents, path, super::KIND)?;
    gt.sort_by_key(|g| g.0);
    odom.sort_by_key(|o| o.0);
    imu.sort_by_key(|i| i.0);
    let mut runs = Vec::new();
    let (paired, problems) = pair_segments(&mut events);
    skipped.extend(problems.into_iter().map(|p| p.message));
    for seg in paired {
        let Some((t0, t)) = seg.range_ns() else {
            continue;
        };
        let s = seg.segment;
        let TrialEvent::SegmentStart {
            direction,
            commanded_m,
            compensation_pct,
            path: p,
            ..
        } = seg.start
        else {
            continue;
        };
        let (Some(direction), Some(commanded_m)) = (direction, commanded_m) else {
            skipped.push(format!("segment {s}: no direction or commanded_m"));
            continue;
        };
        let poses: Vec<&PoseStamped> = within(&gt, |g| g.0, t0, t).iter().map(|(_, p)| p).collect();
        if poses.len() != 2 {
            skipped.push(format!(
                "segment {s}: {} reference poses, need 2",
                poses.len()
            ));
            continue;
        }
        let pose2 = |p: &PoseStamped| Pose2 {
            x_m: p.pose.position.x,
            y_m: p.pose.position.y,
            yaw_rad: p.pose.orientation.yaw_rad(),
        };
        let (a, b) = (pose2(poses[0]), pose2(poses[1]));
        let seg_odom = within(&odom, |o| o.0, t0, t);
        if seg_odom.len() < 3 {
            skipped.push(format!("segment {s}: {} odometry messages", seg_odom.len()));
            continue;
        }
        // Steps between consecutive odometry samples; gyro = mean imu rate in the step
        // (odometry's own angular rate when there is no /imu).
        let mut steps = Vec::with_capacity(seg_odom.len());
        let (mut rest_sum, mut rest_n, mut moving_s, mut odo_m) = (0.0, 0usize, 0.0, 0.0);
        let mut ii = imu.partition_point(|(ts, _)| *ts <= seg_odom[0].0);
        for w in seg_odom.windows(2) {
            let (ta, oa) = (&w[0].0, &w[0].1);
            let (tb, ob) = (&w[1].0, &w[1].1);
            let dt = (*tb - *ta) as f64 * 1e-9;
            let (dx, dy) = (
                ob.pose.pose.position.x - oa.pose.pose.position.x,
                ob.pose.pose.position.y - oa.pose.pose.position.y,
            );
            let ds = (dx * dx + dy * dy).sqrt();
            let (mut sum, mut n) = (0.0, 0);
            while ii < imu.len() && imu[ii].0 <= *tb {
                sum += imu[ii].1;
                n += 1;
                ii += 1;
            }
            let g = if n > 0 {
                sum / n as f64
            } else {
                ob.twist.twist.angular.z
            };
            if ds < 1e-9 && ob.twist.twist.linear.x.abs() < 1e-9 {
                rest_sum += g;
                rest_n += 1;
            } else {
                moving_s += dt;
            }
            odo_m += ds;
            steps.push(OdoStep {
                ds_m: ds,
                gyro_rad_per_s: g,
                dt_s: dt,
            });
        }
        let gyro_change: f64 = steps.iter().map(|s| s.gyro_rad_per_s * s.dt_s).sum();
        let odo_change = wrap(
            seg_odom
                .last()
                .expect("≥ 3")
                .1
                .pose
                .pose
                .orientation
                .yaw_rad()
                - seg_odom[0].1.pose.pose.orientation.yaw_rad(),
        );
        let sign = if direction == Direction::Forward {
            1.0
        } else {
            -1.0
        };
        let (c, sn) = (a.yaw_rad.cos(), a.yaw_rad.sin());
        let (dx, dy) = (b.x_m - a.x_m, b.y_m - a.y_m);
        let along = c * dx + sn * dy;
        let lateral = -sn * dx + c * dy;
        let path = p.unwrap_or(PathType::Straight);
        let along_error = if path == PathType::Straight {
            sign * along - commanded_m
        } else {
            along
        };
        runs.push(Run {
            trial,
            segment: s,
            direction,
            path,
            commanded_m,
            compensation_pct: compensation_pct.unwrap_or(0.0),
            true_start: a,
            true_end: b,
            odometric_m: odo_m,
            true_along_m: along,
            true_lateral_m: lateral,
            along_error_m: along_error,
            lateral_error_m: lateral,
            true_heading_change_deg: wrap(b.yaw_rad - a.yaw_rad).to_degrees(),
            gyro_heading_change_deg: gyro_change.to_degrees(),
            odometry_heading_change_deg: odo_change.to_degrees(),
            moving_s,
            mean_speed_mps: if moving_s > 0.0 {
                odo_m / moving_s
            } else {
                0.0
            },
            rest_gyro_deg_per_s: if rest_n > 0 {
                (rest_sum / rest_n as f64).to_degrees()
            } else {
                f64::NAN
            },
            rest_samples: rest_n,
            steps,
        });
    }
    if runs.is_empty() {
        return Err(bad(
            "no usable run (each needs direction, commanded_m, two reference poses and odometry)"
                .into(),
        ));
    }
    Ok((md.robot, md.trial_id, runs, skipped, messages))
}
