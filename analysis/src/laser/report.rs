//! Laser findings and tables: the JSON-ready [`LaserAnalysis`] and the Parquet/CSV tables.

use std::collections::BTreeMap;
use std::path::Path;

use polars::prelude::*;

use super::estimate::{self, WallFit};
use super::extract::{BeamTable, LaserTrial};
use super::model::LaserProblem;
use super::*;
use crate::discovery::{self, Discovery};
use crate::domain::NamedTable;
use crate::{AnalysisError, Result};

pub(super) fn assemble(
    trials: &[LaserTrial],
    table: BeamTable,
    disc_problem: &LaserProblem,
    d: &Discovery,
    opts: &LaserOptions,
) -> Result<(LaserAnalysis, LaserTables)> {
    let full = LaserProblem::new(trials, &table, 1);
    let cands = &disc_problem.cands;
    // Findings in the JSON shape, with a cause sentence.
    let robot = trials.first().map(|t| t.robot.clone()).unwrap_or_default();
    let recordings = trials
        .iter()
        .map(|t| RecordingUsed {
            path: t.source.clone(),
            trial_id: t.trial_id.clone(),
            segments: t.segments.len(),
            messages: t.messages.clone(),
            scans: t.segments.iter().map(|s| s.scans.len()).sum(),
            skipped: t.skipped.clone(),
        })
        .collect();
    let mut header = AnalysisHeader::new(
        KIND,
        robot,
        recordings,
        "nominal scanner: ranges ray-cast from the recorded reference pose and nominal mounting",
        d,
        crate::sim::effects::cause,
        "poses",
    );
    // Compensations, all judged on held-out poses.
    let (fixed, flexible, flex_coef) = estimate::lopo_compensations(&full);
    let model_pred = discovery::heldout_predictions(&full, &d.chosen, opts.criteria.folds);
    let model_offset: Vec<f64> = model_pred
        .iter()
        .zip(&full.expected)
        .map(|(p, e)| p - e)
        .collect();
    let zero = vec![0.0; full.y.len()];
    let (rms_none, g_none) = estimate::heldout(&full, &zero);
    let (rms_fixed, g_fixed) = estimate::heldout(&full, &fixed);
    let (rms_flex, g_flex) = estimate::heldout(&full, &flexible);
    let (rms_model, _) = estimate::heldout(&full, &model_offset);
    let _ = g_none;
    let z = {
        let a = discovery::CvScore {
            effects: vec![],
            rms: rms_fixed,
            group_mse: g_fixed,
            at_bound: false,
        };
        let b = discovery::CvScore {
            effects: vec![],
            rms: rms_flex,
            group_mse: g_flex,
            at_bound: false,
        };
        let (m, se) = discovery::paired(&a, &b);
        m / se
    };
    let compensation = CompensationComparison {
        validation: "fixed and flexible: leave-one-pose-out; model: grouped K-fold by pose".into(),
        heldout_rms_m: [
            ("none", rms_none),
            ("fixed", rms_fixed),
            ("flexible", rms_flex),
            ("model", rms_model),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect(),
        flexible_vs_fixed_z: z,
    };
    // Per (group, beam) held-out offsets for RANSAC.
    // A dense (group, beam) → offset table per compensation: RANSAC reads one per point.
    let n_beams = full.beam.iter().map(|&b| b as usize + 1).max().unwrap_or(0);
    let lookup = |v: &Vec<f64>| {
        let mut dense = vec![0.0; full.n_groups * n_beams];
        for (i, &o) in v.iter().enumerate() {
            dense[full.g[i] as usize * n_beams + full.beam[i] as usize] = o;
        }
        move |g: u32, b: u32| {
            let at = g as usize * n_beams + b as usize;
            if (b as usize) < n_beams {
                dense.get(at).copied().unwrap_or(0.0)
            } else {
                0.0
            }
        }
    };
    let mut wall_fits: Vec<WallFit> = Vec::new();
    let mut ransac = Vec::new();
    if opts.ransac {
        let none = |_: u32, _: u32| 0.0;
        let fixed_l = lookup(&fixed);
        let flex_l = lookup(&flexible);
        let model_l = lookup(&model_offset);
        type Offset<'a> = &'a (dyn Fn(u32, u32) -> f64 + Sync);
        let methods: [(&str, Offset); 4] = [
            ("none", &none),
            ("fixed", &fixed_l),
            ("flexible", &flex_l),
            ("model", &model_l),
        ];
        for (name, f) in methods {
            let fits = estimate::wall_fits(trials, &table, name, f);
            let n = fits.len() as f64;
            ransac.push(RansacSummary {
                compensation: name.into(),
                fits: fits.len(),
                mean_abs_angle_error_deg: fits.iter().map(|w| w.angle_error_deg.abs()).sum::<f64>()
                    / n,
                rms_angle_error_deg: (fits.iter().map(|w| w.angle_error_deg.powi(2)).sum::<f64>()
                    / n)
                    .sqrt(),
                mean_offset_error_m: fits.iter().map(|w| w.offset_error_m).sum::<f64>() / n,
            });
            wall_fits.extend(fits);
        }
    }
    let beam_offsets = estimate::beam_offsets(&full);
    let averaging = estimate::averaging_study(&table, opts.averaging_min_scans);
    // DTU signatures from the per-beam offsets.
    let mean_where = |f: &dyn Fn(f64) -> bool| {
        let v: Vec<f64> = beam_offsets
            .iter()
            .filter(|b| f(b.angle_deg))
            .map(|b| b.offset_m)
            .collect();
        v.iter().sum::<f64>() / v.len().max(1) as f64
    };
    let near0 = mean_where(&|a| a.abs() < 3.0);
    let pooled_gain = if averaging.is_empty() {
        f64::NAN
    } else {
        let s: f64 = averaging
            .iter()
            .map(|a| a.single_rms_m.powi(2))
            .sum::<f64>()
            / averaging.len() as f64;
        let m: f64 = averaging
            .iter()
            .map(|a| a.averaged_rms_m.powi(2))
            .sum::<f64>()
            / averaging.len() as f64;
        (s.sqrt() - m.sqrt()) / s.sqrt() * 100.0
    };
    let signatures = Signatures {
        right_half_offset_m: mean_where(&|a| a < 0.0),
        left_half_offset_m: mean_where(&|a| a > 0.0),
        offset_near_0deg_m: near0,
        bend_m: mean_where(&|a| a.abs() > 30.0 && a.abs() < 60.0) - near0,
        averaging_gain_pct: pooled_gain,
    };
    // Constants to apply.
    let mut constants = BTreeMap::new();
    let mut model_params = serde_json::Map::new();
    for f in &header.findings {
        model_params.insert(
            f.effect.clone(),
            serde_json::json!({ "parameters": f.parameters, "ci95": f.ci95 }),
        );
    }
    constants.insert(
        "laser.model".into(),
        serde_json::Value::Object(model_params),
    );
    constants.insert(
        "laser.fixed_compensation".into(),
        serde_json::json!({ "table": "laser_beam_offsets", "beams": beam_offsets.len(), "apply": "range_m - offset_m of the beam", "heldout_rms_m": rms_fixed }),
    );
    constants.insert(
        "laser.flexible_compensation".into(),
        serde_json::json!({ "terms": ["P0..P4(theta/90deg)", "P0..P4(theta/90deg) * expected_m", "1/cos(incidence) - 1"], "coefficients": flex_coef, "apply": "range_m - sum(coefficients * terms)", "heldout_rms_m": rms_flex }),
    );
    // The DTU report's guess: "a slightly incorrect determination of the midpoint".
    let mut hypotheses = Vec::new();
    if let Some(idx) = cands.iter().position(|c| c.name == "reference_pose_offset") {
        let alone = d.scored(&[idx]).cloned().unwrap_or_else(|| {
            discovery::cross_validate(disc_problem, &[idx], opts.criteria.folds)
        });
        let found: Vec<&str> = d.findings.iter().map(|f| f.effect.as_str()).collect();
        let verdict = if d.chosen.contains(&idx) {
            "supported: the engine itself chose a reference-pose offset".to_string()
        } else if alone.rms > d.final_heldout_rms * 1.05 {
            format!(
                "not supported: a misplaced midpoint alone leaves {:.2} mm held-out RMS, the discovered model ({}) {:.2} mm",
                alone.rms * 1e3,
                if found.is_empty() { "no effect".to_string() } else { found.join(" + ") },
                d.final_heldout_rms * 1e3
            )
        } else {
            "cannot be excluded: a misplaced midpoint explains the data about as well".to_string()
        };
        hypotheses.push(Hypothesis {
            claim: "DTU 3.2: the larger offsets on one side come from a slightly incorrect midpoint of the box".into(),
            effect: "reference_pose_offset".into(),
            heldout_rms_m: alone.rms,
            discovered_heldout_rms_m: d.final_heldout_rms,
            verdict,
        });
    }
    header.constants = constants;
    let analysis = LaserAnalysis {
        header,
        compensation,
        averaging: averaging.clone(),
        ransac,
        signatures,
        hypotheses,
    };
    let group_labels = table.groups.clone();
    Ok((
        analysis,
        LaserTables {
            beams: table,
            beam_offsets,
            averaging,
            wall_fits,
            group_labels,
        },
    ))
}

fn table_err(path: &Path, e: impl std::fmt::Display) -> AnalysisError {
    AnalysisError::Table {
        path: path.display().to_string(),
        reason: e.to_string(),
    }
}

/// The tidy tables of a laser analysis, named as they are written and served.
pub fn named_tables(t: &LaserTables) -> Result<Vec<NamedTable>> {
    let dir = Path::new("laser tables");
    let b = &t.beams;
    let pose: Vec<&str> = b
        .group
        .iter()
        .map(|&g| t.group_labels[g as usize].1.as_str())
        .collect();
    let beams = df!(
        "trial" => &b.trial, "segment" => &b.segment, "pose" => pose, "scan" => &b.scan, "beam" => &b.beam,
        "angle_deg" => b.angle_rad.iter().map(|a| a.to_degrees()).collect::<Vec<_>>(),
        "range_m" => &b.range_m, "expected_m" => &b.expected_m,
        "residual_m" => b.range_m.iter().zip(&b.expected_m).map(|(r, e)| r - e).collect::<Vec<_>>(),
        "wall" => &b.wall, "incidence_deg" => b.incidence_rad.iter().map(|a| a.to_degrees()).collect::<Vec<_>>(),
        "t_powered_s" => &b.t_powered_s
    )
    .map_err(|e| table_err(dir, e))?;
    let o = &t.beam_offsets;
    let offsets = df!(
        "beam" => o.iter().map(|x| x.beam).collect::<Vec<_>>(), "angle_deg" => o.iter().map(|x| x.angle_deg).collect::<Vec<_>>(),
        "offset_m" => o.iter().map(|x| x.offset_m).collect::<Vec<_>>(), "sd_m" => o.iter().map(|x| x.sd_m).collect::<Vec<_>>(),
        "n_poses" => o.iter().map(|x| x.n_poses as u32).collect::<Vec<_>>(), "n_scans" => o.iter().map(|x| x.n_scans).collect::<Vec<_>>(),
        "ci95_low_m" => o.iter().map(|x| x.ci95_low_m).collect::<Vec<_>>(), "ci95_high_m" => o.iter().map(|x| x.ci95_high_m).collect::<Vec<_>>()
    )
    .map_err(|e| table_err(dir, e))?;
    let a = &t.averaging;
    let avg = df!(
        "pose" => a.iter().map(|x| x.pose.clone()).collect::<Vec<_>>(), "scans" => a.iter().map(|x| x.scans as u32).collect::<Vec<_>>(),
        "single_rms_m" => a.iter().map(|x| x.single_rms_m).collect::<Vec<_>>(), "averaged_rms_m" => a.iter().map(|x| x.averaged_rms_m).collect::<Vec<_>>(),
        "gain_pct" => a.iter().map(|x| x.gain_pct).collect::<Vec<_>>(), "noise_sd_m" => a.iter().map(|x| x.noise_sd_m).collect::<Vec<_>>(),
        "systematic_rms_m" => a.iter().map(|x| x.systematic_rms_m).collect::<Vec<_>>(), "predicted_gain_pct" => a.iter().map(|x| x.predicted_gain_pct).collect::<Vec<_>>()
    )
    .map_err(|e| table_err(dir, e))?;
    let w = &t.wall_fits;
    let walls = df!(
        "pose" => w.iter().map(|x| x.pose.clone()).collect::<Vec<_>>(), "scan" => w.iter().map(|x| x.scan).collect::<Vec<_>>(),
        "wall" => w.iter().map(|x| x.wall.clone()).collect::<Vec<_>>(), "compensation" => w.iter().map(|x| x.compensation.clone()).collect::<Vec<_>>(),
        "points" => w.iter().map(|x| x.points as u32).collect::<Vec<_>>(), "inliers" => w.iter().map(|x| x.inliers as u32).collect::<Vec<_>>(),
        "angle_error_deg" => w.iter().map(|x| x.angle_error_deg).collect::<Vec<_>>(), "offset_error_m" => w.iter().map(|x| x.offset_error_m).collect::<Vec<_>>()
    )
    .map_err(|e| table_err(dir, e))?;
    let n = |name: &str, df: DataFrame| NamedTable {
        name: name.into(),
        df,
    };
    Ok(vec![
        n("laser_beams", beams),
        n("laser_beam_offsets", offsets),
        n("laser_averaging", avg),
        n("laser_wall_fits", walls),
    ])
}
