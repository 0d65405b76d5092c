//! Laser calibration (`laser_box` trials): extract → model → estimate → report.
//!
//! [`analyze`] reads recordings, builds the beam table, runs the discovery engine with the
//! laser catalogue, compares no / fixed / flexible / physical-model compensation on held-out
//! poses, explains the averaging result, and measures RANSAC wall-fit errors before and
//! after each compensation.

pub mod domain;
pub mod estimate;
pub mod extract;
pub mod model;
pub mod report;

#[cfg(test)]
mod tests;

use fieldcal_ingest::recording::Recording;
use std::collections::BTreeMap;

use serde::Serialize;

use crate::discovery::{self, Criteria};
pub use crate::report::{AnalysisHeader, Baseline, FindingOut, RecordingUsed};
use crate::Result;
pub use domain::{LaserDomain, KIND};
use estimate::{Averaging, BeamOffset, WallFit};
use extract::{BeamTable, LaserTrial};
use model::LaserProblem;

/// Knobs of a laser analysis.
#[derive(Debug, Clone)]
pub struct LaserOptions {
    /// Discovery runs on every n-th beam (the final comparisons use all beams).
    pub beam_stride: u32,
    pub criteria: Criteria,
    /// Poses with at least this many scans enter the averaging study.
    pub averaging_min_scans: usize,
    pub ransac: bool,
}

impl Default for LaserOptions {
    fn default() -> Self {
        LaserOptions {
            beam_stride: 2,
            criteria: Criteria::default(),
            averaging_min_scans: 20,
            ransac: true,
        }
    }
}

/// Held-out RMS of the range residual under each compensation.
#[derive(Debug, Clone, Serialize)]
pub struct CompensationComparison {
    pub validation: String,
    pub heldout_rms_m: BTreeMap<String, f64>,
    /// Paired z of flexible against fixed over poses (positive: flexible better).
    pub flexible_vs_fixed_z: f64,
}

/// RANSAC wall-fit errors per compensation (held-out compensations).
#[derive(Debug, Clone, Serialize)]
pub struct RansacSummary {
    pub compensation: String,
    pub fits: usize,
    pub mean_abs_angle_error_deg: f64,
    pub rms_angle_error_deg: f64,
    pub mean_offset_error_m: f64,
}

/// The DTU figures, measured on this data.
#[derive(Debug, Clone, Serialize)]
pub struct Signatures {
    /// Mean per-beam offset for θ in [−90°, 0°) and (0°, 90°].
    pub right_half_offset_m: f64,
    pub left_half_offset_m: f64,
    pub offset_near_0deg_m: f64,
    /// Offset at 30–60° incidence minus near 0°: how much the walls bend.
    pub bend_m: f64,
    pub averaging_gain_pct: f64,
}

/// A cause proposed by the source document, tested against what the engine found.
#[derive(Debug, Clone, Serialize)]
pub struct Hypothesis {
    pub claim: String,
    pub effect: String,
    /// Held-out RMS of the baseline plus that effect alone, and of the discovered model.
    pub heldout_rms_m: f64,
    pub discovered_heldout_rms_m: f64,
    pub verdict: String,
}

/// Everything a laser analysis concludes (serialised by the binary).
#[derive(Debug, Clone, Serialize)]
pub struct LaserAnalysis {
    #[serde(flatten)]
    pub header: AnalysisHeader,
    pub compensation: CompensationComparison,
    pub averaging: Vec<Averaging>,
    pub ransac: Vec<RansacSummary>,
    pub signatures: Signatures,
    pub hypotheses: Vec<Hypothesis>,
}

/// Tables behind an analysis, named by [`report::named_tables`].
pub struct LaserTables {
    pub beams: BeamTable,
    pub beam_offsets: Vec<BeamOffset>,
    pub averaging: Vec<Averaging>,
    pub wall_fits: Vec<WallFit>,
    pub group_labels: Vec<(u32, String, String)>,
}

/// The engine's search on `laser_box` recordings, nothing else (power studies).
pub fn discover_only(paths: &[Recording], opts: &LaserOptions) -> Result<discovery::Discovery> {
    let trials: Vec<LaserTrial> = paths.iter().map(extract::load).collect::<Result<_>>()?;
    let table = extract::beam_table(&trials);
    let problem = LaserProblem::new(&trials, &table, opts.beam_stride);
    Ok(discovery::discover(&problem, &opts.criteria))
}

/// Analyse `laser_box` recordings together.
pub fn analyze(paths: &[Recording], opts: &LaserOptions) -> Result<(LaserAnalysis, LaserTables)> {
    let trials: Vec<LaserTrial> = paths.iter().map(extract::load).collect::<Result<_>>()?;
    let trial_refs = &trials;
    let table = extract::beam_table(trial_refs);
    let disc_problem = LaserProblem::new(trial_refs, &table, opts.beam_stride);
    let d = discovery::discover(&disc_problem, &opts.criteria);
    let advice = design_advice(&trials, &d, opts);
    let (mut a, t) = report::assemble(trial_refs, table, &disc_problem, &d, opts)?;
    a.header.design_advice = advice;
    Ok((a, t))
}

/// Extra poses that would show more: each proposal is simulated with the fitted model (the
/// effects the engine kept, at their fitted values), added to the recorded trials, and the
/// engine's detection limits are computed on the combined design.
pub fn design_advice(
    trials: &[LaserTrial],
    d: &discovery::Discovery,
    opts: &LaserOptions,
) -> Vec<crate::report::Advice> {
    if !crate::report::wants_advice(&d.limits) {
        return Vec::new();
    }
    use crate::sim::laser::{LaserConfig, LaserProtocol};
    let base = LaserConfig {
        protocol: LaserProtocol::NinePoint,
        ..Default::default()
    };
    let wide = LaserConfig {
        nine_point_headings_deg: vec![-45.0, 0.0, 45.0],
        ..base.clone()
    };
    let scale = 3.0 / base.box_edge_m;
    let big = LaserConfig {
        box_edge_m: 3.0,
        nine_point_positions_m: base
            .nine_point_positions_m
            .iter()
            .map(|p| [p[0] * scale, p[1] * scale])
            .collect(),
        ..base.clone()
    };
    let proposals = [
        ("the nine-point protocol at headings −45°, 0° and 45°", wide),
        ("the nine-point protocol in a 3.0 m box", big),
    ];
    let cands = model::candidates(0.0);
    let fitted = crate::sim::effects::effect_strings(&cands, &d.chosen, &d.params);
    let reg = crate::domain::Registry::builtin();
    let mut advice: Vec<crate::report::Advice> = Vec::new();
    for (k, (add, cfg)) in proposals.into_iter().enumerate() {
        let kind = match fieldcal_ingest::trial::TrialKind::new(KIND) {
            Ok(k) => k,
            Err(_) => continue,
        };
        let mut sc = crate::sim::Scenario::new(kind, 0xAD_71CE + k as u64);
        sc.laser = cfg;
        sc.effects = fitted.clone();
        let Ok(extra) = crate::sim::simulate_to_temp(&reg, &sc).and_then(|r| extract::load(&r.0))
        else {
            continue;
        };
        let mut all: Vec<LaserTrial> = trials.to_vec();
        all.push(extra);
        let table = extract::beam_table(&all);
        let combined = LaserProblem::new(&all, &table, opts.beam_stride);
        let with = discovery::limits(&combined, &d.chosen, &d.params, &opts.criteria);
        crate::report::merge_advice(
            &mut advice,
            crate::report::advice_from(&d.limits, &with, add),
        );
    }
    advice
}
