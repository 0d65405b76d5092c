//! The odometry forward model for the discovery engine: integrate each run's recorded
//! odometric increments through the catalogue's effect terms (the inverse of what the
//! simulator does) and predict where the robot truly ended.
//!
//! Rows per run, all in metres or metre-equivalents so one weight fits all: true end x and y
//! in the true start frame; true heading change in radians (× 1 m); and, when the robot stood
//! still inside the segment, the mean gyro rate at rest × 60 s (the heading it would gather in
//! a minute).

use fieldcal_ingest::trial::Direction;

use super::extract::Run;
use crate::discovery::{Candidate, ParamSpec, Problem, ProblemData};

/// Seconds that turn a gyro rate at rest into a heading-equivalent row.
pub const REST_ROW_S: f64 = 60.0;

pub fn candidates() -> Vec<Candidate> {
    let b = |key: &str, limit: f64| ParamSpec {
        key: key.into(),
        initial: 0.0,
        scale: limit / 4.0,
        bounds: Some((-limit, limit)),
    };
    let c = |name: &str, params: Vec<ParamSpec>| Candidate {
        name: name.into(),
        params,
    };
    vec![
        c("distance_scale", vec![b("scale_pct", 20.0)]),
        c(
            "direction_asymmetry",
            vec![b("forward_scale_pct", 20.0), b("backward_scale_pct", 20.0)],
        ),
        c("start_stop_offset", vec![b("offset_m", 1.0)]),
        c("heading_drift", vec![b("curvature_deg_per_m", 5.0)]),
        c("gyro_bias", vec![b("bias_deg_per_s", 1.0)]),
        c("gyro_scale", vec![b("scale_pct", 20.0)]),
    ]
}

/// Effect values of a model (zero = off), in the units the integration uses.
#[derive(Debug, Clone, Copy, Default)]
pub struct OdoFx {
    pub scale_pct: f64,
    pub forward_pct: f64,
    pub backward_pct: f64,
    pub offset_m: f64,
    pub curvature_rad_per_m: f64,
    pub bias_rad_per_s: f64,
    pub gyro_scale_pct: f64,
}

pub fn effects_from(cands: &[Candidate], effects: &[usize], params: &[f64]) -> OdoFx {
    let mut fx = OdoFx::default();
    let mut k = 0;
    for &e in effects {
        let p = &params[k..k + cands[e].params.len()];
        match cands[e].name.as_str() {
            "distance_scale" => fx.scale_pct = p[0],
            "direction_asymmetry" => {
                fx.forward_pct = p[0];
                fx.backward_pct = p[1];
            }
            "start_stop_offset" => fx.offset_m = p[0],
            "heading_drift" => fx.curvature_rad_per_m = p[0].to_radians(),
            "gyro_bias" => fx.bias_rad_per_s = p[0].to_radians(),
            "gyro_scale" => fx.gyro_scale_pct = p[0],
            other => unreachable!("{other} is not an odometry candidate"),
        }
        k += cands[e].params.len();
    }
    fx
}

/// Predicted true end (x, y, heading change) of a run in its true start frame.
pub fn integrate(run: &Run, fx: &OdoFx) -> (f64, f64, f64) {
    let forward = run.direction == Direction::Forward;
    let sign = if forward { 1.0 } else { -1.0 };
    let scale = (1.0 + fx.scale_pct / 100.0)
        * (1.0
            + if forward {
                fx.forward_pct
            } else {
                fx.backward_pct
            } / 100.0);
    let d_odo: f64 = run.steps.iter().map(|s| s.ds_m).sum();
    let f = if d_odo > 0.0 {
        ((d_odo - fx.offset_m) / scale).max(0.0) / d_odo
    } else {
        0.0
    };
    let (mut x, mut y, mut yaw) = (0.0, 0.0, 0.0);
    for s in &run.steps {
        let ds = s.ds_m * f;
        let dth = (s.gyro_rad_per_s - fx.bias_rad_per_s) * s.dt_s
            / (1.0 + fx.gyro_scale_pct / 100.0)
            + fx.curvature_rad_per_m * ds;
        let mid = yaw + 0.5 * dth;
        x += sign * ds * mid.cos();
        y += sign * ds * mid.sin();
        yaw += dth;
    }
    (x, y, yaw)
}

/// Which quantity a row observes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RowKind {
    EndX,
    EndY,
    Heading,
    RestGyro,
}

pub struct OdometryProblem {
    pub runs: Vec<Run>,
    pub y: Vec<f64>,
    pub w: Vec<f64>,
    pub g: Vec<u32>,
    pub rows: Vec<(usize, RowKind)>,
    pub cands: Vec<Candidate>,
}

impl OdometryProblem {
    pub fn new(runs: Vec<Run>) -> Self {
        let mut p = OdometryProblem {
            y: vec![],
            w: vec![],
            g: vec![],
            rows: vec![],
            cands: candidates(),
            runs: vec![],
        };
        for (i, r) in runs.iter().enumerate() {
            let mut push = |kind: RowKind, v: f64| {
                p.y.push(v);
                p.w.push(1.0);
                p.g.push(i as u32);
                p.rows.push((i, kind));
            };
            push(RowKind::EndX, r.true_along_m);
            push(RowKind::EndY, r.true_lateral_m);
            push(RowKind::Heading, r.true_heading_change_deg.to_radians());
            if r.rest_samples > 0 {
                push(
                    RowKind::RestGyro,
                    r.rest_gyro_deg_per_s.to_radians() * REST_ROW_S,
                );
            }
        }
        p.runs = runs;
        p
    }
}

impl Problem for OdometryProblem {
    fn data(&self) -> ProblemData<'_> {
        ProblemData {
            observed: &self.y,
            weights: &self.w,
            groups: &self.g,
            n_groups: self.runs.len(),
            candidates: &self.cands,
        }
    }
    fn predict(&self, effects: &[usize], params: &[f64], out: &mut [f64]) {
        let fx = effects_from(&self.cands, effects, params);
        let ends: Vec<(f64, f64, f64)> = self.runs.iter().map(|r| integrate(r, &fx)).collect();
        for (o, (run, kind)) in out.iter_mut().zip(&self.rows) {
            let (x, y, yaw) = ends[*run];
            *o = match kind {
                RowKind::EndX => x,
                RowKind::EndY => y,
                // Observed heading changes are wrapped to (−π, π]; a square's 2π must be too.
                RowKind::Heading => {
                    (yaw + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU)
                        - std::f64::consts::PI
                }
                RowKind::RestGyro => fx.bias_rad_per_s * REST_ROW_S,
            };
        }
    }
    fn nests(&self, general: usize, special: usize) -> bool {
        self.cands[general].name == "direction_asymmetry"
            && self.cands[special].name == "distance_scale"
    }
    fn separation_hint(&self, a: usize, b: usize) -> String {
        let (na, nb) = (self.cands[a].name.as_str(), self.cands[b].name.as_str());
        let pair = |x: &str, y: &str| (na == x && nb == y) || (na == y && nb == x);
        if pair("distance_scale", "start_stop_offset")
            || pair("direction_asymmetry", "start_stop_offset")
        {
            "runs of clearly different lengths (e.g. 3, 7 and 15 m): a scale error grows with distance, a start/stop offset does not".into()
        } else if pair("distance_scale", "direction_asymmetry") {
            "runs in both directions".into()
        } else if pair("heading_drift", "gyro_bias") {
            "rest periods inside each run's segment (the gyro shows its bias at rest) and runs at different speeds".into()
        } else if na == "gyro_scale" || nb == "gyro_scale" {
            "UMBmark squares driven both clockwise and counter-clockwise".into()
        } else {
            format!("add runs along which {na} and {nb} predict different end poses")
        }
    }
}

/// A sentence a field engineer understands, for a kept odometry effect.
pub fn cause(effect: &str, p: &[(String, f64)]) -> String {
    let v = |k: &str| {
        p.iter()
            .find(|(n, _)| n == k)
            .map(|(_, v)| *v)
            .unwrap_or(f64::NAN)
    };
    match effect {
        "distance_scale" => format!("The odometry over-reports distance by {:.2} % (wheel radius or encoder scale): the robot falls {:.1} cm short per 7 m commanded.", v("scale_pct"), 7.0 * v("scale_pct") / (100.0 + v("scale_pct")) * 100.0),
        "direction_asymmetry" => format!("Odometric distance is off by {:.2} % driving forward and {:.2} % backward: a direction-dependent error (wheel slip or steering geometry), so one compensation per direction is needed.", v("forward_scale_pct"), v("backward_scale_pct")),
        "start_stop_offset" if v("offset_m") >= 0.0 => format!("Each run's odometry counts {:.1} cm that the robot does not travel, whatever the run length (wheel slip when starting and braking): a percentage compensation fixed at one length fails at others.", v("offset_m") * 100.0),
        "start_stop_offset" => format!("Each run the robot travels {:.1} cm that its odometry does not count, whatever the run length (coasting after the stop command, or counting that starts late): a percentage compensation fixed at one length fails at others.", -v("offset_m") * 100.0),
        "heading_drift" => format!("The robot curves {:.3}°/m to the {} while the odometry believes it drives straight (toe-in or unequal tyres).", v("curvature_deg_per_m").abs(), if v("curvature_deg_per_m") >= 0.0 { "left" } else { "right" }),
        "gyro_bias" => format!("The gyro reads {:.4}°/s when the robot stands still: a rate bias that turns the robot by that much per second of driving; subtract it (estimate at rest before each run).", v("bias_deg_per_s")),
        "gyro_scale" => format!("The gyro scale is off by {:.2} %: every turn is {} than the gyro reports (visible only in turning runs such as UMBmark squares).", v("scale_pct"), if v("scale_pct") >= 0.0 { "smaller" } else { "larger" }),
        other => other.to_string(),
    }
}
