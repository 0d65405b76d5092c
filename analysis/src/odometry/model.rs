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
use crate::discovery::{Candidate, Noise, Problem, ProblemData};
use crate::sim::effects::{self, OdometryEffects};

/// Seconds that turn a gyro rate at rest into a heading-equivalent row.
pub const REST_ROW_S: f64 = 60.0;

/// The odometry catalogue as discovery candidates, in catalogue order, with its bounds.
pub fn candidates() -> Vec<Candidate> {
    effects::of_domain(effects::ODOMETRY)
        .iter()
        .map(|s| s.candidate(0.0))
        .collect()
}

/// Effect values of a model (zero = off), through the catalogue's terms: the simulator's own
/// [`OdometryEffects`].
pub fn effects_from(cands: &[Candidate], effects: &[usize], params: &[f64]) -> OdometryEffects {
    effects::terms_of(cands, effects, params).0.odometry
}

/// Predicted true end (x, y, heading change) of a run in its true start frame.
pub fn integrate(run: &Run, fx: &OdometryEffects) -> (f64, f64, f64) {
    let forward = run.direction == Direction::Forward;
    let sign = if forward { 1.0 } else { -1.0 };
    let d_odo: f64 = run.steps.iter().map(|s| s.ds_m).sum();
    let f = if d_odo > 0.0 {
        fx.true_distance_m(d_odo, forward) / d_odo
    } else {
        0.0
    };
    let (mut x, mut y, mut yaw) = (0.0, 0.0, 0.0);
    for s in &run.steps {
        let ds = s.ds_m * f;
        let dth = fx.true_heading_change_rad(s.gyro_rad_per_s, s.dt_s, ds);
        let mid = yaw + 0.5 * dth;
        x += sign * ds * mid.cos();
        y += sign * ds * mid.sin();
        yaw += dth;
    }
    (x, y, yaw)
}

/// [`integrate`]'s end pose and its derivatives by the effect terms, in one pass.
///
/// The heading at step k's midpoint is `mid_k = a·(G_k − b·T_k) + h·f·S_k`, with `a` the
/// inverse gyro scale, `b` the gyro bias, `h` the heading drift, `f` the true/odometric
/// distance ratio and G, T, S the gyro angle, time and odometric distance up to the midpoint;
/// `x = ±f·Σ ds_k cos mid_k`, `y = ±f·Σ ds_k sin mid_k`. So the sums of `ds cos`, `ds sin`
/// and their products with G, T, S give every derivative.
#[derive(Debug, Clone, Copy, Default)]
struct RunSums {
    /// Σ ds cos mid, Σ ds sin mid.
    c0: f64,
    s0: f64,
    /// Σ ds sin mid · (G, T, S) and Σ ds cos mid · (G, T, S) at the midpoint.
    sg: f64,
    st: f64,
    ss: f64,
    cg: f64,
    ct: f64,
    cs: f64,
    /// G, T, S over the whole run.
    g: f64,
    t: f64,
    s: f64,
}

/// The derivatives of one run's predictions by one parameter, through the derivatives of the
/// effect terms (`d` holds them, field by field).
fn run_derivatives(
    run: &Run,
    fx: &OdometryEffects,
    d: &OdometryEffects,
    sums: &RunSums,
    f: f64,
) -> (f64, f64, f64) {
    let forward = run.direction == Direction::Forward;
    let sign = if forward { 1.0 } else { -1.0 };
    let d_odo = sums.s;
    let scale = fx.scale(forward);
    let (dir, d_dir) = if forward {
        (fx.forward_scale_pct, d.forward_scale_pct)
    } else {
        (fx.backward_scale_pct, d.backward_scale_pct)
    };
    let d_scale = d.distance_scale_pct / 100.0 * (1.0 + dir / 100.0)
        + (1.0 + fx.distance_scale_pct / 100.0) * d_dir / 100.0;
    let true_m = fx.true_distance_m(d_odo, forward);
    let df = if d_odo > 0.0 && true_m > 0.0 {
        (-d.start_stop_offset_m / scale - true_m * d_scale / scale) / d_odo
    } else {
        0.0
    };
    let a = 1.0 / (1.0 + fx.gyro_scale_pct / 100.0);
    let da = -a * a * d.gyro_scale_pct / 100.0;
    let b = fx.gyro_bias_rad_per_s;
    let db = d.gyro_bias_rad_per_s;
    let dhf = d.heading_drift_rad_per_m * f + fx.heading_drift_rad_per_m * df;
    let dmid = |g: f64, t: f64, s: f64| da * (g - b * t) - a * db * t + dhf * s;
    let dx = sign * (df * sums.c0 - f * dmid(sums.sg, sums.st, sums.ss));
    let dy = sign * (df * sums.s0 + f * dmid(sums.cg, sums.ct, sums.cs));
    (dx, dy, dmid(sums.g, sums.t, sums.s))
}

/// The sums of [`RunSums`] along the same steps and headings as [`integrate`].
fn run_sums(run: &Run, fx: &OdometryEffects) -> (RunSums, f64) {
    let forward = run.direction == Direction::Forward;
    let d_odo: f64 = run.steps.iter().map(|s| s.ds_m).sum();
    let f = if d_odo > 0.0 {
        fx.true_distance_m(d_odo, forward) / d_odo
    } else {
        0.0
    };
    let mut m = RunSums::default();
    let mut yaw = 0.0;
    for s in &run.steps {
        let ds = s.ds_m * f;
        let dth = fx.true_heading_change_rad(s.gyro_rad_per_s, s.dt_s, ds);
        let mid = yaw + 0.5 * dth;
        let (gm, tm, sm) = (
            m.g + 0.5 * s.gyro_rad_per_s * s.dt_s,
            m.t + 0.5 * s.dt_s,
            m.s + 0.5 * s.ds_m,
        );
        let (sin, cos) = mid.sin_cos();
        let (dc, dsn) = (s.ds_m * cos, s.ds_m * sin);
        m.c0 += dc;
        m.s0 += dsn;
        m.sg += dsn * gm;
        m.st += dsn * tm;
        m.ss += dsn * sm;
        m.cg += dc * gm;
        m.ct += dc * tm;
        m.cs += dc * sm;
        m.g += s.gyro_rad_per_s * s.dt_s;
        m.t += s.dt_s;
        m.s += s.ds_m;
        yaw += dth;
    }
    // The distance is summed as `integrate` sums it.
    m.s = d_odo;
    (m, f)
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
    /// The noise model's class (row kind, straight or turning run) and growth (run length,
    /// m) of each row.
    pub class: Vec<u8>,
    pub growth: Vec<f64>,
    pub cands: Vec<Candidate>,
}

impl OdometryProblem {
    pub fn new(runs: Vec<Run>) -> Self {
        let mut p = OdometryProblem {
            y: vec![],
            w: vec![],
            g: vec![],
            rows: vec![],
            class: vec![],
            growth: vec![],
            cands: candidates(),
            runs: vec![],
        };
        for (i, r) in runs.iter().enumerate() {
            let length_m: f64 = r.steps.iter().map(|s| s.ds_m).sum();
            let mut push = |kind: RowKind, v: f64| {
                p.y.push(v);
                p.w.push(1.0);
                p.g.push(i as u32);
                p.rows.push((i, kind));
                // Straight and turning runs gather noise differently: classes apart.
                let turning = u8::from(r.path != fieldcal_ingest::trial::PathType::Straight);
                p.class.push(kind as u8 + 4 * turning);
                p.growth.push(if kind == RowKind::RestGyro {
                    0.0
                } else {
                    length_m
                });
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
                RowKind::RestGyro => fx.gyro_bias_rad_per_s * REST_ROW_S,
            };
        }
    }
    /// Every column in closed form (see [`RunSums`]); the effect terms' own derivatives by
    /// central differences of the catalogue's (linear) terms, which integrate nothing.
    fn jacobian(&self, effects: &[usize], params: &[f64], jac: &mut [f64], known: &mut [bool]) {
        let fx = effects_from(&self.cands, effects, params);
        let terms: Vec<OdometryEffects> = (0..params.len())
            .map(|k| {
                let (dn, up, h) = effects::terms_around(&self.cands, effects, params, k);
                let (dn, up) = (dn.odometry, up.odometry);
                let q = |u: f64, d: f64| (u - d) / (2.0 * h);
                OdometryEffects {
                    distance_scale_pct: q(up.distance_scale_pct, dn.distance_scale_pct),
                    forward_scale_pct: q(up.forward_scale_pct, dn.forward_scale_pct),
                    backward_scale_pct: q(up.backward_scale_pct, dn.backward_scale_pct),
                    start_stop_offset_m: q(up.start_stop_offset_m, dn.start_stop_offset_m),
                    heading_drift_rad_per_m: q(
                        up.heading_drift_rad_per_m,
                        dn.heading_drift_rad_per_m,
                    ),
                    gyro_bias_rad_per_s: q(up.gyro_bias_rad_per_s, dn.gyro_bias_rad_per_s),
                    gyro_scale_pct: q(up.gyro_scale_pct, dn.gyro_scale_pct),
                }
            })
            .collect();
        let n = self.y.len();
        let sums: Vec<(RunSums, f64)> = self.runs.iter().map(|r| run_sums(r, &fx)).collect();
        for (k, d) in terms.iter().enumerate() {
            let ends: Vec<(f64, f64, f64)> = self
                .runs
                .iter()
                .zip(&sums)
                .map(|(r, (m, f))| run_derivatives(r, &fx, d, m, *f))
                .collect();
            let col = &mut jac[k * n..(k + 1) * n];
            for (o, (run, kind)) in col.iter_mut().zip(&self.rows) {
                let (dx, dy, dyaw) = ends[*run];
                *o = match kind {
                    RowKind::EndX => dx,
                    RowKind::EndY => dy,
                    RowKind::Heading => dyaw,
                    RowKind::RestGyro => d.gyro_bias_rad_per_s * REST_ROW_S,
                };
            }
            known[k] = true;
        }
    }
    fn nests(&self, general: usize, special: usize) -> bool {
        effects::nests(&self.cands[general].name, &self.cands[special].name)
    }
    /// Runs of one design share their noise sources (reference poses at start and end, a
    /// per-run scale error, gyro noise): per row kind and for straight and turning runs
    /// apart, a variance `a + b·length²` fitted to the
    /// residuals, so an effect seen only in the few turning runs is tested against the noise
    /// level of every run.
    fn noise(&self) -> Noise<'_> {
        Noise::Gaussian {
            class: &self.class,
            growth: &self.growth,
        }
    }
    fn separation_hint(&self, a: usize, b: usize) -> String {
        let (na, nb) = (self.cands[a].name.as_str(), self.cands[b].name.as_str());
        effects::separation_hint(na, nb).map_or_else(
            || format!("add runs along which {na} and {nb} predict different end poses"),
            str::to_string,
        )
    }
}
