//! Every image of a `vision_pose` trial through the seed's method and beyond (OpenCV at the
//! edge through `fieldcal-vision`; geometry in nalgebra): both boards' corners
//! (`findChessboardCornersSB`, the second board found after masking the first, as the seed
//! does), each board matched to its landmark and its corner order checked against the board's
//! geometry, the robot pose from all corners (EPnP as the seed, then Levenberg–Marquardt),
//! per-board IPPE with its ambiguity ratio, and the pose covariance from the Jacobian.

use nalgebra::{Isometry3, Matrix3, Matrix6, Point3, Translation3, UnitQuaternion, Vector3};
use rayon::prelude::*;

use super::extract::{BoardTrial, ImageRec};
use crate::marker::camera::Camera;
use crate::sim::chessboard::Board;

/// A robot pose in the plane (x, y in `map`, heading about z, degrees).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct PlanarPose {
    pub x_m: f64,
    pub y_m: f64,
    pub heading_deg: f64,
}

impl PlanarPose {
    pub fn of(map_from_base: &Isometry3<f64>) -> Self {
        let x = map_from_base.rotation * Vector3::x();
        PlanarPose {
            x_m: map_from_base.translation.x,
            y_m: map_from_base.translation.y,
            heading_deg: x.y.atan2(x.x).to_degrees(),
        }
    }

    /// This pose − `truth`: (dx, dy, dheading wrapped).
    pub fn minus(&self, truth: &PlanarPose) -> [f64; 3] {
        [
            self.x_m - truth.x_m,
            self.y_m - truth.y_m,
            crate::marker::geometry::wrap_deg(self.heading_deg - truth.heading_deg),
        ]
    }
}

/// One board found in one image.
#[derive(Debug, Clone, PartialEq)]
pub struct BoardFound {
    /// Index into the trial's boards.
    pub board: usize,
    /// Detected corners, in the board's order (row-major, first corner top-left).
    pub corners_px: Vec<[f64; 2]>,
    /// The corner order had to be reversed to match the board's geometry.
    pub reordered: bool,
    /// IPPE on this board alone: reprojection RMS of the best solution and the ratio of the
    /// second's to it (near 1: the planar pose is ambiguous).
    pub ippe_rms_px: f64,
    pub ippe_ambiguity: f64,
    /// The robot pose from this board alone (IPPE's best solution through the mount).
    pub pose: Option<PlanarPose>,
}

/// One image's result.
#[derive(Debug, Clone)]
pub struct ImageResult {
    pub trial: usize,
    pub image: usize,
    /// Global start index (over all trials).
    pub start: usize,
    pub stamp_ns: u64,
    /// Why the image gave no pose (`None`: it did).
    pub skip: Option<String>,
    pub boards: Vec<BoardFound>,
    /// Robot pose from every corner (EPnP + LM, nominal camera and mount).
    pub pose: Option<PlanarPose>,
    pub reprojection_rms_px: f64,
    /// 1-sigma of x, y (m) and heading (deg) from the Jacobian and the reprojection scatter.
    pub pose_sd: [f64; 3],
    /// The recorded start.
    pub truth: PlanarPose,
}

/// The camera, boards and mount a pose is solved with (nominal, or compensated).
pub struct Solver<'a> {
    pub camera: Camera,
    pub boards: &'a [Board],
    pub base_from_camera: Isometry3<f64>,
}

fn k_of(c: &Camera) -> [f64; 9] {
    [c.fx_px, 0.0, c.cx_px, 0.0, c.fy_px, c.cy_px, 0.0, 0.0, 1.0]
}

fn iso_of(s: &fieldcal_vision::PnpSolution) -> Isometry3<f64> {
    // OpenCV: x_cam = R(rvec)·X + t, i.e. camera_from_object.
    Isometry3::from_parts(
        Translation3::new(s.tvec[0], s.tvec[1], s.tvec[2]),
        UnitQuaternion::from_scaled_axis(Vector3::from(s.rvec)),
    )
}

impl Solver<'_> {
    /// The robot pose from the corners of the boards found: EPnP + LM on all of them (the
    /// seed's method), IPPE for one board alone; the pose, the reprojection RMS and the
    /// 1-sigma of (x, y, heading).
    pub fn solve(&self, found: &[(usize, &[[f64; 2]])]) -> Option<(PlanarPose, f64, [f64; 3])> {
        let mut obj = Vec::new();
        let mut img = Vec::new();
        for (b, px) in found {
            let board = &self.boards[*b];
            for (k, p) in board.corners_in_map().iter().zip(px.iter()) {
                obj.push([k.x, k.y, k.z]);
                img.push(*p);
            }
        }
        let (k, dist) = (k_of(&self.camera), self.camera.dist);
        let s = match found {
            // One board is planar: IPPE (EPnP's planar case can land on the mirror pose),
            // its best solution moved into `map`.
            [(b, px)] => {
                let board = &self.boards[*b];
                let local: Vec<[f64; 3]> = (0..board.rows)
                    .flat_map(|j| (0..board.cols).map(move |i| (i, j)))
                    .map(|(i, j)| {
                        let p = board.corner_in_board(i, j);
                        [p.x, p.y, p.z]
                    })
                    .collect();
                let best = *fieldcal_vision::solve_ippe(&local, px, &k, &dist)
                    .ok()?
                    .first()?;
                let camera_from_map = iso_of(&best) * board.map_from_board.inverse();
                let r = camera_from_map.rotation.scaled_axis();
                let t = camera_from_map.translation.vector;
                fieldcal_vision::PnpSolution {
                    rvec: [r.x, r.y, r.z],
                    tvec: [t.x, t.y, t.z],
                    reprojection_rms_px: best.reprojection_rms_px,
                }
            }
            _ => fieldcal_vision::solve_pnp(&obj, &img, &k, &dist, true).ok()?,
        };
        let camera_from_map = iso_of(&s);
        let base_of = |c_from_m: &Isometry3<f64>| {
            PlanarPose::of(&(c_from_m.inverse() * self.base_from_camera.inverse()))
        };
        let pose = base_of(&camera_from_map);
        let sd = self.pose_sd(&obj, &s, &base_of);
        Some((pose, s.reprojection_rms_px, sd))
    }

    /// Covariance of (rvec, tvec) from the numeric Jacobian of the reprojection, σ² (JᵀJ)⁻¹,
    /// pushed through to (x, y, heading).
    fn pose_sd(
        &self,
        obj: &[[f64; 3]],
        s: &fieldcal_vision::PnpSolution,
        base_of: &dyn Fn(&Isometry3<f64>) -> PlanarPose,
    ) -> [f64; 3] {
        let params = |d: &[f64; 6]| {
            Isometry3::from_parts(
                Translation3::new(s.tvec[0] + d[3], s.tvec[1] + d[4], s.tvec[2] + d[5]),
                UnitQuaternion::from_scaled_axis(Vector3::new(
                    s.rvec[0] + d[0],
                    s.rvec[1] + d[1],
                    s.rvec[2] + d[2],
                )),
            )
        };
        let proj = |t: &Isometry3<f64>, out: &mut Vec<f64>| {
            out.clear();
            for p in obj {
                let q = self
                    .camera
                    .project(&(t * Point3::new(p[0], p[1], p[2])).coords)
                    .map_or([f64::NAN; 2], |v| [v.x, v.y]);
                out.extend_from_slice(&q);
            }
        };
        let h = 1e-6;
        let mut base = Vec::new();
        proj(&params(&[0.0; 6]), &mut base);
        let n = base.len();
        let mut jtj = Matrix6::<f64>::zeros();
        let mut cols: Vec<Vec<f64>> = Vec::with_capacity(6);
        let mut tmp = Vec::with_capacity(n);
        for a in 0..6 {
            let mut d = [0.0; 6];
            d[a] = h;
            proj(&params(&d), &mut tmp);
            cols.push(tmp.iter().zip(&base).map(|(x, y)| (x - y) / h).collect());
        }
        for a in 0..6 {
            for b in 0..6 {
                jtj[(a, b)] = cols[a].iter().zip(&cols[b]).map(|(x, y)| x * y).sum();
            }
        }
        let rms = s.reprojection_rms_px;
        let Some(cov) = jtj.try_inverse().map(|m| m * rms.max(1e-3).powi(2)) else {
            return [f64::NAN; 3];
        };
        // Pose Jacobian of (x, y, heading) w.r.t. the 6 parameters.
        let p0 = base_of(&params(&[0.0; 6]));
        let mut g = nalgebra::Matrix3x6::<f64>::zeros();
        for a in 0..6 {
            let mut d = [0.0; 6];
            d[a] = h;
            let e = base_of(&params(&d)).minus(&p0);
            for r in 0..3 {
                g[(r, a)] = e[r] / h;
            }
        }
        let c: Matrix3<f64> = g * cov * g.transpose();
        [c[(0, 0)].sqrt(), c[(1, 1)].sqrt(), c[(2, 2)].sqrt()]
    }
}

/// Which landmark each found board is, by where the recorded start puts the landmarks in the
/// image (the robot's prior), and its corner order checked against the board: the order (as
/// found or reversed) that lies closer to the board's projected corners.
fn match_boards(
    solver: &Solver<'_>,
    camera_from_map: &Isometry3<f64>,
    found: Vec<Vec<[f64; 2]>>,
) -> Vec<(usize, Vec<[f64; 2]>, bool)> {
    let expected: Vec<Vec<Option<[f64; 2]>>> = solver
        .boards
        .iter()
        .map(|b| {
            b.corners_in_map()
                .iter()
                .map(|p| {
                    solver
                        .camera
                        .project(&(camera_from_map * p).coords)
                        .map(|v| [v.x, v.y])
                })
                .collect()
        })
        .collect();
    let mean_dist = |e: &[Option<[f64; 2]>], c: &[[f64; 2]]| {
        let (s, n) = e.iter().zip(c).fold((0.0, 0), |(s, n), (e, c)| match e {
            Some(e) => (
                s + ((e[0] - c[0]).powi(2) + (e[1] - c[1]).powi(2)).sqrt(),
                n + 1,
            ),
            None => (s, n),
        });
        if n == 0 {
            f64::INFINITY
        } else {
            s / n as f64
        }
    };
    let mut used = vec![false; solver.boards.len()];
    let mut out = Vec::new();
    for corners in found {
        let best = solver
            .boards
            .iter()
            .enumerate()
            .filter(|(b, board)| !used[*b] && (board.cols * board.rows) as usize == corners.len())
            .map(|(b, _)| {
                let mut rev = corners.clone();
                rev.reverse();
                let (d0, d1) = (
                    mean_dist(&expected[b], &corners),
                    mean_dist(&expected[b], &rev),
                );
                (b, d0.min(d1), d1 < d0)
            })
            .min_by(|a, b| a.1.total_cmp(&b.1));
        if let Some((b, _, reversed)) = best {
            used[b] = true;
            let mut c = corners;
            if reversed {
                c.reverse();
            }
            out.push((b, c, reversed));
        }
    }
    out.sort_by_key(|x| x.0);
    out
}

/// One image through the pipeline.
pub fn analyse_image(
    trial: &BoardTrial,
    t: usize,
    image: usize,
    start_offset: usize,
    img: &ImageRec,
) -> ImageResult {
    let st = &trial.starts[img.start];
    let truth = PlanarPose::of(&st.map_from_base);
    let mut r = ImageResult {
        trial: t,
        image,
        start: start_offset + img.start,
        stamp_ns: img.stamp_ns,
        skip: None,
        boards: Vec::new(),
        pose: None,
        reprojection_rms_px: f64::NAN,
        pose_sd: [f64::NAN; 3],
        truth,
    };
    let Some(camera) = img.camera else {
        r.skip = Some("no camera_info before the image".into());
        return r;
    };
    let frame = match fieldcal_vision::Frame::decode(&img.data, &img.format)
        .and_then(|f| f.expect_size(camera.width_px, camera.height_px).map(|_| f))
    {
        Ok(f) => f,
        Err(e) => {
            r.skip = Some(e.to_string());
            return r;
        }
    };
    let (cols, rows) = trial
        .boards
        .first()
        .map_or((7, 5), |b| (b.cols as i32, b.rows as i32));
    let found = match fieldcal_vision::find_chessboards(&frame, cols, rows, trial.boards.len()) {
        Ok(f) => f,
        Err(e) => {
            r.skip = Some(e.to_string());
            return r;
        }
    };
    let solver = Solver {
        camera,
        boards: &trial.boards,
        base_from_camera: trial.base_from_camera,
    };
    let prior = (st.map_from_base * trial.base_from_camera).inverse();
    let matched = match_boards(&solver, &prior, found);
    if matched.is_empty() {
        r.skip = Some("no board found".into());
        return r;
    }
    for (b, corners, reordered) in matched {
        let board = &trial.boards[b];
        let obj: Vec<[f64; 3]> = (0..board.rows)
            .flat_map(|j| (0..board.cols).map(move |i| (i, j)))
            .map(|(i, j)| {
                let p = board.corner_in_board(i, j);
                [p.x, p.y, p.z]
            })
            .collect();
        let ippe = fieldcal_vision::solve_ippe(&obj, &corners, &k_of(&camera), &camera.dist)
            .unwrap_or_default();
        let (rms, amb, pose) = match ippe.as_slice() {
            [a, rest @ ..] => (
                a.reprojection_rms_px,
                rest.first().map_or(f64::NAN, |b| {
                    b.reprojection_rms_px / a.reprojection_rms_px.max(1e-9)
                }),
                Some(PlanarPose::of(
                    &((iso_of(a) * board.map_from_board.inverse()).inverse()
                        * trial.base_from_camera.inverse()),
                )),
            ),
            [] => (f64::NAN, f64::NAN, None),
        };
        r.boards.push(BoardFound {
            board: b,
            corners_px: corners,
            reordered,
            ippe_rms_px: rms,
            ippe_ambiguity: amb,
            pose,
        });
    }
    let found: Vec<(usize, &[[f64; 2]])> = r
        .boards
        .iter()
        .map(|b| (b.board, b.corners_px.as_slice()))
        .collect();
    match solver.solve(&found) {
        Some((p, rms, sd)) => {
            r.pose = Some(p);
            r.reprojection_rms_px = rms;
            r.pose_sd = sd;
        }
        None => r.skip = Some("no pose from the corners found (EPnP failed)".into()),
    }
    r
}

/// Every image of every trial, in parallel (images decoded one at a time per thread).
pub fn analyse(trials: &[BoardTrial]) -> Vec<ImageResult> {
    let mut jobs = Vec::new();
    let mut offset = 0;
    for (t, trial) in trials.iter().enumerate() {
        for (i, img) in trial.images.iter().enumerate() {
            jobs.push((t, i, offset, img));
        }
        offset += trial.starts.len();
    }
    jobs.par_iter()
        .map(|(t, i, off, img)| analyse_image(&trials[*t], *t, *i, *off, img))
        .collect()
}
