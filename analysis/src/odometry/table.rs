//! The published straight-run table (DTU chapter 4) through the odometry model.
//!
//! Each row (a direction, a commanded length, the compensation the script added, the mean
//! x offset of n runs) becomes one synthetic straight run whose odometric length is what
//! the script commanded, `commanded × (1 + compensation/100)`, integrated by the same forward
//! model as recordings ([`super::model::integrate`]). The offset is along x: forward runs
//! fall short with a negative offset; backward runs drive towards −x, so a positive offset
//! is a shortfall too (along-track error = −offset).
//!
//! Six rows leave little room: every model is fitted by weighted least squares with the row
//! uncertainty stated in the table (or the assumption written next to it), parameter
//! intervals use Student t with the residual degrees of freedom and are widened by
//! √(χ²/dof) when the model misfits, and each 24 m and 30 m row is also predicted from a fit
//! that did not see it.

use fieldcal_ingest::trial::{Direction, PathType};
use nalgebra::{DMatrix, DVector};
use serde::Serialize;

use super::extract::{OdoStep, Pose2, Run};
use super::model::{self, integrate};
use crate::discovery::{self, fit_model, Candidate, Criteria, ParamSpec, Problem, ProblemData};
use crate::measured::Table;
use crate::report::{AnalysisHeader, RecordingUsed};
use crate::stats::t95;
use crate::{AnalysisError, Result};

/// The analysis kind of the published straight-run table.
pub const KIND: &str = "odometry_straight_table";

/// One row of the published table, as the analysis reads it.
#[derive(Debug, Clone, Serialize)]
pub struct TableRow {
    pub direction: Direction,
    pub commanded_m: f64,
    pub compensation_pct: f64,
    pub n_runs: usize,
    /// Mean along-track error (negative: fell short).
    pub along_error_m: f64,
    /// Standard error of that mean used in the fits, and where it comes from.
    pub mean_sd_m: f64,
    pub sd_source: String,
    /// Over-report of the odometry this row implies on its own (odometric / true − 1).
    pub implied_scale_pct: f64,
    pub note: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct ParamOut {
    pub key: String,
    pub value: f64,
    pub ci95: [f64; 2],
}

#[derive(Debug, Clone, Serialize)]
pub struct Prediction {
    pub direction: Direction,
    pub commanded_m: f64,
    pub compensation_pct: f64,
    pub predicted_along_error_m: f64,
    /// 95 % interval for the mean of the row's runs (parameter uncertainty and run spread).
    pub pi95_m: [f64; 2],
    pub measured_along_error_m: f64,
    /// (measured − predicted) / combined standard error.
    pub z: f64,
    /// The row was left out of the fit that predicts it.
    pub held_out: bool,
}

#[derive(Debug, Clone, Serialize)]
pub struct ModelFit {
    pub effects: Vec<String>,
    pub params: Vec<ParamOut>,
    pub chi2: f64,
    pub dof: usize,
    /// Measured − fitted along-track error per row (table order), and in row standard errors.
    pub residuals_m: Vec<f64>,
    pub standardized: Vec<f64>,
    /// χ²/dof ≤ 2 and every |standardized residual| ≤ 3.
    pub fits_all_rows: bool,
    /// Each long row predicted from a fit without it.
    pub heldout: Vec<Prediction>,
}

#[derive(Debug, Clone, Serialize)]
pub struct StraightTableAnalysis {
    #[serde(flatten)]
    pub header: AnalysisHeader,
    pub rows: Vec<TableRow>,
    /// The report's own method: percentages from the uncompensated 7 m rows, and what they
    /// predict for every compensated row.
    pub percentage_model: PercentageModel,
    pub models: Vec<ModelFit>,
    pub extended_model: Option<ModelFit>,
    pub unobservable: Vec<super::Unobservable>,
    pub assumptions: Vec<String>,
    pub verdict: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct PercentageModel {
    /// The report's formula, −error / commanded.
    pub report_forward_pct: f64,
    pub report_backward_pct: f64,
    /// The exact compensation for the same rows, commanded / true − 1, with its interval.
    pub exact: Vec<ParamOut>,
    pub predictions: Vec<Prediction>,
}

/// The table rows as a [`Problem`]: one observation (signed true along-track end) per row.
pub struct TableProblem {
    pub runs: Vec<Run>,
    y: Vec<f64>,
    w: Vec<f64>,
    g: Vec<u32>,
    cands: Vec<Candidate>,
}

const STEPS: usize = 200;
/// Speed assumed for the synthetic runs (the report gives none); only the time-based gyro
/// terms would depend on it, and they are not fitted here.
const ASSUMED_SPEED_MPS: f64 = 0.5;

fn synthetic_run(i: usize, r: &TableRow) -> Run {
    let odo = r.commanded_m * (1.0 + r.compensation_pct / 100.0);
    let ds = odo / STEPS as f64;
    let sign = if r.direction == Direction::Forward {
        1.0
    } else {
        -1.0
    };
    let start = Pose2 {
        x_m: 0.0,
        y_m: 0.0,
        yaw_rad: 0.0,
    };
    let along = sign * (r.commanded_m + r.along_error_m);
    Run {
        trial: 0,
        segment: i as u32,
        direction: r.direction,
        path: PathType::Straight,
        commanded_m: r.commanded_m,
        compensation_pct: r.compensation_pct,
        true_start: start,
        true_end: Pose2 {
            x_m: along,
            ..start
        },
        odometric_m: odo,
        true_along_m: along,
        true_lateral_m: f64::NAN,
        along_error_m: r.along_error_m,
        lateral_error_m: f64::NAN,
        true_heading_change_deg: f64::NAN,
        gyro_heading_change_deg: 0.0,
        odometry_heading_change_deg: 0.0,
        moving_s: odo / ASSUMED_SPEED_MPS,
        mean_speed_mps: ASSUMED_SPEED_MPS,
        rest_gyro_deg_per_s: f64::NAN,
        rest_samples: 0,
        steps: vec![
            OdoStep {
                ds_m: ds,
                gyro_rad_per_s: 0.0,
                dt_s: ds / ASSUMED_SPEED_MPS
            };
            STEPS
        ],
    }
}

impl TableProblem {
    pub fn new(rows: &[TableRow]) -> Self {
        // Straight runs with no turns, no rest and no speed: the catalogue terms the table can
        // speak to. heading_drift starts off zero: along-track shortfall is even in the
        // curvature, so its gradient vanishes at zero.
        let cands = model::candidates()
            .into_iter()
            .filter(|c| {
                matches!(
                    c.name.as_str(),
                    "distance_scale"
                        | "direction_asymmetry"
                        | "start_stop_offset"
                        | "heading_drift"
                )
            })
            .map(|mut c| {
                if c.name == "heading_drift" {
                    c.params[0] = ParamSpec {
                        key: c.params[0].key.clone(),
                        initial: 0.5,
                        scale: 0.5,
                        bounds: Some((0.0, 5.0)),
                    };
                }
                c
            })
            .collect();
        let runs: Vec<Run> = rows
            .iter()
            .enumerate()
            .map(|(i, r)| synthetic_run(i, r))
            .collect();
        TableProblem {
            y: runs.iter().map(|r| r.true_along_m).collect(),
            w: rows.iter().map(|r| 1.0 / r.mean_sd_m.powi(2)).collect(),
            g: (0..rows.len() as u32).collect(),
            runs,
            cands,
        }
    }
    fn index(&self, name: &str) -> usize {
        self.cands
            .iter()
            .position(|c| c.name == name)
            .expect("table candidate")
    }
}

impl Problem for TableProblem {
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
        let fx = model::effects_from(&self.cands, effects, params);
        for (o, r) in out.iter_mut().zip(&self.runs) {
            *o = integrate(r, &fx).0;
        }
    }
    fn nests(&self, general: usize, special: usize) -> bool {
        crate::sim::effects::nests(&self.cands[general].name, &self.cands[special].name)
    }
}

/// Weighted least squares on `train` rows with classical (not cluster-robust: one observation
/// per group) covariance, widened by √(χ²/dof) when above 1.
struct Wls {
    params: Vec<f64>,
    cov: DMatrix<f64>,
    chi2: f64,
    dof: usize,
    t: f64,
}

/// d prediction / d parameter for every row, by central differences (step 1e-4 of each
/// parameter's typical scale).
fn prediction_jacobian(p: &TableProblem, effects: &[usize], params: &[f64]) -> DMatrix<f64> {
    let specs: Vec<&ParamSpec> = effects
        .iter()
        .flat_map(|&e| p.cands[e].params.iter())
        .collect();
    let n = p.y.len();
    let mut j = DMatrix::zeros(n, params.len());
    let (mut a, mut b) = (vec![0.0; n], vec![0.0; n]);
    for c in 0..params.len() {
        let h = 1e-4 * specs[c].scale;
        let (mut up, mut dn) = (params.to_vec(), params.to_vec());
        up[c] += h;
        dn[c] -= h;
        p.predict(effects, &up, &mut a);
        p.predict(effects, &dn, &mut b);
        for i in 0..n {
            j[(i, c)] = (a[i] - b[i]) / (2.0 * h);
        }
    }
    j
}

fn wls(p: &TableProblem, effects: &[usize], train: &[bool]) -> Wls {
    let fit = fit_model(p, effects, Some(train));
    let k = fit.params.len();
    let rows: Vec<usize> = (0..p.y.len()).filter(|&i| train[i]).collect();
    let mut base = vec![0.0; p.y.len()];
    p.predict(effects, &fit.params, &mut base);
    let chi2: f64 = rows
        .iter()
        .map(|&i| p.w[i] * (p.y[i] - base[i]).powi(2))
        .sum();
    let dof = rows.len().saturating_sub(k);
    let jp = prediction_jacobian(p, effects, &fit.params);
    let j = DMatrix::from_fn(rows.len(), k, |ri, c| {
        p.w[rows[ri]].sqrt() * jp[(rows[ri], c)]
    });
    let inflate = if dof > 0 {
        (chi2 / dof as f64).max(1.0)
    } else {
        1.0
    };
    let cov = (j.transpose() * &j)
        .try_inverse()
        .map(|m| m * inflate)
        .unwrap_or_else(|| DMatrix::from_element(k, k, f64::NAN));
    // dof 0 (exactly determined): the row uncertainties alone, with the normal quantile.
    let t = if dof > 0 { t95(dof as f64) } else { 1.96 };
    Wls {
        params: fit.params,
        cov,
        chi2,
        dof,
        t,
    }
}

fn param_outs(p: &TableProblem, effects: &[usize], w: &Wls) -> Vec<ParamOut> {
    let keys = effects
        .iter()
        .flat_map(|&e| p.cands[e].params.iter().map(|s| s.key.clone()));
    keys.enumerate()
        .map(|(i, key)| {
            let h = w.t * w.cov[(i, i)].sqrt();
            ParamOut {
                key,
                value: w.params[i],
                ci95: [w.params[i] - h, w.params[i] + h],
            }
        })
        .collect()
}

/// Predict row `i` (its along-track error) from fit `w`, with a 95 % interval for the mean of
/// that row's runs.
fn predict_row(
    p: &TableProblem,
    rows: &[TableRow],
    effects: &[usize],
    w: &Wls,
    i: usize,
    held_out: bool,
) -> Prediction {
    let sign = if rows[i].direction == Direction::Forward {
        1.0
    } else {
        -1.0
    };
    let mut out = vec![0.0; p.y.len()];
    p.predict(effects, &w.params, &mut out);
    let e = sign * out[i] - rows[i].commanded_m;
    let jp = prediction_jacobian(p, effects, &w.params);
    let g = DVector::from_fn(w.params.len(), |c, _| sign * jp[(i, c)]);
    let var_param = if g.is_empty() {
        0.0
    } else {
        (g.transpose() * &w.cov * &g)[(0, 0)]
    };
    let se = (var_param + rows[i].mean_sd_m.powi(2)).sqrt();
    let h = w.t * se;
    Prediction {
        direction: rows[i].direction,
        commanded_m: rows[i].commanded_m,
        compensation_pct: rows[i].compensation_pct,
        predicted_along_error_m: e,
        pi95_m: [e - h, e + h],
        measured_along_error_m: rows[i].along_error_m,
        z: (rows[i].along_error_m - e) / se,
        held_out,
    }
}

/// Read the table into rows, stating every assumption about uncertainties it leaves open.
pub fn read_rows(t: &Table, assumptions: &mut Vec<String>) -> Result<Vec<TableRow>> {
    let dirs = t.strs("direction")?;
    let commanded = t.f64s_required("commanded_m")?;
    let comp = t.f64s("compensation_pct")?;
    let n = t.f64s("n_runs")?;
    let offset = t.f64s_required("mean_offset_x_cm")?;
    let spread = t.f64s("spread_cm")?;
    let notes = if t.has("note") {
        t.strs("note")?
    } else {
        vec![String::new(); dirs.len()]
    };
    // The reference spread: the uncompensated runs of the same direction (the report says the
    // compensated ones kept "the same spread").
    let mut rows = Vec::new();
    for i in 0..dirs.len() {
        let direction = match dirs[i].trim() {
            "forward" => Direction::Forward,
            "backward" => Direction::Backward,
            other => {
                return Err(AnalysisError::Data {
                    origin: t.origin.clone(),
                    reason: format!(
                        "column `direction`, data row {}: `{other}` (forward or backward)",
                        i + 1
                    ),
                })
            }
        };
        let sign = if direction == Direction::Forward {
            1.0
        } else {
            -1.0
        };
        let ref_spread = (0..dirs.len())
            .find(|&k| dirs[k].trim() == dirs[i].trim() && spread[k].is_some())
            .and_then(|k| spread[k].map(|s| (s, commanded[k])));
        let (runs, sd_run_m, source) = match (n[i], spread[i], ref_spread) {
            (Some(n), Some(s), _) => (n as usize, s / 100.0, format!("spread ±{s} cm over {n} runs, taken as the run standard deviation (conservative: a ±range is wider than one sd)")),
            (n, None, Some((s, len))) => {
                let n = n.map(|n| n as usize).unwrap_or(10);
                let sd = s / 100.0 * commanded[i] / len;
                (n, sd, format!("no spread given: the {} {len} m spread ±{s} cm, scaled with length to {:.1} cm per run, over {n} runs{}", dirs[i].trim(), sd * 100.0, if t.f64s("n_runs")?[i].is_none() { " (run count not given, 10 assumed as before)" } else { "" }))
            }
            _ => return Err(AnalysisError::Data { origin: t.origin.clone(), reason: format!("data row {}: no spread_cm in this or any row of the same direction", i + 1) }),
        };
        let mut mean_sd = sd_run_m / (runs.max(1) as f64).sqrt();
        let mut source = source;
        let along = sign * offset[i] / 100.0;
        if offset[i] == 0.0 && notes[i].contains("almost zero") {
            // "almost zero" is a rounded statement, not a measurement of 0.0: allow ±1 cm.
            mean_sd = (mean_sd.powi(2) + 0.005f64.powi(2)).sqrt();
            source.push_str("; reported as \"almost zero\", so ±1 cm (95 %) of rounding added");
        }
        let comp = comp[i].unwrap_or(0.0);
        let odo = commanded[i] * (1.0 + comp / 100.0);
        rows.push(TableRow {
            direction,
            commanded_m: commanded[i],
            compensation_pct: comp,
            n_runs: runs,
            along_error_m: along,
            mean_sd_m: mean_sd,
            sd_source: source,
            implied_scale_pct: (odo / (commanded[i] + along) - 1.0) * 100.0,
            note: notes[i].clone(),
        });
    }
    assumptions.push("the offset is along x, the commanded direction; backward runs drive towards −x, so the along-track error is −offset for them".into());
    assumptions.push("odometric length driven = commanded_m × (1 + compensation_pct/100), as the report's script computes it".into());
    Ok(rows)
}

/// Analyse the published straight-run table.
pub fn analyze(t: &Table) -> Result<StraightTableAnalysis> {
    let mut assumptions = Vec::new();
    let rows = read_rows(t, &mut assumptions)?;
    let p = TableProblem::new(&rows);
    let n = rows.len();
    let all = vec![true; n];
    let ix = |s: &str| p.index(s);
    let long: Vec<usize> = (0..n).filter(|&i| rows[i].commanded_m > 7.5).collect();

    // The report's method.
    let uncomp: Vec<bool> = rows.iter().map(|r| r.compensation_pct == 0.0).collect();
    let pct_of = |d: Direction| {
        rows.iter()
            .find(|r| r.direction == d && r.compensation_pct == 0.0)
            .map(|r| -r.along_error_m / r.commanded_m * 100.0)
            .unwrap_or(f64::NAN)
    };
    let asym = [ix("direction_asymmetry")];
    let w_pct = wls(&p, &asym, &uncomp);
    let percentage_model = PercentageModel {
        report_forward_pct: pct_of(Direction::Forward),
        report_backward_pct: pct_of(Direction::Backward),
        exact: param_outs(&p, &asym, &w_pct),
        predictions: (0..n)
            .filter(|&i| !uncomp[i])
            .map(|i| predict_row(&p, &rows, &asym, &w_pct, i, true))
            .collect(),
    };

    // Candidate models on all rows.
    let sets: Vec<Vec<&str>> = vec![
        vec!["distance_scale"],
        vec!["direction_asymmetry"],
        vec!["start_stop_offset"],
        vec!["distance_scale", "start_stop_offset"],
        vec!["direction_asymmetry", "start_stop_offset"],
        vec!["direction_asymmetry", "heading_drift"],
        vec!["direction_asymmetry", "start_stop_offset", "heading_drift"],
    ];
    let models: Vec<ModelFit> = sets
        .iter()
        .map(|names| {
            let eff: Vec<usize> = names.iter().map(|s| ix(s)).collect();
            let w = wls(&p, &eff, &all);
            let mut fitted = vec![0.0; n];
            p.predict(&eff, &w.params, &mut fitted);
            let residuals_m: Vec<f64> = (0..n).map(|i| if rows[i].direction == Direction::Forward { 1.0 } else { -1.0 } * (p.y[i] - fitted[i])).collect();
            let standardized: Vec<f64> = (0..n).map(|i| residuals_m[i] / rows[i].mean_sd_m).collect();
            let heldout = long
                .iter()
                .map(|&i| {
                    let train: Vec<bool> = (0..n).map(|k| k != i).collect();
                    let wi = wls(&p, &eff, &train);
                    predict_row(&p, &rows, &eff, &wi, i, true)
                })
                .collect();
            ModelFit {
                effects: names.iter().map(|s| s.to_string()).collect(),
                params: param_outs(&p, &eff, &w),
                chi2: w.chi2,
                dof: w.dof,
                fits_all_rows: w.dof > 0 && w.chi2 / w.dof as f64 <= 2.0 && standardized.iter().all(|z| z.abs() <= 3.0),
                residuals_m,
                standardized,
                heldout,
            }
        })
        .collect();
    // The extended model: the best fit per degree of freedom among those with any left.
    let extended_model = models
        .iter()
        .filter(|m| m.dof > 0)
        .min_by(|a, b| (a.chi2 / a.dof as f64).total_cmp(&(b.chi2 / b.dof as f64)))
        .cloned();

    // The engine's own verdict, leave-one-row-out.
    let criteria = Criteria {
        folds: n,
        ..Criteria::default()
    };
    let d = discovery::discover(&p, &criteria);
    let recordings = vec![RecordingUsed {
        path: t.origin.clone(),
        trial_id: "dtu_odometry_straight (published table)".into(),
        segments: n,
        messages: Default::default(),
        scans: 0,
        skipped: vec![],
    }];
    let mut header = AnalysisHeader::new(
        KIND,
        crate::domain::TABLE_ROBOT.into(),
        recordings,
        "odometry as reported (no effect): true distance = odometric distance",
        &d,
        crate::sim::effects::cause,
        "table rows",
    );
    header.baseline.unit = "m (along-track end position of the tabulated runs)".into();
    // The model that fits every row is served, as a hypothesis, for what the engine does not
    // report as a finding (its effects confounded on these rows, or rejected): with the
    // reason, so no constant bypasses the verdict silently.
    if let Some(m) = extended_model.as_ref().filter(|m| m.fits_all_rows) {
        let found: Vec<&str> = d.findings.iter().map(|f| f.effect.as_str()).collect();
        let why = if d.confounded.is_empty() {
            "the engine does not find it on these rows".to_string()
        } else {
            d.confounded
                .iter()
                .map(|c| {
                    format!(
                        "{} confounded on these rows ({})",
                        c.effects.join(" / "),
                        c.reason
                    )
                })
                .collect::<Vec<_>>()
                .join("; ")
        };
        let owners = m.effects.iter().flat_map(|e| {
            let k = crate::sim::effects::spec(e).map_or(0, |s| s.params.len());
            std::iter::repeat_n(e.as_str(), k)
        });
        for (p, effect) in m.params.iter().zip(owners) {
            let key = &p.key;
            if found.contains(&effect) {
                continue;
            }
            header.constants.insert(
                format!("{}.{effect}.{key}", crate::sim::effects::ODOMETRY),
                serde_json::json!({
                    "value": p.value, "ci95": p.ci95,
                    "valid_for": { "kind": KIND, "model": m.effects, "rows": n },
                    "status": crate::domain::HYPOTHESIS,
                    "evidence": format!("the model {} fits every row (χ² {:.1} for {} dof); {why}", m.effects.join(" + "), m.chi2, m.dof),
                }),
            );
        }
    }

    let unobservable = vec![
        super::Unobservable { effect: "gyro_scale".into(), reason: "straight runs only: a gyro scale error needs turns".into() },
        super::Unobservable { effect: "gyro_bias".into(), reason: "no rest periods, no speed and no heading in the table; on straight runs at one speed it acts as heading_drift".into() },
    ];
    assumptions.push("heading_drift enters only through the along-track shortfall (no lateral offsets are tabulated), so only its magnitude is fitted, not its side".into());

    let fits: Vec<&ModelFit> = models.iter().filter(|m| m.fits_all_rows).collect();
    let worst_long = |m: &ModelFit| {
        long.iter()
            .map(|&i| m.residuals_m[i])
            .fold(0.0f64, |a, r| if r.abs() > a.abs() { r } else { a })
    };
    let implied: Vec<String> = rows
        .iter()
        .map(|r| {
            format!(
                "{:?} {} m: {:.2} %",
                r.direction, r.commanded_m, r.implied_scale_pct
            )
            .to_lowercase()
        })
        .collect();
    let pm_long: Vec<String> = percentage_model
        .predictions
        .iter()
        .filter(|q| q.commanded_m > 7.5)
        .map(|q| {
            format!(
                "{} m: predicted {:+.1} cm [{:+.1}, {:+.1}], measured {:+.1} cm (z {:.1})",
                q.commanded_m,
                q.predicted_along_error_m * 100.0,
                q.pi95_m[0] * 100.0,
                q.pi95_m[1] * 100.0,
                q.measured_along_error_m * 100.0,
                q.z
            )
        })
        .collect();
    let verdict = if fits.is_empty() {
        let ext = extended_model
            .as_ref()
            .map(|m| {
                format!(
                    "; the closest, {} (χ²/dof {:.1}), still leaves {:+.1} cm on a long row",
                    m.effects.join(" + "),
                    m.chi2 / m.dof as f64,
                    worst_long(m) * 100.0
                )
            })
            .unwrap_or_default();
        format!(
            "The percentage model fails: {}. No catalogue model fits every row{ext}. Each row alone implies an odometry over-report of {}: the long runs need about 1 % more than the 7 m runs, a scale that changed between the sessions (floor, tyre pressure, load) rather than any length-dependent term in the catalogue. Re-measure the scale on the day and surface of use, with runs of several lengths in one session.",
            pm_long.join("; "),
            implied.join(", ")
        )
    } else {
        let best = extended_model
            .as_ref()
            .filter(|m| m.fits_all_rows)
            .or(fits.first().copied())
            .expect("a fitting model");
        let params: Vec<String> = best
            .params
            .iter()
            .map(|q| {
                format!(
                    "{} {:.3} [{:.3}, {:.3}]",
                    q.key, q.value, q.ci95[0], q.ci95[1]
                )
            })
            .collect();
        let held: Vec<String> = best
            .heldout
            .iter()
            .map(|q| {
                format!(
                    "{} m {:+.1} cm [{:+.1}, {:+.1}] (measured {:+.1})",
                    q.commanded_m,
                    q.predicted_along_error_m * 100.0,
                    q.pi95_m[0] * 100.0,
                    q.pi95_m[1] * 100.0,
                    q.measured_along_error_m * 100.0
                )
            })
            .collect();
        let kept: Vec<&str> = d.findings.iter().map(|f| f.effect.as_str()).collect();
        let missing: Vec<&String> = best
            .effects
            .iter()
            .filter(|e| {
                !(kept.contains(&e.as_str())
                    || e.as_str() == "distance_scale" && kept.contains(&"direction_asymmetry"))
            })
            .collect();
        let engine = if missing.is_empty() {
            "The discovery engine keeps the same effects.".to_string()
        } else {
            let why: Vec<String> = d
                .steps
                .iter()
                .filter(|s| s.action.starts_with("reject"))
                .map(|s| s.action.clone())
                .collect();
            let confounded: Vec<String> = d
                .confounded
                .iter()
                .map(|c| format!("{}: {}", c.effects.join(" / "), c.reason))
                .collect();
            let reasons = if confounded.is_empty() {
                format!("it rejects them ({})", why.join("; "))
            } else {
                format!(
                    "it cannot tell them apart on these rows ({})",
                    confounded.join("; ")
                )
            };
            format!(
                "The discovery engine does not report {} as findings: {reasons}. Only the long rows, two runs each, carry the offset, so it is a hypothesis, not a constant; runs of 3, 7 and 15 m in both directions in one session would settle it.",
                missing.iter().map(|s| s.as_str()).collect::<Vec<_>>().join(", "),
            )
        };
        format!(
            "The percentage model fails: {}. What explains it: {} fits every row (χ² {:.1} for {} dof): {}. Fitted without it, it predicts {}. The 7 m compensation absorbed a per-run offset into the percentage, which a longer run no longer pays back. {engine}",
            pm_long.join("; "),
            best.effects.join(" + "),
            best.chi2,
            best.dof,
            params.join(", "),
            held.join("; ")
        )
    };
    Ok(StraightTableAnalysis {
        header,
        rows,
        percentage_model,
        models,
        extended_model,
        unobservable,
        assumptions,
        verdict,
    })
}
