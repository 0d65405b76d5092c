//! Odometry compensation (`odometry_runs` trials): extract → model → estimate → report.
//!
//! [`analyze`] extracts the runs, computes the DTU report's per-direction percentage
//! compensation, runs the discovery engine with the odometry catalogue (grouped by run),
//! states which effects the trial design cannot observe, and returns constants with their
//! intervals and the design they are valid for.

pub mod domain;
pub mod extract;
pub mod model;
pub mod table;

#[cfg(test)]
mod tests;

use fieldcal_ingest::recording::Recording;
use std::collections::BTreeMap;

use fieldcal_ingest::trial::{Direction, PathType};
use polars::prelude::*;
use serde::Serialize;

use crate::discovery::{self, fit_model, Criteria, Problem};
use crate::domain::NamedTable;
use crate::report::{AnalysisHeader, RecordingUsed};
use crate::sim::odometry::RunSpec;
use crate::stats::summary;
use crate::{AnalysisError, Result};
pub use domain::{OdometryDomain, KIND};
use extract::Run;
use model::OdometryProblem;

/// The DTU method (section 4.2): compensation % = −mean along-track error / commanded, per
/// direction and commanded length, over uncompensated straight runs.
#[derive(Debug, Clone, Serialize)]
pub struct PercentageFactor {
    pub direction: Direction,
    pub commanded_m: f64,
    pub runs: usize,
    pub mean_along_error_m: f64,
    pub compensation_pct: f64,
    pub ci95_pct: [f64; 2],
}

/// An effect this trial's design cannot observe.
#[derive(Debug, Clone, Serialize)]
pub struct Unobservable {
    pub effect: String,
    pub reason: String,
}

#[derive(Debug, Clone, Serialize)]
pub struct OdometryAnalysis {
    #[serde(flatten)]
    pub header: AnalysisHeader,
    pub unobservable: Vec<Unobservable>,
    pub percentage_method: Vec<PercentageFactor>,
    #[serde(skip)]
    pub runs: Vec<Run>,
}

fn design(runs: &[Run]) -> serde_json::Value {
    let mut lengths: Vec<f64> = runs
        .iter()
        .filter(|r| r.path == PathType::Straight)
        .map(|r| r.commanded_m)
        .collect();
    lengths.sort_by(f64::total_cmp);
    lengths.dedup();
    let count = |f: &dyn Fn(&Run) -> bool| runs.iter().filter(|r| f(r)).count();
    serde_json::json!({
        "runs": runs.len(),
        "straight_forward": count(&|r| r.path == PathType::Straight && r.direction == Direction::Forward),
        "straight_backward": count(&|r| r.path == PathType::Straight && r.direction == Direction::Backward),
        "squares_cw": count(&|r| r.path == PathType::SquareCw),
        "squares_ccw": count(&|r| r.path == PathType::SquareCcw),
        "straight_lengths_m": lengths,
    })
}

pub fn percentage_method(runs: &[Run]) -> Vec<PercentageFactor> {
    let mut groups: BTreeMap<(u8, i64), Vec<f64>> = BTreeMap::new();
    for r in runs
        .iter()
        .filter(|r| r.path == PathType::Straight && r.compensation_pct == 0.0)
    {
        groups
            .entry((r.direction as u8, (r.commanded_m * 1000.0).round() as i64))
            .or_default()
            .push(r.along_error_m);
    }
    groups
        .into_iter()
        .map(|((dir, mm), errs)| {
            let s = summary(&errs);
            let commanded = mm as f64 / 1000.0;
            let pct = |e: f64| -e / commanded * 100.0;
            PercentageFactor {
                direction: if dir == 0 {
                    Direction::Forward
                } else {
                    Direction::Backward
                },
                commanded_m: commanded,
                runs: s.n,
                mean_along_error_m: s.mean,
                compensation_pct: pct(s.mean),
                ci95_pct: [pct(s.ci95[1]), pct(s.ci95[0])],
            }
        })
        .collect()
}

/// Analyse `odometry_runs` recordings together.
/// Extra runs that would show more: each proposal is simulated with the fitted model (the
/// effects the engine kept, at their fitted values), appended to the recording's runs, and
/// the engine's detection limits are computed on the combined design.
pub fn design_advice(
    problem: &OdometryProblem,
    d: &discovery::Discovery,
    criteria: &Criteria,
) -> Vec<crate::report::Advice> {
    if !crate::report::wants_advice(&d.limits) {
        return Vec::new();
    }
    let proposals: [(&str, Vec<RunSpec>); 2] = [
        (
            "2 UMBmark squares each way (4 m sides)",
            vec![
                RunSpec::square(PathType::SquareCw, 4.0, 2),
                RunSpec::square(PathType::SquareCcw, 4.0, 2),
            ],
        ),
        (
            "straight runs of 3, 7 and 15 m, forward and backward",
            [3.0, 7.0, 15.0]
                .iter()
                .flat_map(|&l| {
                    [
                        RunSpec::straight(Direction::Forward, l, 1),
                        RunSpec::straight(Direction::Backward, l, 1),
                    ]
                })
                .collect(),
        ),
    ];
    let fitted = crate::sim::effects::effect_strings(problem.candidates(), &d.chosen, &d.params);
    let mut advice: Vec<crate::report::Advice> = Vec::new();
    for (k, (add, runs)) in proposals.into_iter().enumerate() {
        let Ok(extra) = simulate_runs(runs, &fitted, 0xAD_71CE + k as u64) else {
            continue;
        };
        let mut all = problem.runs.clone();
        let trial = all.iter().map(|r| r.trial).max().map_or(0, |t| t + 1);
        all.extend(extra.into_iter().map(|mut r| {
            r.trial = trial;
            r
        }));
        let combined = OdometryProblem::new(all);
        let with = discovery::limits(&combined, &d.chosen, &d.params, criteria);
        crate::report::merge_advice(
            &mut advice,
            crate::report::advice_from(&d.limits, &with, add),
        );
    }
    advice
}

/// Simulate `runs` with `effects` and extract them, as a recording of them would be.
fn simulate_runs(runs: Vec<RunSpec>, effects: &[String], seed: u64) -> Result<Vec<Run>> {
    let kind = fieldcal_ingest::trial::TrialKind::new(KIND).map_err(|e| AnalysisError::Data {
        origin: KIND.into(),
        reason: e.to_string(),
    })?;
    let mut sc = crate::sim::Scenario::new(kind, seed);
    sc.odometry.runs = runs;
    sc.effects = effects.to_vec();
    let rec = crate::sim::simulate_to_temp(&crate::domain::Registry::builtin(), &sc)?;
    extract::load(&rec.0, 0).map(|r| r.2)
}

/// The engine's search on odometry recordings, nothing else (power studies).
pub fn discover_only(paths: &[Recording], criteria: &Criteria) -> Result<discovery::Discovery> {
    let mut runs = Vec::new();
    for (i, p) in paths.iter().enumerate() {
        runs.append(&mut extract::load(p, i as u32)?.2);
    }
    Ok(discovery::discover(&OdometryProblem::new(runs), criteria))
}

pub fn analyze(paths: &[Recording], criteria: &Criteria) -> Result<OdometryAnalysis> {
    let mut runs = Vec::new();
    let mut recordings = Vec::new();
    let mut robot = String::new();
    for (i, p) in paths.iter().enumerate() {
        let (r, trial_id, mut rs, skipped, messages) = extract::load(p, i as u32)?;
        robot = r;
        recordings.push(RecordingUsed {
            path: p.path.display().to_string(),
            trial_id,
            segments: rs.len(),
            messages,
            scans: 0,
            skipped,
        });
        runs.append(&mut rs);
    }
    let problem = OdometryProblem::new(runs);
    let d = discovery::discover(&problem, criteria);
    // Effects this design cannot observe: alone, a parameter has no finite standard error.
    let cands = problem.candidates();
    let unobservable: Vec<Unobservable> = (0..cands.len())
        .filter_map(|c| {
            let fit = fit_model(&problem, &[c], None);
            let bad: Vec<&str> = cands[c]
                .params
                .iter()
                .zip(&fit.se)
                .filter(|(p, s)| {
                    !(s.is_finite()
                        && **s > 0.0
                        && p.bounds.is_none_or(|(lo, hi)| **s < 0.1 * (hi - lo)))
                })
                .map(|(p, _)| p.key.as_str())
                .collect();
            (!bad.is_empty()).then(|| Unobservable {
                effect: cands[c].name.clone(),
                reason: crate::sim::effects::spec(&cands[c].name)
                    .and_then(|s| s.unobservable)
                    .map_or_else(
                        || format!("{} not identifiable with these runs", bad.join(", ")),
                        str::to_string,
                    ),
            })
        })
        .collect();
    let mut header = AnalysisHeader::new(
        KIND,
        robot,
        recordings,
        "odometry as reported: true motion = wheel distance along the gyro-integrated heading",
        &d,
        crate::sim::effects::cause,
        "runs",
    );
    header.baseline.unit = "m (end position; heading × 1 m; rest gyro × 60 s)".into();
    header.design_advice = design_advice(&problem, &d, criteria);
    let validity = design(&problem.runs);
    let mut constants = BTreeMap::new();
    for f in &header.findings {
        for (k, v) in &f.parameters {
            constants.insert(
                format!("{}.{}.{k}", crate::sim::effects::ODOMETRY, f.effect),
                serde_json::json!({ "value": v, "ci95": f.ci95[k], "valid_for": validity }),
            );
        }
    }
    header.constants = constants;
    Ok(OdometryAnalysis {
        header,
        unobservable,
        percentage_method: percentage_method(&problem.runs),
        runs: problem.runs,
    })
}

/// The runs table, one row per run.
pub fn named_tables(a: &OdometryAnalysis) -> Result<Vec<NamedTable>> {
    let err = |e: &dyn std::fmt::Display| AnalysisError::Table {
        path: "odometry_runs".into(),
        reason: e.to_string(),
    };
    let r = &a.runs;
    let col = |f: &dyn Fn(&Run) -> f64| r.iter().map(f).collect::<Vec<f64>>();
    let df = df!(
        "trial" => r.iter().map(|x| x.trial).collect::<Vec<_>>(), "segment" => r.iter().map(|x| x.segment).collect::<Vec<_>>(),
        "direction" => r.iter().map(|x| format!("{:?}", x.direction).to_lowercase()).collect::<Vec<_>>(),
        "path" => r.iter().map(|x| format!("{:?}", x.path).to_lowercase()).collect::<Vec<_>>(),
        "commanded_m" => col(&|x| x.commanded_m), "compensation_pct" => col(&|x| x.compensation_pct), "odometric_m" => col(&|x| x.odometric_m),
        "start_x_m" => col(&|x| x.true_start.x_m), "start_y_m" => col(&|x| x.true_start.y_m), "start_yaw_deg" => col(&|x| x.true_start.yaw_rad.to_degrees()),
        "end_x_m" => col(&|x| x.true_end.x_m), "end_y_m" => col(&|x| x.true_end.y_m), "end_yaw_deg" => col(&|x| x.true_end.yaw_rad.to_degrees()),
        "along_error_m" => col(&|x| x.along_error_m), "lateral_error_m" => col(&|x| x.lateral_error_m),
        "true_heading_change_deg" => col(&|x| x.true_heading_change_deg), "gyro_heading_change_deg" => col(&|x| x.gyro_heading_change_deg),
        "odometry_heading_change_deg" => col(&|x| x.odometry_heading_change_deg), "moving_s" => col(&|x| x.moving_s),
        "mean_speed_mps" => col(&|x| x.mean_speed_mps), "rest_gyro_deg_per_s" => col(&|x| x.rest_gyro_deg_per_s)
    )
    .map_err(|e| err(&e))?;
    Ok(vec![NamedTable {
        name: "odometry_runs".into(),
        df,
    }])
}
