//! OpenCV at the edge of the camera domains (`fieldcal-analysis` with its default feature
//! `vision`): decode a compressed image, the seed's circle detector (undistort with the new
//! camera matrix, HoughCircles, HSV thresholds), and colour blobs with sub-pixel outline points
//! for the improved pipeline. Results are plain Rust values in pixel coordinates of the
//! image as recorded (distorted) unless a name says otherwise; the geometry and statistics
//! live in `fieldcal-analysis` (nalgebra), testable without OpenCV.

pub mod chessboard;

pub use chessboard::{find_chessboards, project, solve_ippe, solve_pnp, PnpSolution};

use opencv::core::{self, Mat, Point, Scalar, Size, Vector};
use opencv::prelude::*;
use opencv::{calib3d, imgcodecs, imgproc};

/// What can go wrong at the OpenCV edge.
#[derive(Debug, thiserror::Error)]
pub enum VisionError {
    /// The bytes are not an image OpenCV can decode (corrupt or truncated JPEG/PNG).
    #[error("image does not decode ({format}, {bytes} bytes)")]
    Decode { format: String, bytes: usize },
    /// The decoded image does not have the size the camera_info states.
    #[error("image is {width}x{height}, the camera_info says {expected_width}x{expected_height}")]
    Size {
        width: u32,
        height: u32,
        expected_width: u32,
        expected_height: u32,
    },
    /// Unusable geometric input: point sets of different lengths, too few points, a
    /// non-finite value, a chessboard pattern too small, or points a solver finds degenerate.
    #[error("points: {reason}")]
    Points { reason: String },
    #[error("OpenCV: {0}")]
    OpenCv(#[from] opencv::Error),
}

pub type Result<T> = std::result::Result<T, VisionError>;

/// An inclusive HSV box in OpenCV's 8-bit convention (H 0–180, S and V 0–255).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HsvRange {
    pub low: [u8; 3],
    pub high: [u8; 3],
}

/// JPEG or PNG bytes decoded by OpenCV with `flag`, required to be of type `typ`; `format`
/// only names the input in errors.
fn imdecode(bytes: &[u8], format: &str, flag: i32, typ: i32) -> Result<Mat> {
    let bad = || VisionError::Decode {
        format: format.to_string(),
        bytes: bytes.len(),
    };
    if bytes.is_empty() {
        return Err(bad());
    }
    let buf = Vector::<u8>::from_slice(bytes);
    let m = imgcodecs::imdecode(&buf, flag).map_err(|_| bad())?;
    if m.empty() || m.typ() != typ {
        return Err(bad());
    }
    Ok(m)
}

/// A decoded colour image (8-bit BGR, as OpenCV decodes it).
pub struct Frame {
    bgr: Mat,
}

impl Frame {
    /// Decode JPEG or PNG bytes; `format` only names the input in errors.
    pub fn decode(bytes: &[u8], format: &str) -> Result<Frame> {
        Ok(Frame {
            bgr: imdecode(bytes, format, imgcodecs::IMREAD_COLOR, core::CV_8UC3)?,
        })
    }

    pub fn width(&self) -> u32 {
        self.bgr.cols() as u32
    }

    pub fn height(&self) -> u32 {
        self.bgr.rows() as u32
    }

    /// Check the size against the camera's.
    pub fn expect_size(&self, width: u32, height: u32) -> Result<()> {
        if self.width() != width || self.height() != height {
            return Err(VisionError::Size {
                width: self.width(),
                height: self.height(),
                expected_width: width,
                expected_height: height,
            });
        }
        Ok(())
    }

    /// The pixels as packed RGB rows (for the pure-Rust outline refinement).
    pub fn rgb(&self) -> Result<Vec<u8>> {
        let mut rgb = Mat::default();
        imgproc::cvt_color(&self.bgr, &mut rgb, imgproc::COLOR_BGR2RGB, 0)?;
        Ok(rgb.data_bytes()?.to_vec())
    }

    /// Colour blobs: the external contours of the HSV mask of each range (opened by a 3×3
    /// ellipse), largest first, each with its contour pixels, area and circularity. Blobs
    /// smaller than `min_area_px` are dropped.
    pub fn blobs(&self, range: &HsvRange, min_area_px: f64) -> Result<Vec<Blob>> {
        let mut hsv = Mat::default();
        imgproc::cvt_color(&self.bgr, &mut hsv, imgproc::COLOR_BGR2HSV, 0)?;
        blobs_of(&hsv, range, min_area_px)
    }
}

fn blobs_of(hsv: &Mat, range: &HsvRange, min_area_px: f64) -> Result<Vec<Blob>> {
    let s = |v: [u8; 3]| Scalar::new(v[0] as f64, v[1] as f64, v[2] as f64, 0.0);
    let mut mask = Mat::default();
    core::in_range(hsv, &s(range.low), &s(range.high), &mut mask)?;
    let kernel = imgproc::get_structuring_element(
        imgproc::MORPH_ELLIPSE,
        Size::new(3, 3),
        Point::new(-1, -1),
    )?;
    let mut opened = Mat::default();
    imgproc::morphology_ex(
        &mask,
        &mut opened,
        imgproc::MORPH_OPEN,
        &kernel,
        Point::new(-1, -1),
        1,
        core::BORDER_CONSTANT,
        imgproc::morphology_default_border_value()?,
    )?;
    let mut contours = Vector::<Vector<Point>>::new();
    imgproc::find_contours(
        &opened,
        &mut contours,
        imgproc::RETR_EXTERNAL,
        imgproc::CHAIN_APPROX_NONE,
        Point::new(0, 0),
    )?;
    let mut out = Vec::new();
    for c in contours.iter() {
        let area = imgproc::contour_area(&c, false)?;
        if area < min_area_px {
            continue;
        }
        let perimeter = imgproc::arc_length(&c, true)?;
        let touches_border = c
            .iter()
            .any(|p| p.x <= 0 || p.y <= 0 || p.x >= hsv.cols() - 1 || p.y >= hsv.rows() - 1);
        out.push(Blob {
            contour_px: c.iter().map(|p| [p.x, p.y]).collect(),
            area_px: area,
            circularity: if perimeter > 0.0 {
                4.0 * std::f64::consts::PI * area / (perimeter * perimeter)
            } else {
                0.0
            },
            touches_border,
        });
    }
    out.sort_by(|a, b| b.area_px.total_cmp(&a.area_px));
    Ok(out)
}

/// One connected region of a colour mask.
#[derive(Debug, Clone, PartialEq)]
pub struct Blob {
    /// The outer contour, pixel centres of the mask's boundary pixels.
    pub contour_px: Vec<[i32; 2]>,
    pub area_px: f64,
    /// 4π·area / perimeter² (1 for a disc).
    pub circularity: f64,
    /// Part of the contour is on the image border (the outline is cut).
    pub touches_border: bool,
}

/// The seed's Hough parameters (its code is not published; these are OpenCV's tutorial
/// values for HOUGH_GRADIENT after a 5×5 median blur).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HoughParams {
    pub dp: f64,
    pub min_dist_px: f64,
    pub canny_high: f64,
    pub accumulator: f64,
    pub min_radius_px: i32,
    pub max_radius_px: i32,
}

impl Default for HoughParams {
    fn default() -> Self {
        HoughParams {
            dp: 1.0,
            min_dist_px: 20.0,
            canny_high: 100.0,
            accumulator: 30.0,
            min_radius_px: 3,
            max_radius_px: 300,
        }
    }
}

/// A circle (centre, radius) in pixels of the undistorted image.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HoughCircle {
    pub x_px: f64,
    pub y_px: f64,
    pub r_px: f64,
}

/// The seed pipeline's detector for one calibration: the undistortion maps to the new camera
/// matrix are computed once.
pub struct SeedDetector {
    map1: Mat,
    map2: Mat,
    width: u32,
    height: u32,
    orange: HsvRange,
    blue: HsvRange,
    hough: HoughParams,
    /// The new camera matrix `[fx, fy, cx, cy]` the undistorted image has.
    pub new_camera: [f64; 4],
}

/// What the seed detector found in one image: the first Hough circle whose centre pixel is
/// in each colour's HSV box (as the seed checks each circle in turn).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct SeedCircles {
    pub orange: Option<HoughCircle>,
    pub blue: Option<HoughCircle>,
    /// Circles Hough returned.
    pub circles: usize,
}

/// What the seed pipeline is set up with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SeedConfig {
    pub width: u32,
    pub height: u32,
    /// Camera matrix, row-major 3×3.
    pub k: [f64; 9],
    /// plumb_bob `[k1, k2, p1, p2, k3]`.
    pub dist: [f64; 5],
    /// The new camera matrix to undistort to (`None`: OpenCV's optimal new camera matrix
    /// with alpha 1, as in its calibration tutorial the seed followed).
    pub new_k: Option<[f64; 9]>,
    pub orange: HsvRange,
    pub blue: HsvRange,
    pub hough: HoughParams,
}

impl SeedDetector {
    pub fn new(cfg: &SeedConfig) -> Result<Self> {
        let SeedConfig {
            width,
            height,
            k,
            dist,
            new_k,
            orange,
            blue,
            hough,
        } = *cfg;
        let km = Mat::new_rows_cols_with_data(3, 3, &k)?.try_clone()?;
        let dm = Mat::new_rows_cols_with_data(1, 5, &dist)?.try_clone()?;
        let size = Size::new(width as i32, height as i32);
        let nk = match new_k {
            Some(n) => Mat::new_rows_cols_with_data(3, 3, &n)?.try_clone()?,
            None => calib3d::get_optimal_new_camera_matrix(&km, &dm, size, 1.0, size, None, false)?,
        };
        let at = |m: &Mat, r: i32, c: i32| -> Result<f64> { Ok(*m.at_2d::<f64>(r, c)?) };
        let new_camera = [
            at(&nk, 0, 0)?,
            at(&nk, 1, 1)?,
            at(&nk, 0, 2)?,
            at(&nk, 1, 2)?,
        ];
        let mut map1 = Mat::default();
        let mut map2 = Mat::default();
        calib3d::init_undistort_rectify_map(
            &km,
            &dm,
            &Mat::default(),
            &nk,
            size,
            core::CV_16SC2,
            &mut map1,
            &mut map2,
        )?;
        Ok(SeedDetector {
            map1,
            map2,
            width,
            height,
            orange,
            blue,
            hough,
            new_camera,
        })
    }

    /// Run the seed pipeline on one frame.
    pub fn detect(&self, frame: &Frame) -> Result<SeedCircles> {
        frame.expect_size(self.width, self.height)?;
        let mut und = Mat::default();
        imgproc::remap(
            &frame.bgr,
            &mut und,
            &self.map1,
            &self.map2,
            imgproc::INTER_LINEAR,
            core::BORDER_CONSTANT,
            Scalar::all(0.0),
        )?;
        let mut gray = Mat::default();
        imgproc::cvt_color(&und, &mut gray, imgproc::COLOR_BGR2GRAY, 0)?;
        let mut blurred = Mat::default();
        imgproc::median_blur(&gray, &mut blurred, 5)?;
        let mut hsv = Mat::default();
        imgproc::cvt_color(&und, &mut hsv, imgproc::COLOR_BGR2HSV, 0)?;
        let mut circles = Vector::<core::Vec3f>::new();
        let h = &self.hough;
        imgproc::hough_circles(
            &blurred,
            &mut circles,
            imgproc::HOUGH_GRADIENT,
            h.dp,
            h.min_dist_px,
            h.canny_high,
            h.accumulator,
            h.min_radius_px,
            h.max_radius_px,
        )?;
        let mut out = SeedCircles {
            circles: circles.len(),
            ..Default::default()
        };
        for c in circles.iter() {
            let (x, y, r) = (c[0] as f64, c[1] as f64, c[2] as f64);
            let (xi, yi) = (x.round() as i32, y.round() as i32);
            if xi < 0 || yi < 0 || xi >= hsv.cols() || yi >= hsv.rows() {
                continue;
            }
            let p = *hsv.at_2d::<core::Vec3b>(yi, xi)?;
            let inside = |r: &HsvRange| (0..3).all(|i| p[i] >= r.low[i] && p[i] <= r.high[i]);
            let circle = HoughCircle {
                x_px: x,
                y_px: y,
                r_px: r,
            };
            if out.orange.is_none() && inside(&self.orange) {
                out.orange = Some(circle);
            } else if out.blue.is_none() && inside(&self.blue) {
                out.blue = Some(circle);
            }
        }
        Ok(out)
    }
}

/// A grey image, row-major 8-bit (`px[row * width + col]`).
#[derive(Debug, Clone, PartialEq)]
pub struct GreyImage {
    pub width: u32,
    pub height: u32,
    pub px: Vec<u8>,
}

impl GreyImage {
    fn mat(&self) -> Result<Mat> {
        if self.px.len() != (self.width * self.height) as usize || self.width == 0 {
            return Err(VisionError::Points {
                reason: format!(
                    "a {}x{} grey image needs {} pixels, has {}",
                    self.width,
                    self.height,
                    self.width * self.height,
                    self.px.len()
                ),
            });
        }
        let m = Mat::new_rows_cols_with_data(self.height as i32, self.width as i32, &self.px)?;
        Ok(m.try_clone()?)
    }

    fn of(m: &Mat) -> Result<GreyImage> {
        Ok(GreyImage {
            width: m.cols() as u32,
            height: m.rows() as u32,
            px: m.data_bytes()?.to_vec(),
        })
    }

    /// Decode JPEG or PNG bytes (grey or colour) to grey; `format` only names the input in
    /// errors.
    pub fn decode(bytes: &[u8], format: &str) -> Result<GreyImage> {
        GreyImage::of(&imdecode(
            bytes,
            format,
            imgcodecs::IMREAD_GRAYSCALE,
            core::CV_8UC1,
        )?)
    }

    /// Contrast Limited Adaptive Histogram Equalization (OpenCV's CLAHE) with `clip_limit`
    /// and a `tiles` × `tiles` grid.
    pub fn clahe(&self, clip_limit: f64, tiles: i32) -> Result<GreyImage> {
        let mut c = imgproc::create_clahe(clip_limit, Size::new(tiles, tiles))?;
        let mut out = Mat::default();
        c.apply(&self.mat()?, &mut out)?;
        GreyImage::of(&out)
    }

    /// Resized to `width` × `height` by pixel-area averaging (OpenCV INTER_AREA).
    pub fn resized(&self, width: u32, height: u32) -> Result<GreyImage> {
        if (width, height) == (self.width, self.height) {
            return Ok(self.clone());
        }
        let mut out = Mat::default();
        imgproc::resize(
            &self.mat()?,
            &mut out,
            Size::new(width as i32, height as i32),
            0.0,
            0.0,
            imgproc::INTER_AREA,
        )?;
        GreyImage::of(&out)
    }
}

/// The number of threads OpenCV's own parallel loops may use (benchmarks on one core).
pub fn set_threads(n: i32) -> Result<()> {
    core::set_num_threads(n)?;
    Ok(())
}

/// Encode packed RGB rows as PNG through OpenCV (tests of the decoder's inputs).
pub fn encode_png_rgb(width: u32, height: u32, rgb: &[u8]) -> Result<Vec<u8>> {
    let m = Mat::new_rows_cols_with_data(height as i32, (width * 3) as i32, rgb)?;
    let m = m.reshape(3, height as i32)?;
    let mut bgr = Mat::default();
    imgproc::cvt_color(&m, &mut bgr, imgproc::COLOR_RGB2BGR, 0)?;
    debug_assert_eq!(bgr.cols() as u32, width);
    let mut buf = Vector::<u8>::new();
    imgcodecs::imencode(".png", &bgr, &mut buf, &Vector::new())?;
    Ok(buf.to_vec())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grey_images_decode_equalize_and_resize() {
        let (w, h) = (72u32, 58u32);
        // A dim gradient: CLAHE widens its grey-level spread.
        let rgb: Vec<u8> = (0..w * h)
            .flat_map(|i| {
                let v = (60 + (i % w) / 4 + (i / w) / 8) as u8;
                [v, v, v]
            })
            .collect();
        let png = encode_png_rgb(w, h, &rgb).unwrap();
        let g = GreyImage::decode(&png, "png").unwrap();
        assert_eq!((g.width, g.height, g.px[0], g.px[71]), (w, h, 60, 77));
        let spread =
            |g: &GreyImage| *g.px.iter().max().unwrap() as i32 - *g.px.iter().min().unwrap() as i32;
        let eq = g.clahe(2.0, 4).unwrap();
        // Clip limit 2 bounds the gain; the spread still grows by a fifth at least.
        assert!(
            spread(&eq) * 10 > spread(&g) * 12,
            "{} vs {}",
            spread(&eq),
            spread(&g)
        );
        let small = g.resized(36, 29).unwrap();
        assert_eq!(
            (small.width, small.height, small.px.len()),
            (36, 29, 36 * 29)
        );
        assert!(GreyImage::decode(&png[..40], "png").is_err());
        let bad = GreyImage {
            width: 3,
            height: 3,
            px: vec![0; 4],
        };
        assert!(bad.clahe(2.0, 2).is_err());
    }

    #[test]
    fn corrupt_bytes_are_a_decode_error_and_a_blob_is_found() {
        assert!(matches!(
            Frame::decode(b"\xff\xd8\xff\xe0garbage", "jpeg"),
            Err(VisionError::Decode { .. })
        ));
        assert!(matches!(
            Frame::decode(&[], "png"),
            Err(VisionError::Decode { .. })
        ));
        // An orange disc of radius 20 px on grey.
        let (w, h) = (120u32, 90u32);
        let mut rgb = vec![128u8; (w * h * 3) as usize];
        for y in 0..h {
            for x in 0..w {
                let (dx, dy) = (x as f64 - 60.0, y as f64 - 45.0);
                if dx * dx + dy * dy < 400.0 {
                    let i = ((y * w + x) * 3) as usize;
                    rgb[i..i + 3].copy_from_slice(&[255, 120, 0]);
                }
            }
        }
        let png = encode_png_rgb(w, h, &rgb).unwrap();
        let f = Frame::decode(&png, "png").unwrap();
        assert_eq!((f.width(), f.height()), (w, h));
        assert!(f.expect_size(640, 480).is_err());
        let orange = HsvRange {
            low: [0, 100, 60],
            high: [25, 255, 255],
        };
        let b = f.blobs(&orange, 10.0).unwrap();
        assert_eq!(b.len(), 1);
        // The contour runs through boundary pixel centres: the area of a disc of r − ½.
        let expected = std::f64::consts::PI * 19.5f64.powi(2);
        assert!(
            (b[0].area_px - expected).abs() < 25.0,
            "area {}",
            b[0].area_px
        );
        assert!(b[0].circularity > 0.85 && !b[0].touches_border);
    }
}

#[cfg(test)]
mod seed_tests {
    use super::*;

    #[test]
    fn the_optimal_new_camera_matrix_of_the_seed_calibration() {
        let d = SeedDetector::new(&SeedConfig {
            width: 1280,
            height: 720,
            k: [746.09, 0.0, 611.06, 0.0, 746.32, 357.96, 0.0, 0.0, 1.0],
            dist: [0.1253, -0.252, -0.001, -0.009, 0.111],
            new_k: None,
            orange: HsvRange {
                low: [0, 150, 110],
                high: [25, 255, 255],
            },
            blue: HsvRange {
                low: [88, 100, 80],
                high: [138, 255, 255],
            },
            hough: HoughParams::default(),
        })
        .unwrap();
        // The seed printed fx 730.62, fy 718.50, cx 590.99, cy 355.76 (eq. 4.3): alpha 1
        // reproduces it within about a pixel, so the seed pipeline undistorts as the seed did.
        let printed = [730.62, 718.50, 590.99, 355.76];
        for (got, want) in d.new_camera.iter().zip(printed) {
            assert!(
                (got - want).abs() < 1.5,
                "{:?} vs {printed:?}",
                d.new_camera
            );
        }
    }
}
