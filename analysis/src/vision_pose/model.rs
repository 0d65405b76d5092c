//! The forward model of the detected chessboard corners, for the engine: every corner of
//! every image as two observations (u, v in pixels of the image as recorded), predicted by
//! sending the corner of the board where it truly is (`board_pose_error`) through the camera
//! where it truly sits on the robot (`camera_lateral_offset`, `camera_height_offset`, the
//! camera catalogue's tilt and yaw) and its true lens (focal length, principal point, radial
//! distortion), from the robot's recorded start. With no effect the prediction is the
//! recorded world through the nominal camera: what the seed's pipeline assumes.

use nalgebra::{Isometry3, Point3};

use crate::discovery::{Candidate, Problem, ProblemData};
use crate::marker::camera::Camera;
use crate::sim::chessboard::{true_boards, true_mount, Board};
use crate::sim::effects::{self, MountEffects, Terms};
use crate::sim::marker::CameraEffects;

/// The camera catalogue's effects a chessboard view can show (the outline's radius bias and
/// the lighting move no corner).
pub const CAMERA_EFFECTS: [&str; 5] = [
    "focal_error",
    "principal_point_offset",
    "camera_tilt",
    "camera_yaw_offset",
    "unmodelled_distortion",
];
/// The domain's own geometric effects.
pub const OWN_EFFECTS: [&str; 3] = [
    "camera_lateral_offset",
    "camera_height_offset",
    "board_pose_error",
];

/// The engine's candidates: the `board` key of `board_pose_error` is not fitted (the problem
/// fixes which board it tests).
pub fn candidates() -> Vec<Candidate> {
    CAMERA_EFFECTS
        .iter()
        .chain(OWN_EFFECTS.iter())
        .filter_map(|n| effects::spec(n))
        .map(|s| {
            let mut c = s.candidate(0.0);
            c.params.retain(|p| p.key != "board");
            c
        })
        .collect()
}

/// One detected corner.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CornerObs {
    /// Global start (group) and image indices.
    pub start: usize,
    pub image: usize,
    pub board: usize,
    /// Inner corner (i along the row, j down).
    pub i: u32,
    pub j: u32,
    pub detected_px: [f64; 2],
}

/// The detections of a set of images as the engine's problem (one nominal camera, mount and
/// board set: those of the first trial).
pub struct BoardProblem {
    pub camera: Camera,
    pub boards: Vec<Board>,
    pub base_from_camera: Isometry3<f64>,
    /// Recorded `base_link` in `map` per global start.
    pub starts: Vec<Isometry3<f64>>,
    pub corners: Vec<CornerObs>,
    /// The board `board_pose_error` is tested on: the one whose corners the nominal model
    /// misses most.
    pub tested_board: usize,
    y: Vec<f64>,
    w: Vec<f64>,
    g: Vec<u32>,
    n_groups: usize,
    cands: Vec<Candidate>,
}

impl BoardProblem {
    pub fn new(
        camera: Camera,
        boards: Vec<Board>,
        base_from_camera: Isometry3<f64>,
        starts: Vec<Isometry3<f64>>,
        corners: Vec<CornerObs>,
    ) -> Self {
        // Groups: the starts that have corners, numbered in order.
        let mut group_of = vec![u32::MAX; starts.len()];
        let mut n_groups = 0;
        for c in &corners {
            if group_of[c.start] == u32::MAX {
                group_of[c.start] = n_groups as u32;
                n_groups += 1;
            }
        }
        let mut y = Vec::with_capacity(corners.len() * 2);
        let mut g = Vec::with_capacity(corners.len() * 2);
        for c in &corners {
            y.extend_from_slice(&c.detected_px);
            g.extend([group_of[c.start]; 2]);
        }
        let mut p = BoardProblem {
            camera,
            boards,
            base_from_camera,
            starts,
            corners,
            tested_board: 0,
            w: vec![1.0; y.len()],
            y,
            g,
            n_groups,
            cands: candidates(),
        };
        let mut pred = vec![0.0; p.y.len()];
        p.predict(&[], &[], &mut pred);
        // Weights: the inverse of the residuals' robust scatter (u and v alike).
        if let Some(sd) = crate::stats::robust_sd(p.y.iter().zip(&pred).map(|(a, b)| a - b), 1e-3) {
            p.w.iter_mut().for_each(|w| *w = 1.0 / (sd * sd));
        }
        // The board whose mean residual is largest.
        let mut per_board = vec![(0.0, 0usize); p.boards.len()];
        for (k, c) in p.corners.iter().enumerate() {
            let du = p.y[2 * k] - pred[2 * k];
            let dv = p.y[2 * k + 1] - pred[2 * k + 1];
            if du.is_finite() && dv.is_finite() {
                per_board[c.board].0 += (du * du + dv * dv).sqrt();
                per_board[c.board].1 += 1;
            }
        }
        p.tested_board = per_board
            .iter()
            .enumerate()
            .max_by(|a, b| {
                let m = |x: &(f64, usize)| x.0 / x.1.max(1) as f64;
                m(a.1).total_cmp(&m(b.1))
            })
            .map_or(0, |(i, _)| i);
        p
    }

    /// The camera and scene terms of a model.
    pub fn effects_of(&self, effects: &[usize], params: &[f64]) -> (CameraEffects, MountEffects) {
        let mut t = Terms::default();
        let mut k = 0;
        for &e in effects {
            let c = &self.cands[e];
            let n = c.params.len();
            if let Some(s) = effects::spec(&c.name) {
                let mut values = Vec::with_capacity(s.params.len());
                for p in s.params {
                    if p.key == "board" {
                        values.push(self.tested_board as f64);
                    } else {
                        let i = c.params.iter().position(|q| q.key == p.key).unwrap_or(0);
                        values.push(params[k + i]);
                    }
                }
                (s.apply)(&mut t, &values);
            }
            k += n;
        }
        (t.camera, t.vision_pose)
    }

    /// Predicted pixels of every corner under camera and scene terms (NaN behind the camera).
    pub fn predict_with(&self, cam: &CameraEffects, m: &MountEffects, out: &mut [f64]) {
        let lens = cam.true_camera(&self.camera);
        let boards = true_boards(&self.boards, m);
        let mount = true_mount(&self.base_from_camera, cam, m);
        let mut last: Option<(usize, Isometry3<f64>)> = None;
        for (k, c) in self.corners.iter().enumerate() {
            let camera_from_map = match last {
                Some((s, t)) if s == c.start => t,
                _ => {
                    let t = (self.starts[c.start] * mount).inverse();
                    last = Some((c.start, t));
                    t
                }
            };
            let b = &boards[c.board];
            let p: Point3<f64> = b.map_from_board * b.corner_in_board(c.i, c.j);
            let px = lens.project(&(camera_from_map * p).coords);
            let (u, v) = px.map_or((f64::NAN, f64::NAN), |q| (q.x, q.y));
            out[2 * k] = u;
            out[2 * k + 1] = v;
        }
    }

    /// Residuals (detected − predicted, px) under a model, two per corner.
    pub fn residuals(&self, effects: &[usize], params: &[f64]) -> Vec<f64> {
        let mut pred = vec![0.0; self.y.len()];
        self.predict(effects, params, &mut pred);
        self.y.iter().zip(&pred).map(|(a, b)| a - b).collect()
    }

    /// The corners' scatter within images (px, per axis): residuals about each image's
    /// mean, pooled — what is left once a model and each start's pose error are removed.
    pub fn within_image_sd_px(&self, residuals: &[f64]) -> f64 {
        let mut sums: std::collections::BTreeMap<usize, ([f64; 2], usize)> = Default::default();
        for (k, c) in self.corners.iter().enumerate() {
            let e = sums.entry(c.image).or_default();
            e.0[0] += residuals[2 * k];
            e.0[1] += residuals[2 * k + 1];
            e.1 += 1;
        }
        let (mut ss, mut n) = (0.0, 0usize);
        for (k, c) in self.corners.iter().enumerate() {
            let (s, m) = sums[&c.image];
            for a in 0..2 {
                let d = residuals[2 * k + a] - s[a] / m as f64;
                if d.is_finite() {
                    ss += d * d;
                    n += 1;
                }
            }
        }
        let images = sums.len();
        (ss / (n.saturating_sub(2 * images)).max(1) as f64).sqrt()
    }
}

impl Problem for BoardProblem {
    fn data(&self) -> ProblemData<'_> {
        ProblemData {
            observed: &self.y,
            weights: &self.w,
            groups: &self.g,
            n_groups: self.n_groups,
            candidates: &self.cands,
        }
    }

    fn predict(&self, effects: &[usize], params: &[f64], out: &mut [f64]) {
        let (cam, m) = self.effects_of(effects, params);
        self.predict_with(&cam, &m, out);
    }

    fn nests(&self, general: usize, special: usize) -> bool {
        effects::nests(&self.cands[general].name, &self.cands[special].name)
    }

    fn separation_hint(&self, a: usize, b: usize) -> String {
        let c = &self.cands;
        effects::separation_hint(&c[a].name, &c[b].name)
            .map(str::to_string)
            .unwrap_or_else(|| {
                format!(
                    "starts at other distances and headings, where {} and {} move the corners differently",
                    c[a].name, c[b].name
                )
            })
    }
}
