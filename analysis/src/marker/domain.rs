//! The camera domain in the registry: `marker_sphere` recordings (seed 002's two-sphere
//! trailer marker), the camera catalogue, the renderer, both pipelines and the engine.

use fieldcal_ingest::inspect::{KindRules, Severity};
use fieldcal_ingest::record::Item;
use fieldcal_ingest::trial::{topics, ENVIRONMENT_ATTACHMENT};

use crate::domain::{Domain, DomainResult, Input, ReportSection, Simulation, TableSpec};
use crate::measured::Table;
use crate::sim::effects::{self, EffectSpec};
use crate::sim::marker::MarkerConfig;
use crate::{AnalysisError, Result};

/// The trial kind of two-sphere marker recordings.
pub const KIND: &str = "marker_sphere";
/// The analysis kind of the seed's published tables 5.1–5.12.
pub use super::tables::KIND as TABLE_KIND;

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
    fn tables(&self) -> Vec<TableSpec> {
        vec![TableSpec {
            kind: TABLE_KIND,
            recognise: super::tables::recognise,
            single: false,
            robot: super::tables::TABLE_ROBOT,
            about: "the Capra two-sphere marker tables 5.1–5.12 (real_distance_mm + measured_distance_mm, or true_rot_y_deg, distance_mm, measured_rot_y_deg, measured_rot_z_deg)",
        }]
    }
    fn check_table(&self, _kind: &str, name: &std::path::Path, t: &Table) -> Result<()> {
        super::tables::read_rows(t, name, 0).map(|_| ())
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
        if kind == TABLE_KIND {
            return analyze_tables(input);
        }
        let (a, data) = super::analyze(input.recordings(kind)?, &Default::default())?;
        let mut r = DomainResult::new(a.header.clone(), &a)?;
        r.summary = format!("{} images, {} skipped", a.images, a.images_skipped);
        r.text = render(&a);
        r.section = section(&a);
        r.tables = super::named_tables(&a, &data)?;
        Ok(r)
    }
    #[cfg(not(feature = "vision"))]
    fn analyze(&self, kind: &str, _robot: &str, input: &Input<'_>) -> Result<DomainResult> {
        if kind == TABLE_KIND {
            return analyze_tables(input);
        }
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
    for by in ["camera_angle_deg", "marker_yaw_deg", "lighting"] {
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
        if w.working_range_mm.is_none() {
            let _ = writeln!(
                s,
                "  working range, {} pipeline: none (both spheres in fewer than 90 % of the images at every distance): the ±{:.0} mm requirement is met nowhere",
                w.pipeline, a.requirement_mm
            );
            continue;
        }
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
        .map(|w| match w.working_range_mm {
            Some(r) => format!(
                "{} pipeline: working range {r:.0} mm, worst mean distance error {:.1} mm",
                w.pipeline, w.worst_mean_distance_error_mm
            ),
            None => format!(
                "{} pipeline: no working range (both spheres in fewer than 90 % of the images at every distance)",
                w.pipeline
            ),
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

/// The published tables through the engine (no OpenCV: the forward model is geometry).
fn analyze_tables(input: &Input<'_>) -> Result<DomainResult> {
    let tables = input.tables(TABLE_KIND)?;
    let a = super::tables::analyze(tables, &Default::default())?;
    let mut r = DomainResult::new(a.header.clone(), &a)?;
    r.summary = format!(
        "{} rows of {} table(s)",
        a.rows.len(),
        a.header.recordings.len()
    );
    r.text = render_tables(&a);
    r.section = ReportSection {
        title: "Two-sphere marker — the published tables (seed 002)".into(),
        paragraphs: std::iter::once(artefact_sentence(&a.artefacts))
            .chain(
                a.answers
                    .iter()
                    .map(|q| format!("{} {}", q.question, q.answer)),
            )
            .collect(),
        plots: table_plots(&a),
    };
    r.tables = vec![crate::domain::NamedTable {
        name: "published_rows".into(),
        df: rows_table(&a.rows)?,
    }];
    Ok(r)
}

/// The published rows with the artefacts removed (one row per published row).
fn rows_table(rows: &[super::tables::PublishedRow]) -> Result<crate::domain::DataFrame> {
    use crate::domain::{Column, DataFrame};
    let f = |g: &dyn Fn(&super::tables::PublishedRow) -> Option<f64>| -> Vec<Option<f64>> {
        rows.iter().map(g).collect()
    };
    let cols = vec![
        Column::new(
            "table".into(),
            rows.iter().map(|r| r.table.clone()).collect::<Vec<_>>(),
        ),
        Column::new(
            "row".into(),
            rows.iter().map(|r| r.row as u32).collect::<Vec<_>>(),
        ),
        Column::new(
            "pose".into(),
            rows.iter().map(|r| r.pose as u32).collect::<Vec<_>>(),
        ),
        Column::new("true_yaw_deg".into(), f(&|r| Some(r.true_yaw_deg))),
        Column::new("distance_mm".into(), f(&|r| Some(r.distance_mm))),
        Column::new(
            "measured_distance_mm".into(),
            f(&|r| r.measured_distance_mm),
        ),
        Column::new("measured_rot_y_deg".into(), f(&|r| r.measured_rot_y_deg)),
        Column::new("measured_rot_z_deg".into(), f(&|r| r.measured_rot_z_deg)),
        Column::new(
            "published_error_y_deg".into(),
            f(&|r| r.published_error_y_deg),
        ),
        Column::new(
            "published_error_z_deg".into(),
            f(&|r| r.published_error_z_deg),
        ),
        Column::new("yaw_error_deg".into(), f(&|r| r.yaw_error_deg)),
        Column::new("elevation_deg".into(), f(&|r| r.elevation_deg)),
        Column::new(
            "consistent".into(),
            rows.iter().map(|r| r.consistent).collect::<Vec<_>>(),
        ),
        Column::new(
            "lighting".into(),
            rows.iter().map(|r| r.lighting.clone()).collect::<Vec<_>>(),
        ),
    ];
    DataFrame::new_infer_height(cols).map_err(|e| AnalysisError::Data {
        origin: "published_rows".into(),
        reason: e.to_string(),
    })
}

/// Elevation vs the marker's turn and distance error vs distance: the published rows (the
/// artefacts removed) beside the seed model with and without the explanations.
fn table_plots(a: &super::tables::MarkerTableAnalysis) -> Vec<crate::domain::Plot> {
    use super::tables::{Quantity, RowKind};
    use crate::domain::{Plot, Series};
    const COLOURS: [&str; 4] = ["#1d4f91", "#b05a00", "#2e7d32", "#7b1fa2"];
    let mut plots = Vec::new();
    for (q, id, title, x, y) in [
        (Quantity::ElevationDeg, "plot-marker-tables-elevation", "The seed's Z as the orange→blue vector's elevation, against the marker's turn (published rows; model curves at 360 mm)", "true Y rotation (deg)", "elevation (deg)"),
        (Quantity::DistanceMm, "plot-marker-tables-distance", "Distance error (measured − real) of table 5.1 against distance, with the seed model's curves", "distance (mm)", "distance error (mm)"),
    ] {
        let Some(ans) = a.answers.iter().find(|x| x.quantity == q) else {
            continue;
        };
        let pts: Vec<(f64, f64)> = a
            .rows
            .iter()
            .filter_map(|r| match (q, r.kind) {
                (Quantity::ElevationDeg, RowKind::Orientation) => {
                    r.elevation_deg.map(|e| (super::geometry::wrap_deg(r.true_yaw_deg), e))
                }
                (Quantity::DistanceMm, RowKind::Distance) => r
                    .measured_distance_mm
                    .map(|m| (r.distance_mm, m - r.distance_mm)),
                _ => None,
            })
            .collect();
        let mut series = vec![Series::Points {
            name: "published".into(),
            color: "#555555".into(),
            pts,
        }];
        for (k, (name, pts)) in ans.curves.iter().enumerate() {
            series.push(Series::Line {
                name: name.clone(),
                color: COLOURS[k % COLOURS.len()].into(),
                pts: pts.clone(),
            });
        }
        plots.push(Plot {
            id: id.into(),
            title: title.into(),
            x_label: x.into(),
            y_label: y.into(),
            series,
        });
    }
    plots
}

fn artefact_sentence(x: &super::tables::Artefacts) -> String {
    let mut s = format!(
        "Of {} orientation rows, {} print a Y error beyond ±180° (true − measured, not wrapped) and {} a Z near ±180° (ψ = atan2(y, x) of a vector pointing left, |θ| > 90°); θ and ψ of every row but {} describe one vector. Wrapped, the Y error is {:+.2} ± {:.2}° (RMS {:.1}° as published); as the vector's elevation, Z is {:+.2} ± {:.2}° (RMS {:.1}° as published).",
        x.orientation_rows,
        x.y_unwrapped,
        x.z_flipped,
        x.inconsistent,
        x.yaw_error.mean,
        x.yaw_error.sd,
        x.published_y_rms_deg,
        x.elevation.mean,
        x.elevation.sd,
        x.published_z_rms_deg
    );
    if !x.published_error_mismatches.is_empty() {
        s.push_str(&format!(
            " Published error columns that are not true − measured: {} (fieldcal uses the measured columns).",
            x.published_error_mismatches.join("; ")
        ));
    }
    s
}

/// The text report of the published tables.
pub fn render_tables(a: &super::tables::MarkerTableAnalysis) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{TABLE_KIND}: the seed's published tables ({} rows from {} file(s), engine {})",
        a.rows.len(),
        a.header.recordings.len(),
        a.header.engine_version
    );
    let _ = writeln!(s, "  artefacts: {}", artefact_sentence(&a.artefacts));
    let naive: Vec<String> = a
        .naive_formula_error_mm
        .iter()
        .map(|(d, e)| format!("{d:.0} mm {e:+.1}"))
        .collect();
    if !naive.is_empty() {
        let _ = writeln!(
            s,
            "  the naive formula on a perfect camera (table 5.1 poses): {} mm",
            naive.join(", ")
        );
    }
    s.push_str(&crate::report::render_findings(&a.header));
    for q in &a.answers {
        let _ = writeln!(s, "  {}", q.question);
        let _ = writeln!(s, "    {}", q.answer);
        let alts: Vec<String> = q
            .alternatives
            .iter()
            .map(|x| {
                format!(
                    "{}{} {:.2}",
                    if x.effects.is_empty() {
                        "none".to_string()
                    } else {
                        x.effects.join("+")
                    },
                    if x.chosen { " (kept)" } else { "" },
                    x.heldout_rms
                )
            })
            .collect();
        let _ = writeln!(
            s,
            "    held-out RMS ({} rows, {}): seed model {:.2}; {}",
            q.rows,
            q.unit,
            q.baseline_heldout_rms,
            alts.join(", ")
        );
    }
    s
}
