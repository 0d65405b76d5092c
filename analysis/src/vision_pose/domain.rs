//! The `vision_pose` domain in the registry: for now the published camera alignment table
//! (DTU table 2.1).

use super::alignment::{self, AlignmentAnalysis};
use crate::discovery::Criteria;
use crate::domain::{Domain, DomainResult, Input, ReportSection, TableSpec, HYPOTHESIS};
use crate::measured::Table;
use crate::report::{AnalysisHeader, Baseline, RecordingUsed};
use crate::Result;

/// The analysis kind of the published camera alignment table.
pub const KIND: &str = "camera_alignment_table";

/// The domain's name: the first part of its constant names.
pub const NAME: &str = "vision_pose";

pub struct VisionPoseDomain;

fn recognise(t: &Table) -> bool {
    [
        "dist_to_wall_cm",
        "left_dist_to_axis_px",
        "right_dist_to_axis_px",
        "dist_between_laser_points_px",
    ]
    .iter()
    .all(|c| t.has(c))
}

impl Domain for VisionPoseDomain {
    fn name(&self) -> &'static str {
        NAME
    }
    fn about(&self) -> &'static str {
        "the DTU robot's camera pose: the camera alignment check (table 2.1); chessboards and EPnP to come"
    }
    fn tables(&self) -> Vec<TableSpec> {
        vec![TableSpec {
            kind: KIND,
            recognise,
            single: true,
            robot: crate::domain::TABLE_ROBOT,
            about: "the DTU camera alignment table 2.1 (dist_to_wall_cm, left_dist_to_axis_px, right_dist_to_axis_px, dist_between_laser_points_px)",
        }]
    }
    fn check_table(&self, _kind: &str, _name: &std::path::Path, t: &Table) -> Result<()> {
        alignment::read_rows(t).map(|_| ())
    }
    fn analyze(&self, kind: &str, _robot: &str, input: &Input<'_>) -> Result<DomainResult> {
        let tables = input.tables(kind)?;
        // One table at a time (the service passes the newest); the CLI's several: the last.
        let (path, t) = tables.last().ok_or_else(|| crate::AnalysisError::Data {
            origin: KIND.into(),
            reason: "no table".into(),
        })?;
        let mut a = alignment::analyze(t, alignment::FOCAL_PX, alignment::PIXEL_SD)?;
        a.verdict.push(' ');
        a.verdict.push_str(&connection(&a)?);
        let header = header_of(&a, path);
        #[derive(serde::Serialize)]
        struct Doc<'a> {
            #[serde(flatten)]
            header: &'a AnalysisHeader,
            #[serde(flatten)]
            alignment: &'a AlignmentAnalysis,
        }
        let doc = Doc {
            header: &header,
            alignment: &a,
        };
        let mut r = DomainResult::new(header.clone(), &doc)?;
        r.summary = format!("{} images", a.rows.len());
        r.text = render(&r.header, &a);
        r.section = ReportSection {
            title: "Camera alignment — published table 2.1".into(),
            paragraphs: vec![a.verdict.clone()],
            plots: Vec::new(),
        };
        Ok(r)
    }
}

fn header_of(a: &AlignmentAnalysis, path: &std::path::Path) -> AnalysisHeader {
    let n = a.rows.len();
    let aligned = a.hypotheses.first().map_or(f64::NAN, |h| h.chi2);
    let mut constants = std::collections::BTreeMap::new();
    if let Some(h) = a
        .hypotheses
        .iter()
        .find(|h| h.name == "yaw and lateral offset")
    {
        let valid_for = serde_json::json!({ "from": "DTU table 2.1 (two laser pointers, two wall distances)", "focal_px": a.focal_px, "pixel_sd": a.pixel_sd, "relative_to": "the laser pointers' midline and direction" });
        let evidence = "two rows solved exactly for yaw and lateral offset; intervals from the spot-reading precision, not from replicates; the table cannot tell a camera offset from pointers not centred on the robot";
        for (name, ci) in [
            (
                "vision_pose.camera_lateral_offset.left_mm",
                h.lateral_left_mm,
            ),
            ("vision_pose.camera_yaw_offset.yaw_deg", h.yaw_deg),
        ] {
            if let Some(c) = ci {
                constants.insert(
                    name.to_string(),
                    serde_json::json!({ "value": c.value, "ci95": c.ci95, "valid_for": valid_for, "status": HYPOTHESIS, "evidence": evidence }),
                );
            }
        }
    }
    AnalysisHeader {
        kind: KIND.into(),
        robot: crate::domain::TABLE_ROBOT.into(),
        recordings: vec![RecordingUsed {
            path: path.display().to_string(),
            trial_id: "dtu_camera_alignment (published table)".into(),
            segments: n,
            messages: Default::default(),
            scans: 0,
            skipped: vec![],
        }],
        engine_version: env!("CARGO_PKG_VERSION").into(),
        baseline: Baseline {
            model: "the camera aligned with the pointers (no yaw, no lateral offset)".into(),
            heldout_rms: f64::NAN,
            unit: format!(
                "χ² {aligned:.1} on {n} dof (midpoints, {} px spot precision)",
                a.pixel_sd
            ),
            heldout_rms_m: f64::NAN,
            n,
            groups: n,
        },
        findings: Vec::new(),
        confounded: Vec::new(),
        constants,
        search: Vec::new(),
        limits: Vec::new(),
        design_advice: Vec::new(),
        criteria: Criteria::default(),
        tables: Default::default(),
    }
}

fn render(h: &AnalysisHeader, a: &AlignmentAnalysis) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "{KIND}: DTU table 2.1 ({} images, f {:.0} px, spot precision {} px, engine {})",
        a.rows.len(),
        a.focal_px,
        a.pixel_sd,
        h.engine_version
    );
    for r in &a.rows {
        let _ = writeln!(
            s,
            "  {:.2} m: spots' midpoint {:+.2} px from the axis, left ratio {:.2} %, pointers {:.1} mm apart",
            r.distance_m,
            r.midpoint_px,
            r.ratio_left_pct,
            r.separation_m * 1e3
        );
    }
    for x in &a.hypotheses {
        let f = |c: Option<alignment::Ci>, u: &str| {
            c.map_or(String::new(), |c| {
                format!(" {:+.3}{u} [{:+.3}, {:+.3}]", c.value, c.ci95[0], c.ci95[1])
            })
        };
        let _ = writeln!(
            s,
            "  {}:{}{} χ² {:.2} on {} dof",
            x.name,
            f(x.yaw_deg, "°"),
            f(x.lateral_left_mm, " mm left"),
            x.chi2,
            x.dof
        );
    }
    let _ = writeln!(s, "  verdict: {}", a.verdict);
    s
}

/// The DTU initial-pose tables 5.1–5.3 as published (embedded: `datasets/measured/`).
const INITIAL_POSE_TABLES: [(&str, &str); 3] = [
    (
        "dtu_initial_pose_laser.csv",
        include_str!("../../../datasets/measured/dtu_initial_pose_laser.csv"),
    ),
    (
        "dtu_initial_pose_vision.csv",
        include_str!("../../../datasets/measured/dtu_initial_pose_vision.csv"),
    ),
    (
        "dtu_initial_pose_combined.csv",
        include_str!("../../../datasets/measured/dtu_initial_pose_combined.csv"),
    ),
];

/// What table 2.1 says about the vision estimator's heading bias that the initial-pose
/// analysis of the published tables 5.1–5.3 reports.
fn connection(a: &AlignmentAnalysis) -> Result<String> {
    let mut drives = Vec::new();
    for (name, text) in INITIAL_POSE_TABLES {
        let t = Table::from_csv_bytes(name, text.as_bytes())?;
        drives.extend(crate::initial_pose::read_drives(
            &t,
            std::path::Path::new(name),
        )?);
    }
    let ip = crate::initial_pose::analyze(
        drives,
        INITIAL_POSE_TABLES
            .iter()
            .map(|(n, _)| n.to_string())
            .collect(),
        crate::initial_pose::Geometry::default(),
        &Criteria::default(),
    )?;
    let yaw = a
        .hypotheses
        .iter()
        .find(|h| h.name == "yaw and lateral offset")
        .and_then(|h| h.yaw_deg);
    let (Some(v), Some(yaw)) = (ip.estimator_biases_deg.get("vision"), yaw) else {
        return Ok(String::new());
    };
    let bound = yaw.ci95[0].abs().max(yaw.ci95[1].abs());
    let diff = ip
        .header
        .findings
        .iter()
        .find(|f| f.effect == "heading_bias_difference");
    Ok(format!(
        "The initial-pose analysis of tables 5.1–5.3 puts the vision estimator's heading bias at {:+.2}° [{:+.2}, {:+.2}] relative to the drive{}: a camera yaw inside table 2.1's bound (|yaw| < {bound:.2}°) explains at most {:.0} % of it (of its interval's smallest magnitude), and a lateral offset moves the estimated position, not the heading. The camera's yaw in its mount is therefore not the cause; what remains to test (with rendered chessboard trials) is what the seed did not model or measure: lens distortion, the boards' tape-measured poses and the principal point.",
        v.value,
        v.ci95[0],
        v.ci95[1],
        diff.map_or(String::new(), |f| format!(
            " (laser − vision {:+.2}°, a finding)",
            f.parameters.values().next().copied().unwrap_or(f64::NAN)
        )),
        (bound / v.ci95[0].abs().min(v.ci95[1].abs()).max(1e-9) * 100.0).min(100.0)
    ))
}
