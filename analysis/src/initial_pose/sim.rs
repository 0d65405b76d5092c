//! Seeded simulation of the DTU validation drives: the robot placed at the start facing
//! roughly the corner, pose estimates with a heading bias and noise per estimator, a drive
//! planned from the estimate, and the odometry's own along-track and lateral noise.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::{Drive, Drove, Geometry, PoseEstimate};

#[derive(Debug, Clone)]
pub struct PoseSimConfig {
    pub geometry: Geometry,
    pub drives_per_table: usize,
    pub laser_bias_deg: f64,
    pub vision_bias_deg: f64,
    pub laser_sd_deg: f64,
    pub vision_sd_deg: f64,
    /// Position noise of both estimators.
    pub position_sd_m: f64,
    /// The drive's own heading noise and relative distance noise.
    pub drive_heading_sd_deg: f64,
    pub drive_distance_sd: f64,
}

impl Default for PoseSimConfig {
    fn default() -> Self {
        PoseSimConfig {
            geometry: Geometry::default(),
            drives_per_table: 8,
            laser_bias_deg: 0.0,
            vision_bias_deg: 0.0,
            laser_sd_deg: 0.5,
            vision_sd_deg: 0.5,
            position_sd_m: 0.02,
            drive_heading_sd_deg: 0.15,
            drive_distance_sd: 0.002,
        }
    }
}

/// Three tables as in the report: laser only, vision only, the mean of both.
pub fn simulate(cfg: &PoseSimConfig, seed: u64) -> Vec<Drive> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let n01 = Normal::new(0.0, 1.0).expect("unit normal");
    let geo = cfg.geometry;
    let mut drives = Vec::new();
    for (table, drove_on) in [
        ("laser", Drove::Laser),
        ("vision", Drove::Vision),
        ("mean", Drove::Mean),
    ] {
        for run in 1..=cfg.drives_per_table {
            let theta_true = -135.0 + rng.gen_range(-3.0..3.0);
            let mut g = |sd: f64| sd * n01.sample(&mut rng);
            let est = |bias: f64, sd: f64, g: &mut dyn FnMut(f64) -> f64| PoseEstimate {
                x_m: geo.start_m[0] + g(cfg.position_sd_m),
                y_m: geo.start_m[1] + g(cfg.position_sd_m),
                theta_deg: theta_true + bias + g(sd),
            };
            let laser = est(cfg.laser_bias_deg, cfg.laser_sd_deg, &mut g);
            let vision = est(cfg.vision_bias_deg, cfg.vision_sd_deg, &mut g);
            let d = Drive {
                table: table.into(),
                run: run as u32,
                drove_on,
                laser: Some(laser),
                vision: Some(vision),
                final_offset_x_m: 0.0,
                final_offset_y_m: 0.0,
            };
            let used = d.used();
            // Plan from the estimate, drive from the truth.
            let (dx, dy) = (geo.goal_m[0] - used.x_m, geo.goal_m[1] - used.y_m);
            let turn = dy.atan2(dx).to_degrees() - used.theta_deg;
            let heading = (theta_true + turn + g(cfg.drive_heading_sd_deg)).to_radians();
            let l = dx.hypot(dy) * (1.0 + g(cfg.drive_distance_sd));
            let end = [
                geo.start_m[0] + l * heading.cos(),
                geo.start_m[1] + l * heading.sin(),
            ];
            drives.push(Drive {
                laser: matches!(drove_on, Drove::Laser | Drove::Mean).then_some(laser),
                vision: matches!(drove_on, Drove::Vision | Drove::Mean).then_some(vision),
                final_offset_x_m: end[0] - geo.goal_m[0],
                final_offset_y_m: end[1] - geo.goal_m[1],
                ..d
            });
        }
    }
    drives
}
