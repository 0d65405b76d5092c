//! The camera domain in the registry: `marker_sphere` recordings (seed 002's two-sphere
//! trailer marker), the camera catalogue, the renderer, both pipelines and the engine.

use fieldcal_ingest::inspect::{KindRules, Severity};
use fieldcal_ingest::record::Item;
use fieldcal_ingest::trial::{topics, ENVIRONMENT_ATTACHMENT};

use crate::domain::{Domain, DomainResult, Input, Simulation};
use crate::sim::effects::{self, EffectSpec};
use crate::sim::marker::MarkerConfig;
use crate::{AnalysisError, Result};

/// The trial kind of two-sphere marker recordings.
pub const KIND: &str = "marker_sphere";

pub struct MarkerDomain;

/// The `[marker]` section of a scenario (defaults when absent).
pub fn config_of(
    sim_sections: &std::collections::BTreeMap<String, toml::Value>,
) -> Result<MarkerConfig> {
    match sim_sections.get("marker") {
        Some(v) => parse_section(v),
        None => Ok(MarkerConfig::default()),
    }
}

/// Parse and check a `[marker]` section (unknown keys and impossible numbers named).
fn parse_section(v: &toml::Value) -> Result<MarkerConfig> {
    let bad = |reason: String| AnalysisError::Scenario {
        origin: "[marker]".into(),
        reason,
    };
    let cfg: MarkerConfig = v
        .clone()
        .try_into()
        .map_err(|e: toml::de::Error| bad(e.to_string()))?;
    cfg.check().map_err(bad)?;
    Ok(cfg)
}

impl Domain for MarkerDomain {
    fn name(&self) -> &'static str {
        effects::CAMERA
    }
    fn about(&self) -> &'static str {
        "camera: the two-sphere trailer marker (seed 002): both pipelines, camera effects, working range"
    }
    fn recording_kinds(&self) -> Vec<KindRules> {
        vec![KindRules {
            kind: KIND.into(),
            topics: vec![
                (topics::IMAGE, Severity::Error),
                (topics::CAMERA_INFO, Severity::Error),
                (topics::GROUND_TRUTH, Severity::Error),
                (topics::EVENTS, Severity::Error),
            ],
            attachments: vec![(ENVIRONMENT_ATTACHMENT, "markers")],
            ground_truth_per_segment: Some(1),
            segment_fields: vec!["marker"],
            warn_segments_without_scans: false,
        }]
    }
    fn effects(&self) -> Vec<&'static EffectSpec> {
        effects::of_domain(effects::CAMERA)
    }
    fn scenario_section(&self) -> Option<&'static str> {
        Some("marker")
    }
    fn check_section(&self, section: &toml::Value) -> Result<()> {
        parse_section(section).map(|_| ())
    }
    fn simulate(&self, sim: &mut Simulation<'_>) -> Result<()> {
        let cfg = config_of(&sim.scenario.sections)?;
        sim.out.attach(Item::Attachment {
            name: ENVIRONMENT_ATTACHMENT.into(),
            media_type: "application/json".into(),
            data: serde_json::to_vec_pretty(&crate::sim::marker::environment_json()).map_err(
                |e| AnalysisError::Scenario {
                    origin: "environment".into(),
                    reason: e.to_string(),
                },
            )?,
        });
        let fx = sim.effects.camera;
        let out = &mut sim.out;
        crate::sim::marker::simulate(&cfg, &fx, &mut sim.rng, sim.t0_ns, &mut |i| out.emit(i));
        Ok(())
    }
    #[cfg(feature = "vision")]
    fn discover(
        &self,
        kind: &str,
        input: &Input<'_>,
    ) -> Result<Option<crate::discovery::Discovery>> {
        Ok(Some(super::discover_only(
            input.recordings(kind)?,
            &Default::default(),
        )?))
    }
    #[cfg(feature = "vision")]
    fn analyze(&self, kind: &str, _robot: &str, input: &Input<'_>) -> Result<DomainResult> {
        let (a, data) = super::analyze(input.recordings(kind)?, &Default::default())?;
        let mut r = DomainResult::new(a.header.clone(), &a)?;
        r.summary = format!("{} images, {} skipped", a.images, a.images_skipped);
        r.text = render(&a);
        r.section = section(&a);
        r.tables = super::named_tables(&a, &data)?;
        Ok(r)
    }
    #[cfg(not(feature = "vision"))]
    fn analyze(&self, kind: &str, _robot: &str, _input: &Input<'_>) -> Result<DomainResult> {
        Err(AnalysisError::Data {
            origin: kind.into(),
            reason: "this fieldcal was built without the `vision` feature (OpenCV): camera recordings cannot be analysed".into(),
        })
    }
}

#[cfg(feature = "vision")]
fn fmt_pm(m: f64, sd: f64, unit: &str) -> String {
    if m.is_finite() {
        format!("{m:+.2} ± {sd:.2} {unit}")
    } else {
        "—".into()
    }
}

/// The text report (`report.txt`, and what `fieldcal analyze` prints).
#[cfg(feature = "vision")]
pub fn render(a: &super::MarkerAnalysis) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{KIND} analysis of {} ({} recording(s), {} images, {} skipped, engine {})",
        a.header.robot,
        a.header.recordings.len(),
        a.images,
        a.images_skipped,
        a.header.engine_version
    );
    for (why, n) in &a.skips {
        let _ = writeln!(s, "  skipped {n} image(s): {why}");
    }
    let _ = writeln!(
        s,
        "  baseline: {} — held-out RMS {:.3} px (outline axis and radius, per pose)",
        a.header.baseline.model, a.header.baseline.heldout_rms
    );
    s.push_str(&crate::report::render_findings(&a.header));
    let _ = writeln!(
        s,
        "  per distance (both spheres found, Wilson 95 %; errors measured − true, mean ± sd):"
    );
    let _ = writeln!(
        s,
        "    {:<9} {:>8} {:>5} {:>18} {:>20} {:>18} {:>18}",
        "pipeline", "dist mm", "imgs", "found", "distance error", "yaw error", "Z/elev. error"
    );
    for b in a.bins.iter().filter(|b| b.by == "distance_mm") {
        let _ = writeln!(
            s,
            "    {:<9} {:>8.0} {:>5} {:>5.0} % [{:>3.0}, {:>3.0}] {:>20} {:>18} {:>18}",
            b.pipeline,
            b.value,
            b.images,
            b.detection_rate * 100.0,
            b.detection_ci95[0] * 100.0,
            b.detection_ci95[1] * 100.0,
            fmt_pm(b.distance_error_mean_mm, b.distance_error_sd_mm, "mm"),
            fmt_pm(b.yaw_error_mean_deg, b.yaw_error_sd_deg, "°"),
            fmt_pm(b.tilt_error_mean_deg, b.tilt_error_sd_deg, "°"),
        );
    }
    for by in ["camera_angle_deg", "marker_yaw_deg"] {
        let rows: Vec<_> = a.bins.iter().filter(|b| b.by == by).collect();
        if rows.is_empty() {
            continue;
        }
        let _ = writeln!(s, "  per {by}:");
        for b in rows {
            let _ = writeln!(
                s,
                "    {:<9} {:>8.1} {:>5} {:>5.0} % {:>20} {:>18} {:>18}",
                b.pipeline,
                b.value,
                b.images,
                b.detection_rate * 100.0,
                fmt_pm(b.distance_error_mean_mm, b.distance_error_sd_mm, "mm"),
                fmt_pm(b.yaw_error_mean_deg, b.yaw_error_sd_deg, "°"),
                fmt_pm(b.tilt_error_mean_deg, b.tilt_error_sd_deg, "°"),
            );
        }
    }
    if let Some(c) = &a.compensation {
        let _ = writeln!(
            s,
            "  compensation with {} ({}, {} images): distance RMS {:.2} → {:.2} mm, yaw RMS {:.2} → {:.2}°, elevation RMS {:.2} → {:.2}°",
            c.effects.join(" + "),
            c.validation,
            c.images,
            c.distance_rms_mm[0],
            c.distance_rms_mm[1],
            c.yaw_rms_deg[0],
            c.yaw_rms_deg[1],
            c.elevation_rms_deg[0],
            c.elevation_rms_deg[1]
        );
        let parts: Vec<String> = c
            .by_distance_mm
            .iter()
            .map(|(d, b, a)| format!("{d:.0} mm {b:+.1} → {a:+.1}"))
            .collect();
        let _ = writeln!(
            s,
            "    mean distance error per distance, before → after: {}",
            parts.join(", ")
        );
    }
    for w in &a.working_range {
        let _ = writeln!(
            s,
            "  working range, {} pipeline: {} (largest distance with both spheres in ≥ 90 % of images); worst mean distance error up to it {:.1} mm — {} the ±{:.0} mm requirement{}",
            w.pipeline,
            w.working_range_mm.map_or("none".into(), |r| format!("{r:.0} mm")),
            w.worst_mean_distance_error_mm,
            if w.meets_requirement { "meets" } else { "misses" },
            a.requirement_mm,
            if w.working_range_mm.is_some_and(|r| r >= a.requirement_range_mm) {
                format!(", and reaches the required {:.0} mm", a.requirement_range_mm)
            } else {
                format!(", short of the required {:.0} mm", a.requirement_range_mm)
            }
        );
    }
    s
}

#[cfg(feature = "vision")]
fn section(a: &super::MarkerAnalysis) -> crate::domain::ReportSection {
    use crate::domain::{Plot, ReportSection, Series};
    let mut series = Vec::new();
    for (p, (band, line)) in [
        ("seed", ("#e0a060", "#b05a00")),
        ("improved", ("#6aa0d8", "#1d4f91")),
    ] {
        let rows: Vec<_> = a
            .bins
            .iter()
            .filter(|b| {
                b.by == "distance_mm" && b.pipeline == p && b.distance_error_mean_mm.is_finite()
            })
            .collect();
        series.push(Series::Band {
            name: format!("{p}: ± 1 sd"),
            color: band.into(),
            pts: rows
                .iter()
                .map(|b| {
                    (
                        b.value,
                        b.distance_error_mean_mm - b.distance_error_sd_mm,
                        b.distance_error_mean_mm + b.distance_error_sd_mm,
                    )
                })
                .collect(),
        });
        series.push(Series::Line {
            name: format!("{p}: mean"),
            color: line.into(),
            pts: rows
                .iter()
                .map(|b| (b.value, b.distance_error_mean_mm))
                .collect(),
        });
    }
    let words: Vec<String> = a
        .working_range
        .iter()
        .map(|w| {
            format!(
                "{} pipeline: working range {}, worst mean distance error {:.1} mm",
                w.pipeline,
                w.working_range_mm
                    .map_or("none".into(), |r| format!("{r:.0} mm")),
                w.worst_mean_distance_error_mm
            )
        })
        .collect();
    let mut paragraphs = vec![format!("{}.", words.join("; "))];
    if let Some(c) = &a.compensation {
        paragraphs.push(format!(
            "Compensated with {} ({}): distance RMS {:.1} → {:.1} mm, yaw RMS {:.2} → {:.2}°, elevation RMS {:.2} → {:.2}°.",
            c.effects.join(" + "),
            c.validation,
            c.distance_rms_mm[0],
            c.distance_rms_mm[1],
            c.yaw_rms_deg[0],
            c.yaw_rms_deg[1],
            c.elevation_rms_deg[0],
            c.elevation_rms_deg[1]
        ));
    }
    ReportSection {
        title: "Camera: two-sphere marker".into(),
        paragraphs,
        plots: vec![Plot {
            id: "plot-marker-distance".into(),
            title: "Distance error (measured − true) of both pipelines, mean ± 1 sd per distance"
                .into(),
            x_label: "distance (mm)".into(),
            y_label: "distance error (mm)".into(),
            series,
        }],
    }
}
