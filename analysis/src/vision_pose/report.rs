//! What a `vision_pose` analysis prints, plots and tabulates.

use std::fmt::Write;

use polars::prelude::*;

use super::analysis::{MeanSd, PoseErrors, VisionPoseAnalysis, VisionPoseData};
use crate::domain::{NamedTable, Plot, ReportSection, Series};
use crate::Result;

fn pm(m: &MeanSd, unit: &str) -> String {
    if m.mean.is_finite() {
        format!("{:+.2} ± {:.2} {unit}", m.mean, m.sd)
    } else {
        "—".into()
    }
}

fn errors_line(e: &PoseErrors) -> String {
    format!(
        "heading {}, x {}, y {}, lateral {}, depth {}; after the {:.0} m drive {}",
        pm(&e.heading_deg, "°"),
        pm(&e.x_mm, "mm"),
        pm(&e.y_mm, "mm"),
        pm(&e.lateral_mm, "mm"),
        pm(&e.depth_mm, "mm"),
        super::DRIVE_M,
        pm(
            &MeanSd {
                mean: e.lateral_after_drive_m.mean * 100.0,
                sd: e.lateral_after_drive_m.sd * 100.0,
                n: e.lateral_after_drive_m.n
            },
            "cm sideways"
        ),
    )
}

/// The text report (`report.txt`, and what `fieldcal analyze` prints).
pub fn render(a: &VisionPoseAnalysis) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{} analysis of {} ({} recording(s), {} images, {} skipped, {} corners, engine {})",
        super::TRIAL_KIND,
        a.header.robot,
        a.header.recordings.len(),
        a.images,
        a.images_skipped,
        a.corners,
        a.header.engine_version
    );
    for (why, n) in &a.skips {
        let _ = writeln!(s, "  skipped {n} image(s): {why}");
    }
    let found: Vec<String> = a
        .boards_found
        .iter()
        .enumerate()
        .map(|(k, n)| format!("{n} with {k}"))
        .collect();
    let _ = writeln!(
        s,
        "  boards found per image: {}; corner order reversed to match the board in {} image(s)",
        found.join(", "),
        a.reordered
    );
    let _ = writeln!(
        s,
        "  EPnP + LM: median reprojection RMS {:.3} px; median 1σ x {:.1} mm, y {:.1} mm, heading {:.3}° (Jacobian); per-board IPPE ambiguity ratio median {:.1}",
        a.reprojection_rms_px,
        a.pose_sd_median[0],
        a.pose_sd_median[1],
        a.pose_sd_median[2],
        a.ippe_ambiguity_median
    );
    let _ = writeln!(
        s,
        "  baseline: {} — held-out RMS {:.3} px (corner u, v)",
        a.header.baseline.model, a.header.baseline.heldout_rms
    );
    s.push_str(&crate::report::render_findings(&a.header));
    let _ = writeln!(
        s,
        "  corner scatter within images after the model: {:.3} px per axis",
        a.corner_scatter_px
    );
    let _ = writeln!(
        s,
        "  pose errors (estimated − recorded): {}",
        errors_line(&a.errors)
    );
    for b in &a.by_distance {
        let _ = writeln!(
            s,
            "    {:.1} m from the corner ({} images, {} posed, boards seen at {:.0}°): {}",
            b.distance_m,
            b.images,
            b.posed,
            b.viewing_angle_deg,
            errors_line(&b.errors)
        );
    }
    if let Some(c) = &a.compensation {
        let _ = writeln!(
            s,
            "  compensation with {} ({}, {} images): heading RMS {:.3} → {:.3}°, position RMS {:.1} → {:.1} mm",
            c.effects.join(" + "),
            c.validation,
            c.images,
            c.heading_rms_deg[0],
            c.heading_rms_deg[1],
            c.position_rms_mm[0],
            c.position_rms_mm[1]
        );
        let _ = writeln!(s, "    before: {}", errors_line(&c.before));
        let _ = writeln!(s, "    after:  {}", errors_line(&c.after));
    }
    s
}

/// The report section: sentences and two plots (the corner residuals, the heading error per
/// image before and after compensation).
pub fn section(a: &VisionPoseAnalysis) -> ReportSection {
    let mut paragraphs = vec![format!(
        "{} images, {} corners; the seed's estimate (EPnP on both boards, the nominal camera and mount) is off by {}.",
        a.images,
        a.corners,
        errors_line(&a.errors)
    )];
    if let Some(c) = &a.compensation {
        paragraphs.push(format!(
            "Compensated with {} ({}): heading RMS {:.3} → {:.3}°, position RMS {:.1} → {:.1} mm; after the {:.0} m drive the sideways offset goes from {:+.1} ± {:.1} cm to {:+.1} ± {:.1} cm.",
            c.effects.join(" + "),
            c.validation,
            c.heading_rms_deg[0],
            c.heading_rms_deg[1],
            c.position_rms_mm[0],
            c.position_rms_mm[1],
            super::DRIVE_M,
            c.before.lateral_after_drive_m.mean * 100.0,
            c.before.lateral_after_drive_m.sd * 100.0,
            c.after.lateral_after_drive_m.mean * 100.0,
            c.after.lateral_after_drive_m.sd * 100.0,
        ));
    }
    let residual = |k: usize, after: bool| -> Vec<(f64, f64)> {
        a.corner_residuals
            .iter()
            .enumerate()
            .map(|(n, (_, _, r0, r1))| (n as f64, if after { r1[k] } else { r0[k] }))
            .collect()
    };
    let mut plots = vec![Plot {
        id: "plot-vision-pose-corners".into(),
        title: "Mean corner residual (detected − predicted) per board corner, nominal model and the chosen one".into(),
        x_label: "corner (board by board, row-major)".into(),
        y_label: "residual (px)".into(),
        series: vec![
            Series::Points {
                name: "u, nominal".into(),
                color: "#b05a00".into(),
                pts: residual(0, false),
            },
            Series::Points {
                name: "v, nominal".into(),
                color: "#1d4f91".into(),
                pts: residual(1, false),
            },
            Series::Line {
                name: "u, with the findings".into(),
                color: "#e0a060".into(),
                pts: residual(0, true),
            },
            Series::Line {
                name: "v, with the findings".into(),
                color: "#6aa0d8".into(),
                pts: residual(1, true),
            },
        ],
    }];
    if let Some(c) = &a.compensation {
        let pts = |after: bool| -> Vec<(f64, f64)> {
            c.per_image
                .iter()
                .enumerate()
                .map(|(n, (_, b, a))| (n as f64, if after { *a } else { *b }))
                .collect()
        };
        plots.push(Plot {
            id: "plot-vision-pose-heading".into(),
            title: "Heading error of each image's start estimate, before and after compensation (held out)".into(),
            x_label: "image".into(),
            y_label: "heading error (deg)".into(),
            series: vec![
                Series::Points {
                    name: "before".into(),
                    color: "#b05a00".into(),
                    pts: pts(false),
                },
                Series::Points {
                    name: "after".into(),
                    color: "#1d4f91".into(),
                    pts: pts(true),
                },
            ],
        });
    }
    ReportSection {
        title: "Camera: the start pose from two chessboards (seed 000)".into(),
        paragraphs,
        plots,
    }
}

/// The corner table (one row per detected corner, with its expectation from the recorded
/// world through the nominal camera) and the pose table (one row per image).
pub fn named_tables(data: &VisionPoseData) -> Result<Vec<NamedTable>> {
    let Some(p) = super::problem(data) else {
        return Ok(Vec::new());
    };
    let mut expected = vec![0.0; p.corners.len() * 2];
    p.predict_with(&Default::default(), &Default::default(), &mut expected);
    let trial_of = |image: usize| data.trials[image / 1_000_000].trial_id.clone();
    let c = &p.corners;
    let corners = df!(
        "trial" => c.iter().map(|c| trial_of(c.image)).collect::<Vec<_>>(),
        "start" => c.iter().map(|c| c.start as u32).collect::<Vec<_>>(),
        "image" => c.iter().map(|c| (c.image % 1_000_000) as u32).collect::<Vec<_>>(),
        "board" => c.iter().map(|c| p.boards[c.board].id.clone()).collect::<Vec<_>>(),
        "col" => c.iter().map(|c| c.i).collect::<Vec<_>>(),
        "row" => c.iter().map(|c| c.j).collect::<Vec<_>>(),
        "detected_u_px" => c.iter().map(|c| c.detected_px[0]).collect::<Vec<_>>(),
        "detected_v_px" => c.iter().map(|c| c.detected_px[1]).collect::<Vec<_>>(),
        "expected_u_px" => (0..c.len()).map(|k| expected[2 * k]).collect::<Vec<_>>(),
        "expected_v_px" => (0..c.len()).map(|k| expected[2 * k + 1]).collect::<Vec<_>>()
    )
    .map_err(|e| crate::domain::table_error("corners", e))?;
    let r = &data.results;
    let est = |f: &dyn Fn(&super::estimate::PlanarPose) -> f64| -> Vec<f64> {
        r.iter()
            .map(|x| x.pose.as_ref().map_or(f64::NAN, f))
            .collect()
    };
    let err = |k: usize| -> Vec<f64> {
        r.iter()
            .map(|x| x.pose.map_or(f64::NAN, |p| p.minus(&x.truth)[k]))
            .collect()
    };
    let poses = df!(
        "trial" => r.iter().map(|x| data.trials[x.trial].trial_id.clone()).collect::<Vec<_>>(),
        "start" => r.iter().map(|x| x.start as u32).collect::<Vec<_>>(),
        "image" => r.iter().map(|x| x.image as u32).collect::<Vec<_>>(),
        "boards_found" => r.iter().map(|x| x.boards.len() as u32).collect::<Vec<_>>(),
        "flag" => r.iter().map(|x| x.skip.clone().unwrap_or_default()).collect::<Vec<_>>(),
        "true_x_m" => r.iter().map(|x| x.truth.x_m).collect::<Vec<_>>(),
        "true_y_m" => r.iter().map(|x| x.truth.y_m).collect::<Vec<_>>(),
        "true_heading_deg" => r.iter().map(|x| x.truth.heading_deg).collect::<Vec<_>>(),
        "x_m" => est(&|p| p.x_m),
        "y_m" => est(&|p| p.y_m),
        "heading_deg" => est(&|p| p.heading_deg),
        "x_error_m" => err(0),
        "y_error_m" => err(1),
        "heading_error_deg" => err(2),
        "lateral_after_drive_m" => r.iter().map(|x| x.pose.map_or(f64::NAN, |p| super::lateral_after_drive_m(p.minus(&x.truth)))).collect::<Vec<_>>(),
        "reprojection_rms_px" => r.iter().map(|x| x.reprojection_rms_px).collect::<Vec<_>>(),
        "x_sd_m" => r.iter().map(|x| x.pose_sd[0]).collect::<Vec<_>>(),
        "y_sd_m" => r.iter().map(|x| x.pose_sd[1]).collect::<Vec<_>>(),
        "heading_sd_deg" => r.iter().map(|x| x.pose_sd[2]).collect::<Vec<_>>(),
        "ippe_ambiguity_max" => r.iter().map(|x| x.boards.iter().map(|b| b.ippe_ambiguity).fold(f64::NAN, f64::max)).collect::<Vec<_>>()
    )
    .map_err(|e| crate::domain::table_error("poses", e))?;
    Ok(vec![
        NamedTable {
            name: "corners".into(),
            df: corners,
        },
        NamedTable {
            name: "poses".into(),
            df: poses,
        },
    ])
}
