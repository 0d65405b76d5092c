//! Initial pose → final offset (DTU chapter 5, tables 5.1–5.3).
//!
//! The robot stands at the start, estimates its pose (laser, vision, or the mean of both),
//! plans the straight drive to the goal from that estimate and drives it blind on odometry.
//! If the estimate's heading is off by `e = θ̂ − θ_true`, the robot's true drive direction
//! is off by `−e`, and after the `L ≈ 9 m` drive the lateral offset is `≈ −L·e` (15.7 cm per
//! degree). Exactly, with start `p0`, goal `g`, estimate `p̂` and measured offset `o`:
//!
//! `e = atan2(g − p̂) − atan2(g + o − p0)`
//!
//! so every run of every table yields the heading error of the estimate it drove on. The
//! naive model (what the report's "mean of both" assumed would work by luck) is unbiased
//! estimators; the catalogue here is one heading bias per estimator. The engine
//! ([`crate::discovery`]) decides which biases the offsets support, grouped by run; table
//! 5.3's direct laser − vision heading difference is an independent check of the biases'
//! difference; and the fused estimator is predicted, against the plain mean.
//!
//! A common heading error of the drive itself (odometry heading drift) adds to every
//! table alike and cannot be told from the biases' mean with these tables: the biases are
//! relative to the drive. Their difference is not affected.

pub mod sim;
#[cfg(test)]
mod tests;

pub mod domain;

use serde::Serialize;

use crate::discovery::{self, Candidate, Criteria, Problem, ProblemData};
use crate::measured::{Table, TableKind};
use crate::report::{AnalysisHeader, RecordingUsed};
use crate::sim::effects;
use crate::stats::{summary, t95, Summary};
use crate::{AnalysisError, Result};
pub use domain::{InitialPoseDomain, KIND};

/// The validation geometry (`setups.toml`, `[dtu_field_robot]`).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Geometry {
    pub start_m: [f64; 2],
    pub goal_m: [f64; 2],
}

impl Default for Geometry {
    fn default() -> Self {
        Geometry {
            start_m: [0.9, 0.9],
            goal_m: [9.9, 0.9],
        }
    }
}

impl Geometry {
    pub fn drive_m(&self) -> f64 {
        (self.goal_m[0] - self.start_m[0]).hypot(self.goal_m[1] - self.start_m[1])
    }
    /// Lateral offset per degree of heading error at the goal.
    pub fn offset_per_deg_m(&self) -> f64 {
        self.drive_m() * 1f64.to_radians()
    }
}

/// A pose estimate (world frame).
#[derive(Debug, Clone, Copy, Serialize)]
pub struct PoseEstimate {
    pub x_m: f64,
    pub y_m: f64,
    pub theta_deg: f64,
}

/// Which estimate the robot drove on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Drove {
    Laser,
    Vision,
    Mean,
}

/// One drive of one table.
#[derive(Debug, Clone, Serialize)]
pub struct Drive {
    pub table: String,
    pub run: u32,
    pub drove_on: Drove,
    pub laser: Option<PoseEstimate>,
    pub vision: Option<PoseEstimate>,
    pub final_offset_x_m: f64,
    pub final_offset_y_m: f64,
}

impl Drive {
    /// The estimate the robot planned from.
    pub fn used(&self) -> PoseEstimate {
        match (self.drove_on, self.laser, self.vision) {
            (Drove::Laser, Some(l), _) => l,
            (Drove::Vision, _, Some(v)) => v,
            (Drove::Mean, Some(l), Some(v)) => PoseEstimate {
                x_m: (l.x_m + v.x_m) / 2.0,
                y_m: (l.y_m + v.y_m) / 2.0,
                theta_deg: (l.theta_deg + v.theta_deg) / 2.0,
            },
            _ => unreachable!("drives are built with the estimates they drove on"),
        }
    }
}

/// Heading error (deg) of the estimate `est` that produced final offset (`ox`, `oy`).
pub fn implied_heading_error_deg(geo: &Geometry, est: &PoseEstimate, ox: f64, oy: f64) -> f64 {
    let beta = (geo.goal_m[1] - est.y_m).atan2(geo.goal_m[0] - est.x_m);
    let phi = (geo.goal_m[1] + oy - geo.start_m[1]).atan2(geo.goal_m[0] + ox - geo.start_m[0]);
    (beta - phi).to_degrees()
}

/// Final lateral offset when planning from `est` with heading error `e_deg`.
pub fn offset_y_for(geo: &Geometry, est: &PoseEstimate, e_deg: f64) -> f64 {
    let (dx, dy) = (geo.goal_m[0] - est.x_m, geo.goal_m[1] - est.y_m);
    let beta = dy.atan2(dx);
    let l = dx.hypot(dy);
    geo.start_m[1] + l * (beta - e_deg.to_radians()).sin() - geo.goal_m[1]
}

/// Read a DTU initial-pose table. A single-estimator table says which estimator in its file
/// name (`…laser…` or `…vision…`).
pub fn read_drives(t: &Table, path: &std::path::Path) -> Result<Vec<Drive>> {
    let runs = t.f64s_required("run")?;
    let ox = t.f64s_required("final_offset_x_cm")?;
    let oy = t.f64s_required("final_offset_y_cm")?;
    let est = |p: &str| -> Result<Vec<PoseEstimate>> {
        let (x, y, th) = (
            t.f64s_required(&format!("{p}x_m"))?,
            t.f64s_required(&format!("{p}y_m"))?,
            t.f64s_required(&format!("{p}theta_deg"))?,
        );
        Ok((0..x.len())
            .map(|i| PoseEstimate {
                x_m: x[i],
                y_m: y[i],
                theta_deg: th[i],
            })
            .collect())
    };
    let stem = path
        .file_stem()
        .map(|s| s.to_string_lossy().to_lowercase())
        .unwrap_or_default();
    let (drove_on, laser, vision) = match t.kind() {
        Some(TableKind::InitialPoseCombined) => (Drove::Mean, Some(est("laser_")?), Some(est("vision_")?)),
        Some(TableKind::InitialPoseSingle) if stem.contains("laser") && !stem.contains("vision") => (Drove::Laser, Some(est("est_")?), None),
        Some(TableKind::InitialPoseSingle) if stem.contains("vision") && !stem.contains("laser") => (Drove::Vision, None, Some(est("est_")?)),
        Some(TableKind::InitialPoseSingle) => {
            return Err(AnalysisError::Data { origin: t.origin.clone(), reason: "a single-estimator initial-pose table must say its estimator in the file name (…laser….csv or …vision….csv)".into() })
        }
        _ => return Err(AnalysisError::Data { origin: t.origin.clone(), reason: "not an initial-pose table (needs final_offset_x_cm, final_offset_y_cm and est_* or laser_*/vision_* columns)".into() }),
    };
    let table = match drove_on {
        Drove::Laser => "laser",
        Drove::Vision => "vision",
        Drove::Mean => "mean",
    };
    Ok((0..runs.len())
        .map(|i| Drive {
            table: table.into(),
            run: runs[i] as u32,
            drove_on,
            laser: laser.as_ref().map(|v| v[i]),
            vision: vision.as_ref().map(|v| v[i]),
            final_offset_x_m: ox[i] / 100.0,
            final_offset_y_m: oy[i] / 100.0,
        })
        .collect())
}

/// The drives as a [`Problem`]: one observation (final lateral offset) per drive, one group
/// per drive. The candidates are what drives can tell apart: the laser − vision heading
/// difference `heading_bias_difference{laser_minus_vision_deg}` (laser drives see +d/2,
/// vision drives −d/2, drives on the mean none) and `common_heading_bias{bias_deg}` (every
/// drive: the estimators' mean bias plus any heading error of the drive itself). Each
/// estimator's bias is `common ± difference/2`. (Per-estimator candidates would each, alone,
/// shift the mean-table drives by half their bias and fail greedy selection although the
/// pair fits.)
pub struct PoseProblem {
    pub drives: Vec<Drive>,
    pub geo: Geometry,
    y: Vec<f64>,
    w: Vec<f64>,
    g: Vec<u32>,
    cands: Vec<Candidate>,
}

impl PoseProblem {
    pub fn new(drives: Vec<Drive>, geo: Geometry) -> Self {
        let cands = effects::of_domain(effects::INITIAL_POSE)
            .iter()
            .map(|s| s.candidate(0.0))
            .collect();
        PoseProblem {
            y: drives.iter().map(|d| d.final_offset_y_m).collect(),
            w: vec![1.0; drives.len()],
            g: (0..drives.len() as u32).collect(),
            drives,
            geo,
            cands,
        }
    }
}

impl Problem for PoseProblem {
    fn data(&self) -> ProblemData<'_> {
        ProblemData {
            observed: &self.y,
            weights: &self.w,
            groups: &self.g,
            n_groups: self.drives.len(),
            candidates: &self.cands,
        }
    }
    fn predict(&self, effects: &[usize], params: &[f64], out: &mut [f64]) {
        let (bl, bv) = effects::terms_of(&self.cands, effects, params)
            .0
            .initial_pose
            .per_estimator_deg();
        for (o, d) in out.iter_mut().zip(&self.drives) {
            let b = match d.drove_on {
                Drove::Laser => bl,
                Drove::Vision => bv,
                Drove::Mean => (bl + bv) / 2.0,
            };
            *o = offset_y_for(&self.geo, &d.used(), b);
        }
    }
    /// One 9 m drive per group, all alike in scale.
    fn paired_statistic(&self) -> discovery::PairedStatistic {
        discovery::PairedStatistic::Difference
    }
    fn separation_hint(&self, a: usize, b: usize) -> String {
        effects::separation_hint(&self.cands[a].name, &self.cands[b].name)
            .unwrap_or("drives on each estimator alone and on their mean")
            .to_string()
    }
}

/// One estimator's heading error, from the drives on it alone.
#[derive(Debug, Clone, Serialize)]
pub struct EstimatorError {
    pub estimator: String,
    /// Heading error θ̂ − θ_true (deg) implied by each drive's offset.
    pub heading_error_deg: Summary,
    /// Mean lateral offset and the naive model's test: t of the offsets against "unbiased".
    pub mean_offset_y_m: f64,
    pub naive_t: f64,
}

#[derive(Debug, Clone, Serialize)]
pub struct ParamCi {
    pub value: f64,
    pub ci95: [f64; 2],
}

#[derive(Debug, Clone, Serialize)]
pub struct DifferenceCheck {
    /// b_laser − b_vision from the single-estimator drives (deg).
    pub from_offsets_deg: f64,
    pub from_offsets_ci95_deg: [f64; 2],
    /// Mean of laser θ − vision θ measured at the same start (table 5.3), independent of any
    /// drive.
    pub direct_deg: Summary,
    pub z: f64,
    pub consistent: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct FusionPrediction {
    /// Weight of the laser in the inverse-variance fusion of the bias-corrected estimators.
    pub laser_weight: f64,
    /// Predicted RMS lateral offset (m) of drives planned on each estimator.
    pub predicted_rms_m: std::collections::BTreeMap<String, f64>,
    /// The same, counterfactually replayed on the mean-table drives: the heading each drive
    /// would have had with the fused estimate (true heading from the drive's own offset).
    pub replayed_rms_m: std::collections::BTreeMap<String, f64>,
    pub note: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct InitialPoseAnalysis {
    #[serde(flatten)]
    pub header: AnalysisHeader,
    pub geometry: Geometry,
    pub offset_per_deg_m: f64,
    pub estimators: Vec<EstimatorError>,
    /// Each estimator's heading bias (θ̂ − θ_true, relative to the drive) from the drives on it
    /// alone, with its t interval.
    pub estimator_biases_deg: std::collections::BTreeMap<String, ParamCi>,
    pub mean_table: Option<EstimatorError>,
    pub difference_check: Option<DifferenceCheck>,
    /// Held-out (leave-one-drive-out) RMS of the final lateral offset: unbiased estimators
    /// vs the found biases, and the gain.
    /// (The bias model is one bias per estimator, fitted on the training drives.)
    pub heldout_rms_m: std::collections::BTreeMap<String, f64>,
    pub gain_pct: f64,
    pub fusion: Option<FusionPrediction>,
    pub x_offsets: String,
    pub drives: Vec<Drive>,
    pub verdict: String,
}

fn rms(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x * x, n + 1));
    (s / n.max(1) as f64).sqrt()
}

/// Analyse the drives of any of the three tables together.
pub fn analyze(
    drives: Vec<Drive>,
    origins: Vec<String>,
    geo: Geometry,
    criteria: &Criteria,
) -> Result<InitialPoseAnalysis> {
    if drives.is_empty() {
        return Err(AnalysisError::Data {
            origin: origins.join(", "),
            reason: "no drives".into(),
        });
    }
    let errors: Vec<f64> = drives
        .iter()
        .map(|d| implied_heading_error_deg(&geo, &d.used(), d.final_offset_x_m, d.final_offset_y_m))
        .collect();
    let per_table = |which: Drove, name: &str| -> Option<EstimatorError> {
        let idx: Vec<usize> = (0..drives.len())
            .filter(|&i| drives[i].drove_on == which)
            .collect();
        (idx.len() >= 2).then(|| {
            let oy: Vec<f64> = idx.iter().map(|&i| drives[i].final_offset_y_m).collect();
            let s = summary(&oy);
            EstimatorError {
                estimator: name.into(),
                heading_error_deg: summary(&idx.iter().map(|&i| errors[i]).collect::<Vec<_>>()),
                mean_offset_y_m: s.mean,
                naive_t: s.mean / (s.sd / (s.n as f64).sqrt()),
            }
        })
    };
    let estimators: Vec<EstimatorError> = [(Drove::Laser, "laser"), (Drove::Vision, "vision")]
        .iter()
        .filter_map(|(w, n)| per_table(*w, n))
        .collect();
    let mean_table = per_table(Drove::Mean, "mean of laser and vision");
    let find = |n: &str| estimators.iter().find(|e| e.estimator == n);

    // The independent check: the heading difference at the same start, no drive involved.
    let both: Vec<&Drive> = drives
        .iter()
        .filter(|d| d.laser.is_some() && d.vision.is_some())
        .collect();
    let difference_check = match (find("laser"), find("vision"), both.len() >= 2) {
        (Some(l), Some(v), true) => {
            let direct = summary(
                &both
                    .iter()
                    .map(|d| d.laser.unwrap().theta_deg - d.vision.unwrap().theta_deg)
                    .collect::<Vec<_>>(),
            );
            let (hl, hv) = (&l.heading_error_deg, &v.heading_error_deg);
            let diff = hl.mean - hv.mean;
            let se_diff = (hl.sd.powi(2) / hl.n as f64 + hv.sd.powi(2) / hv.n as f64).sqrt();
            let se_direct = direct.sd / (direct.n as f64).sqrt();
            let dof = (hl.n + hv.n - 2) as f64;
            let z = (diff - direct.mean) / (se_diff.powi(2) + se_direct.powi(2)).sqrt();
            Some(DifferenceCheck {
                from_offsets_deg: diff,
                from_offsets_ci95_deg: [diff - t95(dof) * se_diff, diff + t95(dof) * se_diff],
                direct_deg: direct,
                z,
                consistent: z.abs() < 2.0,
            })
        }
        _ => None,
    };

    // The engine: which biases do the offsets support?
    let problem = PoseProblem::new(drives, geo);
    let d = discovery::discover(&problem, criteria);
    let k = geo.offset_per_deg_m();
    let context = [("offset_per_deg_m", k), ("drive_m", geo.drive_m())];
    let cause = |effect: &str, p: &[(String, f64)]| effects::cause_with(effect, p, &context);
    let recordings = origins
        .iter()
        .map(|o| RecordingUsed {
            path: o.clone(),
            trial_id: "dtu_initial_pose (published table)".into(),
            segments: 0,
            messages: Default::default(),
            scans: 0,
            skipped: vec![],
        })
        .collect();
    let mut header = AnalysisHeader::new(
        KIND,
        crate::domain::TABLE_ROBOT.into(),
        recordings,
        "unbiased pose estimators: the drive ends on the goal line up to noise",
        &d,
        cause,
        "drives",
    );
    header.baseline.unit = "m (lateral offset from the goal)".into();
    // Each estimator's bias: the mean heading error of the drives on it alone (t interval);
    // relative to the drive, since a drive heading error adds to both alike.
    let estimator_biases: std::collections::BTreeMap<String, ParamCi> = estimators
        .iter()
        .map(|e| {
            (
                e.estimator.clone(),
                ParamCi {
                    value: e.heading_error_deg.mean,
                    ci95: e.heading_error_deg.ci95,
                },
            )
        })
        .collect();
    // Served as constants when two independent sources agree: the offsets (engine finding, or
    // the laser − vision difference they imply matching the direct measurement).
    let supported = !d.findings.is_empty()
        || difference_check.as_ref().is_some_and(|c| {
            c.consistent && (c.direct_deg.ci95[0] > 0.0 || c.direct_deg.ci95[1] < 0.0)
        });
    // Each estimator's bias is common ± difference/2: a finding only when the engine found
    // both parts; otherwise a hypothesis, with what is missing.
    let found: Vec<&str> = d.findings.iter().map(|f| f.effect.as_str()).collect();
    let both = found.contains(&"common_heading_bias") && found.contains(&"heading_bias_difference");
    let evidence = if both {
        "the engine found the common part and the laser − vision difference".to_string()
    } else {
        let missing: Vec<String> = ["heading_bias_difference", "common_heading_bias"]
            .iter()
            .filter(|e| !found.contains(e))
            .map(|e| {
                d.limits
                    .iter()
                    .find(|l| l.effect == *e)
                    .map_or_else(|| format!("{e} not found"), crate::report::limit_sentence)
            })
            .collect();
        format!(
            "relative to the drive heading; not a finding: {}{}",
            missing.join("; "),
            difference_check.as_ref().map_or(String::new(), |c| format!(
                "; the laser − vision difference {} the direct measurement of table 5.3",
                if c.consistent {
                    "agrees with"
                } else {
                    "disagrees with"
                }
            ))
        )
    };
    if supported {
        for (n, b) in &estimator_biases {
            header.constants.insert(
                format!("initial_pose.{n}.heading_bias_deg"),
                serde_json::json!({ "value": b.value, "ci95": b.ci95, "valid_for": { "drive_m": geo.drive_m(), "start_m": geo.start_m, "goal_m": geo.goal_m, "relative_to": "the robot's drive heading", "from": "drives on that estimator alone; the laser − vision difference checked against table 5.3" }, "status": if both { crate::domain::FINDING } else { crate::domain::HYPOTHESIS }, "evidence": evidence }),
            );
        }
    }
    let (bl, bv) = (
        estimator_biases.get("laser").map_or(0.0, |b| b.value),
        estimator_biases.get("vision").map_or(0.0, |b| b.value),
    );

    // Leave-one-drive-out: unbiased vs the chosen biases.
    // The bias model: both candidates (= one bias per estimator), whatever the engine kept.
    let chosen: Vec<usize> = (0..problem.candidates().len()).collect();
    let lodo = |effects: &[usize]| -> f64 {
        let n = problem.drives.len();
        rms((0..n).map(|i| {
            let train: Vec<bool> = (0..n).map(|k| k != i).collect();
            let mut pred = vec![0.0; n];
            if effects.is_empty() {
                problem.predict(&[], &[], &mut pred);
            } else {
                let fit = discovery::fit_model(&problem, effects, Some(&train));
                problem.predict(effects, &fit.params, &mut pred);
            }
            problem.drives[i].final_offset_y_m - pred[i]
        }))
    };
    let (naive, biased) = (lodo(&[]), lodo(&chosen));
    let heldout_rms_m = [
        ("unbiased".to_string(), naive),
        ("biases".to_string(), biased),
    ]
    .into_iter()
    .collect();
    let gain_pct = (1.0 - biased / naive) * 100.0;

    // Fusion of the bias-corrected estimators, against the report's plain mean.
    let fusion = match (find("laser"), find("vision")) {
        (Some(l), Some(v)) => {
            let (sl, sv) = (l.heading_error_deg.sd, v.heading_error_deg.sd);
            let wl = sv.powi(2) / (sl.powi(2) + sv.powi(2));
            let mut predicted = std::collections::BTreeMap::new();
            predicted.insert(
                "laser".into(),
                k * (l.heading_error_deg.mean.powi(2) + sl.powi(2)).sqrt(),
            );
            predicted.insert(
                "vision".into(),
                k * (v.heading_error_deg.mean.powi(2) + sv.powi(2)).sqrt(),
            );
            let bm = (l.heading_error_deg.mean + v.heading_error_deg.mean) / 2.0;
            predicted.insert(
                "plain_mean".into(),
                k * (bm.powi(2) + (sl.powi(2) + sv.powi(2)) / 4.0).sqrt(),
            );
            predicted.insert(
                "bias_corrected_mean".into(),
                k * ((sl.powi(2) + sv.powi(2)) / 4.0).sqrt(),
            );
            predicted.insert(
                "fused".into(),
                k * (sl.powi(2) * sv.powi(2) / (sl.powi(2) + sv.powi(2))).sqrt(),
            );
            // Replay on the mean-table drives: true heading from each drive's own offset.
            let mut replayed = std::collections::BTreeMap::new();
            let mean_drives: Vec<(usize, &Drive)> = problem
                .drives
                .iter()
                .enumerate()
                .filter(|(_, d)| d.drove_on == Drove::Mean)
                .collect();
            if !mean_drives.is_empty() {
                let replay = |theta: &dyn Fn(&PoseEstimate, &PoseEstimate) -> f64| {
                    rms(mean_drives.iter().map(|(i, d)| {
                        let used = d.used();
                        let truth = used.theta_deg - errors[*i];
                        let (lz, vz) = (d.laser.unwrap(), d.vision.unwrap());
                        offset_y_for(&geo, &used, theta(&lz, &vz) - truth)
                    }))
                };
                replayed.insert(
                    "plain_mean (as driven)".into(),
                    rms(mean_drives.iter().map(|(_, d)| d.final_offset_y_m)),
                );
                replayed.insert(
                    "bias_corrected_mean".into(),
                    replay(&|l, v| ((l.theta_deg - bl) + (v.theta_deg - bv)) / 2.0),
                );
                replayed.insert(
                    "fused".into(),
                    replay(&|l, v| wl * (l.theta_deg - bl) + (1.0 - wl) * (v.theta_deg - bv)),
                );
                let half = (bl - bv) / 2.0;
                replayed.insert(
                    "fused_difference_only".into(),
                    replay(&|l, v| wl * (l.theta_deg - half) + (1.0 - wl) * (v.theta_deg + half)),
                );
                replayed.insert("laser_corrected".into(), replay(&|l, _| l.theta_deg - bl));
                replayed.insert("vision_corrected".into(), replay(&|_, v| v.theta_deg - bv));
            }
            Some(FusionPrediction {
                laser_weight: wl,
                predicted_rms_m: predicted,
                replayed_rms_m: replayed,
                note: format!("σ_laser {sl:.2}°, σ_vision {sv:.2}° from the single-estimator drives (they include the drive's own lateral noise); predicted RMS assumes independent estimator errors; the replay uses the biases from the single-estimator drives (laser {bl:+.2}°, vision {bv:+.2}°)"),
            })
        }
        _ => None,
    };

    let all_x: Vec<f64> = problem.drives.iter().map(|d| d.final_offset_x_m).collect();
    let sx = summary(&all_x);
    let x_offsets = format!("x (along the drive) offsets: mean {:+.1} cm, sd {:.1} cm over {} drives, independent of the estimate's x error (e.g. an estimate 15 cm short in x does not end 15 cm long): along-track is the odometry's, not the pose estimate's", sx.mean * 100.0, sx.sd * 100.0, sx.n);
    let mut verdict = String::new();
    for e in estimators.iter().chain(mean_table.iter()) {
        verdict.push_str(&format!(
            "{}: mean lateral offset {:+.1} cm (t {:.1} against unbiased), heading error {:+.2}° [{:+.2}, {:+.2}]. ",
            e.estimator,
            e.mean_offset_y_m * 100.0,
            e.naive_t,
            e.heading_error_deg.mean,
            e.heading_error_deg.ci95[0],
            e.heading_error_deg.ci95[1]
        ));
    }
    if let Some(c) = &difference_check {
        verdict.push_str(&format!(
            "Independent check: the offsets imply laser − vision = {:+.2}° [{:+.2}, {:+.2}]; table 5.3 measures it directly as {:+.2}° [{:+.2}, {:+.2}] ({}). ",
            c.from_offsets_deg,
            c.from_offsets_ci95_deg[0],
            c.from_offsets_ci95_deg[1],
            c.direct_deg.mean,
            c.direct_deg.ci95[0],
            c.direct_deg.ci95[1],
            if c.consistent { "consistent" } else { "NOT consistent" }
        ));
    }
    let engine = if d.findings.is_empty() {
        let why: Vec<String> = d
            .steps
            .iter()
            .filter(|s| s.action.starts_with("reject"))
            .map(|s| s.action.clone())
            .collect();
        format!(
            "The discovery engine, from the offsets alone, keeps no effect at its bar ({})",
            why.join("; ")
        )
    } else {
        format!(
            "The discovery engine keeps {}",
            d.findings
                .iter()
                .map(|f| format!(
                    "{} {:+.2}°",
                    f.effect,
                    f.parameters.first().map_or(f64::NAN, |p| p.1)
                ))
                .collect::<Vec<_>>()
                .join(" + ")
        )
    };
    verdict.push_str(&format!(
        "{engine}; {}. ",
        match (supported, both) {
            (true, true) => "the per-estimator biases are served as constants from those findings (the naive unbiased-estimator simulation is rejected)",
            (true, false) => "the laser − vision difference is served as a finding; the per-estimator biases are served as hypotheses (status `hypothesis`: their common part is not a finding)",
            _ => "the biases are not served as constants",
        }
    ));
    verdict.push_str(&format!("Held-out lateral RMS (leave one drive out): unbiased {:.1} cm, one bias per estimator {:.1} cm ({gain_pct:.0} % gain).", naive * 100.0, biased * 100.0));
    if let Some(f) = &fusion {
        verdict.push_str(&format!(
            " Predicted: plain mean {:.1} cm RMS, inverse-variance fusion of the corrected estimators {:.1} cm (laser weight {:.2}).",
            f.predicted_rms_m["plain_mean"] * 100.0,
            f.predicted_rms_m["fused"] * 100.0,
            f.laser_weight
        ));
        if let (Some(asis), Some(fused), Some(diff)) = (
            f.replayed_rms_m.get("plain_mean (as driven)"),
            f.replayed_rms_m.get("fused"),
            f.replayed_rms_m.get("fused_difference_only"),
        ) {
            verdict.push_str(&format!(
                " Replayed on the table 5.3 drives: as driven {:.1} cm, corrected fusion {:.1} cm, fusion correcting only the laser − vision difference {:.1} cm{}",
                asis * 100.0,
                fused * 100.0,
                diff * 100.0,
                if fused > asis { ": the common part of the biases did not recur in that session (it is inseparable from the drive's own heading error), only their difference did, so serve the difference and re-check the common part per session." } else { "." }
            ));
        }
    }
    Ok(InitialPoseAnalysis {
        header,
        geometry: geo,
        offset_per_deg_m: k,
        estimators,
        estimator_biases_deg: estimator_biases,
        mean_table,
        difference_check,
        heldout_rms_m,
        gain_pct,
        fusion,
        x_offsets,
        drives: problem.drives,
        verdict,
    })
}
