//! The seed's published tables 5.1–5.12 (`datasets/measured/capra_*.csv`) through the engine.
//!
//! The tables hold, per image, the true pose (distance from the lens to the marker's midpoint,
//! the marker's turn θ about the vertical) and what the seed pipeline printed: its distance,
//! θ = atan2(z, x) and ψ = atan2(y, x) of the orange→blue vector, and `true − measured`.
//!
//! Two things in them are arithmetic, not physics, and are removed first:
//! - **Y errors near 360°**: `true − measured` is not wrapped (180° − (−172°) = 352°);
//!   the yaw error here is `wrap(measured − true)`.
//! - **Z values near ±180°**: ψ = atan2(y, x) is the angle of the vector in the image's x–y
//!   plane, so whenever the blue sphere is left of the orange one (|θ| > 90°, x < 0) ψ is near
//!   ±180° however level the marker is. From θ and ψ the vector is `(cos θ, cos θ·tan ψ,
//!   sin θ)` up to scale, so its elevation above the camera's horizontal plane is
//!   `atan(−cos θ · tan ψ)` (y points down): near 0 for a level marker on either side.
//!
//! What remains is explained by the forward model of the seed pipeline ([`TableProblem`]):
//! the marker's two spheres at the table's pose in front of the NOMINAL camera (the seed's
//! calibration, `setups.toml`), their true outlines through the camera the catalogue's
//! effects describe, undistorted to the seed's new camera matrix (730.62 × 718.50 px) and
//! read as circles, then eqs. 4.5–4.9. Without effects this is what a perfect Hough detector
//! would print: the naive formula's own error is in the baseline. The engine compares the
//! camera catalogue over three kinds of rows (distance, wrapped yaw error, elevation).
//!
//! Rig assumptions (the seed gives no more): the camera's nominal optical axis passes through
//! the marker's midpoint, level with it; the marker's spheres are level at θ = 0, blue on the
//! camera's right.

use std::collections::BTreeMap;
use std::path::Path;

use nalgebra::{Matrix3, Vector2, Vector3};
use serde::Serialize;

use super::camera::Camera;
use super::geometry::{seed_pose, sphere_outline_px, wrap_deg, Circle};
use crate::discovery::{self, Candidate, Criteria, Problem, ProblemData};
use crate::measured::{Table, TableKind};
use crate::report::{AnalysisHeader, RecordingUsed};
use crate::sim::effects::{self, CAMERA};
use crate::sim::marker::{
    capra_camera, CameraEffects, BLUE_RADIUS_M, CAPRA_NEW_K, ORANGE_RADIUS_M, SEPARATION_M,
};
use crate::stats::{summary, Summary};
use crate::{AnalysisError, Result};

/// What a row of a published table observed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum RowKind {
    /// Table 5.1: the measured distance (mm).
    Distance,
    /// Tables 5.2–5.12: the measured θ and ψ.
    Orientation,
}

impl RowKind {
    /// Does a row of this kind observe `q`?
    pub fn observes(self, q: Quantity) -> bool {
        match self {
            RowKind::Distance => q == Quantity::DistanceMm,
            RowKind::Orientation => q != Quantity::DistanceMm,
        }
    }
}

/// One published row, with the artefacts removed.
#[derive(Debug, Clone, Serialize)]
pub struct PublishedRow {
    /// The table (file stem) and data row (1-based).
    pub table: String,
    pub row: usize,
    pub kind: RowKind,
    /// The engine's group: rows of one table at one pose (the repeatability tables' 10
    /// images of a pose are one group).
    pub pose: usize,
    pub true_yaw_deg: f64,
    pub distance_mm: f64,
    pub lighting: Option<String>,
    pub measured_distance_mm: Option<f64>,
    /// Table 5.1's published error column, when present (`measured − real`).
    pub published_error_mm: Option<f64>,
    pub measured_rot_y_deg: Option<f64>,
    pub measured_rot_z_deg: Option<f64>,
    /// As published (`true − measured`, unwrapped; Z against a true 0).
    pub published_error_y_deg: Option<f64>,
    pub published_error_z_deg: Option<f64>,
    /// `wrap(measured θ − true θ)`.
    pub yaw_error_deg: Option<f64>,
    /// `atan(−cos θ · tan ψ)`: the orange→blue vector's elevation (the truth is 0).
    pub elevation_deg: Option<f64>,
    /// θ and ψ agree on the sign of x (`cos θ` and `cos ψ` alike): one vector explains both.
    pub consistent: bool,
}

/// The elevation (deg, up positive) of the vector whose seed angles are θ = atan2(z, x) and
/// ψ = atan2(y, x) (y down).
pub fn elevation_from_seed_angles(rot_y_deg: f64, rot_z_deg: f64) -> f64 {
    (-rot_y_deg.to_radians().cos() * rot_z_deg.to_radians().tan())
        .atan()
        .to_degrees()
}

/// Which table a file is, by its columns: `Some` for the two Capra layouts.
pub fn recognise(t: &Table) -> bool {
    matches!(
        t.kind(),
        Some(TableKind::MarkerDistance | TableKind::MarkerOrientation)
    )
}

/// Read one published table into rows (the pose index continues from `pose0`).
pub fn read_rows(t: &Table, path: &Path, pose0: usize) -> Result<Vec<PublishedRow>> {
    let table = path
        .file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .unwrap_or_else(|| t.origin.clone());
    let mut out = Vec::new();
    match t.kind() {
        Some(TableKind::MarkerDistance) => {
            let real = t.f64s_required("real_distance_mm")?;
            let meas = t.f64s_required("measured_distance_mm")?;
            let err = t.has("error_mm").then(|| t.f64s("error_mm")).transpose()?;
            for (i, (r, m)) in real.iter().zip(&meas).enumerate() {
                if *r <= 0.0 {
                    return Err(bad_row(t, "real_distance_mm", i, "must be > 0"));
                }
                out.push(PublishedRow {
                    table: table.clone(),
                    row: i + 1,
                    kind: RowKind::Distance,
                    pose: pose0 + i,
                    true_yaw_deg: 0.0,
                    distance_mm: *r,
                    lighting: None,
                    measured_distance_mm: Some(*m),
                    published_error_mm: err.as_ref().and_then(|e| e[i]),
                    measured_rot_y_deg: None,
                    measured_rot_z_deg: None,
                    published_error_y_deg: None,
                    published_error_z_deg: None,
                    yaw_error_deg: None,
                    elevation_deg: None,
                    consistent: true,
                });
            }
        }
        Some(TableKind::MarkerOrientation) => {
            let yaw = t.f64s_required("true_rot_y_deg")?;
            let dist = t.f64s_required("distance_mm")?;
            let my = t.f64s_required("measured_rot_y_deg")?;
            let mz = t.f64s_required("measured_rot_z_deg")?;
            let ey = t.has("error_y_deg").then(|| t.f64s("error_y_deg")).transpose()?;
            let ez = t.has("error_z_deg").then(|| t.f64s("error_z_deg")).transpose()?;
            let light = t.has("lighting").then(|| t.strs("lighting")).transpose()?;
            let mut poses: BTreeMap<(i64, i64), usize> = BTreeMap::new();
            for i in 0..yaw.len() {
                if dist[i] <= 0.0 {
                    return Err(bad_row(t, "distance_mm", i, "must be > 0"));
                }
                if mz[i].abs() >= 90.0 - 1e-9 && mz[i].abs() <= 90.0 + 1e-9 {
                    return Err(bad_row(t, "measured_rot_z_deg", i, "±90° has no elevation"));
                }
                // One group per (pose) of this table; lighting rows are one pose each.
                let key = if light.is_some() {
                    (i as i64, -1)
                } else {
                    ((yaw[i] * 1e3).round() as i64, (dist[i] * 1e3).round() as i64)
                };
                let next = pose0 + poses.len();
                let pose = *poses.entry(key).or_insert(next);
                let (th, ps) = (my[i].to_radians(), mz[i].to_radians());
                out.push(PublishedRow {
                    table: table.clone(),
                    row: i + 1,
                    kind: RowKind::Orientation,
                    pose,
                    true_yaw_deg: yaw[i],
                    distance_mm: dist[i],
                    lighting: light.as_ref().map(|l| l[i].clone()),
                    measured_distance_mm: None,
                    published_error_mm: None,
                    measured_rot_y_deg: Some(my[i]),
                    measured_rot_z_deg: Some(mz[i]),
                    published_error_y_deg: ey.as_ref().and_then(|v| v[i]),
                    published_error_z_deg: ez.as_ref().and_then(|v| v[i]),
                    yaw_error_deg: Some(wrap_deg(my[i] - yaw[i])),
                    elevation_deg: Some(elevation_from_seed_angles(my[i], mz[i])),
                    consistent: (th.cos() >= 0.0) == (ps.cos() >= 0.0),
                });
            }
        }
        _ => {
            return Err(AnalysisError::Data {
                origin: t.origin.clone(),
                reason: "not a Capra marker table (needs real_distance_mm + measured_distance_mm, or true_rot_y_deg, distance_mm, measured_rot_y_deg and measured_rot_z_deg)".into(),
            })
        }
    }
    Ok(out)
}

fn bad_row(t: &Table, col: &str, i: usize, why: &str) -> AnalysisError {
    AnalysisError::Data {
        origin: t.origin.clone(),
        reason: format!("column `{col}`, data row {}: {why}", i + 1),
    }
}

/// A least-squares circle through points (Kåsa): what a Hough detector settles on for an
/// outline that is nearly a circle.
pub fn fit_circle(pts: &[Vector2<f64>]) -> Option<Circle> {
    if pts.len() < 3 {
        return None;
    }
    // x² + y² = 2a x + 2b y + c about the points' mean (well conditioned far from 0)
    let m = pts.iter().sum::<Vector2<f64>>() / pts.len() as f64;
    let (mut ata, mut atb) = (Matrix3::zeros(), Vector3::zeros());
    for p in pts {
        let q = p - m;
        let row = Vector3::new(2.0 * q.x, 2.0 * q.y, 1.0);
        ata += row * row.transpose();
        atb += row * q.norm_squared();
    }
    let s = ata.try_inverse()? * atb;
    let r2 = s.z + s.x * s.x + s.y * s.y;
    (r2 > 0.0).then(|| Circle {
        x_px: m.x + s.x,
        y_px: m.y + s.y,
        r_px: r2.sqrt(),
    })
}

/// The seed's new camera matrix (fx, fy, cx, cy) of the undistorted images.
pub fn new_camera() -> [f64; 4] {
    [
        CAPRA_NEW_K[0][0],
        CAPRA_NEW_K[1][1],
        CAPRA_NEW_K[0][2],
        CAPRA_NEW_K[1][2],
    ]
}

/// What the seed pipeline prints for a marker at `distance_m` turned by `yaw_deg`, when the
/// true camera is `fx` applied to `nominal`: (distance mm, θ deg, ψ deg), `None` when a sphere
/// is out of view.
pub fn seed_reading(
    nominal: &Camera,
    new_k: [f64; 4],
    fx: &CameraEffects,
    distance_m: f64,
    yaw_deg: f64,
) -> Option<(f64, f64, f64)> {
    let truth = fx.true_camera(nominal);
    let true_from_nominal = fx.nominal_from_true().inverse();
    let (s, c) = yaw_deg.to_radians().sin_cos();
    let u = Vector3::new(c, 0.0, s) * (SEPARATION_M / 2.0);
    let mid = Vector3::new(0.0, 0.0, distance_m);
    let circle = |centre: Vector3<f64>, r: f64| -> Option<Circle> {
        let c_true = true_from_nominal * centre;
        let d = c_true.norm();
        let a = (r / d).min(1.0).asin() + fx.radius_bias_px / truth.fx_px;
        let r_eff = d * a.clamp(1e-6, 1.5).sin();
        let px = sphere_outline_px(&truth, &c_true, r_eff, 24);
        let undistorted: Vec<Vector2<f64>> = px
            .iter()
            .map(|p| {
                let n = nominal.pixel_to_normalized(*p);
                Vector2::new(new_k[0] * n.x + new_k[2], new_k[1] * n.y + new_k[3])
            })
            .collect();
        fit_circle(&undistorted)
    };
    let o = circle(mid - u, ORANGE_RADIUS_M)?;
    let b = circle(mid + u, BLUE_RADIUS_M)?;
    let p = seed_pose(
        &o,
        &b,
        ORANGE_RADIUS_M,
        BLUE_RADIUS_M,
        new_k[0],
        new_k[2],
        new_k[3],
    );
    Some((p.distance_m * 1e3, p.rot_y_deg, p.rot_z_deg))
}

/// Which quantity an observation is.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Quantity {
    DistanceMm,
    YawErrorDeg,
    ElevationDeg,
}

impl Quantity {
    pub const ALL: [Quantity; 3] = [
        Quantity::DistanceMm,
        Quantity::YawErrorDeg,
        Quantity::ElevationDeg,
    ];
    pub fn name(self) -> &'static str {
        match self {
            Quantity::DistanceMm => "distance",
            Quantity::YawErrorDeg => "yaw error",
            Quantity::ElevationDeg => "elevation",
        }
    }
    /// The poses a curve of this quantity is drawn over: (distance m, yaw deg).
    pub fn curve_poses(self) -> Vec<(f64, f64)> {
        match self {
            Quantity::DistanceMm => (15..=60).map(|d| (d as f64 / 100.0, 0.0)).collect(),
            _ => (-36..=36).map(|k| (0.36, k as f64 * 5.0)).collect(),
        }
    }
    pub fn unit(self) -> &'static str {
        match self {
            Quantity::DistanceMm => "mm",
            _ => "°",
        }
    }
}

/// The published rows as the engine's problem: one observation per distance row, two per
/// orientation row (wrapped yaw error, elevation); each quantity weighted by the inverse of
/// its robust scatter about the baseline so that neither drowns the others.
pub struct TableProblem {
    pub nominal: Camera,
    pub new_k: [f64; 4],
    /// Distinct poses (distance m, yaw deg).
    pub poses: Vec<(f64, f64)>,
    /// Per observation: its pose index and quantity.
    pub obs: Vec<(usize, Quantity)>,
    y: Vec<f64>,
    w: Vec<f64>,
    g: Vec<u32>,
    n_groups: usize,
    cands: Vec<Candidate>,
}

impl TableProblem {
    /// The observations of `quantities` in `rows`.
    pub fn new(rows: &[PublishedRow], quantities: &[Quantity]) -> Self {
        let mut pose_of: BTreeMap<(i64, i64), usize> = BTreeMap::new();
        let mut poses = Vec::new();
        let (mut obs, mut y, mut g) = (Vec::new(), Vec::new(), Vec::new());
        let mut groups: BTreeMap<usize, u32> = BTreeMap::new();
        for r in rows {
            if !quantities.iter().any(|q| r.kind.observes(*q)) {
                continue;
            }
            let key = (
                (r.distance_mm * 1e3).round() as i64,
                (r.true_yaw_deg * 1e3).round() as i64,
            );
            let p = *pose_of.entry(key).or_insert_with(|| {
                poses.push((r.distance_mm / 1e3, r.true_yaw_deg));
                poses.len() - 1
            });
            let next = groups.len() as u32;
            let grp = *groups.entry(r.pose).or_insert(next);
            let mut push = |q: Quantity, v: f64| {
                if !quantities.contains(&q) {
                    return;
                }
                obs.push((p, q));
                y.push(v);
                g.push(grp);
            };
            match r.kind {
                RowKind::Distance => push(
                    Quantity::DistanceMm,
                    r.measured_distance_mm.unwrap_or(f64::NAN),
                ),
                RowKind::Orientation => {
                    push(Quantity::YawErrorDeg, r.yaw_error_deg.unwrap_or(f64::NAN));
                    push(Quantity::ElevationDeg, r.elevation_deg.unwrap_or(f64::NAN));
                }
            }
        }
        let cands = effects::of_domain(CAMERA)
            .iter()
            .filter(|s| s.geometric)
            .map(|s| s.candidate(0.0))
            .collect();
        let mut p = TableProblem {
            nominal: capra_camera(),
            new_k: new_camera(),
            poses,
            w: vec![1.0; y.len()],
            obs,
            y,
            g,
            n_groups: groups.len(),
            cands,
        };
        p.weigh_by_scatter();
        p
    }

    fn weigh_by_scatter(&mut self) {
        let mut pred = vec![0.0; self.y.len()];
        self.predict(&[], &[], &mut pred);
        for q in Quantity::ALL {
            let idx: Vec<usize> = (0..self.y.len()).filter(|&i| self.obs[i].1 == q).collect();
            let Some(sd) = crate::stats::robust_sd(idx.iter().map(|&i| self.y[i] - pred[i]), 1e-3)
            else {
                continue;
            };
            for i in idx {
                self.w[i] = 1.0 / (sd * sd);
            }
        }
    }

    pub fn effects_of(&self, effects: &[usize], params: &[f64]) -> CameraEffects {
        effects::terms_of(&self.cands, effects, params).0.camera
    }

    /// Indices of the observations of one quantity.
    pub fn of(&self, q: Quantity) -> Vec<usize> {
        (0..self.obs.len())
            .filter(|&i| self.obs[i].1 == q)
            .collect()
    }
}

impl Problem for TableProblem {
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
        let fx = self.effects_of(effects, params);
        let readings: Vec<Option<(f64, f64, f64)>> = self
            .poses
            .iter()
            .map(|&(d, yaw)| seed_reading(&self.nominal, self.new_k, &fx, d, yaw))
            .collect();
        for (o, &(p, q)) in out.iter_mut().zip(&self.obs) {
            *o = match readings[p] {
                None => f64::NAN,
                Some((d_mm, th, ps)) => match q {
                    Quantity::DistanceMm => d_mm,
                    Quantity::YawErrorDeg => wrap_deg(th - self.poses[p].1),
                    Quantity::ElevationDeg => elevation_from_seed_angles(th, ps),
                },
            };
        }
    }

    fn nests(&self, general: usize, special: usize) -> bool {
        effects::nests(&self.cands[general].name, &self.cands[special].name)
    }

    fn separation_hint(&self, a: usize, b: usize) -> String {
        let c = &self.cands;
        effects::separation_hint(&c[a].name, &c[b].name)
            .map(str::to_string)
            .unwrap_or_else(|| {
                format!(
                    "images with the marker away from the image centre, where {} and {} move it differently (the tables only hold poses on the optical axis)",
                    c[a].name, c[b].name
                )
            })
    }
}

/// What the published artefacts were, counted.
#[derive(Debug, Clone, Serialize)]
pub struct Artefacts {
    pub orientation_rows: usize,
    /// Rows whose published Y error is beyond ±180° (unwrapped difference).
    pub y_unwrapped: usize,
    /// Rows whose published Z is beyond ±90° (ψ of a vector pointing left).
    pub z_flipped: usize,
    /// Rows whose θ and ψ disagree on the vector's x sign (none: one vector explains both).
    pub inconsistent: usize,
    /// Rows whose published error columns are not `true − measured` (to 0.01°/0.01 mm).
    pub published_error_mismatches: Vec<String>,
    /// RMS of the published Y and Z error columns, and of the wrapped yaw error and the
    /// elevation that replace them.
    pub published_y_rms_deg: f64,
    pub published_z_rms_deg: f64,
    pub yaw_error: Summary,
    pub elevation: Summary,
    /// Pooled sd within poses imaged more than once (repeatability tables): the detector's
    /// image-to-image scatter, (yaw error, elevation) in degrees, and how many poses.
    pub within_pose_sd_deg: (f64, f64),
    pub repeated_poses: usize,
}

/// One alternative model for one question, with its held-out score on that quantity.
#[derive(Debug, Clone, Serialize)]
pub struct Alternative {
    pub effects: Vec<String>,
    pub heldout_rms: f64,
    pub chosen: bool,
    /// Every parameter is determined by these rows (else the score means little).
    pub identifiable: bool,
}

/// An effect of the engine's model with its fit alone on all rows of its run (for members of
/// a confounded set, which are not findings: each one's value if it were the cause).
#[derive(Debug, Clone, Serialize)]
pub struct Explanation {
    pub effect: String,
    pub finding: bool,
    pub parameters: Vec<(String, f64, [f64; 2])>,
}

/// One question the issue asks of the tables, answered.
#[derive(Debug, Clone, Serialize)]
pub struct Answer {
    pub question: String,
    pub quantity: Quantity,
    pub unit: &'static str,
    pub rows: usize,
    /// Held-out RMS of this quantity: the seed's model as it is (perfect camera, naive formula),
    /// the engine's model, and every single-effect alternative.
    pub baseline_heldout_rms: f64,
    pub model_heldout_rms: f64,
    pub gain_pct: f64,
    pub explanations: Vec<Explanation>,
    pub alternatives: Vec<Alternative>,
    /// The quantity the seed model predicts over [`Quantity::curve_poses`] (x: distance mm or
    /// yaw deg; y: the distance error, yaw error or elevation), without effects and with each
    /// explanation alone at its fitted value.
    pub curves: Vec<(String, Vec<(f64, f64)>)>,
    pub answer: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct MarkerTableAnalysis {
    #[serde(flatten)]
    pub header: AnalysisHeader,
    pub artefacts: Artefacts,
    pub answers: Vec<Answer>,
    /// The engine's search per question (its steps, limits and confounded sets); the header
    /// holds their findings together.
    pub searches: Vec<(Quantity, discovery::Discovery)>,
    /// The naive formula alone on table 5.1's poses: what a perfect circle detector would
    /// print (pose mm, error mm).
    pub naive_formula_error_mm: Vec<(f64, f64)>,
    pub rows: Vec<PublishedRow>,
}

fn rms_of(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v
        .filter(|x| x.is_finite())
        .fold((0.0, 0usize), |(s, n), x| (s + x * x, n + 1));
    (s / n.max(1) as f64).sqrt()
}

/// The analysis kind of the seed's published tables 5.1–5.12.
pub const KIND: &str = "marker_sphere_table";

/// The robot the Capra tables describe.
pub const TABLE_ROBOT: &str = "capra_trailer_marker";

/// One engine run over some rows, answering the questions of its quantities.
struct Run {
    problem: TableProblem,
    d: discovery::Discovery,
}

impl Run {
    fn new(rows: &[PublishedRow], q: Quantity, criteria: &Criteria) -> Option<Run> {
        if !rows.iter().any(|r| r.kind.observes(q)) {
            return None;
        }
        let problem = TableProblem::new(rows, &[q]);
        let mut c = criteria.clone();
        // K-fold needs a group per fold: table 5.1 has 5 poses. So few groups carry one
        // effect at most (a second parameter on five rows fits their noise).
        c.folds = c.folds.min(problem.n_groups()).max(2);
        if problem.n_groups() < 10 {
            c.max_effects = c.max_effects.min(1);
        }
        let d = discovery::discover(&problem, &c);
        Some(Run { problem, d })
    }

    fn explanations(&self) -> Vec<Explanation> {
        let cands = self.problem.candidates();
        let mut out = Vec::new();
        let mut members: Vec<usize> = self.d.chosen.clone();
        for k in &self.d.confounded {
            for e in &k.effects {
                if let Some(i) = cands.iter().position(|c| &c.name == e) {
                    if !members.contains(&i) {
                        members.push(i);
                    }
                }
            }
        }
        for i in members {
            let finding = self.d.findings.iter().any(|f| f.effect == cands[i].name);
            // Its own fit with the other kept effects (a member of a confounded set in place
            // of its partner).
            let mut model: Vec<usize> = self
                .d
                .chosen
                .iter()
                .copied()
                .filter(|&c| {
                    c == i
                        || !self.d.confounded.iter().any(|k| {
                            k.effects.contains(&cands[c].name) && k.effects.contains(&cands[i].name)
                        })
                })
                .collect();
            if !model.contains(&i) {
                model.push(i);
            }
            let fit = discovery::fit_model(&self.problem, &model, None);
            // As the engine's findings: Student t on (groups − 1) degrees of freedom.
            let t = crate::stats::t95((self.problem.n_groups().max(2) - 1) as f64);
            let mut off = 0;
            for &m in &model {
                if m == i {
                    break;
                }
                off += cands[m].params.len();
            }
            let parameters = cands[i]
                .params
                .iter()
                .enumerate()
                .map(|(k, p)| {
                    let (v, se) = (fit.params[off + k], fit.se[off + k]);
                    (p.key.clone(), v, [v - t * se, v + t * se])
                })
                .collect();
            out.push(Explanation {
                effect: cands[i].name.clone(),
                finding,
                parameters,
            });
        }
        out
    }

    fn answer(&self, q: Quantity, question: &str) -> Option<Answer> {
        let p = &self.problem;
        let idx = p.of(q);
        if idx.is_empty() {
            return None;
        }
        let folds = self.d.criteria.folds;
        let y = p.observed();
        let score = |effects: &[usize]| {
            let pred = discovery::heldout_predictions(p, effects, folds);
            rms_of(idx.iter().map(|&i| y[i] - pred[i]))
        };
        let (b, m) = (score(&[]), score(&self.d.chosen));
        let name = |c: usize| p.candidates()[c].name.clone();
        let mut alternatives: Vec<Alternative> = (0..p.candidates().len())
            .filter(|c| self.d.chosen != [*c])
            .map(|c| Alternative {
                effects: vec![name(c)],
                heldout_rms: score(&[c]),
                chosen: false,
                identifiable: discovery::identifiable(
                    p,
                    &[c],
                    &discovery::fit_model(p, &[c], None),
                ),
            })
            .collect();
        alternatives.push(Alternative {
            effects: self.d.chosen.iter().map(|&c| name(c)).collect(),
            heldout_rms: m,
            chosen: true,
            identifiable: true,
        });
        alternatives.sort_by(|a, b| a.heldout_rms.total_cmp(&b.heldout_rms));
        let explanations = self.explanations();
        let curve = |fx: &CameraEffects| -> Vec<(f64, f64)> {
            q.curve_poses()
                .into_iter()
                .filter_map(|(d, yaw)| {
                    let (d_mm, th, ps) = seed_reading(&p.nominal, p.new_k, fx, d, yaw)?;
                    Some(match q {
                        Quantity::DistanceMm => (d * 1e3, d_mm - d * 1e3),
                        Quantity::YawErrorDeg => (yaw, wrap_deg(th - yaw)),
                        Quantity::ElevationDeg => (yaw, elevation_from_seed_angles(th, ps)),
                    })
                })
                .collect()
        };
        let mut curves = vec![(
            "the seed's model".to_string(),
            curve(&CameraEffects::default()),
        )];
        for e in &explanations {
            let Some(i) = p.candidates().iter().position(|c| c.name == e.effect) else {
                continue;
            };
            let params: Vec<f64> = e.parameters.iter().map(|x| x.1).collect();
            curves.push((
                format!("with {}", e.effect),
                curve(&p.effects_of(&[i], &params)),
            ));
        }
        let answer = answer_text(q, &self.d, &explanations, b, m, &alternatives);
        Some(Answer {
            question: question.into(),
            quantity: q,
            unit: q.unit(),
            rows: idx.len(),
            baseline_heldout_rms: b,
            model_heldout_rms: m,
            gain_pct: (1.0 - m / b) * 100.0,
            explanations,
            alternatives,
            curves,
            answer,
        })
    }
}

/// Analyse the published tables together: the engine over the orientation rows (yaw error
/// and elevation, tables 5.2–5.12) and, separately, over the distance rows (table 5.1).
pub fn analyze(
    tables: &[(std::path::PathBuf, Table)],
    criteria: &Criteria,
) -> Result<MarkerTableAnalysis> {
    let mut rows = Vec::new();
    for (path, t) in tables {
        let pose0 = rows
            .iter()
            .map(|r: &PublishedRow| r.pose + 1)
            .max()
            .unwrap_or(0);
        rows.extend(read_rows(t, path, pose0)?);
    }
    if rows.is_empty() {
        return Err(AnalysisError::Data {
            origin: tables
                .iter()
                .map(|(p, _)| p.display().to_string())
                .collect::<Vec<_>>()
                .join(", "),
            reason: "no rows".into(),
        });
    }
    let artefacts = artefacts(&rows);
    // One engine run per question: the quantities share no observation, and the yaw rows'
    // Hough noise (several degrees, heavy-tailed) would otherwise set the standard error of
    // every comparison on the elevation rows.
    let questions = [
        (Quantity::ElevationDeg, "Why does the Z error grow with |Y|, with opposite signs on either side (tables 5.2–5.12, Z read as the elevation)?"),
        (Quantity::DistanceMm, "Why does the distance error grow with distance the way it does (table 5.1)?"),
        (Quantity::YawErrorDeg, "What is left of the Y error once it is wrapped (tables 5.2–5.12)?"),
    ];
    let runs: Vec<(Quantity, &str, Run)> = questions
        .iter()
        .filter_map(|&(q, text)| Run::new(&rows, q, criteria).map(|r| (q, text, r)))
        .collect();
    let recordings: Vec<RecordingUsed> = tables
        .iter()
        .map(|(p, t)| RecordingUsed {
            path: p.display().to_string(),
            trial_id: "capra_trailer_marker (published table)".into(),
            segments: t.df.height(),
            messages: Default::default(),
            scans: 0,
            skipped: vec![],
        })
        .collect();
    let baseline = "the seed pipeline on a perfect camera: its calibration, a perfect circle detector, the naive distance formula (eq. 4.5) and eqs. 4.6–4.9";
    // The header: the first run's, with the others' findings, confounded sets and steps
    // added (each run's detection limits are in `searches`).
    let mut header: Option<AnalysisHeader> = None;
    for (q, _, r) in &runs {
        let h = AnalysisHeader::new(
            KIND,
            TABLE_ROBOT.into(),
            recordings.clone(),
            baseline,
            &r.d,
            effects::cause,
            "poses",
        );
        match &mut header {
            None => {
                let mut h = h;
                h.baseline.unit = format!("{} ({} rows)", q.unit(), q.name());
                for s in &mut h.search {
                    s.action = format!("{} rows: {}", q.name(), s.action);
                }
                header = Some(h);
            }
            Some(head) => {
                head.findings.extend(h.findings);
                head.confounded.extend(h.confounded);
                for mut s in h.search {
                    s.action = format!("{} rows: {}", q.name(), s.action);
                    head.search.push(s);
                }
            }
        }
    }
    let header = header.ok_or_else(|| AnalysisError::Data {
        origin: KIND.into(),
        reason: "no row observes a distance or an orientation".into(),
    })?;
    let mut answers: Vec<Answer> = runs
        .iter()
        .filter_map(|(q, text, r)| r.answer(*q, text))
        .collect();
    if artefacts.repeated_poses > 0 {
        for a in answers
            .iter_mut()
            .filter(|a| a.quantity == Quantity::YawErrorDeg)
        {
            a.answer.push_str(&format!(
                " The wrapped Y error scatters {:.2}° within a pose imaged repeatedly ({} poses, tables 5.8–5.10) and {:.2}° over all rows: image-to-image noise of the circle detector (θ comes from the spheres' depth difference, i.e. from their radii in pixels){}.",
                artefacts.within_pose_sd_deg.0,
                artefacts.repeated_poses,
                artefacts.yaw_error.sd,
                if artefacts.yaw_error.sd > 1.3 * artefacts.within_pose_sd_deg.0 {
                    ", plus pose-to-pose scatter that no camera effect predicts (the camera is placed on tape lines by hand)"
                } else {
                    ""
                }
            ));
        }
    }
    let nominal = capra_camera();
    let naive_formula_error_mm = rows
        .iter()
        .filter(|r| r.kind == RowKind::Distance)
        .filter_map(|r| {
            seed_reading(
                &nominal,
                new_camera(),
                &CameraEffects::default(),
                r.distance_mm / 1e3,
                0.0,
            )
            .map(|(d_mm, _, _)| (r.distance_mm, d_mm - r.distance_mm))
        })
        .collect();
    Ok(MarkerTableAnalysis {
        header,
        artefacts,
        answers,
        searches: runs.into_iter().map(|(q, _, r)| (q, r.d)).collect(),
        naive_formula_error_mm,
        rows,
    })
}

fn answer_text(
    q: Quantity,
    d: &discovery::Discovery,
    ex: &[Explanation],
    baseline: f64,
    model: f64,
    alternatives: &[Alternative],
) -> String {
    let unit = q.unit();
    let fmt = |e: &Explanation| {
        let p: Vec<String> = e
            .parameters
            .iter()
            .map(|(k, v, ci)| format!("{k} {v:+.3} [{:+.3}, {:+.3}]", ci[0], ci[1]))
            .collect();
        format!("{} ({})", e.effect, p.join(", "))
    };
    let found: Vec<String> = ex.iter().filter(|e| e.finding).map(fmt).collect();
    let mut s = if d.chosen.is_empty() {
        format!("The engine keeps no camera effect: the seed's model as it is predicts held-out {} to {baseline:.2} {unit} RMS and no candidate does better at the engine's bar.", q.name())
    } else {
        let mut s = format!(
            "Held-out {} RMS {baseline:.2} → {model:.2} {unit} ({:.0} % gain) with the engine's model",
            q.name(),
            (1.0 - model / baseline) * 100.0
        );
        if !found.is_empty() {
            s.push_str(&format!("; findings: {}", found.join(" + ")));
        }
        s.push('.');
        s
    };
    for k in &d.confounded {
        let members: Vec<String> = ex
            .iter()
            .filter(|e| k.effects.contains(&e.effect))
            .map(fmt)
            .collect();
        s.push_str(&format!(
            " Either {} explains it and these rows cannot tell which ({}); to separate them: {}.",
            members.join(" or "),
            k.reason,
            k.separate_by
        ));
    }
    // What the seed's own numbers suggest for a focal error: eq. 4.5 with the original
    // matrix's focal length on images undistorted to the new one.
    if let Some(e) = ex.iter().find(|e| e.effect == "focal_error") {
        let hyp = (CAPRA_NEW_K[0][0] / crate::sim::marker::CAPRA_K[0][0] - 1.0) * 100.0;
        if let Some((_, _, ci)) = e.parameters.first() {
            s.push_str(&format!(
                " A focal error of {hyp:+.2} % is what eq. 4.5 gives with the calibration's f = {:.2} px on images undistorted to the new matrix's {:.2} px; the interval {} it.",
                crate::sim::marker::CAPRA_K[0][0],
                CAPRA_NEW_K[0][0],
                if ci[0] <= hyp && hyp <= ci[1] { "contains" } else { "excludes" }
            ));
        }
    }
    // Alternatives that predict these rows nearly as well are not excluded by them.
    if !d.chosen.is_empty() {
        let close: Vec<String> = alternatives
            .iter()
            .filter(|a| !a.chosen && a.heldout_rms <= model * 1.05)
            .filter(|a| {
                !d.confounded
                    .iter()
                    .any(|k| a.effects.iter().all(|e| k.effects.contains(e)))
            })
            .map(|a| {
                format!(
                    "{} ({:.2} {unit}{})",
                    a.effects.join("+"),
                    a.heldout_rms,
                    if a.identifiable {
                        ""
                    } else {
                        ", with a parameter these rows do not determine"
                    }
                )
            })
            .collect();
        let first_close = alternatives
            .iter()
            .find(|a| !a.chosen && a.heldout_rms <= model * 1.05)
            .map(|a| a.effects[0].as_str());
        if !close.is_empty() {
            s.push_str(&format!(
                " Within 5 % of the kept model's held-out score, and so not excluded by these rows: {}; {}.",
                close.join(", "),
                first_close
                    .and_then(|other| {
                        let kept = &alternatives.iter().find(|a| a.chosen)?.effects[0];
                        effects::separation_hint(kept, other)
                            .map(|h| format!("to separate {kept} from {other}: {h}"))
                    })
                    .unwrap_or_else(|| "images with the marker away from the image centre would separate them".into())
            ));
        }
    }
    let rejected: Vec<String> = alternatives
        .iter()
        .filter(|a| !a.chosen)
        .map(|a| {
            format!(
                "{} {:.2}{}",
                a.effects.join("+"),
                a.heldout_rms,
                if a.identifiable {
                    ""
                } else {
                    " (not determined by these rows)"
                }
            )
        })
        .collect();
    s.push_str(&format!(
        " Single-effect alternatives, held-out {} RMS ({unit}): {}.",
        q.name(),
        rejected.join(", ")
    ));
    s
}

fn artefacts(rows: &[PublishedRow]) -> Artefacts {
    let orient: Vec<&PublishedRow> = rows
        .iter()
        .filter(|r| r.kind == RowKind::Orientation)
        .collect();
    let mut mismatches = Vec::new();
    for r in rows {
        let at = format!("{} row {}", r.table, r.row);
        match r.kind {
            RowKind::Orientation => {
                let (t, my, mz) = (
                    r.true_yaw_deg,
                    r.measured_rot_y_deg.unwrap_or(f64::NAN),
                    r.measured_rot_z_deg.unwrap_or(f64::NAN),
                );
                if let Some(e) = r
                    .published_error_y_deg
                    .filter(|e| (e - (t - my)).abs() > 0.011)
                {
                    mismatches.push(format!(
                        "{at}: error_y_deg {e} but true − measured is {:.2}",
                        t - my
                    ));
                }
                if let Some(e) = r.published_error_z_deg.filter(|e| (e + mz).abs() > 0.011) {
                    mismatches.push(format!(
                        "{at}: error_z_deg {e} but 0 − measured is {:.2}",
                        -mz
                    ));
                }
            }
            RowKind::Distance => {
                if let (Some(e), Some(m)) = (r.published_error_mm, r.measured_distance_mm) {
                    if (e - (m - r.distance_mm)).abs() > 0.011 {
                        mismatches.push(format!(
                            "{at}: error_mm {e} but measured − real is {:.2}",
                            m - r.distance_mm
                        ));
                    }
                }
            }
        }
    }
    let mut by_pose: BTreeMap<usize, Vec<(f64, f64)>> = BTreeMap::new();
    for r in &orient {
        if let (Some(y), Some(e)) = (r.yaw_error_deg, r.elevation_deg) {
            by_pose.entry(r.pose).or_default().push((y, e));
        }
    }
    let (mut ss, mut dof, mut repeated) = ((0.0, 0.0), 0usize, 0usize);
    for v in by_pose.values().filter(|v| v.len() >= 2) {
        let n = v.len() as f64;
        let (my, me) = (
            v.iter().map(|x| x.0).sum::<f64>() / n,
            v.iter().map(|x| x.1).sum::<f64>() / n,
        );
        ss.0 += v.iter().map(|x| (x.0 - my).powi(2)).sum::<f64>();
        ss.1 += v.iter().map(|x| (x.1 - me).powi(2)).sum::<f64>();
        dof += v.len() - 1;
        repeated += 1;
    }
    let within = if dof > 0 {
        ((ss.0 / dof as f64).sqrt(), (ss.1 / dof as f64).sqrt())
    } else {
        (f64::NAN, f64::NAN)
    };
    let yaw: Vec<f64> = orient.iter().filter_map(|r| r.yaw_error_deg).collect();
    let el: Vec<f64> = orient.iter().filter_map(|r| r.elevation_deg).collect();
    Artefacts {
        orientation_rows: orient.len(),
        y_unwrapped: orient
            .iter()
            .filter(|r| r.published_error_y_deg.unwrap_or(0.0).abs() > 180.0)
            .count(),
        z_flipped: orient
            .iter()
            .filter(|r| r.measured_rot_z_deg.unwrap_or(0.0).abs() > 90.0)
            .count(),
        inconsistent: orient.iter().filter(|r| !r.consistent).count(),
        published_error_mismatches: mismatches,
        published_y_rms_deg: rms_of(orient.iter().filter_map(|r| r.published_error_y_deg)),
        published_z_rms_deg: rms_of(orient.iter().filter_map(|r| r.published_error_z_deg)),
        yaw_error: summary(&yaw),
        elevation: summary(&el),
        within_pose_sd_deg: within,
        repeated_poses: repeated,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_elevation_of_a_level_vector_is_zero_on_either_side() {
        // A level vector pointing left: θ = 170°, ψ = atan2(0⁻, −1) = ±180°.
        assert!(elevation_from_seed_angles(170.0, 180.0).abs() < 1e-9);
        assert!(elevation_from_seed_angles(-150.0, -179.999).abs() < 1e-3);
        // 5° up (y = −tan 5°·ρ), turned 120°: ψ = atan2(y, x) with x = cos 120° < 0.
        let (th, el) = (120f64.to_radians(), 5f64.to_radians());
        let v = Vector3::new(th.cos() * el.cos(), -el.sin(), th.sin() * el.cos());
        let psi = v.y.atan2(v.x).to_degrees();
        assert!(psi.abs() > 170.0, "ψ {psi}");
        assert!((elevation_from_seed_angles(120.0, psi) - 5.0).abs() < 1e-9);
    }

    #[test]
    fn a_perfect_camera_reads_the_truth_up_to_the_naive_formula() {
        let nominal = capra_camera();
        for &(d, yaw) in &[(0.16, 0.0), (0.56, 30.0), (0.36, 150.0), (0.26, -120.0)] {
            let (d_mm, th, ps) =
                seed_reading(&nominal, new_camera(), &CameraEffects::default(), d, yaw).unwrap();
            // The naive formula alone: R·f/r with the anisotropic new matrix (fx 730.62, fy
            // 718.50) reads long, the off-axis spheres' wider outlines short (−2 % at 160 mm).
            assert!((d_mm / (d * 1e3) - 1.0).abs() < 0.025, "{d} {yaw}: {d_mm}");
            assert!(wrap_deg(th - yaw).abs() < 1.0, "{d} {yaw}: θ {th}");
            assert!(
                elevation_from_seed_angles(th, ps).abs() < 0.05,
                "{d} {yaw}: ψ {ps}"
            );
        }
    }

    #[test]
    fn a_pitched_camera_makes_the_seeds_z_grow_with_y_with_opposite_signs() {
        let nominal = capra_camera();
        let fx = CameraEffects {
            pitch_rad: 4f64.to_radians(),
            ..Default::default()
        };
        let z = |yaw: f64| {
            seed_reading(&nominal, new_camera(), &fx, 0.36, yaw)
                .unwrap()
                .2
        };
        let (zp, zm, z0) = (z(45.0), z(-45.0), z(0.0));
        assert!(zp * zm < 0.0 && z0.abs() < 0.5, "{zp} {zm} {z0}");
        assert!(z(60.0).abs() > zp.abs());
        // ≈ −pitch·tan θ in magnitude
        assert!((zp.abs() - 4.0).abs() < 0.6, "{zp}");
    }

    #[test]
    fn the_circle_fit_recovers_a_circle() {
        let pts: Vec<Vector2<f64>> = (0..12)
            .map(|k| {
                let t = k as f64 * 0.5;
                Vector2::new(100.0 + 7.0 * t.cos(), 50.0 + 7.0 * t.sin())
            })
            .collect();
        let c = fit_circle(&pts).unwrap();
        assert!((c.x_px - 100.0).abs() < 1e-9 && (c.y_px - 50.0).abs() < 1e-9);
        assert!((c.r_px - 7.0).abs() < 1e-9);
    }
}

#[cfg(test)]
mod engine_tests {
    //! The table analysis on synthetic tables with the published layout and poses: a hidden
    //! camera effect is named with an interval covering it, nothing is claimed where nothing
    //! is hidden, and the published tables themselves.
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;
    use rand_distr::{Distribution, Normal};
    use std::path::PathBuf;

    fn measured(name: &str) -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../datasets/measured")
            .join(name)
    }

    fn published() -> Vec<(PathBuf, Table)> {
        [
            "capra_sphere_distance.csv",
            "capra_camera_orientation.csv",
            "capra_sphere_orientation.csv",
            "capra_repeatability.csv",
            "capra_illumination.csv",
        ]
        .iter()
        .map(|n| (measured(n), Table::read(&measured(n)).unwrap()))
        .collect()
    }

    /// The published tables' poses re-measured by the seed model with `fx` and Gaussian noise
    /// (distance 2 mm, θ 3°, elevation 0.8° per image), written as the published CSV layout.
    fn synthetic(fx: &CameraEffects, seed: u64) -> Vec<(PathBuf, Table)> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let nominal = capra_camera();
        let mut out = Vec::new();
        for (path, t) in published() {
            let mut csv = String::new();
            match t.kind() {
                Some(TableKind::MarkerDistance) => {
                    csv.push_str("real_distance_mm,measured_distance_mm\n");
                    for d in t.f64s_required("real_distance_mm").unwrap() {
                        let (m, _, _) =
                            seed_reading(&nominal, new_camera(), fx, d / 1e3, 0.0).unwrap();
                        let n = Normal::new(0.0, 2.0).unwrap().sample(&mut rng);
                        csv.push_str(&format!("{d},{:.2}\n", m + n));
                    }
                }
                _ => {
                    csv.push_str(
                        "true_rot_y_deg,distance_mm,measured_rot_y_deg,measured_rot_z_deg\n",
                    );
                    let (yaw, dist) = (
                        t.f64s_required("true_rot_y_deg").unwrap(),
                        t.f64s_required("distance_mm").unwrap(),
                    );
                    for (y, d) in yaw.iter().zip(&dist) {
                        let (_, th, ps) =
                            seed_reading(&nominal, new_camera(), fx, d / 1e3, *y).unwrap();
                        // Noise on θ and on the elevation, then back to the seed's ψ.
                        let th = th + Normal::new(0.0, 3.0).unwrap().sample(&mut rng);
                        let el = elevation_from_seed_angles(th, ps)
                            + Normal::new(0.0, 0.8).unwrap().sample(&mut rng);
                        let (tr, er) = (th.to_radians(), el.to_radians());
                        let v = Vector3::new(tr.cos() * er.cos(), -er.sin(), tr.sin() * er.cos());
                        csv.push_str(&format!(
                            "{y},{d},{:.2},{:.2}\n",
                            v.z.atan2(v.x).to_degrees(),
                            v.y.atan2(v.x).to_degrees()
                        ));
                    }
                }
            }
            let origin = path.display().to_string();
            out.push((
                path,
                Table::from_csv_bytes(&origin, csv.as_bytes()).unwrap(),
            ));
        }
        out
    }

    /// (effect, parameter, truth) drawn from the RNG.
    fn draw(
        rng: &mut ChaCha8Rng,
        which: usize,
    ) -> (&'static str, &'static str, f64, CameraEffects) {
        let sign = if rng.gen_bool(0.5) { 1.0 } else { -1.0 };
        let mut fx = CameraEffects::default();
        match which % 3 {
            0 => {
                let v = sign * rng.gen_range(2.0..6.0);
                fx.pitch_rad = f64::to_radians(v);
                ("camera_tilt", "pitch_deg", v, fx)
            }
            1 => {
                let v = sign * rng.gen_range(3.0..6.0);
                fx.yaw_rad = f64::to_radians(v);
                ("camera_yaw_offset", "yaw_deg", v, fx)
            }
            _ => {
                let v = sign * rng.gen_range(2.5..5.0);
                fx.focal_scale_pct = v;
                ("focal_error", "scale_pct", v, fx)
            }
        }
    }

    #[test]
    fn a_hidden_effect_in_tables_of_the_published_layout_is_named_with_its_interval() {
        let mut rng = ChaCha8Rng::seed_from_u64(0x7AB1E5);
        for k in 0..6 {
            let (effect, key, truth, fx) = draw(&mut rng, k);
            let a = analyze(&synthetic(&fx, 100 + k as u64), &Criteria::default()).unwrap();
            // Named: a finding, or one member of a confounded set (table 5.1's five poses may
            // not tell a focal error from a radius bias); its fitted interval covers the truth.
            let ex = a
                .answers
                .iter()
                .flat_map(|q| &q.explanations)
                .find(|e| e.effect == effect)
                .unwrap_or_else(|| panic!("{effect} {truth:+.2} not named: {:?}", a.header.search));
            let (_, v, ci) = ex.parameters.iter().find(|p| p.0 == key).unwrap();
            assert!(
                ci[0] <= truth && truth <= ci[1],
                "{effect}: {truth:+.3} outside {v:+.3} [{:+.3}, {:+.3}]",
                ci[0],
                ci[1]
            );
            // Nothing else is claimed as a finding.
            let others: Vec<&str> = a
                .header
                .findings
                .iter()
                .map(|f| f.effect.as_str())
                .filter(|e| *e != effect)
                .collect();
            assert!(others.len() <= 1, "{effect}: also {others:?}");
            // The tables' confounded design: every pose on the optical axis, so a tilt and a
            // vertical principal-point shift move the marker alike; the answer says the
            // shift is not excluded and names the design that would separate them.
            if effect == "camera_tilt" {
                let el = a
                    .answers
                    .iter()
                    .find(|q| q.quantity == Quantity::ElevationDeg)
                    .unwrap();
                let pp = el
                    .alternatives
                    .iter()
                    .find(|x| x.effects == ["principal_point_offset"])
                    .unwrap();
                assert!(
                    pp.heldout_rms <= el.model_heldout_rms * 1.05
                        && el
                            .answer
                            .contains("not excluded by these rows: principal_point_offset")
                        && el.answer.contains("several heights in the image"),
                    "{}",
                    el.answer
                );
            }
        }
    }

    #[test]
    fn tables_with_nothing_hidden_give_no_finding() {
        let mut claims = 0;
        for seed in 0..8 {
            let a = analyze(
                &synthetic(&CameraEffects::default(), 900 + seed),
                &Criteria::default(),
            )
            .unwrap();
            claims += a.header.findings.len() + a.header.confounded.len();
            // The artefact removal leaves nothing near ±180° in a clean table.
            assert!(a.artefacts.elevation.mean.abs() < 1.0);
        }
        // Three runs per analysis at the engine's 5 % each: ≈ 1.2 expected in 8 analyses.
        assert!(claims <= 3, "{claims} claims in 8 clean analyses");
    }

    #[test]
    fn the_published_tables_their_artefacts_and_the_camera_tilt() {
        let a = analyze(&published(), &Criteria::default()).unwrap();
        let x = &a.artefacts;
        // Every row's θ and ψ describe one vector; after wrapping, no yaw error is beyond
        // ±90° and no elevation beyond ±30°, whereas the published columns reach ±360°/±180°.
        assert_eq!(x.inconsistent, 0);
        assert!(x.y_unwrapped > 0 && x.z_flipped > 0);
        assert!(a
            .rows
            .iter()
            .filter_map(|r| r.yaw_error_deg)
            .all(|e| e.abs() < 90.0));
        assert!(a
            .rows
            .iter()
            .filter_map(|r| r.elevation_deg)
            .all(|e| e.abs() < 30.0));
        assert!(x.published_z_rms_deg > 10.0 * x.elevation.sd);
        // The Z error's growth with |Y| is a rotation about the camera's x axis (a tilt, or
        // a vertical principal-point shift that moves an on-axis marker alike).
        let el = a
            .answers
            .iter()
            .find(|q| q.quantity == Quantity::ElevationDeg)
            .unwrap();
        assert!(el.gain_pct > 20.0, "{}", el.answer);
        assert!(
            el.explanations
                .iter()
                .any(|e| e.effect == "camera_tilt" || e.effect == "principal_point_offset"),
            "{}",
            el.answer
        );
        // Table 5.1's error at 560 mm is printed 15.58 where measured − real is 15.50; every
        // other published error column is true − measured (or measured − real).
        assert!(a.answers.iter().any(|q| q.quantity == Quantity::DistanceMm));
        assert_eq!(
            x.published_error_mismatches.len(),
            1,
            "{:?}",
            x.published_error_mismatches
        );
        assert!(x.published_error_mismatches[0].contains("capra_sphere_distance row 1"));
    }

    #[test]
    fn a_bad_cell_is_named_with_its_column_and_row() {
        let t = Table::from_csv_bytes(
            "x.csv",
            b"true_rot_y_deg,distance_mm,measured_rot_y_deg,measured_rot_z_deg\n10,360,9,1\n10,-5,9,1\n",
        )
        .unwrap();
        let e = read_rows(&t, Path::new("x.csv"), 0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("distance_mm") && e.contains("row 2"), "{e}");
        let t = Table::from_csv_bytes(
            "y.csv",
            b"true_rot_y_deg,distance_mm,measured_rot_y_deg,measured_rot_z_deg\n10,360,nan,1\n",
        )
        .unwrap();
        let e = read_rows(&t, Path::new("y.csv"), 0)
            .unwrap_err()
            .to_string();
        assert!(e.contains("measured_rot_y_deg"), "{e}");
    }
}
