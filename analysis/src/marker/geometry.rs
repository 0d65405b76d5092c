//! The geometry of a sphere seen by a camera, and the two-sphere marker's pose, in nalgebra
//! (no OpenCV): the exact back-projection of a sphere from its outline, the expected outline
//! from the truth, the seed's formulas (eqs. 4.5–4.9) and wrap-aware angles.

use nalgebra::{Matrix3, Vector2, Vector3};

use super::camera::Camera;

/// Wrap an angle in degrees into (−180, 180].
pub fn wrap_deg(a: f64) -> f64 {
    let mut w = a % 360.0;
    if w <= -180.0 {
        w += 360.0;
    } else if w > 180.0 {
        w -= 360.0;
    }
    w
}

/// A sphere located from its outline: the cone of rays tangent to the sphere has its axis
/// through the centre and half-angle `asin(R / distance)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SphereFit {
    pub centre_in_camera_m: Vector3<f64>,
    pub half_angle_rad: f64,
    /// RMS of the outline rays' angular residuals (radians).
    pub rms_rad: f64,
    /// Covariance of the centre (m²), from the residual scatter.
    pub cov_m2: Matrix3<f64>,
    /// Outline rays used (after the outlier pass).
    pub used: usize,
}

/// Fit the tangent cone to unit outline rays `u_i` of a sphere of radius `radius_m`: every
/// tangent ray satisfies `u_i · axis = cos α`, i.e. `u_i · w = 1` with `w = axis / cos α`,
/// which is linear in `w`. One pass drops rays more than 4 robust SDs off, then refits.
/// `None` with fewer than 5 rays or a degenerate outline.
pub fn fit_sphere(rays: &[Vector3<f64>], radius_m: f64) -> Option<SphereFit> {
    let solve = |keep: &dyn Fn(usize) -> bool| -> Option<(Vector3<f64>, usize)> {
        let mut ata = Matrix3::zeros();
        let mut atb = Vector3::zeros();
        let mut n = 0;
        for (i, u) in rays.iter().enumerate() {
            if keep(i) {
                ata += u * u.transpose();
                atb += u;
                n += 1;
            }
        }
        if n < 5 {
            return None;
        }
        let w = ata.try_inverse()? * atb;
        w.iter().all(|v| v.is_finite()).then_some((w, n))
    };
    let (w0, _) = solve(&|_| true)?;
    let res0: Vec<f64> = rays.iter().map(|u| u.dot(&w0) - 1.0).collect();
    let mut abs: Vec<f64> = res0.iter().map(|r| r.abs()).collect();
    abs.sort_by(|a, b| a.total_cmp(b));
    let mad = abs[abs.len() / 2].max(1e-12) * 1.4826;
    let (w, used) = solve(&|i| res0[i].abs() <= 4.0 * mad)?;
    let norm = w.norm();
    if norm <= 1.0 {
        return None; // cos α ≥ 1: no cone
    }
    let cos_a = 1.0 / norm;
    let sin_a = (1.0 - cos_a * cos_a).sqrt();
    let axis = w / norm;
    let dist = radius_m / sin_a;
    let centre = axis * dist;
    // Residuals in angle: d(u·axis)/dα = −sin α.
    let mut ata = Matrix3::zeros();
    let mut ss = 0.0;
    for (i, u) in rays.iter().enumerate() {
        if res0[i].abs() <= 4.0 * mad {
            let r = u.dot(&w) - 1.0;
            ss += r * r;
            ata += u * u.transpose();
        }
    }
    let dof = (used as f64 - 3.0).max(1.0);
    let sigma2 = ss / dof;
    let cov_w = ata.try_inverse()? * sigma2;
    // centre = w/|w| · R / sqrt(1 − 1/|w|²) = R w / sqrt(|w|² − 1): its Jacobian in w.
    let s = (norm * norm - 1.0).sqrt();
    let j = (Matrix3::identity() / s - w * w.transpose() / (s * s * s)) * radius_m;
    Some(SphereFit {
        centre_in_camera_m: centre,
        half_angle_rad: sin_a.asin(),
        rms_rad: (ss / used as f64).sqrt() / sin_a,
        cov_m2: j * cov_w * j.transpose(),
        used,
    })
}

/// `n` points of the true outline of a sphere (centre in the camera frame) through `camera`;
/// empty when the camera is inside the sphere or it is behind the camera.
pub fn sphere_outline_px(
    camera: &Camera,
    centre_in_camera_m: &Vector3<f64>,
    radius_m: f64,
    n: usize,
) -> Vec<Vector2<f64>> {
    let d = centre_in_camera_m.norm();
    if d <= radius_m || centre_in_camera_m.z <= 0.0 {
        return Vec::new();
    }
    let axis = centre_in_camera_m / d;
    let sin_a = radius_m / d;
    let cos_a = (1.0 - sin_a * sin_a).sqrt();
    let helper = if axis.x.abs() < 0.9 {
        Vector3::x()
    } else {
        Vector3::y()
    };
    let e1 = axis.cross(&helper).normalize();
    let e2 = axis.cross(&e1);
    (0..n)
        .filter_map(|k| {
            let t = std::f64::consts::TAU * k as f64 / n as f64;
            let u = axis * cos_a + (e1 * t.cos() + e2 * t.sin()) * sin_a;
            camera.project(&u)
        })
        .collect()
}

/// The marker's pose seen from the camera: the distance to the midpoint of the two centres
/// and the direction from the orange to the blue centre as a yaw about the camera's vertical
/// (`atan2(z, x)`, the seed's θ, wrapped) and an elevation above the camera's horizontal
/// plane (`atan2(−y, √(x² + z²))`; y points down).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MarkerPose {
    pub distance_m: f64,
    pub yaw_deg: f64,
    pub elevation_deg: f64,
}

impl MarkerPose {
    pub fn from_centres(
        orange_in_camera_m: &Vector3<f64>,
        blue_in_camera_m: &Vector3<f64>,
    ) -> Self {
        let mid = (orange_in_camera_m + blue_in_camera_m) / 2.0;
        let d = blue_in_camera_m - orange_in_camera_m;
        MarkerPose {
            distance_m: mid.norm(),
            yaw_deg: d.z.atan2(d.x).to_degrees(),
            elevation_deg: (-d.y).atan2(d.x.hypot(d.z)).to_degrees(),
        }
    }
}

/// A circle found in an (undistorted) image: centre and radius in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Circle {
    pub x_px: f64,
    pub y_px: f64,
    pub r_px: f64,
}

/// What the seed pipeline reports for one image (eqs. 4.5–4.9, exactly as published):
/// per-sphere distance `R·f / r_px`, the centre `((u − cx)·Z/f, (v − cy)·Z/f, Z)` with Z that
/// distance, θ = atan2(z, x) and ψ = atan2(y, x) of the orange→blue vector, φ = 0, and
/// R = Rz(ψ) Ry(θ) Rx(φ). Angles unwrapped as the seed printed them, in (−180, 180].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SeedPose {
    pub orange_in_camera_m: Vector3<f64>,
    pub blue_in_camera_m: Vector3<f64>,
    pub distance_m: f64,
    pub rot_y_deg: f64,
    pub rot_z_deg: f64,
    pub rotation: Matrix3<f64>,
}

/// The seed's pose from its two circles on the image undistorted with the new camera matrix
/// `(f, cx, cy)`.
pub fn seed_pose(
    orange: &Circle,
    blue: &Circle,
    orange_radius_m: f64,
    blue_radius_m: f64,
    f_px: f64,
    cx_px: f64,
    cy_px: f64,
) -> SeedPose {
    let centre = |c: &Circle, r_m: f64| {
        let z = r_m * f_px / c.r_px.max(1e-9);
        Vector3::new((c.x_px - cx_px) * z / f_px, (c.y_px - cy_px) * z / f_px, z)
    };
    let o = centre(orange, orange_radius_m);
    let b = centre(blue, blue_radius_m);
    let d = b - o;
    let theta = d.z.atan2(d.x);
    let psi = d.y.atan2(d.x);
    let (phi, (st, ct), (sp, cp)) = (0.0f64, theta.sin_cos(), psi.sin_cos());
    let (sf, cf) = phi.sin_cos();
    let rz = Matrix3::new(cp, -sp, 0.0, sp, cp, 0.0, 0.0, 0.0, 1.0);
    let ry = Matrix3::new(ct, 0.0, st, 0.0, 1.0, 0.0, -st, 0.0, ct);
    let rx = Matrix3::new(1.0, 0.0, 0.0, 0.0, cf, -sf, 0.0, sf, cf);
    SeedPose {
        orange_in_camera_m: o,
        blue_in_camera_m: b,
        distance_m: ((o + b) / 2.0).norm(),
        rot_y_deg: theta.to_degrees(),
        rot_z_deg: psi.to_degrees(),
        rotation: rz * ry * rx,
    }
}

/// A binomial proportion with its Wilson 95 % interval.
pub fn wilson95(successes: usize, n: usize) -> (f64, f64, f64) {
    if n == 0 {
        return (f64::NAN, 0.0, 1.0);
    }
    let z = 1.959_963_984_540_054_f64;
    let nf = n as f64;
    let p = successes as f64 / nf;
    let denom = 1.0 + z * z / nf;
    let centre = (p + z * z / (2.0 * nf)) / denom;
    let half = z * (p * (1.0 - p) / nf + z * z / (4.0 * nf * nf)).sqrt() / denom;
    (p, (centre - half).max(0.0), (centre + half).min(1.0))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cone_fit_recovers_a_sphere_from_its_true_outline() {
        let cam = crate::sim::marker::capra_camera();
        for centre in [
            Vector3::new(0.0, 0.0, 0.3),
            Vector3::new(0.25, -0.1, 0.6),
            Vector3::new(-0.3, 0.12, 1.2),
        ] {
            let px = sphere_outline_px(&cam, &centre, 0.02, 64);
            let rays: Vec<_> = px.iter().map(|p| cam.ray(*p)).collect();
            let fit = fit_sphere(&rays, 0.02).unwrap();
            assert!(
                (fit.centre_in_camera_m - centre).norm() < 1e-7,
                "{centre:?} → {:?}",
                fit.centre_in_camera_m
            );
        }
    }

    #[test]
    fn angles_wrap_and_the_seed_formula_is_the_naive_one() {
        assert!((wrap_deg(364.62) - 4.62).abs() < 1e-9);
        assert_eq!(wrap_deg(-180.0), 180.0);
        let o = Circle {
            x_px: 500.0,
            y_px: 300.0,
            r_px: 40.0,
        };
        let b = Circle {
            x_px: 650.0,
            y_px: 300.0,
            r_px: 25.0,
        };
        let p = seed_pose(&o, &b, 0.02, 0.0125, 730.0, 600.0, 350.0);
        // Both at the same depth (R/r equal): the vector is along x, θ = ψ = 0.
        assert!((p.orange_in_camera_m.z - 0.365).abs() < 1e-12);
        assert!(p.rot_y_deg.abs() < 1e-9 && p.rot_z_deg.abs() < 1e-9);
        let (r, lo, hi) = wilson95(29, 90);
        assert!((r - 0.3222).abs() < 1e-3 && lo < r && hi > r && lo > 0.2 && hi < 0.45);
    }
}
