//! What could make the seed's vision estimate turn its heading by the bias the initial-pose
//! analysis of tables 5.1–5.3 reports? For each candidate camera or world effect: the
//! magnitude that produces that bias from the table's own starts (corners of the nominal
//! scene through the effect, solved as the seed did: EPnP on both boards, nominal camera and
//! mount), whether that magnitude is physically plausible (table 2.1 bounds the yaw), how
//! well the candidate's start-to-start variation follows the table's spread of headings, and
//! which measurement would settle it.

use serde::Serialize;

use super::estimate::{PlanarPose, Solver};
use crate::sim::chessboard::{
    base_from_camera, dtu_camera, map_from_base, nominal_boards, true_boards, true_mount,
    ChessboardConfig,
};
use crate::sim::effects::{Effect, EffectSet};

/// One candidate cause.
#[derive(Debug, Clone, Serialize)]
pub struct CauseCandidate {
    pub effect: String,
    /// Which parameter is scaled (the others at the values shown in `values`).
    pub key: String,
    pub values: String,
    pub unit: String,
    /// The magnitude that gives the bias (NaN: none within physical bounds).
    pub magnitude: f64,
    pub plausible_limit: f64,
    pub plausible: bool,
    pub why: String,
    /// Per drive: the heading error the candidate predicts at that start (deg).
    pub predicted_heading_deg: Vec<f64>,
    /// SD of the table's heading errors about the candidate's predictions (deg), and their
    /// correlation.
    pub residual_sd_deg: f64,
    pub correlation: f64,
    pub settle: String,
}

/// The whole study.
#[derive(Debug, Clone, Serialize)]
pub struct CauseStudy {
    pub bias_deg: f64,
    /// The table's per-drive heading errors (deg) and their SD.
    pub table_heading_deg: Vec<f64>,
    pub table_sd_deg: f64,
    pub candidates: Vec<CauseCandidate>,
    pub most_likely: Option<String>,
    pub verdict: String,
}

/// The heading error (deg) the seed's estimate makes at a start under an effect.
fn heading_error(effect: &Effect, start: &PlanarPose) -> Option<f64> {
    let set = EffectSet::new(vec![effect.clone()]).ok()?;
    let cfg = ChessboardConfig::default();
    let nominal = dtu_camera();
    let lens = set.camera.true_camera(&nominal);
    let boards = nominal_boards(&cfg);
    let truth_boards = true_boards(&boards, &set.vision_pose);
    let mount = base_from_camera(cfg.camera_height_m);
    let truth = map_from_base(start.x_m, start.y_m, start.heading_deg.to_radians());
    let camera_from_map = (truth * true_mount(&mount, &set.camera, &set.vision_pose)).inverse();
    let px: Vec<Vec<[f64; 2]>> = truth_boards
        .iter()
        .map(|b| {
            b.corners_in_map()
                .iter()
                .map(|p| {
                    lens.project(&(camera_from_map * p).coords)
                        .map_or([f64::NAN; 2], |v| [v.x, v.y])
                })
                .collect()
        })
        .collect();
    if px.iter().flatten().any(|p| !p[0].is_finite()) {
        return None;
    }
    let found: Vec<(usize, &[[f64; 2]])> = px
        .iter()
        .enumerate()
        .map(|(b, v)| (b, v.as_slice()))
        .collect();
    let solver = Solver {
        camera: nominal,
        boards: &boards,
        base_from_camera: mount,
    };
    let (est, _, _) = solver.solve(&found)?;
    Some(est.minus(start)[2])
}

struct Spec {
    effect: &'static str,
    key: &'static str,
    /// The parameters, with `m` standing for the scaled one.
    values: fn(f64) -> Vec<(&'static str, f64)>,
    probe: f64,
    why: &'static str,
    settle: &'static str,
}

fn specs(yaw_bound_deg: f64) -> Vec<(Spec, f64)> {
    vec![
        (Spec {
            effect: "camera_yaw_offset",
            key: "yaw_deg",
            values: |m| vec![("yaw_deg", m)],
            probe: 0.5,
            why: "table 2.1 bounds the camera's yaw against the laser pointers",
            settle: "the laser-pointer check of table 2.1 with the pointers' own alignment to the chassis measured",
        }, yaw_bound_deg),
        (Spec {
            effect: "principal_point_offset",
            key: "dx_px",
            values: |m| vec![("dx_px", m), ("dy_px", 0.0)],
            probe: 5.0,
            why: "a chessboard calibration (the seed's Matlab toolbox) places the principal point to a few pixels",
            settle: "a recalibration with the boards at the image edges, or the calibration's own principal-point uncertainty",
        }, 10.0),
        (Spec {
            effect: "camera_lateral_offset",
            key: "dy_m",
            values: |m| vec![("dy_m", m)],
            probe: 0.02,
            why: "table 2.1 puts the camera 28 mm from the pointers' midline; a mount is not off by decimetres",
            settle: "the camera's position on the chassis measured from the robot centre",
        }, 0.1),
        (Spec {
            effect: "focal_error",
            key: "scale_pct",
            values: |m| vec![("scale_pct", m)],
            probe: 1.0,
            why: "a chessboard calibration gets the focal length to about a percent",
            settle: "a recalibration",
        }, 5.0),
        (Spec {
            effect: "unmodelled_distortion",
            key: "k1",
            values: |m| vec![("k1", m)],
            probe: 0.05,
            why: "the OV5647's lens has |k1| of a few tenths at most",
            settle: "a calibration with distortion (the seed chose not to model it)",
        }, 0.3),
        (Spec {
            effect: "board_pose_error",
            key: "dy_m",
            values: |m| vec![("board", 1.0), ("dx_m", 0.0), ("dy_m", m), ("dyaw_deg", 0.0)],
            probe: 0.01,
            why: "paper boards placed with rulers and tape (the seed's words) are a few centimetres off at most",
            settle: "the boards' positions re-measured, or each board's pose solved alone (IPPE): a board that is off disagrees with the other",
        }, 0.03),
        (Spec {
            effect: "board_pose_error",
            key: "dyaw_deg",
            values: |m| vec![("board", 1.0), ("dx_m", 0.0), ("dy_m", 0.0), ("dyaw_deg", m)],
            probe: 1.0,
            why: "a paper board taped to a wood plank can be turned by a few degrees",
            settle: "each board's pose solved alone (IPPE) against the wall it is on",
        }, 5.0),
    ]
}

fn sd(v: &[f64]) -> f64 {
    let n = v.len() as f64;
    if v.len() < 2 {
        return f64::NAN;
    }
    let m = v.iter().sum::<f64>() / n;
    (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
}

fn corr(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let (ma, mb) = (a.iter().sum::<f64>() / n, b.iter().sum::<f64>() / n);
    let (mut sab, mut saa, mut sbb) = (0.0, 0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        sab += (x - ma) * (y - mb);
        saa += (x - ma).powi(2);
        sbb += (y - mb).powi(2);
    }
    sab / (saa * sbb).sqrt().max(1e-300)
}

/// The study for a vision heading bias `bias_deg` measured on drives started from `starts`
/// (the table's estimated poses, as the true starts) whose own heading errors were
/// `table_heading_deg`; `yaw_bound_deg` is table 2.1's bound on the camera yaw.
pub fn study(
    bias_deg: f64,
    starts: &[PlanarPose],
    table_heading_deg: &[f64],
    yaw_bound_deg: f64,
) -> CauseStudy {
    let table_sd = sd(table_heading_deg);
    let mut candidates = Vec::new();
    for (s, limit) in specs(yaw_bound_deg) {
        let effect_at = |m: f64| Effect::new(s.effect, &(s.values)(m)).ok();
        let mean_at = |m: f64| -> Option<(f64, Vec<f64>)> {
            let e = effect_at(m)?;
            let v: Option<Vec<f64>> = starts.iter().map(|p| heading_error(&e, p)).collect();
            let v = v?;
            Some((v.iter().sum::<f64>() / v.len().max(1) as f64, v))
        };
        let Some((probe_mean, _)) = mean_at(s.probe) else {
            continue;
        };
        let slope = probe_mean / s.probe;
        let magnitude = if slope.abs() > 1e-9 {
            bias_deg / slope
        } else {
            f64::NAN
        };
        // One refinement step on the (nearly linear) response.
        let magnitude = match mean_at(magnitude) {
            Some((m1, _)) if magnitude.is_finite() && m1.abs() > 1e-9 => magnitude * bias_deg / m1,
            _ => magnitude,
        };
        // Beyond the catalogue's physical bounds the effect cannot be the cause.
        let bound = crate::sim::effects::spec(s.effect)
            .and_then(|e| e.params.iter().find(|p| p.key == s.key))
            .map_or(f64::INFINITY, |p| match p.fit {
                crate::sim::effects::Fit::Bounded { hi, .. } => hi,
                crate::sim::effects::Fit::TrialTime { .. } => f64::INFINITY,
            });
        let magnitude = if magnitude.abs() <= bound {
            magnitude
        } else {
            f64::NAN
        };
        let predicted = if magnitude.is_finite() {
            mean_at(magnitude).map(|(_, v)| v).unwrap_or_default()
        } else {
            Vec::new()
        };
        let (residual_sd, r) =
            if predicted.len() == table_heading_deg.len() && !predicted.is_empty() {
                let resid: Vec<f64> = table_heading_deg
                    .iter()
                    .zip(&predicted)
                    .map(|(t, p)| t - p)
                    .collect();
                (sd(&resid), corr(table_heading_deg, &predicted))
            } else {
                (f64::NAN, f64::NAN)
            };
        candidates.push(CauseCandidate {
            effect: s.effect.into(),
            key: s.key.into(),
            values: (s.values)(f64::NAN)
                .iter()
                .map(|(k, v)| {
                    if v.is_nan() {
                        format!("{k} = m")
                    } else {
                        format!("{k} = {v}")
                    }
                })
                .collect::<Vec<_>>()
                .join(", "),
            unit: crate::domain::unit_of(s.key).into(),
            magnitude,
            plausible_limit: limit,
            plausible: magnitude.is_finite() && magnitude.abs() <= limit,
            why: s.why.into(),
            predicted_heading_deg: predicted,
            residual_sd_deg: residual_sd,
            correlation: r,
            settle: s.settle.into(),
        });
    }
    let most_likely = candidates
        .iter()
        .filter(|c| c.plausible && c.residual_sd_deg.is_finite())
        .min_by(|a, b| a.residual_sd_deg.total_cmp(&b.residual_sd_deg))
        .map(|c| format!("{} ({})", c.effect, c.key));
    let verdict = verdict_of(bias_deg, table_sd, &candidates, most_likely.as_deref());
    CauseStudy {
        bias_deg,
        table_heading_deg: table_heading_deg.to_vec(),
        table_sd_deg: table_sd,
        candidates,
        most_likely,
        verdict,
    }
}

fn verdict_of(bias: f64, table_sd: f64, c: &[CauseCandidate], best: Option<&str>) -> String {
    let fmt = |x: &CauseCandidate| {
        if x.magnitude.is_finite() {
            format!(
                "{} {} {:+.3} {} ({}; limit {:.3} {})",
                x.effect,
                x.key,
                x.magnitude,
                x.unit,
                if x.plausible {
                    "plausible"
                } else {
                    "implausible"
                },
                x.plausible_limit,
                x.unit
            )
        } else {
            format!("{} {}: not within its physical bounds", x.effect, x.key)
        }
    };
    let list: Vec<String> = c.iter().map(fmt).collect();
    let mut s = format!(
        "To turn the seed's vision heading by {bias:+.2}° from the table's starts (EPnP on both boards, nominal camera and mount), each candidate needs: {}.",
        list.join("; ")
    );
    match best.and_then(|b| c.iter().find(|x| format!("{} ({})", x.effect, x.key) == b)) {
        Some(x) => {
            let explained = 1.0 - (x.residual_sd_deg / table_sd).powi(2);
            s.push_str(&format!(
                " Of the plausible ones, {} follows the table's start-to-start spread best (the table's headings scatter {:.2}° about their mean, {:.2}° about this candidate's predictions, correlation {:+.2}: {}). Most likely: {}. To settle it: {}.",
                b_name(x),
                table_sd,
                x.residual_sd_deg,
                x.correlation,
                if explained > 0.2 {
                    format!("it explains {:.0} % of the spread's variance", explained * 100.0)
                } else {
                    "the spread is start-to-start noise no candidate predicts".to_string()
                },
                b_name(x),
                x.settle
            ))
        }
        None => s.push_str(" None of them is plausible: the bias is not one of the catalogue's camera or board effects."),
    }
    s
}

fn b_name(x: &CauseCandidate) -> String {
    format!("{} ({} {:+.3} {})", x.effect, x.key, x.magnitude, x.unit)
}
