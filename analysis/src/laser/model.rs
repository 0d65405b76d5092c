//! The laser forward model for the discovery engine: the simulator's sensor model
//! ([`LaserEffects`]) applied to every (pose, beam) row, with the catalogue as candidates.

use nalgebra::Point2;
use rayon::prelude::*;

use super::extract::{BeamTable, LaserTrial};
use crate::discovery::{Candidate, ParamSpec, Problem, ProblemData};
use crate::sim::effects::LaserEffects;
use crate::sim::world::World;

/// The laser catalogue as discovery candidates, in catalogue order. `t_max_s` is the longest
/// time since power-on in the data: a warm-up time constant is only a drift if the trial can
/// observe it, so it is bounded to [t_max/20, 3 t_max]. Every other parameter has a physical
/// bound too (e.g. 20 cm of offset, 10 % of scale, 10° of yaw).
pub fn candidates(t_max_s: f64) -> Vec<Candidate> {
    let t = t_max_s.max(60.0);
    let c = |name: &str, params: Vec<ParamSpec>| Candidate {
        name: name.into(),
        params,
    };
    // Physical bounds: a fit that needs more than these is not that effect.
    let b = |key: &str, limit: f64| ParamSpec {
        key: key.into(),
        initial: 0.0,
        scale: limit / 2.0,
        bounds: Some((-limit, limit)),
    };
    vec![
        c("range_offset", vec![b("offset_m", 0.2)]),
        c("range_scale", vec![b("scale_pct", 10.0)]),
        c("mount_yaw", vec![b("yaw_deg", 10.0)]),
        c("angular_scale", vec![b("scale_pct", 5.0)]),
        c("incidence_bias", vec![b("bias_at_60deg_m", 0.1)]),
        c("side_asymmetry", vec![b("left_minus_right_m", 0.1)]),
        c(
            "warmup_drift",
            vec![
                ParamSpec {
                    key: "amplitude_m".into(),
                    initial: 0.005,
                    scale: 0.05,
                    bounds: Some((-0.1, 0.1)),
                },
                ParamSpec::bounded("time_constant_s", t / 3.0, t / 20.0, 3.0 * t),
            ],
        ),
        c(
            "reference_pose_offset",
            vec![b("dx_m", 0.5), b("dy_m", 0.5)],
        ),
    ]
}

/// Effects built from a model (candidate indices) and its parameter vector.
pub fn effects_from(
    cands: &[Candidate],
    effects: &[usize],
    params: &[f64],
) -> (LaserEffects, bool) {
    let mut fx = LaserEffects {
        warmup_time_constant_s: 1.0,
        ..Default::default()
    };
    let mut geometric = false;
    let mut k = 0;
    for &e in effects {
        let p = &params[k..k + cands[e].params.len()];
        match cands[e].name.as_str() {
            "range_offset" => fx.range_offset_m = p[0],
            "range_scale" => fx.range_scale_pct = p[0],
            "mount_yaw" => {
                fx.mount_yaw_rad = p[0].to_radians();
                geometric = true;
            }
            "angular_scale" => {
                fx.angular_scale_pct = p[0];
                geometric = true;
            }
            "incidence_bias" => fx.incidence_bias_at_60deg_m = p[0],
            "side_asymmetry" => fx.side_left_minus_right_m = p[0],
            "warmup_drift" => {
                fx.warmup_amplitude_m = p[0];
                fx.warmup_time_constant_s = p[1];
            }
            "reference_pose_offset" => {
                fx.reference_dx_m = p[0];
                fx.reference_dy_m = p[1];
                geometric = true;
            }
            other => unreachable!("{other} is not a laser candidate"),
        }
        k += cands[e].params.len();
    }
    (fx, geometric)
}

/// Rows = (pose, beam) means of the beam table; weight = number of scans averaged.
pub struct LaserProblem {
    pub y: Vec<f64>,
    pub w: Vec<f64>,
    pub g: Vec<u32>,
    pub n_groups: usize,
    pub beam: Vec<u32>,
    pub theta: Vec<f64>,
    pub t_s: Vec<f64>,
    pub x: Vec<f64>,
    pub y0: Vec<f64>,
    pub yaw: Vec<f64>,
    pub trial: Vec<u32>,
    pub expected: Vec<f64>,
    pub incidence: Vec<f64>,
    pub worlds: Vec<World>,
    pub cands: Vec<Candidate>,
}

impl LaserProblem {
    /// Aggregate `table` into (group, beam) rows, keeping every `beam_stride`-th beam.
    pub fn new(trials: &[LaserTrial], table: &BeamTable, beam_stride: u32) -> Self {
        let n_groups = table.groups.len();
        // Rows are contiguous per group in the table; accumulate per (group, beam).
        let mut index = std::collections::HashMap::new();
        let mut p = LaserProblem {
            y: vec![],
            w: vec![],
            g: vec![],
            n_groups,
            beam: vec![],
            theta: vec![],
            t_s: vec![],
            x: vec![],
            y0: vec![],
            yaw: vec![],
            trial: vec![],
            expected: vec![],
            incidence: vec![],
            worlds: trials.iter().map(|t| World::new(&t.env)).collect(),
            cands: candidates(table.t_powered_s.iter().copied().fold(0.0, f64::max)),
        };
        for i in 0..table.len() {
            if !table.beam[i].is_multiple_of(beam_stride.max(1)) {
                continue;
            }
            let key = (table.group[i], table.beam[i]);
            let r = *index.entry(key).or_insert_with(|| {
                p.y.push(0.0);
                p.w.push(0.0);
                p.g.push(table.group[i]);
                p.beam.push(table.beam[i]);
                p.theta.push(table.angle_rad[i]);
                p.t_s.push(0.0);
                p.x.push(table.laser_x_m[i]);
                p.y0.push(table.laser_y_m[i]);
                p.yaw.push(table.laser_yaw_rad[i]);
                p.trial.push(table.trial[i]);
                p.expected.push(table.expected_m[i]);
                p.incidence.push(table.incidence_rad[i]);
                p.y.len() - 1
            });
            p.y[r] += table.range_m[i];
            p.t_s[r] += table.t_powered_s[i];
            p.w[r] += 1.0;
        }
        for r in 0..p.y.len() {
            p.y[r] /= p.w[r];
            p.t_s[r] /= p.w[r];
        }
        p
    }
}

impl Problem for LaserProblem {
    fn data(&self) -> ProblemData<'_> {
        ProblemData {
            observed: &self.y,
            weights: &self.w,
            groups: &self.g,
            n_groups: self.n_groups,
            candidates: &self.cands,
        }
    }

    fn predict(&self, effects: &[usize], params: &[f64], out: &mut [f64]) {
        let (fx, geometric) = effects_from(&self.cands, effects, params);
        out.par_iter_mut()
            .enumerate()
            .with_min_len(1024)
            .for_each(|(i, o)| {
                let theta = self.theta[i];
                let (r_true, alpha) = if geometric {
                    let origin = Point2::new(
                        self.x[i] + fx.reference_dx_m,
                        self.y0[i] + fx.reference_dy_m,
                    );
                    match self.worlds[self.trial[i] as usize]
                        .cast(origin, self.yaw[i] + fx.true_beam_angle_rad(theta))
                    {
                        Some(h) => (h.range_m, h.incidence_rad),
                        None => (self.expected[i], self.incidence[i]),
                    }
                } else {
                    (self.expected[i], self.incidence[i])
                };
                *o = fx.range_m(r_true, theta, alpha.min(85f64.to_radians()), self.t_s[i]);
            });
    }

    fn separation_hint(&self, a: usize, b: usize) -> String {
        let (na, nb) = (self.cands[a].name.as_str(), self.cands[b].name.as_str());
        let pair = |x: &str, y: &str| (na == x && nb == y) || (na == y && nb == x);
        if pair("range_offset", "reference_pose_offset") {
            "poses facing each wall of the box in turn (the 19-heading sweep): an offset box moves opposite walls in opposite directions, a range offset lengthens every beam".into()
        } else if pair("range_scale", "reference_pose_offset") {
            "poses at clearly different distances from the same wall, or facing other walls: a range scale grows with distance, a misplaced pose shifts each wall by a constant".into()
        } else if pair("range_offset", "range_scale") {
            "poses at clearly different distances: close to one wall and across the box from it"
                .into()
        } else if pair("range_scale", "incidence_bias") || pair("range_offset", "incidence_bias") {
            "poses where long beams hit a wall head-on and short beams hit it at grazing angles (face a far wall from near a side wall)".into()
        } else if pair("mount_yaw", "angular_scale") {
            "poses close to a side wall, so beams near ±90° hit it steeply: angular scale grows with |θ|, mount yaw does not".into()
        } else if pair("mount_yaw", "reference_pose_offset") || pair("mount_yaw", "side_asymmetry")
        {
            "the same position at several headings (±20° and facing a wall head-on)".into()
        } else if na == "warmup_drift" || nb == "warmup_drift" {
            "a trial that starts scanning right at power-on and lasts several time constants".into()
        } else {
            format!("add poses along which {na} and {nb} predict different range errors")
        }
    }
}

/// A sentence a field engineer understands, for a kept laser effect.
pub fn cause(effect: &str, p: &[(String, f64)]) -> String {
    let v = |k: &str| {
        p.iter()
            .find(|(n, _)| n == k)
            .map(|(_, v)| *v)
            .unwrap_or(f64::NAN)
    };
    match effect {
        "range_offset" => format!("Every beam reads {:.1} mm {}: a constant range offset (zero-point calibration of the time of flight).", v("offset_m").abs() * 1e3, if v("offset_m") >= 0.0 { "long" } else { "short" }),
        "range_scale" => format!("Ranges are {:.2} % {} than true: the range scale (clock) calibration is off; the error grows with distance.", v("scale_pct").abs(), if v("scale_pct") >= 0.0 { "longer" } else { "shorter" }),
        "mount_yaw" => format!("The scanner is turned {:.2}° to the {} of its nominal mounting: beams travel that much off the reported angle (a constant heading error of every reference pose would look the same).", v("yaw_deg").abs(), if v("yaw_deg") >= 0.0 { "left" } else { "right" }),
        "angular_scale" => format!("Beam angles are stretched by {:.2} %: the angular encoder scale is off, so beams near ±90° point furthest from where they are reported.", v("scale_pct")),
        "incidence_bias" => format!("Beams that strike a wall obliquely read long ({:.1} mm at 60° incidence): an incidence-angle bias of the spot on the wall, which bends straight walls in the scan and rotates RANSAC lines.", v("bias_at_60deg_m") * 1e3),
        "side_asymmetry" => format!("The {} half of the scan reads {:.1} mm longer than the other: a left/right asymmetry of the scanner itself, not a misplaced box midpoint.", if v("left_minus_right_m") >= 0.0 { "left (θ > 0)" } else { "right (θ < 0)" }, v("left_minus_right_m").abs() * 1e3),
        "warmup_drift" => format!("Ranges drift by {:.1} mm after power-on, decaying with a {:.0} min time constant: warm the scanner up for about {:.0} min before calibrating.", v("amplitude_m") * 1e3, v("time_constant_s") / 60.0, 3.0 * v("time_constant_s") / 60.0),
        "reference_pose_offset" => format!("The robot stood ({:.1}, {:.1}) mm from where the trial records it: the reference positions (box or midpoint) are offset, not the scanner.", v("dx_m") * 1e3, v("dy_m") * 1e3),
        other => other.to_string(),
    }
}
