//! The `vision_pose` domain in the registry: `vision_pose` recordings (two chessboards at a
//! corner seen from the start; the renderer, the pipeline and the engine over the corners)
//! and the published camera alignment table (DTU table 2.1).

use fieldcal_ingest::inspect::{KindRules, Severity};
use fieldcal_ingest::record::Item;
use fieldcal_ingest::trial::{topics, ENVIRONMENT_ATTACHMENT};

use super::alignment::{self, AlignmentAnalysis};
use crate::discovery::Criteria;
use crate::domain::{
    Domain, DomainResult, Input, ReportSection, Simulation, TableSpec, HYPOTHESIS,
};
use crate::measured::Table;
use crate::report::{AnalysisHeader, Baseline, RecordingUsed};
use crate::sim::chessboard::{self, ChessboardConfig};
use crate::sim::effects::{self, EffectSpec};
use crate::{AnalysisError, Result};

/// The analysis kind of the published camera alignment table.
pub const KIND: &str = "camera_alignment_table";

/// The trial kind of chessboard start recordings.
pub use super::extract::KIND as TRIAL_KIND;

/// The domain's name: the first part of its constant names (its trial kind's).
pub const NAME: &str = crate::sim::effects::VISION_POSE;

pub struct VisionPoseDomain;

/// The `[vision_pose]` section of a scenario (defaults when absent).
pub fn config_of(
    sections: &std::collections::BTreeMap<String, toml::Value>,
) -> Result<ChessboardConfig> {
    match sections.get(effects::VISION_POSE) {
        Some(v) => parse_section(v),
        None => Ok(ChessboardConfig::default()),
    }
}

fn parse_section(v: &toml::Value) -> Result<ChessboardConfig> {
    let bad = |reason: String| AnalysisError::Scenario {
        origin: format!("[{}]", effects::VISION_POSE),
        reason,
    };
    let cfg: ChessboardConfig = v
        .clone()
        .try_into()
        .map_err(|e: toml::de::Error| bad(e.to_string()))?;
    cfg.check().map_err(bad)?;
    Ok(cfg)
}

#[cfg(not(feature = "vision"))]
fn analyze_trials(_input: &Input<'_>) -> Result<DomainResult> {
    Err(AnalysisError::Data {
        origin: TRIAL_KIND.into(),
        reason: "this fieldcal was built without the `vision` feature (OpenCV): camera recordings cannot be analysed".into(),
    })
}

#[cfg(feature = "vision")]
fn analyze_trials(input: &Input<'_>) -> Result<DomainResult> {
    let (a, data) = super::analyze(input.recordings(TRIAL_KIND)?, &Default::default())?;
    let mut r = DomainResult::new(a.header.clone(), &a)?;
    r.summary = format!(
        "{} images, {} skipped, {} corners",
        a.images, a.images_skipped, a.corners
    );
    r.text = super::report::render(&a);
    r.section = super::report::section(&a);
    r.tables = super::report::named_tables(&data)?;
    Ok(r)
}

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
        "the DTU robot's start pose from two chessboards (seed 000): corners, EPnP, camera and world effects; the camera alignment table 2.1"
    }
    fn recording_kinds(&self) -> Vec<KindRules> {
        vec![KindRules {
            kind: TRIAL_KIND.into(),
            topics: vec![
                (topics::IMAGE, Severity::Error),
                (topics::CAMERA_INFO, Severity::Error),
                (topics::GROUND_TRUTH, Severity::Error),
                (topics::TF_STATIC, Severity::Error),
                (topics::EVENTS, Severity::Error),
            ],
            attachments: vec![(ENVIRONMENT_ATTACHMENT, "landmarks")],
            ground_truth_per_segment: Some(1),
            segment_fields: vec![],
            warn_segments_without_scans: false,
        }]
    }
    fn effects(&self) -> Vec<&'static EffectSpec> {
        // The camera catalogue's effects a board view shows, then the domain's own.
        super::model::CAMERA_EFFECTS
            .iter()
            .chain(["lighting_gain"].iter())
            .filter_map(|n| effects::spec(n))
            .chain(effects::of_domain(effects::VISION_POSE))
            .collect()
    }
    fn scenario_section(&self) -> Option<&'static str> {
        Some(effects::VISION_POSE)
    }
    fn check_section(&self, section: &toml::Value) -> Result<()> {
        parse_section(section).map(|_| ())
    }
    fn simulate(&self, sim: &mut Simulation<'_>) -> Result<()> {
        let cfg = config_of(&sim.scenario.sections)?;
        sim.out.attach(Item::Attachment {
            name: ENVIRONMENT_ATTACHMENT.into(),
            media_type: "application/json".into(),
            data: serde_json::to_vec_pretty(&chessboard::environment_json(&cfg)).map_err(|e| {
                AnalysisError::Scenario {
                    origin: "environment".into(),
                    reason: e.to_string(),
                }
            })?,
        });
        let (cam, mount) = (sim.effects.camera, sim.effects.vision_pose);
        if mount.board >= chessboard::nominal_boards(&cfg).len() {
            return Err(AnalysisError::Effect {
                effect: "board_pose_error".into(),
                reason: format!(
                    "board {} does not exist (the scene has 2 boards: 0 left, 1 right)",
                    mount.board
                ),
            });
        }
        let out = &mut sim.out;
        chessboard::simulate(&cfg, &cam, &mount, &mut sim.rng, sim.t0_ns, &mut |i| {
            out.emit(i)
        });
        Ok(())
    }
    #[cfg(feature = "vision")]
    fn discover(
        &self,
        kind: &str,
        input: &Input<'_>,
    ) -> Result<Option<crate::discovery::Discovery>> {
        if kind != TRIAL_KIND {
            return Ok(None);
        }
        Ok(Some(super::discover_only(
            input.recordings(kind)?,
            &Default::default(),
        )?))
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
        if kind == TRIAL_KIND {
            return analyze_trials(input);
        }
        let tables = input.tables(kind)?;
        // One table at a time (the service passes the newest); the CLI's several: the last.
        let (path, t) = tables.last().ok_or_else(|| crate::AnalysisError::Data {
            origin: KIND.into(),
            reason: "no table".into(),
        })?;
        let mut a = alignment::analyze(t, alignment::FOCAL_PX, alignment::PIXEL_SD)?;
        let (words, causes) = connection(&a)?;
        a.verdict.push(' ');
        a.verdict.push_str(&words);
        let header = header_of(&a, path);
        #[derive(serde::Serialize)]
        struct Doc<'a> {
            #[serde(flatten)]
            header: &'a AnalysisHeader,
            #[serde(flatten)]
            alignment: &'a AlignmentAnalysis,
            /// The candidate causes of the vision heading bias (OpenCV builds).
            causes: Option<&'a Causes>,
        }
        let doc = Doc {
            header: &header,
            alignment: &a,
            causes: causes.as_ref(),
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

#[cfg(feature = "vision")]
type Causes = super::cause::CauseStudy;
#[cfg(not(feature = "vision"))]
type Causes = ();

/// The candidate causes of the vision bias, simulated from the vision table's starts.
#[cfg(feature = "vision")]
fn causes_of(
    ip: &crate::initial_pose::InitialPoseAnalysis,
    bias_deg: f64,
    yaw_bound_deg: f64,
) -> Option<Causes> {
    use crate::initial_pose::{implied_heading_error_deg, Drove};
    let (mut starts, mut headings) = (Vec::new(), Vec::new());
    for d in ip.drives.iter().filter(|d| d.drove_on == Drove::Vision) {
        let est = d.vision?;
        starts.push(super::estimate::PlanarPose {
            x_m: est.x_m,
            y_m: est.y_m,
            heading_deg: est.theta_deg,
        });
        headings.push(implied_heading_error_deg(
            &ip.geometry,
            &est,
            d.final_offset_x_m,
            d.final_offset_y_m,
        ));
    }
    (!starts.is_empty()).then(|| super::cause::study(bias_deg, &starts, &headings, yaw_bound_deg))
}

#[cfg(not(feature = "vision"))]
fn causes_of(
    _ip: &crate::initial_pose::InitialPoseAnalysis,
    _bias_deg: f64,
    _yaw_bound_deg: f64,
) -> Option<Causes> {
    None
}

/// What table 2.1 says about the vision estimator's heading bias that the initial-pose
/// analysis of the published tables 5.1–5.3 reports, and (OpenCV builds) what each candidate
/// cause would need to produce it.
fn connection(a: &AlignmentAnalysis) -> Result<(String, Option<Causes>)> {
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
        return Ok((String::new(), None));
    };
    let bound = yaw.ci95[0].abs().max(yaw.ci95[1].abs());
    let diff = ip
        .header
        .findings
        .iter()
        .find(|f| f.effect == "heading_bias_difference");
    let causes = causes_of(&ip, v.value, bound);
    let words = format!(
        "The initial-pose analysis of tables 5.1–5.3 puts the vision estimator's heading bias at {:+.2}° [{:+.2}, {:+.2}] relative to the drive{}: a camera yaw inside table 2.1's bound (|yaw| < {bound:.2}°) explains at most {:.0} % of it (of its interval's smallest magnitude), and a lateral offset moves the estimated position, not the heading. The camera's yaw in its mount is therefore not the cause; what remains is what the seed did not model or measure: lens distortion, the boards' tape-measured poses and the principal point.",
        v.value,
        v.ci95[0],
        v.ci95[1],
        diff.map_or(String::new(), |f| format!(
            " (laser − vision {:+.2}°, a finding)",
            f.parameters.values().next().copied().unwrap_or(f64::NAN)
        )),
        (bound / v.ci95[0].abs().min(v.ci95[1].abs()).max(1e-9) * 100.0).min(100.0)
    );
    #[cfg(feature = "vision")]
    let words = match &causes {
        Some(c) => format!("{words} {}", c.verdict),
        None => words,
    };
    Ok((words, causes))
}
