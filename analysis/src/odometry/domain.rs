//! The odometry domain in the registry: `odometry_runs` recordings and the published DTU
//! straight-run table, the odometry catalogue, the runs simulator, the analyses, their text
//! reports and report sections.

use fieldcal_ingest::inspect::{KindRules, Severity};
use fieldcal_ingest::trial::{topics, Direction, PathType};

use super::model::{self, effects_from, integrate};
use super::table::{self, StraightTableAnalysis};
use super::{analyze, OdometryAnalysis};
use crate::discovery::Criteria;
use crate::domain::{Domain, DomainResult, Input, Plot, ReportSection, Series, Simulation};
use crate::measured::TableKind;
use crate::report::render_findings;
use crate::sim::effects::{self, EffectSpec};
use crate::{AnalysisError, Result};

/// The trial kind of odometry-run recordings.
pub const KIND: &str = "odometry_runs";

pub struct OdometryDomain;

impl Domain for OdometryDomain {
    fn name(&self) -> &'static str {
        effects::ODOMETRY
    }
    fn about(&self) -> &'static str {
        "wheel odometry and gyro: distance scale per direction, start/stop offset, heading drift, gyro bias and scale"
    }
    fn recording_kinds(&self) -> Vec<KindRules> {
        vec![KindRules {
            kind: KIND.into(),
            topics: vec![
                (topics::ODOM, Severity::Error),
                (topics::GROUND_TRUTH, Severity::Error),
                (topics::EVENTS, Severity::Error),
                (topics::IMU, Severity::Warning),
            ],
            attachments: Vec::new(),
            ground_truth_per_segment: Some(2),
            segment_fields: vec!["direction", "commanded_m"],
            warn_segments_without_scans: false,
        }]
    }
    fn tables(&self) -> Vec<crate::domain::TableSpec> {
        vec![crate::domain::TableSpec {
            kind: table::KIND,
            recognise: |t| t.kind() == Some(TableKind::OdometryStraight),
            single: true,
            robot: crate::domain::TABLE_ROBOT,
            about: "the DTU straight-run table (direction, commanded_m, compensation_pct, mean_offset_x_cm)",
        }]
    }
    fn effects(&self) -> Vec<&'static EffectSpec> {
        effects::of_domain(effects::ODOMETRY)
    }
    fn check_table(
        &self,
        _kind: &str,
        _name: &std::path::Path,
        t: &crate::measured::Table,
    ) -> Result<()> {
        table::read_rows(t, &mut Vec::new()).map(|_| ())
    }
    fn simulate(&self, sim: &mut Simulation<'_>) -> Result<()> {
        crate::sim::simulate_odometry(sim);
        Ok(())
    }
    fn power_table(&self) -> Option<&'static str> {
        Some(include_str!("../../../datasets/power/odometry.json"))
    }
    fn discover(
        &self,
        kind: &str,
        input: &Input<'_>,
    ) -> Result<Option<crate::discovery::Discovery>> {
        Ok(Some(super::discover_only(
            input.recordings(kind)?,
            &Criteria::default(),
        )?))
    }
    fn analyze(&self, kind: &str, _robot: &str, input: &Input<'_>) -> Result<DomainResult> {
        if kind == table::KIND {
            let tables = input.tables(kind)?;
            let [(path, t)] = tables else {
                return Err(AnalysisError::Data {
                    origin: kind.into(),
                    reason: format!(
                        "{} straight-run tables given; analyse one at a time",
                        tables.len()
                    ),
                });
            };
            let a = table::analyze(t)?;
            let mut r = DomainResult::new(a.header.clone(), &a)?;
            r.summary = format!("{} rows", a.rows.len());
            r.text = render_straight_table(&a, &path.display().to_string());
            r.section = table_section(&a);
            return Ok(r);
        }
        let a = analyze(input.recordings(kind)?, &Criteria::default())?;
        let mut r = DomainResult::new(a.header.clone(), &a)?;
        r.summary = format!("{} runs", a.runs.len());
        r.text = render(&a);
        r.section = section(&a);
        r.tables = super::named_tables(&a)?;
        Ok(r)
    }
}

/// Along-track error of the straight runs against commanded distance, as measured and after
/// the fitted model's prediction is removed (what a compensated robot would be left with).
fn section(a: &OdometryAnalysis) -> ReportSection {
    let cands = model::candidates();
    let mut chosen = Vec::new();
    let mut params = Vec::new();
    for f in &a.header.findings {
        if let Some(c) = cands.iter().position(|c| c.name == f.effect) {
            chosen.push(c);
            params.extend(
                cands[c]
                    .params
                    .iter()
                    .map(|p| f.parameters.get(&p.key).copied().unwrap_or(0.0)),
            );
        }
    }
    let fx = effects_from(&cands, &chosen, &params);
    let mut series = Vec::new();
    for (d, c1, c2) in [
        (Direction::Forward, "#c0392b", "#27ae60"),
        (Direction::Backward, "#e67e22", "#16a085"),
    ] {
        let runs: Vec<_> = a
            .runs
            .iter()
            .filter(|r| r.path == PathType::Straight && r.direction == d)
            .collect();
        if runs.is_empty() {
            continue;
        }
        let sign = if d == Direction::Forward { 1.0 } else { -1.0 };
        let name = format!("{d:?}").to_lowercase();
        series.push(Series::Points {
            name: format!("{name}, as measured"),
            color: c1.into(),
            pts: runs
                .iter()
                .map(|r| (r.commanded_m, r.along_error_m * 100.0))
                .collect(),
        });
        let after = runs
            .iter()
            .map(|r| {
                (
                    r.commanded_m,
                    sign * (r.true_along_m - integrate(r, &fx).0) * 100.0,
                )
            })
            .collect();
        series.push(Series::Points {
            name: format!("{name}, after compensation"),
            color: c2.into(),
            pts: after,
        });
    }
    let found: Vec<&str> = a
        .header
        .findings
        .iter()
        .map(|f| f.effect.as_str())
        .collect();
    ReportSection {
        title: "Odometry".into(),
        paragraphs: vec![format!(
            "{} runs; the compensation removes the fitted model ({}).",
            a.runs.len(),
            if found.is_empty() {
                "no effect found".to_string()
            } else {
                found.join(" + ")
            }
        )],
        plots: vec![Plot {
            id: "plot-odometry-error".into(),
            title: "Along-track error of straight runs before and after compensation".into(),
            x_label: "commanded distance (m)".into(),
            y_label: "along-track error (cm)".into(),
            series,
        }],
    }
}

/// The published straight-run table: its rows and the verdict.
fn table_section(a: &StraightTableAnalysis) -> ReportSection {
    let mut series = Vec::new();
    for (d, c) in [
        (Direction::Forward, "#c0392b"),
        (Direction::Backward, "#e67e22"),
    ] {
        let pts: Vec<(f64, f64)> = a
            .rows
            .iter()
            .filter(|r| r.direction == d)
            .map(|r| (r.commanded_m, r.along_error_m * 100.0))
            .collect();
        if !pts.is_empty() {
            series.push(Series::Points {
                name: format!("{}, published", format!("{d:?}").to_lowercase()),
                color: c.into(),
                pts,
            });
        }
    }
    ReportSection {
        title: "Odometry — published straight-run table".into(),
        paragraphs: vec![a.verdict.clone()],
        plots: vec![Plot {
            id: "plot-odometry-table".into(),
            title: "Published along-track error of straight runs".into(),
            x_label: "commanded distance (m)".into(),
            y_label: "along-track error (cm)".into(),
            series,
        }],
    }
}

pub fn render(a: &OdometryAnalysis) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{KIND} analysis of {} ({} recording(s), {} runs, engine {})",
        a.header.robot,
        a.header.recordings.len(),
        a.header.baseline.groups,
        a.header.engine_version
    );
    let _ = writeln!(
        s,
        "  baseline: {} — held-out RMS {:.1} mm (end position, heading × 1 m)",
        a.header.baseline.model,
        a.header.baseline.heldout_rms_m * 1e3
    );
    for p in &a.percentage_method {
        let _ = writeln!(s, "  DTU percentage method, {:?} {} m ({} runs): mean along-track error {:+.1} cm → compensation {:.3} % [{:.3}, {:.3}]", p.direction, p.commanded_m, p.runs, p.mean_along_error_m * 100.0, p.compensation_pct, p.ci95_pct[0], p.ci95_pct[1]);
    }
    s.push_str(&render_findings(&a.header));
    for u in &a.unobservable {
        let _ = writeln!(
            s,
            "  NOT OBSERVABLE with this design: {} ({})",
            u.effect, u.reason
        );
    }
    s
}

fn cm(m: f64) -> String {
    format!("{:+.1} cm", m * 100.0)
}

pub fn render_straight_table(a: &StraightTableAnalysis, path: &str) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "straight-run table {} ({} rows, engine {})",
        path,
        a.rows.len(),
        a.header.engine_version
    );
    for r in &a.rows {
        let _ = writeln!(s, "  {:<8} {:>4} m, compensation {:>5.3} %: along-track {} ± {:.1} cm (n {}) → implies odometry over-report {:.2} %", format!("{:?}", r.direction).to_lowercase(), r.commanded_m, r.compensation_pct, cm(r.along_error_m), r.mean_sd_m * 100.0, r.n_runs, r.implied_scale_pct);
    }
    let p = &a.percentage_model;
    let ex: Vec<String> = p
        .exact
        .iter()
        .map(|q| {
            format!(
                "{} {:.3} % [{:.3}, {:.3}]",
                q.key, q.value, q.ci95[0], q.ci95[1]
            )
        })
        .collect();
    let _ = writeln!(s, "  percentage model (report: forward {:.3} %, backward {:.3} %; exact from the same rows: {}):", p.report_forward_pct, p.report_backward_pct, ex.join(", "));
    for q in &p.predictions {
        let _ = writeln!(
            s,
            "    predicts {:?} {} m: {} [{}, {}], measured {} (z {:.1})",
            q.direction,
            q.commanded_m,
            cm(q.predicted_along_error_m),
            cm(q.pi95_m[0]),
            cm(q.pi95_m[1]),
            cm(q.measured_along_error_m),
            q.z
        );
    }
    for m in &a.models {
        let res: Vec<String> = m.residuals_m.iter().map(|r| cm(*r)).collect();
        let _ = writeln!(
            s,
            "  model {:<55} χ² {:>8.1} / {} dof {}; residuals {}",
            m.effects.join(" + "),
            m.chi2,
            m.dof,
            if m.fits_all_rows { "FITS" } else { "misfits" },
            res.join(" ")
        );
    }
    if let Some(m) = &a.extended_model {
        let params: Vec<String> = m
            .params
            .iter()
            .map(|q| {
                format!(
                    "{} {:.3} [{:.3}, {:.3}]",
                    q.key, q.value, q.ci95[0], q.ci95[1]
                )
            })
            .collect();
        let _ = writeln!(
            s,
            "  extended model {}: {}",
            m.effects.join(" + "),
            params.join(", ")
        );
        for q in &m.heldout {
            let _ = writeln!(
                s,
                "    predicts (held out) {} m: {} [{}, {}], measured {}",
                q.commanded_m,
                cm(q.predicted_along_error_m),
                cm(q.pi95_m[0]),
                cm(q.pi95_m[1]),
                cm(q.measured_along_error_m)
            );
        }
    }
    for u in &a.unobservable {
        let _ = writeln!(
            s,
            "  NOT OBSERVABLE with this table: {} ({})",
            u.effect, u.reason
        );
    }
    let _ = writeln!(s, "  verdict: {}", a.verdict);
    s
}
