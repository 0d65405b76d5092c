//! The forward model of the improved pipeline's detections, for the engine: each pose's
//! spheres (mean over its images) as three observations (outline-cone axis u, v and radius,
//! pixels through the NOMINAL camera), predicted by sending the true sphere's outline through
//! the camera the effects describe (the renderer's own `CameraEffects`) and reading it back
//! exactly as the pipeline does (nominal undistortion, cone fit). With no effect the
//! prediction is the truth through the nominal camera.

use nalgebra::{Vector2, Vector3};

use super::camera::Camera;
use super::detect::ImageResult;
use super::geometry::{fit_sphere, sphere_outline_px};
use crate::discovery::{Candidate, Problem, ProblemData};
use crate::sim::effects::{self, CAMERA};
use crate::sim::marker::CameraEffects;

/// The camera candidates the detections can show (the geometric ones; `lighting_gain` moves
/// no outline, it is read from detection rates).
pub fn candidates() -> Vec<Candidate> {
    effects::of_domain(CAMERA)
        .iter()
        .filter(|s| s.geometric)
        .map(|s| s.candidate(0.0))
        .collect()
}

/// One sphere of one pose: the truth and the mean detection.
#[derive(Debug, Clone, Copy)]
pub struct SphereRow {
    pub pose: usize,
    pub sphere: usize,
    pub radius_m: f64,
    pub true_centre_in_camera_m: Vector3<f64>,
    pub images: usize,
}

/// The detections of a set of trials as the engine's problem (one camera: the nominal
/// calibration of the first image).
pub struct MarkerProblem {
    pub camera: Camera,
    pub rows: Vec<SphereRow>,
    /// The engine's group of each pose (`u32::MAX`: no sphere found in it).
    pub group_of_pose: Vec<u32>,
    y: Vec<f64>,
    w: Vec<f64>,
    g: Vec<u32>,
    n_groups: usize,
    cands: Vec<Candidate>,
}

/// Axis u, v and radius (px) of a sphere's outline as the pipeline reads it, when the true
/// camera is `fx` applied to `nominal`.
pub fn predict_one(nominal: &Camera, fx: &CameraEffects, c: &Vector3<f64>, r: f64) -> [f64; 3] {
    let truth = fx.true_camera(nominal);
    let c_true = fx.nominal_from_true().inverse() * c;
    let d = c_true.norm();
    // The inflated outline cone of the renderer: α + bias/f.
    let a = (r / d).min(1.0).asin() + fx.radius_bias_px / truth.fx_px;
    let r_eff = d * a.clamp(1e-6, 1.5).sin();
    let px = sphere_outline_px(&truth, &c_true, r_eff, 24);
    let rays: Vec<Vector3<f64>> = px.iter().map(|p| nominal.ray(*p)).collect();
    match fit_sphere(&rays, r) {
        Some(f) => {
            let axis = nominal
                .project(&f.centre_in_camera_m)
                .unwrap_or(Vector2::new(f64::NAN, f64::NAN));
            [axis.x, axis.y, nominal.fx_px * f.half_angle_rad.tan()]
        }
        None => [f64::NAN; 3],
    }
}

/// A sphere's centre re-estimated with camera effects applied (first order, from the
/// pipeline's cone through the nominal camera): the cone axis pixel is sent back through the
/// camera `fx` describes and turned into the nominal frame; the half-angle is read with the
/// true focal length and the radius bias removed.
pub fn compensate(
    nominal: &Camera,
    fx: &CameraEffects,
    fit: &super::geometry::SphereFit,
    radius_m: f64,
) -> Option<Vector3<f64>> {
    let axis_px = nominal.project(&fit.centre_in_camera_m)?;
    let r_px = nominal.fx_px * fit.half_angle_rad.tan();
    let t = fx.true_camera(nominal);
    let axis = fx.nominal_from_true() * t.ray(axis_px);
    let alpha = (r_px / t.fx_px).atan() - fx.radius_bias_px / t.fx_px;
    (alpha > 1e-6).then(|| axis * (radius_m / alpha.sin()))
}

impl MarkerProblem {
    /// `results` from every trial, with a pose index made unique across trials by the caller
    /// (`pose_offset` per trial). Poses where a sphere was found in no image give no row.
    pub fn new(camera: Camera, results: &[(usize, &ImageResult)], n_poses: usize) -> Self {
        // (sum u, sum v, sum r, n, truth centre, radius) per (pose, sphere)
        let mut acc: Vec<[(f64, f64, f64, usize); 2]> = vec![[(0.0, 0.0, 0.0, 0); 2]; n_poses];
        let mut truth: Vec<[(Vector3<f64>, f64); 2]> = vec![[(Vector3::zeros(), 0.0); 2]; n_poses];
        for (pose, r) in results {
            for (k, s) in r.spheres.iter().enumerate() {
                truth[*pose][k] = (s.true_centre_in_camera_m, s.radius_m);
                if let (Some(a), true) = (s.detected_axis_px, s.detected_radius_px.is_finite()) {
                    let e = &mut acc[*pose][k];
                    e.0 += a.x;
                    e.1 += a.y;
                    e.2 += s.detected_radius_px;
                    e.3 += 1;
                }
            }
        }
        let mut rows = Vec::new();
        let (mut y, mut w, mut g) = (Vec::new(), Vec::new(), Vec::new());
        let mut group_of = vec![u32::MAX; n_poses];
        let mut n_groups = 0;
        for pose in 0..n_poses {
            for k in 0..2 {
                let (su, sv, sr, n) = acc[pose][k];
                if n == 0 {
                    continue;
                }
                if group_of[pose] == u32::MAX {
                    group_of[pose] = n_groups as u32;
                    n_groups += 1;
                }
                let nf = n as f64;
                rows.push(SphereRow {
                    pose,
                    sphere: k,
                    radius_m: truth[pose][k].1,
                    true_centre_in_camera_m: truth[pose][k].0,
                    images: n,
                });
                for v in [su / nf, sv / nf, sr / nf] {
                    y.push(v);
                    w.push(nf);
                    g.push(group_of[pose]);
                }
            }
        }
        let mut p = MarkerProblem {
            camera,
            rows,
            group_of_pose: group_of,
            y,
            w,
            g,
            n_groups,
            cands: candidates(),
        };
        p.weigh_by_scatter();
        p
    }

    /// Axis rows scatter with the rig's pose error (degrees of aim: pixels), radius rows with
    /// its distance error (a fraction of a pixel): each of the three kinds is weighted by the
    /// inverse of its robust scatter about its median in the nominal model, so neither
    /// drowns the other. (A constant offset, e.g. a principal-point shift, does not inflate
    /// the scatter; the weights only scale rows, the fitted model is unchanged.)
    fn weigh_by_scatter(&mut self) {
        let mut pred = vec![0.0; self.y.len()];
        self.predict(&[], &[], &mut pred);
        for kind in 0..3 {
            let residuals = (kind..self.y.len()).step_by(3).map(|i| self.y[i] - pred[i]);
            let Some(sd) = crate::stats::robust_sd(residuals, 1e-3) else {
                continue;
            };
            for i in (kind..self.y.len()).step_by(3) {
                self.w[i] /= sd * sd;
            }
        }
    }

    /// The camera effects of a model.
    pub fn effects_of(&self, effects: &[usize], params: &[f64]) -> CameraEffects {
        effects::terms_of(&self.cands, effects, params).0.camera
    }
}

impl Problem for MarkerProblem {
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
        let fx = self.effects_of(effects, params);
        for (i, row) in self.rows.iter().enumerate() {
            let p = predict_one(
                &self.camera,
                &fx,
                &row.true_centre_in_camera_m,
                row.radius_m,
            );
            out[3 * i..3 * i + 3].copy_from_slice(&p);
        }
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
                    "poses that put the marker at other places in the image and at other distances, where {} and {} move the outline differently",
                    c[a].name, c[b].name
                )
            })
    }
}
