//! The DTU robot's camera pose estimation (seed 000, chapters 2 and 5): the camera alignment
//! check of table 2.1 ([`alignment`]), and `vision_pose` recordings — two chessboards on
//! either side of a corner seen from the start — through the seed's method (corners, EPnP,
//! the robot through the mount) and the engine over the corner residuals ([`model`]):
//! which camera or world effect the corners show, the compensation's held-out gain in robot
//! heading and position, and what it means after the seed's 9 m drive.
//!
//! `extract` (recordings → boards, mount, starts, images), `estimate` (OpenCV corners, PnP,
//! covariance; feature `vision`), `model` (the engine's problem), `domain` (registry entry).

pub mod alignment;
#[cfg(feature = "vision")]
pub mod cause;
pub mod domain;
#[cfg(feature = "vision")]
pub mod estimate;
pub mod extract;
pub mod model;
#[cfg(feature = "vision")]
mod report;
#[cfg(all(test, feature = "vision"))]
mod tests;

pub use domain::{VisionPoseDomain, KIND, TRIAL_KIND};

#[cfg(feature = "vision")]
pub use analysis::*;

/// The seed's drive after the estimate: from (0.9, 0.9) to (9.9, 0.9) m.
pub const DRIVE_M: f64 = 9.0;

/// The lateral offset (m, left positive) after driving `DRIVE_M` along the planned line from a
/// start estimated with errors (dx, dy, dheading_deg) across the drive (the seed's
/// "1° ≈ 15 cm after 9 m").
pub fn lateral_after_drive_m(error: [f64; 3]) -> f64 {
    -error[1] - DRIVE_M * error[2].to_radians().sin()
}

#[cfg(feature = "vision")]
mod analysis {
    use std::collections::BTreeMap;

    use fieldcal_ingest::recording::Recording;
    use serde::Serialize;

    use super::estimate::{analyse, ImageResult, PlanarPose, Solver};
    use super::extract::{load, BoardTrial};
    use super::model::{BoardProblem, CornerObs};
    use crate::discovery::{self, Criteria, Problem};
    use crate::report::{AnalysisHeader, RecordingUsed};
    use crate::sim::chessboard::{true_boards, true_mount};
    use crate::{AnalysisError, Result};

    /// Mean and SD of one error.
    #[derive(Debug, Clone, Copy, Serialize, Default)]
    pub struct MeanSd {
        pub mean: f64,
        pub sd: f64,
        pub n: usize,
    }

    impl MeanSd {
        pub fn of(v: &[f64]) -> Self {
            let v: Vec<f64> = v.iter().copied().filter(|x| x.is_finite()).collect();
            let n = v.len();
            if n == 0 {
                return MeanSd {
                    mean: f64::NAN,
                    sd: f64::NAN,
                    n,
                };
            }
            let m = v.iter().sum::<f64>() / n as f64;
            let sd = if n > 1 {
                (v.iter().map(|x| (x - m).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt()
            } else {
                0.0
            };
            MeanSd { mean: m, sd, n }
        }
    }

    /// Pose errors (estimated − recorded) of a set of images.
    #[derive(Debug, Clone, Copy, Serialize, Default)]
    pub struct PoseErrors {
        pub x_mm: MeanSd,
        pub y_mm: MeanSd,
        pub heading_deg: MeanSd,
        /// Across the view (the camera's x) and along it (depth), as the fiducial
        /// literature reports accuracy.
        pub lateral_mm: MeanSd,
        pub depth_mm: MeanSd,
        /// After the seed's 9 m drive (m, left positive).
        pub lateral_after_drive_m: MeanSd,
    }

    impl PoseErrors {
        pub fn of(pairs: &[(PlanarPose, PlanarPose)]) -> Self {
            let e: Vec<[f64; 3]> = pairs.iter().map(|(est, t)| est.minus(t)).collect();
            let col = |f: &dyn Fn(&[f64; 3], &PlanarPose) -> f64| -> Vec<f64> {
                e.iter().zip(pairs).map(|(e, (_, t))| f(e, t)).collect()
            };
            PoseErrors {
                x_mm: MeanSd::of(&col(&|e, _| e[0] * 1e3)),
                y_mm: MeanSd::of(&col(&|e, _| e[1] * 1e3)),
                heading_deg: MeanSd::of(&col(&|e, _| e[2])),
                lateral_mm: MeanSd::of(&col(&|e, t| {
                    let h = t.heading_deg.to_radians();
                    // The robot's left (the camera's −x) is positive.
                    (-e[0] * h.sin() + e[1] * h.cos()) * 1e3
                })),
                depth_mm: MeanSd::of(&col(&|e, t| {
                    let h = t.heading_deg.to_radians();
                    (e[0] * h.cos() + e[1] * h.sin()) * 1e3
                })),
                lateral_after_drive_m: MeanSd::of(&col(&|e, _| super::lateral_after_drive_m(*e))),
            }
        }
    }

    /// Accuracy per distance from the start to the corner.
    #[derive(Debug, Clone, Serialize)]
    pub struct DistanceBin {
        pub distance_m: f64,
        pub images: usize,
        pub posed: usize,
        /// Mean angle between each board's normal and the line of sight to it (deg).
        pub viewing_angle_deg: f64,
        pub errors: PoseErrors,
    }

    /// The estimate before and after compensation with the engine's findings, each start's
    /// images solved with the model fitted without its fold (grouped K-fold over starts).
    #[derive(Debug, Clone, Serialize)]
    pub struct Compensation {
        pub effects: Vec<String>,
        pub validation: String,
        pub images: usize,
        pub before: PoseErrors,
        pub after: PoseErrors,
        pub heading_rms_deg: [f64; 2],
        pub position_rms_mm: [f64; 2],
        /// Per image: (start, heading error before, after) in degrees.
        pub per_image: Vec<(usize, f64, f64)>,
    }

    /// The whole analysis (`analyze --json`).
    #[derive(Debug, Clone, Serialize)]
    pub struct VisionPoseAnalysis {
        #[serde(flatten)]
        pub header: AnalysisHeader,
        pub images: usize,
        pub images_skipped: usize,
        pub skips: BTreeMap<String, usize>,
        /// Images by number of boards found (index = boards).
        pub boards_found: Vec<usize>,
        pub corners: usize,
        /// Median reprojection RMS of the EPnP + LM poses (px).
        pub reprojection_rms_px: f64,
        /// Corner scatter within images after the chosen model (px per axis).
        pub corner_scatter_px: f64,
        /// Median IPPE ambiguity ratio over boards (second solution's error / best).
        pub ippe_ambiguity_median: f64,
        /// Images whose corner order had to be reversed to match the board geometry.
        pub reordered: usize,
        /// The board `board_pose_error` was tested on.
        pub tested_board: String,
        pub errors: PoseErrors,
        /// Median 1-sigma of the pose from the Jacobian (x mm, y mm, heading deg).
        pub pose_sd_median: [f64; 3],
        pub by_distance: Vec<DistanceBin>,
        pub drive_m: f64,
        pub compensation: Option<Compensation>,
        /// Per board corner: (board, corner index, mean u and v residual under the nominal
        /// model, and under the chosen one), px.
        pub corner_residuals: Vec<(usize, usize, [f64; 2], [f64; 2])>,
    }

    fn corner_residuals(
        p: &BoardProblem,
        chosen: &[usize],
        params: &[f64],
    ) -> Vec<(usize, usize, [f64; 2], [f64; 2])> {
        let r0 = p.residuals(&[], &[]);
        let r1 = p.residuals(chosen, params);
        let mut acc: BTreeMap<(usize, usize), ([f64; 4], usize)> = BTreeMap::new();
        for (k, c) in p.corners.iter().enumerate() {
            let cols = p.boards[c.board].cols;
            let e = acc
                .entry((c.board, (c.j * cols + c.i) as usize))
                .or_default();
            for (a, v) in [r0[2 * k], r0[2 * k + 1], r1[2 * k], r1[2 * k + 1]]
                .iter()
                .enumerate()
            {
                e.0[a] += v;
            }
            e.1 += 1;
        }
        acc.into_iter()
            .map(|((b, i), (s, n))| {
                let n = n as f64;
                (b, i, [s[0] / n, s[1] / n], [s[2] / n, s[3] / n])
            })
            .collect()
    }

    /// The trials and every image's result.
    pub struct VisionPoseData {
        pub trials: Vec<BoardTrial>,
        pub results: Vec<ImageResult>,
        pub n_starts: usize,
    }

    /// Load every recording and run the pipeline on its images.
    pub fn detect(paths: &[Recording]) -> Result<VisionPoseData> {
        let trials: Vec<BoardTrial> = paths
            .iter()
            .map(|r| load(r, super::TRIAL_KIND))
            .collect::<Result<_>>()?;
        let results = analyse(&trials);
        let n_starts = trials.iter().map(|t| t.starts.len()).sum();
        Ok(VisionPoseData {
            trials,
            results,
            n_starts,
        })
    }

    /// The engine's problem of the detected corners (the first trial's camera, boards and
    /// mount; every start's recorded pose). `None` without any camera_info.
    pub fn problem(data: &VisionPoseData) -> Option<BoardProblem> {
        let first = data.trials.first()?;
        let camera = data
            .trials
            .iter()
            .flat_map(|t| t.images.iter())
            .find_map(|i| i.camera)?;
        let starts: Vec<_> = data
            .trials
            .iter()
            .flat_map(|t| t.starts.iter().map(|s| s.map_from_base))
            .collect();
        let mut corners = Vec::new();
        for r in &data.results {
            for b in &r.boards {
                let board = &first.boards[b.board];
                for (k, px) in b.corners_px.iter().enumerate() {
                    corners.push(CornerObs {
                        start: r.start,
                        image: r.trial * 1_000_000 + r.image,
                        board: b.board,
                        i: k as u32 % board.cols,
                        j: k as u32 / board.cols,
                        detected_px: *px,
                    });
                }
            }
        }
        Some(BoardProblem::new(
            camera,
            first.boards.clone(),
            first.base_from_camera,
            starts,
            corners,
        ))
    }

    /// How many threads OpenCV's own loops may use (`fieldcal bench analyze` on one core).
    pub fn set_opencv_threads(n: i32) -> Result<()> {
        fieldcal_vision::set_threads(n).map_err(|e| AnalysisError::Data {
            origin: "OpenCV".into(),
            reason: e.to_string(),
        })
    }

    /// The engine's search alone (power studies).
    pub fn discover_only(paths: &[Recording], criteria: &Criteria) -> Result<discovery::Discovery> {
        let data = detect(paths)?;
        let p = problem(&data).ok_or_else(|| AnalysisError::Data {
            origin: super::TRIAL_KIND.into(),
            reason: "no image has a camera_info".into(),
        })?;
        Ok(discovery::discover(&p, criteria))
    }

    fn rms(v: &[f64]) -> f64 {
        (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt()
    }

    fn median(mut v: Vec<f64>) -> f64 {
        v.retain(|x| x.is_finite());
        if v.is_empty() {
            return f64::NAN;
        }
        v.sort_by(f64::total_cmp);
        v[v.len() / 2]
    }

    fn compensation(
        data: &VisionPoseData,
        p: &BoardProblem,
        d: &discovery::Discovery,
        folds: usize,
    ) -> Option<Compensation> {
        if d.chosen.is_empty() || p.n_groups() < 2 {
            return None;
        }
        let (fold_of, params) = discovery::fold_fits(p, &d.chosen, folds);
        let k = params.len();
        let fits: Vec<_> = params.iter().map(|q| p.effects_of(&d.chosen, q)).collect();
        // Group of each start (as the problem numbered them).
        let mut group_of_start = vec![u32::MAX; data.n_starts];
        for (c, g) in p.corners.iter().zip(p.groups().iter().step_by(2)) {
            group_of_start[c.start] = *g;
        }
        let (mut before, mut after, mut per_image) = (Vec::new(), Vec::new(), Vec::new());
        for r in &data.results {
            let (Some(est), g) = (r.pose, group_of_start[r.start]) else {
                continue;
            };
            if g == u32::MAX {
                continue;
            }
            let (cam, m) = &fits[fold_of[g as usize]];
            let boards = true_boards(&p.boards, m);
            let solver = Solver {
                camera: cam.true_camera(&p.camera),
                boards: &boards,
                base_from_camera: true_mount(&p.base_from_camera, cam, m),
            };
            let found: Vec<(usize, &[[f64; 2]])> = r
                .boards
                .iter()
                .map(|b| (b.board, b.corners_px.as_slice()))
                .collect();
            let Some((comp, _, _)) = solver.solve(&found) else {
                continue;
            };
            per_image.push((r.start, est.minus(&r.truth)[2], comp.minus(&r.truth)[2]));
            before.push((est, r.truth));
            after.push((comp, r.truth));
        }
        if before.is_empty() {
            return None;
        }
        let head = |v: &[(PlanarPose, PlanarPose)]| {
            rms(&v.iter().map(|(e, t)| e.minus(t)[2]).collect::<Vec<_>>())
        };
        let pos = |v: &[(PlanarPose, PlanarPose)]| {
            rms(&v
                .iter()
                .map(|(e, t)| {
                    let d = e.minus(t);
                    (d[0] * d[0] + d[1] * d[1]).sqrt() * 1e3
                })
                .collect::<Vec<_>>())
        };
        Some(Compensation {
            effects: d
                .chosen
                .iter()
                .map(|&e| p.candidates()[e].name.clone())
                .collect(),
            validation: format!(
                "{k}-fold over starts: each start's images solved with the model fitted without its fold"
            ),
            images: before.len(),
            heading_rms_deg: [head(&before), head(&after)],
            position_rms_mm: [pos(&before), pos(&after)],
            before: PoseErrors::of(&before),
            after: PoseErrors::of(&after),
            per_image,
        })
    }

    fn by_distance(data: &VisionPoseData) -> Vec<DistanceBin> {
        let mut bins: BTreeMap<i64, (Vec<&ImageResult>, Vec<f64>)> = BTreeMap::new();
        for r in &data.results {
            let t = &data.trials[r.trial];
            let local = r.start
                - data.trials[..r.trial]
                    .iter()
                    .map(|x| x.starts.len())
                    .sum::<usize>();
            let base = t.starts[local].map_from_base;
            let cam = base * t.base_from_camera;
            let d = (r.truth.x_m.powi(2) + r.truth.y_m.powi(2)).sqrt();
            let e = bins.entry((d * 10.0).round() as i64).or_default();
            e.0.push(r);
            for b in &t.boards {
                let c = b.map_from_board * b.centre_in_board();
                let sight = (c - cam.translation.vector).coords.normalize();
                let n = b.map_from_board.rotation * nalgebra::Vector3::z();
                e.1.push(n.dot(&sight).clamp(-1.0, 1.0).acos().to_degrees());
            }
        }
        bins.into_iter()
            .map(|(k, (rs, angles))| {
                let pairs: Vec<(PlanarPose, PlanarPose)> = rs
                    .iter()
                    .filter_map(|r| r.pose.map(|p| (p, r.truth)))
                    .collect();
                DistanceBin {
                    distance_m: k as f64 / 10.0,
                    images: rs.len(),
                    posed: pairs.len(),
                    viewing_angle_deg: angles.iter().sum::<f64>() / angles.len().max(1) as f64,
                    errors: PoseErrors::of(&pairs),
                }
            })
            .collect()
    }

    /// Analyse `vision_pose` recordings together.
    pub fn analyze(
        paths: &[Recording],
        criteria: &Criteria,
    ) -> Result<(VisionPoseAnalysis, VisionPoseData)> {
        let data = detect(paths)?;
        let origin = paths
            .first()
            .map(|p| p.path.display().to_string())
            .unwrap_or_default();
        let p = problem(&data).ok_or_else(|| AnalysisError::Data {
            origin: origin.clone(),
            reason: "no image has a camera_info (topic /camera/camera_info)".into(),
        })?;
        if p.corners.is_empty() {
            return Err(AnalysisError::Data {
                origin,
                reason: format!(
                    "no chessboard was found in any of the {} image(s): check that the boards are in view and the landmarks' cols/rows are the inner corners",
                    data.results.len()
                ),
            });
        }
        let d = discovery::discover(&p, criteria);
        let tested = p.tested_board as f64;
        let recordings = data
            .trials
            .iter()
            .map(|t| RecordingUsed {
                path: t.source.clone(),
                trial_id: t.trial_id.clone(),
                segments: t.starts.len(),
                messages: t.messages.clone(),
                scans: 0,
                skipped: t.skipped.clone(),
            })
            .collect();
        let robot = data
            .trials
            .first()
            .map(|t| t.robot.clone())
            .unwrap_or_default();
        let mut header = AnalysisHeader::new(
            super::TRIAL_KIND,
            robot,
            recordings,
            "the recorded world (landmarks, start, mount) through the nominal camera_info",
            &d,
            |e: &str, ps: &[(String, f64)]| {
                crate::sim::effects::cause_with(e, ps, &[("board", tested)])
            },
            "starts",
        );
        header.baseline.unit = "px".into();
        let tested_board = p
            .boards
            .get(p.tested_board)
            .map_or_else(String::new, |b| b.id.clone());
        if d.chosen
            .iter()
            .any(|&e| p.candidates()[e].name == "board_pose_error")
        {
            for key in ["dx_m", "dy_m", "dyaw_deg"] {
                let name = format!("{}.board_pose_error.{key}", super::domain::NAME);
                if let Some(f) = header
                    .findings
                    .iter()
                    .find(|f| f.effect == "board_pose_error")
                {
                    if let (Some(v), Some(ci)) = (f.parameters.get(key), f.ci95.get(key)) {
                        header.constants.insert(
                            name,
                            serde_json::json!({ "value": v, "ci95": ci, "valid_for": { "board": tested_board, "kind": super::TRIAL_KIND }, "status": crate::domain::FINDING, "evidence": f.evidence }),
                        );
                    }
                }
            }
        }
        let mut skips: BTreeMap<String, usize> = BTreeMap::new();
        let mut boards_found = vec![0usize; p.boards.len() + 1];
        for r in &data.results {
            if let Some(s) = &r.skip {
                *skips.entry(s.clone()).or_default() += 1;
            }
            boards_found[r.boards.len().min(p.boards.len())] += 1;
        }
        let residuals = p.residuals(&d.chosen, &d.params);
        let pairs: Vec<(PlanarPose, PlanarPose)> = data
            .results
            .iter()
            .filter_map(|r| r.pose.map(|e| (e, r.truth)))
            .collect();
        let col = |i: usize, scale: f64| {
            median(data.results.iter().map(|r| r.pose_sd[i] * scale).collect())
        };
        let a = VisionPoseAnalysis {
            images: data.results.len(),
            images_skipped: skips.values().sum(),
            skips,
            boards_found,
            corners: p.corners.len(),
            reprojection_rms_px: median(
                data.results.iter().map(|r| r.reprojection_rms_px).collect(),
            ),
            corner_scatter_px: p.within_image_sd_px(&residuals),
            ippe_ambiguity_median: median(
                data.results
                    .iter()
                    .flat_map(|r| r.boards.iter().map(|b| b.ippe_ambiguity))
                    .collect(),
            ),
            reordered: data
                .results
                .iter()
                .filter(|r| r.boards.iter().any(|b| b.reordered))
                .count(),
            tested_board,
            errors: PoseErrors::of(&pairs),
            pose_sd_median: [col(0, 1e3), col(1, 1e3), col(2, 1.0)],
            by_distance: by_distance(&data),
            drive_m: super::DRIVE_M,
            compensation: compensation(&data, &p, &d, criteria.folds),
            corner_residuals: corner_residuals(&p, &d.chosen, &d.params),
            header,
        };
        Ok((a, data))
    }
}
