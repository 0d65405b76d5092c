//! Both pipelines on every image (OpenCV at the edge through `fieldcal-vision`; geometry in
//! nalgebra): the seed's, exactly as published, and the improved one (colour blobs, sub-pixel
//! outline, exact sphere back-projection). One image at a time is decoded, in parallel.

use nalgebra::{Matrix3, Vector2, Vector3};
use rayon::prelude::*;

use super::camera::Camera;
use super::extract::{ImageRec, MarkerTrial, PoseRec};
use super::geometry::{fit_sphere, seed_pose, Circle, MarkerPose, SeedPose, SphereFit};
use super::outline::{refine, Colour, RgbView};

/// HSV boxes (OpenCV 8-bit convention) of the two pipelines.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Settings {
    /// The seed's thresholds for its test lighting (section 5: orange (0,150,110)–(25,255,255),
    /// blue (88,100,80)–(138,255,255)).
    pub seed_orange: fieldcal_vision::HsvRange,
    pub seed_blue: fieldcal_vision::HsvRange,
    /// The improved pipeline's masks: wider (an outline needs the whole sphere, also its
    /// shaded side; the sub-pixel step decides the edge, not the mask).
    pub orange: fieldcal_vision::HsvRange,
    pub blue: fieldcal_vision::HsvRange,
    pub min_area_px: f64,
    pub min_circularity: f64,
    /// Which pipelines run (both by default; `fieldcal bench analyze` times each alone).
    pub run_seed: bool,
    pub run_improved: bool,
}

impl Default for Settings {
    fn default() -> Self {
        use fieldcal_vision::HsvRange;
        Settings {
            seed_orange: HsvRange {
                low: [0, 150, 110],
                high: [25, 255, 255],
            },
            seed_blue: HsvRange {
                low: [88, 100, 80],
                high: [138, 255, 255],
            },
            orange: HsvRange {
                low: [0, 90, 40],
                high: [28, 255, 255],
            },
            blue: HsvRange {
                low: [90, 80, 25],
                high: [135, 255, 255],
            },
            min_area_px: 12.0,
            min_circularity: 0.6,
            run_seed: true,
            run_improved: true,
        }
    }
}

/// One sphere in one image, improved pipeline, beside its expectation from the truth through
/// the NOMINAL camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SphereObs {
    pub colour: Colour,
    pub radius_m: f64,
    /// The true centre in the nominal camera frame.
    pub true_centre_in_camera_m: Vector3<f64>,
    /// Expected: the true centre's pixel and the outline cone's radius `fx·tan α`.
    pub expected_axis_px: Option<Vector2<f64>>,
    pub expected_radius_px: f64,
    pub fit: Option<SphereFit>,
    pub detected_axis_px: Option<Vector2<f64>>,
    pub detected_radius_px: f64,
    pub outline_points: usize,
    /// Why it was not found (empty when found).
    pub flag: &'static str,
}

/// Both pipelines on one image.
#[derive(Debug, Clone)]
pub struct ImageResult {
    pub image: usize,
    pub pose: usize,
    pub stamp_ns: u64,
    /// Why the image was not analysed (decode, size, no camera_info), `None` when it was.
    pub skip: Option<String>,
    pub seed: Option<SeedPose>,
    pub seed_circles: usize,
    pub spheres: [SphereObs; 2],
    pub improved: Option<MarkerPose>,
    /// Covariance of the improved midpoint (m²).
    pub improved_cov_m2: Option<Matrix3<f64>>,
    pub truth: MarkerPose,
}

fn truth_in_camera(p: &PoseRec) -> (Vector3<f64>, Vector3<f64>) {
    let cam_from_map = p.map_from_camera.inverse();
    (
        (cam_from_map * p.marker.orange_centre_m).coords,
        (cam_from_map * p.marker.blue_centre_m).coords,
    )
}

/// The truth of a pose: true centres in the nominal camera frame and the marker pose.
pub fn truth_of(p: &PoseRec) -> (Vector3<f64>, Vector3<f64>, MarkerPose) {
    let (o, b) = truth_in_camera(p);
    (o, b, MarkerPose::from_centres(&o, &b))
}

fn expected(camera: &Camera, c: &Vector3<f64>, r: f64) -> (Option<Vector2<f64>>, f64) {
    let d = c.norm();
    let a = (r / d).min(1.0).asin();
    (camera.project(c), camera.fx_px * a.tan())
}

fn blank(colour: Colour, radius_m: f64, c: Vector3<f64>, camera: Option<&Camera>) -> SphereObs {
    let (ea, er) = camera.map_or((None, f64::NAN), |cam| expected(cam, &c, radius_m));
    SphereObs {
        colour,
        radius_m,
        true_centre_in_camera_m: c,
        expected_axis_px: ea,
        expected_radius_px: er,
        fit: None,
        detected_axis_px: None,
        detected_radius_px: f64::NAN,
        outline_points: 0,
        flag: "not analysed",
    }
}

type Detectors = Vec<(Camera, fieldcal_vision::SeedDetector)>;

fn seed_detector<'a>(
    cache: &'a mut Detectors,
    cam: &Camera,
    s: &Settings,
) -> Option<&'a fieldcal_vision::SeedDetector> {
    if let Some(i) = cache.iter().position(|(c, _)| c == cam) {
        return Some(&cache[i].1);
    }
    let k = [
        cam.fx_px, 0.0, cam.cx_px, 0.0, cam.fy_px, cam.cy_px, 0.0, 0.0, 1.0,
    ];
    let d = fieldcal_vision::SeedDetector::new(&fieldcal_vision::SeedConfig {
        width: cam.width_px,
        height: cam.height_px,
        k,
        dist: cam.dist,
        new_k: None,
        orange: s.seed_orange,
        blue: s.seed_blue,
        hough: fieldcal_vision::HoughParams::default(),
    })
    .ok()?;
    cache.push((*cam, d));
    cache.last().map(|(_, d)| d)
}

/// Run both pipelines on every image of a trial held in memory (rayon; one decoded image per
/// worker at a time).
pub fn detect_all(trial: &MarkerTrial, s: &Settings) -> Vec<ImageResult> {
    trial
        .images
        .par_iter()
        .enumerate()
        .map_init(Detectors::new, |cache, (i, img)| {
            detect_one(cache, trial, i, img, s)
        })
        .collect()
}

/// Images decoded per batch of [`detect_recording`], per worker thread.
const BATCH_PER_THREAD: usize = 4;

/// Run both pipelines on every image of `trial` (an index from
/// [`super::extract::load_index`], images without their bytes), reading the bytes from the
/// recording as they come, in batches of a few images per worker: memory stays flat in the
/// number of images (the recording is memory-mapped, not read into memory).
pub fn detect_recording(
    rec: &fieldcal_ingest::recording::Recording,
    trial: &MarkerTrial,
    s: &Settings,
) -> crate::Result<Vec<ImageResult>> {
    use fieldcal_ingest::msgs::{CompressedImage, RosMessage};
    use fieldcal_ingest::trial::topics;
    // Which index entries an image stamp is (stamps may repeat in a foreign file).
    let mut by_stamp: std::collections::HashMap<u64, std::collections::VecDeque<usize>> =
        std::collections::HashMap::new();
    for (i, img) in trial.images.iter().enumerate() {
        by_stamp.entry(img.stamp_ns).or_default().push_back(i);
    }
    let threads = rayon::current_num_threads().max(1);
    let mut pool: Vec<Detectors> = (0..threads).map(|_| Detectors::new()).collect();
    let cap = threads * BATCH_PER_THREAD;
    let mut batch: Vec<(usize, ImageRec)> = Vec::with_capacity(cap);
    let mut out: Vec<ImageResult> = Vec::with_capacity(trial.images.len());
    let run = |batch: &mut Vec<(usize, ImageRec)>,
               pool: &mut Vec<Detectors>,
               out: &mut Vec<ImageResult>| {
        let chunk = batch.len().div_ceil(pool.len()).max(1);
        let parts: Vec<Vec<ImageResult>> = batch
            .par_chunks(chunk)
            .zip(pool.par_iter_mut())
            .map(|(items, cache)| {
                items
                    .iter()
                    .map(|(i, img)| detect_one(cache, trial, *i, img, s))
                    .collect()
            })
            .collect();
        out.extend(parts.into_iter().flatten());
        batch.clear();
    };
    rec.read(|m| {
        if m.channel.topic != topics::IMAGE {
            return;
        }
        // Undecodable messages were counted as skips by the index.
        let Ok(ci) = CompressedImage::from_cdr(m.data, topics::IMAGE) else {
            return;
        };
        let Some(i) = by_stamp
            .get_mut(&ci.header.stamp.to_ns())
            .and_then(|q| q.pop_front())
        else {
            return;
        };
        let mut img = trial.images[i].clone();
        img.data = ci.data;
        batch.push((i, img));
        if batch.len() >= cap {
            run(&mut batch, &mut pool, &mut out);
        }
    })?;
    run(&mut batch, &mut pool, &mut out);
    out.sort_by_key(|r| r.image);
    Ok(out)
}

/// Both pipelines on one image (`i`: its index in `trial.images`).
fn detect_one(
    cache: &mut Detectors,
    trial: &MarkerTrial,
    i: usize,
    img: &ImageRec,
    s: &Settings,
) -> ImageResult {
    {
        {
            let pose = &trial.poses[img.pose];
            let (o, b, truth) = truth_of(pose);
            let m = &pose.marker;
            let cam = img.camera.as_ref();
            let mut r = ImageResult {
                image: i,
                pose: img.pose,
                stamp_ns: img.stamp_ns,
                skip: None,
                seed: None,
                seed_circles: 0,
                spheres: [
                    blank(Colour::Orange, m.orange_radius_m, o, cam),
                    blank(Colour::Blue, m.blue_radius_m, b, cam),
                ],
                improved: None,
                improved_cov_m2: None,
                truth,
            };
            let Some(cam) = cam else {
                r.skip = Some("no camera_info before the image".into());
                return r;
            };
            let frame = match fieldcal_vision::Frame::decode(&img.data, &img.format)
                .and_then(|f| f.expect_size(cam.width_px, cam.height_px).map(|()| f))
            {
                Ok(f) => f,
                Err(e) => {
                    r.skip = Some(e.to_string());
                    return r;
                }
            };
            // The seed pipeline.
            if let Some(det) = seed_detector(cache, cam, s).filter(|_| s.run_seed) {
                if let Ok(found) = det.detect(&frame) {
                    r.seed_circles = found.circles;
                    if let (Some(oc), Some(bc)) = (found.orange, found.blue) {
                        let [f, _, cx, cy] = det.new_camera;
                        let c = |h: fieldcal_vision::HoughCircle| Circle {
                            x_px: h.x_px,
                            y_px: h.y_px,
                            r_px: h.r_px,
                        };
                        r.seed = Some(seed_pose(
                            &c(oc),
                            &c(bc),
                            m.orange_radius_m,
                            m.blue_radius_m,
                            f,
                            cx,
                            cy,
                        ));
                    }
                }
            }
            // The improved pipeline.
            if !s.run_improved {
                return r;
            }
            let rgb = match frame.rgb() {
                Ok(v) => v,
                Err(e) => {
                    r.skip = Some(e.to_string());
                    return r;
                }
            };
            let view = RgbView {
                rgb: &rgb,
                width: cam.width_px as usize,
                height: cam.height_px as usize,
            };
            for (k, range) in [s.orange, s.blue].iter().enumerate() {
                let obs = &mut r.spheres[k];
                obs.flag = "";
                let blobs = match frame.blobs(range, s.min_area_px) {
                    Ok(b) => b,
                    Err(_) => {
                        obs.flag = "mask failed";
                        continue;
                    }
                };
                let Some(blob) = blobs
                    .iter()
                    .filter(|b| b.circularity >= s.min_circularity)
                    .max_by(|a, b| a.area_px.total_cmp(&b.area_px))
                else {
                    obs.flag = if blobs.is_empty() {
                        "no blob"
                    } else {
                        "no round blob"
                    };
                    continue;
                };
                if blob.touches_border {
                    obs.flag = "cut by the image border";
                    continue;
                }
                let pts = refine(&view, obs.colour, &blob.contour_px);
                obs.outline_points = pts.len();
                let rays: Vec<Vector3<f64>> = pts
                    .iter()
                    .map(|p| cam.ray(Vector2::new(p[0], p[1])))
                    .collect();
                match fit_sphere(&rays, obs.radius_m) {
                    Some(fit) => {
                        obs.detected_axis_px = cam.project(&fit.centre_in_camera_m);
                        obs.detected_radius_px = cam.fx_px * fit.half_angle_rad.tan();
                        obs.fit = Some(fit);
                    }
                    None => obs.flag = "outline fit failed",
                }
            }
            if let (Some(fo), Some(fb)) = (r.spheres[0].fit, r.spheres[1].fit) {
                r.improved = Some(MarkerPose::from_centres(
                    &fo.centre_in_camera_m,
                    &fb.centre_in_camera_m,
                ));
                r.improved_cov_m2 = Some((fo.cov_m2 + fb.cov_m2) / 4.0);
            }
            r
        }
    }
}
