//! The pinhole camera with plumb_bob distortion (the `sensor_msgs/CameraInfo` model), in
//! nalgebra: projection of points in the camera optical frame (z forward, x right, y down) to
//! pixels and back. The renderer inverts the TRUE camera per pixel; the estimators undistort
//! with the NOMINAL one.

use fieldcal_ingest::msgs::CameraInfo;
use nalgebra::{Matrix2, Vector2, Vector3};

/// Intrinsics and plumb_bob distortion `[k1, k2, p1, p2, k3]`. Invariant: `fx`, `fy` > 0 and
/// every value finite (checked by [`Camera::new`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    pub width_px: u32,
    pub height_px: u32,
    pub fx_px: f64,
    pub fy_px: f64,
    pub cx_px: f64,
    pub cy_px: f64,
    pub dist: [f64; 5],
}

impl Camera {
    pub fn new(
        width_px: u32,
        height_px: u32,
        k: [[f64; 3]; 3],
        dist: [f64; 5],
    ) -> std::result::Result<Self, String> {
        let c = Camera {
            width_px,
            height_px,
            fx_px: k[0][0],
            fy_px: k[1][1],
            cx_px: k[0][2],
            cy_px: k[1][2],
            dist,
        };
        let finite = [c.fx_px, c.fy_px, c.cx_px, c.cy_px]
            .iter()
            .chain(dist.iter())
            .all(|v| v.is_finite());
        if !finite || c.fx_px <= 0.0 || c.fy_px <= 0.0 {
            return Err("camera matrix and distortion must be finite with fx, fy > 0".into());
        }
        if width_px == 0 || height_px == 0 {
            return Err("image size must be non-zero".into());
        }
        Ok(c)
    }

    /// The camera of a `CameraInfo` (plumb_bob, 5 coefficients; fewer are padded with zeros;
    /// `rational_polynomial` and others are refused).
    pub fn from_info(info: &CameraInfo) -> std::result::Result<Self, String> {
        let model = info.distortion_model.as_str();
        if !(model == "plumb_bob" || (model.is_empty() && info.d.iter().all(|v| *v == 0.0))) {
            return Err(format!(
                "field `distortion_model` is `{model}`, only `plumb_bob` is supported"
            ));
        }
        if info.d.len() > 5 {
            return Err(format!(
                "field `d` has {} coefficients, plumb_bob has 5",
                info.d.len()
            ));
        }
        let mut d = [0.0; 5];
        d[..info.d.len()].copy_from_slice(&info.d);
        let k = info.k;
        Camera::new(
            info.width,
            info.height,
            [[k[0], k[1], k[2]], [k[3], k[4], k[5]], [k[6], k[7], k[8]]],
            d,
        )
    }

    /// The `CameraInfo` message of this camera (`frame`, stamp left to the caller).
    pub fn to_info(&self, frame: &str) -> CameraInfo {
        let mut info = CameraInfo {
            width: self.width_px,
            height: self.height_px,
            distortion_model: "plumb_bob".into(),
            d: self.dist.to_vec(),
            k: [
                self.fx_px, 0.0, self.cx_px, 0.0, self.fy_px, self.cy_px, 0.0, 0.0, 1.0,
            ],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [
                self.fx_px, 0.0, self.cx_px, 0.0, 0.0, self.fy_px, self.cy_px, 0.0, 0.0, 0.0, 1.0,
                0.0,
            ],
            ..Default::default()
        };
        info.header.frame_id = frame.into();
        info
    }

    /// Distort a point of the normalized plane (x/z, y/z).
    pub fn distort(&self, n: Vector2<f64>) -> Vector2<f64> {
        let [k1, k2, p1, p2, k3] = self.dist;
        let (x, y) = (n.x, n.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        Vector2::new(
            x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x),
            y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y,
        )
    }

    /// The Jacobian of [`Camera::distort`] at `n`.
    fn distort_jacobian(&self, n: Vector2<f64>) -> Matrix2<f64> {
        let [k1, k2, p1, p2, k3] = self.dist;
        let (x, y) = (n.x, n.y);
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
        // d radial / d r2
        let dr = k1 + r2 * (2.0 * k2 + 3.0 * r2 * k3);
        Matrix2::new(
            radial + 2.0 * x * x * dr + 2.0 * p1 * y + 6.0 * p2 * x,
            2.0 * x * y * dr + 2.0 * p1 * x + 2.0 * p2 * y,
            2.0 * x * y * dr + 2.0 * p1 * x + 2.0 * p2 * y,
            radial + 2.0 * y * y * dr + 6.0 * p1 * y + 2.0 * p2 * x,
        )
    }

    /// Normalized-plane point → pixel.
    pub fn normalized_to_pixel(&self, n: Vector2<f64>) -> Vector2<f64> {
        let d = self.distort(n);
        Vector2::new(self.fx_px * d.x + self.cx_px, self.fy_px * d.y + self.cy_px)
    }

    /// A point in the camera optical frame → pixel; `None` behind the camera.
    pub fn project(&self, p_in_camera: &Vector3<f64>) -> Option<Vector2<f64>> {
        if p_in_camera.z <= 1e-9 {
            return None;
        }
        Some(self.normalized_to_pixel(Vector2::new(
            p_in_camera.x / p_in_camera.z,
            p_in_camera.y / p_in_camera.z,
        )))
    }

    /// Pixel → normalized-plane point, inverting the distortion by Newton's method (converges
    /// in a few steps inside the image for any calibration a real lens has).
    pub fn pixel_to_normalized(&self, px: Vector2<f64>) -> Vector2<f64> {
        let target = Vector2::new(
            (px.x - self.cx_px) / self.fx_px,
            (px.y - self.cy_px) / self.fy_px,
        );
        let mut n = target;
        for _ in 0..20 {
            let r = self.distort(n) - target;
            if r.norm_squared() < 1e-24 {
                break;
            }
            match self.distort_jacobian(n).try_inverse() {
                Some(j) => n -= j * r,
                None => break,
            }
        }
        n
    }

    /// The unit ray in the camera optical frame through a pixel.
    pub fn ray(&self, px: Vector2<f64>) -> Vector3<f64> {
        let n = self.pixel_to_normalized(px);
        Vector3::new(n.x, n.y, 1.0).normalize()
    }

    /// The camera with the focal lengths scaled by `1 + scale`.
    pub fn with_focal_scale(mut self, scale: f64) -> Self {
        self.fx_px *= 1.0 + scale;
        self.fy_px *= 1.0 + scale;
        self
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn capra() -> Camera {
        crate::sim::marker::capra_camera()
    }

    #[test]
    fn pixel_ray_round_trip_over_the_whole_image() {
        let c = capra();
        let mut worst: f64 = 0.0;
        for v in (0..720).step_by(37) {
            for u in (0..1280).step_by(41) {
                let px = Vector2::new(u as f64, v as f64);
                let back = c.project(&c.ray(px)).unwrap();
                worst = worst.max((back - px).norm());
            }
        }
        assert!(worst < 1e-8, "round trip error {worst} px");
    }

    #[test]
    fn camera_info_round_trip() {
        let c = capra();
        assert_eq!(
            Camera::from_info(&c.to_info("camera_optical_frame")).unwrap(),
            c
        );
        let mut bad = c.to_info("x");
        bad.distortion_model = "equidistant".into();
        assert!(Camera::from_info(&bad)
            .unwrap_err()
            .contains("distortion_model"));
    }
}
