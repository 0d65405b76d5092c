//! The `laser_box` trial: the DTU protocols of section 3.2 (19 headings x 50 scans from the
//! box centre) and section 3.4 (9 positions x 3 headings), in a 1.80 m box.

use fieldcal_ingest::msgs::{
    Header, LaserScan, Pose, PoseStamped, Quaternion, TfMessage, Transform, TransformStamped,
    Vector3,
};
use fieldcal_ingest::record::Item;
use fieldcal_ingest::trial::{topics, Environment, TrialEvent};
use nalgebra::{Isometry2, Point2, Vector2};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::Deserialize;

use super::effects::LaserEffects;
use super::world::World;
use super::{event, message, NS};

/// Which of the DTU protocols to run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LaserProtocol {
    /// 9 positions x 3 headings (section 3.4).
    NinePoint,
    /// 19 headings x 50 scans from the centre (section 3.2).
    HeadingSweep,
    Both,
}

/// Scanner, box and protocol constants. Defaults follow `datasets/measured/setups.toml`.
#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LaserConfig {
    pub protocol: LaserProtocol,
    pub beams: usize,
    pub angle_min_deg: f64,
    pub angle_increment_deg: f64,
    pub range_noise_m: f64,
    pub range_min_m: f64,
    pub range_max_m: f64,
    /// Reported ranges are rounded to this (1 mm for the URG-class scanner).
    pub range_quantum_m: f64,
    pub box_edge_m: f64,
    /// Nominal mounting, `base_link` → `laser` (x, y metres; yaw degrees).
    pub mount_x_m: f64,
    pub mount_y_m: f64,
    pub mount_yaw_deg: f64,
    pub scans_per_pose: usize,
    pub sweep_scans_per_heading: usize,
    pub scan_rate_hz: f64,
    /// Time to move the robot between poses.
    pub move_time_s: f64,
    /// Laser positions of the nine-point protocol, metres from the south-west corner.
    pub nine_point_positions_m: Vec<[f64; 2]>,
    /// Headings relative to facing the east wall.
    pub nine_point_headings_deg: Vec<f64>,
    pub sweep_headings_deg: Vec<f64>,
    /// Tape-measure noise of the recorded reference pose.
    pub reference_noise_m: f64,
    pub reference_noise_deg: f64,
    /// Chance per scan of one NaN beam (a dropout, as real scanners have).
    pub dropout_prob: f64,
    /// Walls to use instead of the square box (for designs other than the DTU box).
    pub walls: Option<Vec<fieldcal_ingest::trial::Wall>>,
}

impl Default for LaserConfig {
    fn default() -> Self {
        let grid = [0.55, 0.9, 1.25];
        LaserConfig {
            protocol: LaserProtocol::Both,
            beams: 512,
            angle_min_deg: -90.0,
            angle_increment_deg: 0.3516,
            range_noise_m: 0.002,
            range_min_m: 0.02,
            range_max_m: 5.6,
            range_quantum_m: 0.001,
            box_edge_m: 1.80,
            mount_x_m: 0.20,
            mount_y_m: 0.0,
            mount_yaw_deg: 0.0,
            scans_per_pose: 10,
            sweep_scans_per_heading: 50,
            scan_rate_hz: 10.0,
            move_time_s: 45.0,
            nine_point_positions_m: grid
                .iter()
                .flat_map(|&x| grid.iter().map(move |&y| [x, y]))
                .collect(),
            nine_point_headings_deg: vec![-20.0, 0.0, 20.0],
            sweep_headings_deg: (0..19).map(|i| i as f64 * 5.0).collect(),
            reference_noise_m: 0.001,
            reference_noise_deg: 0.05,
            dropout_prob: 0.02,
            walls: None,
        }
    }
}

/// One static pose of the trial: laser position and heading in `map`.
struct PoseSpec {
    label: String,
    protocol: &'static str,
    laser_x_m: f64,
    laser_y_m: f64,
    heading_deg: f64,
    scans: usize,
}

impl LaserConfig {
    fn poses(&self) -> Vec<PoseSpec> {
        let mut out = Vec::new();
        if matches!(
            self.protocol,
            LaserProtocol::NinePoint | LaserProtocol::Both
        ) {
            for (i, p) in self.nine_point_positions_m.iter().enumerate() {
                for h in &self.nine_point_headings_deg {
                    out.push(PoseSpec {
                        label: format!("p{}_h{h:+.0}", i + 1),
                        protocol: "nine_point",
                        laser_x_m: p[0],
                        laser_y_m: p[1],
                        heading_deg: *h,
                        scans: self.scans_per_pose,
                    });
                }
            }
        }
        if matches!(
            self.protocol,
            LaserProtocol::HeadingSweep | LaserProtocol::Both
        ) {
            let c = self.box_edge_m / 2.0;
            for h in &self.sweep_headings_deg {
                out.push(PoseSpec {
                    label: format!("sweep_h{h:.0}"),
                    protocol: "heading_sweep",
                    laser_x_m: c,
                    laser_y_m: c,
                    heading_deg: *h,
                    scans: self.sweep_scans_per_heading,
                });
            }
        }
        out
    }

    pub fn base_from_laser(&self) -> Isometry2<f64> {
        Isometry2::new(
            Vector2::new(self.mount_x_m, self.mount_y_m),
            self.mount_yaw_deg.to_radians(),
        )
    }

    pub fn environment(&self) -> Environment {
        let mut env = Environment::square_box(self.box_edge_m);
        if let Some(walls) = &self.walls {
            env.walls = walls.clone();
        }
        env
    }
}

impl LaserConfig {
    /// Every protocol number that must be positive (or non-negative) and finite is; the error
    /// names the key.
    pub fn check(&self) -> std::result::Result<(), String> {
        let positive = [
            ("angle_increment_deg", self.angle_increment_deg),
            ("range_max_m", self.range_max_m),
            ("box_edge_m", self.box_edge_m),
            ("scan_rate_hz", self.scan_rate_hz),
        ];
        let non_negative = [
            ("range_noise_m", self.range_noise_m),
            ("range_min_m", self.range_min_m),
            ("range_quantum_m", self.range_quantum_m),
            ("move_time_s", self.move_time_s),
            ("reference_noise_m", self.reference_noise_m),
            ("reference_noise_deg", self.reference_noise_deg),
            ("dropout_prob", self.dropout_prob),
        ];
        super::check_numbers("laser", &positive, &non_negative)?;
        if !(1..=100_000).contains(&self.beams) {
            return Err(format!(
                "[laser] beams must be 1 to 100000, is {}",
                self.beams
            ));
        }
        if self.range_min_m >= self.range_max_m {
            return Err(format!(
                "[laser] range_min_m ({}) must be below range_max_m ({})",
                self.range_min_m, self.range_max_m
            ));
        }
        if self.dropout_prob > 1.0 {
            return Err(format!(
                "[laser] dropout_prob is a probability, is {}",
                self.dropout_prob
            ));
        }
        if !self.angle_min_deg.is_finite()
            || !self.mount_yaw_deg.is_finite()
            || !self.mount_x_m.is_finite()
            || !self.mount_y_m.is_finite()
        {
            return Err(
                "[laser] angle_min_deg, mount_x_m, mount_y_m and mount_yaw_deg must be finite"
                    .into(),
            );
        }
        Ok(())
    }
}

/// Simulate a whole laser-box trial into `out`, in stamp order (nothing is held in memory but
/// one scan). `t0_ns` is the trial start (= laser power-on).
pub fn simulate(
    cfg: &LaserConfig,
    fx: &LaserEffects,
    rng: &mut ChaCha8Rng,
    t0_ns: u64,
    out: &mut dyn FnMut(Item),
) {
    let env = cfg.environment();
    let world = World::new(&env);
    let base_from_laser = cfg.base_from_laser();
    let m = base_from_laser.translation.vector;
    out(message(
        topics::TF_STATIC,
        t0_ns,
        &TfMessage {
            transforms: vec![TransformStamped {
                header: Header::new(t0_ns, "base_link"),
                child_frame_id: "laser".into(),
                transform: Transform {
                    translation: Vector3 {
                        x: m.x,
                        y: m.y,
                        z: 0.25,
                    },
                    rotation: Quaternion::from_yaw(base_from_laser.rotation.angle()),
                },
            }],
        },
    ));
    let range_noise = Normal::new(0.0, cfg.range_noise_m.max(0.0)).expect("finite sigma");
    let ref_noise = Normal::new(0.0, cfg.reference_noise_m.max(0.0)).expect("finite sigma");
    let ref_noise_yaw =
        Normal::new(0.0, cfg.reference_noise_deg.max(0.0).to_radians()).expect("finite sigma");
    let increment = cfg.angle_increment_deg.to_radians();
    let angle_min = cfg.angle_min_deg.to_radians();
    let scan_dt_ns = (NS as f64 / cfg.scan_rate_hz) as u64;
    let mut t = t0_ns + NS;
    let mut ranges = vec![0f32; cfg.beams];
    for (k, pose) in cfg.poses().iter().enumerate() {
        let segment = k as u32 + 1;
        // True laser pose; base pose follows from the mounting.
        let map_from_laser = Isometry2::new(
            Vector2::new(pose.laser_x_m, pose.laser_y_m),
            pose.heading_deg.to_radians(),
        );
        let map_from_base = map_from_laser * base_from_laser.inverse();
        let mut start = TrialEvent::start(segment);
        if let TrialEvent::SegmentStart { extra, .. } = &mut start {
            extra.insert("pose".into(), pose.label.clone().into());
            extra.insert("protocol".into(), pose.protocol.into());
        }
        out(event(t, &start));
        // The recorded reference is the designed pose (plus tape noise); with
        // `reference_pose_offset` the robot truly stands at recorded + (dx, dy).
        let rec = map_from_base.translation.vector;
        let recorded = Pose::planar(
            rec.x + ref_noise.sample(rng),
            rec.y + ref_noise.sample(rng),
            map_from_base.rotation.angle() + ref_noise_yaw.sample(rng),
        );
        out(message(
            topics::GROUND_TRUTH,
            t + NS / 5,
            &PoseStamped {
                header: Header::new(t + NS / 5, "map"),
                pose: recorded,
            },
        ));
        // Where the laser really is when the box is offset.
        let true_laser = Isometry2::new(Vector2::new(fx.reference_dx_m, fx.reference_dy_m), 0.0)
            * map_from_laser;
        let origin = Point2::from(true_laser.translation.vector);
        let yaw = true_laser.rotation.angle();
        let mut ts = t + NS / 2;
        for _ in 0..pose.scans {
            let t_powered_s = ts.saturating_sub(t0_ns) as f64 / NS as f64;
            for (i, r) in ranges.iter_mut().enumerate() {
                let theta_reported = angle_min + i as f64 * increment;
                let heading = yaw + fx.true_beam_angle_rad(theta_reported);
                *r = match world.cast(origin, heading) {
                    Some(hit) if hit.incidence_rad < 85f64.to_radians() => {
                        let range =
                            fx.range_m(hit.range_m, theta_reported, hit.incidence_rad, t_powered_s)
                                + range_noise.sample(rng);
                        let q = cfg.range_quantum_m;
                        let range = if q > 0.0 {
                            (range / q).round() * q
                        } else {
                            range
                        };
                        if range < cfg.range_min_m || range > cfg.range_max_m {
                            f32::INFINITY
                        } else {
                            range as f32
                        }
                    }
                    _ => f32::INFINITY,
                };
            }
            if cfg.dropout_prob > 0.0 && rng.gen_bool(cfg.dropout_prob.min(1.0)) {
                let i = rng.gen_range(0..cfg.beams);
                ranges[i] = f32::NAN;
            }
            let scan = LaserScan {
                header: Header::new(ts, "laser"),
                angle_min: angle_min as f32,
                angle_max: (angle_min + (cfg.beams - 1) as f64 * increment) as f32,
                angle_increment: increment as f32,
                time_increment: (1.0 / cfg.scan_rate_hz / cfg.beams as f64 / 2.0) as f32,
                scan_time: (1.0 / cfg.scan_rate_hz) as f32,
                range_min: cfg.range_min_m as f32,
                range_max: cfg.range_max_m as f32,
                ranges: ranges.clone(),
                intensities: Vec::new(),
            };
            out(message(topics::SCAN, ts, &scan));
            ts += scan_dt_ns;
        }
        out(event(ts, &TrialEvent::SegmentEnd { segment }));
        t = ts + (cfg.move_time_s * NS as f64) as u64;
    }
}
