//! The initial-pose domain in the registry: the published DTU tables 5.1–5.3, the
//! estimator-bias analysis, its text report and report section.

use super::{analyze, read_drives, Geometry, InitialPoseAnalysis};
use crate::discovery::Criteria;
use crate::domain::{Domain, DomainResult, Input, ReportSection, TableSpec};
use crate::measured::TableKind;
use crate::report::render_findings;
use crate::sim::effects::{self, EffectSpec};
use crate::Result;

/// The analysis kind of the published initial-pose tables.
pub const KIND: &str = "initial_pose_table";

pub struct InitialPoseDomain;

impl Domain for InitialPoseDomain {
    fn name(&self) -> &'static str {
        effects::INITIAL_POSE
    }
    fn effects(&self) -> Vec<&'static EffectSpec> {
        effects::of_domain(effects::INITIAL_POSE)
    }
    fn about(&self) -> &'static str {
        "laser and vision initial-pose estimators: heading bias of each, and their fusion"
    }
    fn tables(&self) -> Vec<TableSpec> {
        vec![TableSpec {
            kind: KIND,
            recognise: |t| matches!(t.kind(), Some(TableKind::InitialPoseSingle | TableKind::InitialPoseCombined)),
            single: false,
            robot: crate::domain::TABLE_ROBOT,
            about: "the DTU initial-pose tables (final_offset_y_cm with est_theta_deg, or laser_theta_deg and vision_theta_deg)",
        }]
    }
    fn check_table(
        &self,
        _kind: &str,
        name: &std::path::Path,
        t: &crate::measured::Table,
    ) -> Result<()> {
        read_drives(t, name).map(|_| ())
    }
    fn analyze(&self, kind: &str, _robot: &str, input: &Input<'_>) -> Result<DomainResult> {
        let tables = input.tables(kind)?;
        let mut drives = Vec::new();
        for (path, t) in tables {
            drives.extend(read_drives(t, path)?);
        }
        let a = analyze(
            drives,
            tables
                .iter()
                .map(|(p, _)| p.display().to_string())
                .collect(),
            Geometry::default(),
            &Criteria::default(),
        )?;
        let mut r = DomainResult::new(a.header.clone(), &a)?;
        r.summary = format!("{} drives", a.drives.len());
        r.text = render(&a);
        r.section = ReportSection {
            title: "Initial pose — published tables".into(),
            paragraphs: vec![a.verdict.clone(), a.x_offsets.to_string()],
            plots: Vec::new(),
        };
        Ok(r)
    }
}

pub fn render(a: &InitialPoseAnalysis) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "initial-pose tables ({} drives of {:.1} m, {:.1} cm lateral per degree, engine {})",
        a.drives.len(),
        a.geometry.goal_m[0] - a.geometry.start_m[0],
        a.offset_per_deg_m * 100.0,
        a.header.engine_version
    );
    s.push_str(&render_findings(&a.header));
    if let Some(f) = &a.fusion {
        let p: Vec<String> = f
            .predicted_rms_m
            .iter()
            .map(|(k, v)| format!("{k} {:.1} cm", v * 100.0))
            .collect();
        let r: Vec<String> = f
            .replayed_rms_m
            .iter()
            .map(|(k, v)| format!("{k} {:.1} cm", v * 100.0))
            .collect();
        let _ = writeln!(s, "  predicted lateral RMS: {}", p.join(", "));
        let _ = writeln!(s, "  replayed on the mean-table drives: {}", r.join(", "));
    }
    let _ = writeln!(s, "  {}", a.x_offsets);
    let _ = writeln!(s, "  verdict: {}", a.verdict);
    s
}
