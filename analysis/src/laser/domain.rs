//! The laser domain in the registry: `laser_box` recordings, the laser catalogue, the
//! laser-box simulator, the analysis, its text report and its report section.

use fieldcal_ingest::inspect::{KindRules, Severity};
use fieldcal_ingest::trial::{topics, ENVIRONMENT_ATTACHMENT};

use super::{analyze, LaserAnalysis, LaserOptions, LaserTables};
use crate::domain::{Domain, DomainResult, Input, Plot, ReportSection, Series, Simulation};
use crate::report::render_findings;
use crate::sim::effects::{self, EffectSpec};
use crate::Result;

/// The trial kind of laser-box recordings.
pub const KIND: &str = "laser_box";

pub struct LaserDomain;

impl Domain for LaserDomain {
    fn name(&self) -> &'static str {
        effects::LASER
    }
    fn about(&self) -> &'static str {
        "2-D laser: per-beam range offsets, mounting and range effects (DTU laser-box protocol)"
    }
    fn recording_kinds(&self) -> Vec<KindRules> {
        vec![KindRules {
            kind: KIND.into(),
            topics: vec![
                (topics::SCAN, Severity::Error),
                (topics::GROUND_TRUTH, Severity::Error),
                (topics::EVENTS, Severity::Error),
            ],
            attachments: vec![(ENVIRONMENT_ATTACHMENT, "walls")],
            ground_truth_per_segment: Some(1),
            segment_fields: Vec::new(),
            warn_segments_without_scans: true,
        }]
    }
    fn effects(&self) -> Vec<&'static EffectSpec> {
        effects::of_domain(effects::LASER)
    }
    fn simulate(&self, sim: &mut Simulation<'_>) -> Result<()> {
        crate::sim::simulate_laser(sim);
        Ok(())
    }
    fn power_table(&self) -> Option<&'static str> {
        Some(include_str!("../../../datasets/power/laser.json"))
    }
    fn discover(
        &self,
        kind: &str,
        input: &Input<'_>,
    ) -> Result<Option<crate::discovery::Discovery>> {
        Ok(Some(super::discover_only(
            input.recordings(kind)?,
            &LaserOptions::default(),
        )?))
    }
    fn analyze(&self, kind: &str, _robot: &str, input: &Input<'_>) -> Result<DomainResult> {
        let (a, tables) = analyze(input.recordings(kind)?, &LaserOptions::default())?;
        let mut r = DomainResult::new(a.header.clone(), &a)?;
        let scans: usize = a.header.recordings.iter().map(|r| r.scans).sum();
        r.summary = format!("{scans} scans, {} beams", tables.beams.len());
        r.text = render(&a);
        r.section = section(&a, &tables);
        r.tables = super::report::named_tables(&tables)?;
        Ok(r)
    }
}

fn mm(m: f64) -> String {
    format!("{:.2} mm", m * 1e3)
}

/// The per-beam offsets with their band, and the held-out comparison in words.
fn section(a: &LaserAnalysis, t: &LaserTables) -> ReportSection {
    let o = &t.beam_offsets;
    let band = o
        .iter()
        .filter(|b| b.ci95_low_m.is_finite() && b.ci95_high_m.is_finite())
        .map(|b| (b.angle_deg, b.ci95_low_m * 1e3, b.ci95_high_m * 1e3))
        .collect();
    let line = o.iter().map(|b| (b.angle_deg, b.offset_m * 1e3)).collect();
    let parts: Vec<String> = a
        .compensation
        .heldout_rms_m
        .iter()
        .map(|(k, v)| format!("{k} {:.2} mm", v * 1e3))
        .collect();
    ReportSection {
        title: "Laser".into(),
        paragraphs: vec![format!(
            "Held-out RMS by compensation: {}.",
            parts.join(", ")
        )],
        plots: vec![Plot {
            id: "plot-laser-offsets".into(),
            title: "Per-beam range offset (measured − expected) with 95 % interval".into(),
            x_label: "beam angle (deg)".into(),
            y_label: "offset (mm)".into(),
            series: vec![
                Series::Band {
                    name: "95 % interval".into(),
                    color: "#6aa0d8".into(),
                    pts: band,
                },
                Series::Line {
                    name: "mean offset".into(),
                    color: "#1d4f91".into(),
                    pts: line,
                },
            ],
        }],
    }
}

/// The text report (`report.txt`, and what `fieldcal analyze` prints).
pub fn render(a: &LaserAnalysis) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{KIND} analysis of {} ({} recording(s), {} poses, engine {})",
        a.header.robot,
        a.header.recordings.len(),
        a.header.baseline.groups,
        a.header.engine_version
    );
    let _ = writeln!(
        s,
        "  baseline: {} — held-out RMS {}",
        a.header.baseline.model,
        mm(a.header.baseline.heldout_rms_m)
    );
    s.push_str(&render_findings(&a.header));
    let h = &a.compensation.heldout_rms_m;
    let _ = writeln!(
        s,
        "  compensation, held-out RMS ({}): none {}, fixed {}, flexible {}, physical model {}",
        a.compensation.validation,
        mm(h["none"]),
        mm(h["fixed"]),
        mm(h["flexible"]),
        mm(h["model"])
    );
    for r in &a.ransac {
        let _ = writeln!(
            s,
            "  RANSAC wall fits, {:<9} {} fits: |angle error| {:.3}° (RMS {:.3}°), offset {}",
            r.compensation,
            r.fits,
            r.mean_abs_angle_error_deg,
            r.rms_angle_error_deg,
            mm(r.mean_offset_error_m)
        );
    }
    let g = &a.signatures;
    let _ = writeln!(s, "  DTU signatures: mean offset right half (θ<0) {}, left half {}, near 0° {}, bend (30–60° minus 0°) {}, averaging gain {:.2} %", mm(g.right_half_offset_m), mm(g.left_half_offset_m), mm(g.offset_near_0deg_m), mm(g.bend_m), g.averaging_gain_pct);
    for h in &a.hypotheses {
        let _ = writeln!(s, "  hypothesis \"{}\": {}", h.claim, h.verdict);
    }
    if let Some(av) = a.averaging.first() {
        let _ = writeln!(s, "  averaging ({} poses with ≥ 20 scans): e.g. {}: single {} vs averaged {} ({:.2} %); noise {} is all averaging removes, the systematic {} stays", a.averaging.len(), av.pose, mm(av.single_rms_m), mm(av.averaged_rms_m), av.gain_pct, mm(av.noise_sd_m), mm(av.systematic_rms_m));
    }
    s
}
