//! The `odometry_runs` trial: straight runs forward and backward (DTU chapter 4) and UMBmark
//! squares clockwise and counter-clockwise, for an Ackermann robot with gyro heading.
//!
//! The robot's controller follows the commanded path *in odometric terms*: it stops when the
//! odometry says it has covered the commanded distance, and steers so the gyro-integrated
//! heading follows the path. The effects then decide where the robot truly goes:
//! odometric distance = d_true * scale(direction) + start_stop_offset, and the true heading
//! rate is (gyro - bias - noise) / (1 + gyro_scale) + heading_drift * |v_true|.

use fieldcal_ingest::msgs::{Header, Imu, Odometry, Pose, PoseStamped};
use fieldcal_ingest::record::Item;
use fieldcal_ingest::trial::{topics, Direction, PathType, TrialEvent};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::Deserialize;

use super::effects::OdometryEffects;
use super::{event, message, NS};

/// One line of the run plan: `repeats` runs of the same kind.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RunSpec {
    pub path: PathType,
    #[serde(default = "forward")]
    pub direction: Direction,
    /// Straight runs: commanded length. Squares: the side length is `side_m`.
    #[serde(default)]
    pub length_m: f64,
    #[serde(default)]
    pub side_m: f64,
    #[serde(default = "one")]
    pub repeats: usize,
    /// Fixed-percentage compensation added to the commanded distance (DTU section 4.2).
    #[serde(default)]
    pub compensation_pct: Option<f64>,
}

fn forward() -> Direction {
    Direction::Forward
}
fn one() -> usize {
    1
}

impl RunSpec {
    pub fn straight(direction: Direction, length_m: f64, repeats: usize) -> Self {
        RunSpec {
            path: PathType::Straight,
            direction,
            length_m,
            side_m: 0.0,
            repeats,
            compensation_pct: None,
        }
    }
    pub fn square(path: PathType, side_m: f64, repeats: usize) -> Self {
        RunSpec {
            path,
            direction: Direction::Forward,
            length_m: 0.0,
            side_m,
            repeats,
            compensation_pct: None,
        }
    }
}

/// Robot and protocol constants.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OdometryConfig {
    pub rate_hz: f64,
    pub speed_mps: f64,
    pub accel_mps2: f64,
    /// Corner radius of the squares (an Ackermann robot cannot turn on the spot).
    pub turn_radius_m: f64,
    /// White noise on the gyro rate.
    pub gyro_noise_deg_per_s: f64,
    /// Run-to-run spread of the true distance (wheel slip, floor), as a fraction.
    pub run_scale_sigma: f64,
    /// Placement error of the robot at each start.
    pub placement_sigma_m: f64,
    pub placement_sigma_deg: f64,
    /// Tape-measure noise of the reference poses.
    pub reference_noise_m: f64,
    pub reference_noise_deg: f64,
    /// Rest before moving and after stopping.
    pub rest_s: f64,
    pub runs: Vec<RunSpec>,
}

impl OdometryConfig {
    /// Every protocol number that must be positive (or non-negative) and finite is; the error
    /// names the key. (A zero speed would make a run last forever.)
    pub fn check(&self) -> std::result::Result<(), String> {
        let positive = [
            ("rate_hz", self.rate_hz),
            ("speed_mps", self.speed_mps),
            ("accel_mps2", self.accel_mps2),
            ("turn_radius_m", self.turn_radius_m),
        ];
        let non_negative = [
            ("gyro_noise_deg_per_s", self.gyro_noise_deg_per_s),
            ("run_scale_sigma", self.run_scale_sigma),
            ("placement_sigma_m", self.placement_sigma_m),
            ("placement_sigma_deg", self.placement_sigma_deg),
            ("reference_noise_m", self.reference_noise_m),
            ("reference_noise_deg", self.reference_noise_deg),
            ("rest_s", self.rest_s),
        ];
        super::check_numbers("odometry", &positive, &non_negative)?;
        if self.rate_hz > 10_000.0 {
            return Err(format!(
                "[odometry] rate_hz is at most 10000, is {}",
                self.rate_hz
            ));
        }
        for (i, r) in self.runs.iter().enumerate() {
            if !r.path.is_odometry_run() {
                return Err(format!(
                    "[odometry] runs[{i}].path must be straight, square_cw or square_ccw, is {:?}",
                    r.path
                ));
            }
            let (key, v) = if r.path == PathType::Straight {
                ("length_m", r.length_m)
            } else {
                ("side_m", r.side_m)
            };
            if !(v.is_finite() && v > 0.0) {
                return Err(format!(
                    "[odometry] runs[{i}].{key} must be positive and finite, is {v}"
                ));
            }
            if let Some(c) = r
                .compensation_pct
                .filter(|c| !c.is_finite() || *c <= -100.0)
            {
                return Err(format!(
                    "[odometry] runs[{i}].compensation_pct must be finite and above -100, is {c}"
                ));
            }
        }
        Ok(())
    }
}

impl Default for OdometryConfig {
    fn default() -> Self {
        use Direction::*;
        OdometryConfig {
            rate_hz: 100.0,
            speed_mps: 0.5,
            accel_mps2: 0.5,
            turn_radius_m: 0.5,
            gyro_noise_deg_per_s: 0.05,
            run_scale_sigma: 0.0007,
            placement_sigma_m: 0.01,
            placement_sigma_deg: 0.3,
            reference_noise_m: 0.003,
            reference_noise_deg: 0.1,
            rest_s: 1.0,
            runs: vec![
                RunSpec::straight(Forward, 7.0, 4),
                RunSpec::straight(Backward, 7.0, 4),
                RunSpec::straight(Forward, 3.0, 3),
                RunSpec::straight(Backward, 3.0, 3),
                RunSpec::straight(Forward, 15.0, 2),
                RunSpec::straight(Backward, 15.0, 2),
                RunSpec::square(PathType::SquareCw, 4.0, 3),
                RunSpec::square(PathType::SquareCcw, 4.0, 3),
            ],
        }
    }
}

/// Curvature (1/m, left positive) at odometric arc length `s` of a path.
struct PathShape {
    /// (arc length where the piece ends, curvature)
    pieces: Vec<(f64, f64)>,
    total_m: f64,
}

impl PathShape {
    fn straight(length_m: f64) -> Self {
        PathShape {
            pieces: vec![(length_m, 0.0)],
            total_m: length_m,
        }
    }
    /// A square of `side_m` with rounded corners of radius `r`, turning left (ccw) or right.
    fn square(side_m: f64, r: f64, ccw: bool) -> Self {
        let k = if ccw { 1.0 / r } else { -1.0 / r };
        let straight = (side_m - 2.0 * r).max(0.0);
        let arc = std::f64::consts::FRAC_PI_2 * r;
        let mut pieces = Vec::new();
        let mut s = 0.0;
        // Start in the middle of a side so the run starts and ends on a straight.
        s += straight / 2.0;
        pieces.push((s, 0.0));
        for i in 0..4 {
            s += arc;
            pieces.push((s, k));
            s += if i < 3 { straight } else { straight / 2.0 };
            pieces.push((s, 0.0));
        }
        PathShape { pieces, total_m: s }
    }
    /// Heading change from the start of the path to arc length `s` (exact, piecewise).
    fn heading_at(&self, s: f64) -> f64 {
        let mut start = 0.0;
        let mut heading = 0.0;
        for (end, k) in &self.pieces {
            let seg = (s.min(*end) - start).max(0.0);
            heading += k * seg;
            if s <= *end {
                break;
            }
            start = *end;
        }
        heading
    }
}

/// Trapezoidal speed profile over `distance_m`: arc length at time `t_s` and total duration.
fn trapezoid(distance_m: f64, v: f64, a: f64) -> (f64, impl Fn(f64) -> f64) {
    let t_acc = v / a;
    let d_acc = 0.5 * a * t_acc * t_acc;
    let (t_acc, v_peak, t_cruise) = if 2.0 * d_acc >= distance_m {
        let t = (distance_m / a).sqrt();
        (t, a * t, 0.0)
    } else {
        (t_acc, v, (distance_m - 2.0 * d_acc) / v)
    };
    let total = 2.0 * t_acc + t_cruise;
    let s = move |t: f64| {
        if t <= 0.0 {
            0.0
        } else if t < t_acc {
            0.5 * a * t * t
        } else if t < t_acc + t_cruise {
            0.5 * a * t_acc * t_acc + v_peak * (t - t_acc)
        } else if t < total {
            let td = total - t;
            distance_m - 0.5 * a * td * td
        } else {
            distance_m
        }
    };
    (total, s)
}

/// Planar pose (x, y, yaw).
#[derive(Debug, Clone, Copy, Default)]
struct State {
    x: f64,
    y: f64,
    yaw: f64,
}

/// Simulate the whole run plan into `out`, in stamp order, starting at `t0_ns`.
pub fn simulate(
    cfg: &OdometryConfig,
    fx: &OdometryEffects,
    rng: &mut ChaCha8Rng,
    t0_ns: u64,
    out: &mut dyn FnMut(Item),
) {
    let dt = 1.0 / cfg.rate_hz;
    let dt_ns = (NS as f64 * dt) as u64;
    let gyro_noise =
        Normal::new(0.0, cfg.gyro_noise_deg_per_s.max(0.0).to_radians()).expect("finite");
    let unit = Normal::new(0.0, 1.0).expect("finite");
    let mut odo = State::default();
    let mut t = t0_ns + NS;
    let mut segment = 0u32;
    for spec in &cfg.runs {
        for _ in 0..spec.repeats {
            segment += 1;
            let forward = spec.direction == Direction::Forward;
            let sign = if forward { 1.0 } else { -1.0 };
            // `check` refuses the topological paths (they would run straight).
            let (shape, commanded_m) = match spec.path {
                PathType::Straight
                | PathType::Panorama
                | PathType::Route
                | PathType::Spin
                | PathType::Sweep => (
                    PathShape::straight(
                        spec.length_m * (1.0 + spec.compensation_pct.unwrap_or(0.0) / 100.0),
                    ),
                    spec.length_m,
                ),
                _ => {
                    let s = PathShape::square(
                        spec.side_m,
                        cfg.turn_radius_m,
                        spec.path == PathType::SquareCcw,
                    );
                    let total = s.total_m;
                    (s, total)
                }
            };
            let odo_total = shape.total_m;
            // True distance for this run: invert odometric = d * scale + offset, with slip.
            let run_noise = 1.0 + cfg.run_scale_sigma * unit.sample(rng);
            let true_total =
                ((odo_total - fx.start_stop_offset_m) / fx.scale(forward) * run_noise).max(0.0);
            let true_per_odo = if odo_total > 0.0 {
                true_total / odo_total
            } else {
                0.0
            };
            // True start: nominal (0.9, 0.9) facing +x, placed by hand.
            let mut truth = State {
                x: 0.9 + cfg.placement_sigma_m * unit.sample(rng),
                y: 0.9 + cfg.placement_sigma_m * unit.sample(rng),
                yaw: (cfg.placement_sigma_deg * unit.sample(rng)).to_radians(),
            };
            let mut start = TrialEvent::start(segment);
            if let TrialEvent::SegmentStart {
                direction,
                commanded_m: c,
                compensation_pct,
                path,
                side_m,
                ..
            } = &mut start
            {
                *direction = Some(spec.direction);
                *c = Some(commanded_m);
                *compensation_pct = spec.compensation_pct;
                *path = Some(spec.path);
                *side_m = (spec.path != PathType::Straight).then_some(spec.side_m);
            }
            out(event(t, &start));
            let rest_ns = (cfg.rest_s * NS as f64) as u64;
            let reference = |s: &State, rng: &mut ChaCha8Rng| {
                Pose::planar(
                    s.x + cfg.reference_noise_m * unit.sample(rng),
                    s.y + cfg.reference_noise_m * unit.sample(rng),
                    s.yaw + (cfg.reference_noise_deg * unit.sample(rng)).to_radians(),
                )
            };
            // Rest before moving: gyro sees only bias and noise.
            let p = reference(&truth, rng);
            let mut ts = rest(
                out,
                t + dt_ns,
                t + rest_ns,
                dt_ns,
                &mut odo,
                p,
                fx,
                &gyro_noise,
                rng,
            );
            // Motion along the odometric path.
            let (duration_s, s_of_t) = trapezoid(odo_total, cfg.speed_mps, cfg.accel_mps2);
            let steps = (duration_s / dt).ceil() as usize;
            let mut s_prev = 0.0;
            for k in 1..=steps {
                let s_now = s_of_t(k as f64 * dt);
                let ds_odo = s_now - s_prev;
                let dheading = shape.heading_at(s_now) - shape.heading_at(s_prev);
                s_prev = s_now;
                // The controller makes the gyro read the path's heading rate.
                let g = dheading / dt;
                let n = gyro_noise.sample(rng);
                let ds_true = ds_odo * true_per_odo;
                let true_rate = (g - fx.gyro_bias_rad_per_s - n)
                    / (1.0 + fx.gyro_scale_pct / 100.0)
                    + fx.heading_drift_rad_per_m * ds_true / dt;
                // Odometry integrates along its own heading.
                let yaw_mid = odo.yaw + 0.5 * g * dt;
                odo.x += sign * ds_odo * yaw_mid.cos();
                odo.y += sign * ds_odo * yaw_mid.sin();
                odo.yaw += g * dt;
                let true_mid = truth.yaw + 0.5 * true_rate * dt;
                truth.x += sign * ds_true * true_mid.cos();
                truth.y += sign * ds_true * true_mid.sin();
                truth.yaw += true_rate * dt;
                push_sensors(out, ts, &odo, sign * ds_odo / dt, g);
                ts += dt_ns;
            }
            // Rest after stopping, reference pose in the middle of it.
            let p = reference(&truth, rng);
            ts = rest(
                out,
                ts,
                ts + rest_ns,
                dt_ns,
                &mut odo,
                p,
                fx,
                &gyro_noise,
                rng,
            );
            out(event(ts, &TrialEvent::SegmentEnd { segment }));
            // The robot is carried back to the start; odometry is not streamed meanwhile.
            t = ts + 10 * NS;
        }
    }
}

/// The robot at rest from `from_ns` until `until_ns`: the gyro reads bias + noise and the
/// odometric heading integrates it; the reference pose `reference` is taken half way.
/// Returns the first time step after the rest.
#[allow(clippy::too_many_arguments)]
fn rest(
    out: &mut dyn FnMut(Item),
    from_ns: u64,
    until_ns: u64,
    dt_ns: u64,
    odo: &mut State,
    reference: Pose,
    fx: &OdometryEffects,
    gyro_noise: &Normal<f64>,
    rng: &mut ChaCha8Rng,
) -> u64 {
    let dt = dt_ns as f64 / NS as f64;
    let half = from_ns + (until_ns - from_ns) / 2;
    let mut reference = Some(reference);
    let mut ts = from_ns;
    while ts < until_ns {
        if ts >= half {
            if let Some(pose) = reference.take() {
                out(message(
                    topics::GROUND_TRUTH,
                    ts,
                    &PoseStamped {
                        header: Header::new(ts, "map"),
                        pose,
                    },
                ));
            }
        }
        let g = fx.gyro_bias_rad_per_s + gyro_noise.sample(rng);
        odo.yaw += g * dt;
        push_sensors(out, ts, odo, 0.0, g);
        ts += dt_ns;
    }
    ts
}

fn push_sensors(out: &mut dyn FnMut(Item), ts: u64, odo: &State, v_mps: f64, gyro_rad_per_s: f64) {
    let mut o = Odometry {
        header: Header::new(ts, "odom"),
        child_frame_id: "base_link".into(),
        ..Default::default()
    };
    o.pose.pose = Pose::planar(odo.x, odo.y, odo.yaw);
    o.twist.twist.linear.x = v_mps;
    o.twist.twist.angular.z = gyro_rad_per_s;
    out(message(topics::ODOM, ts, &o));
    let mut imu = Imu {
        header: Header::new(ts, "base_link"),
        ..Default::default()
    };
    imu.angular_velocity.z = gyro_rad_per_s;
    out(message(topics::IMU, ts, &imu));
}
