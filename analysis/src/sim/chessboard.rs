//! The DTU robot's initial-pose scene (seed 000, chapters 2 and 5): two printed 8×6-square
//! chessboards (7×5 inner corners each) on either side of a 90° corner, seen by the robot's
//! camera from a start near (0.9, 0.9) m facing the corner. Rendered per pixel through the
//! TRUE camera (its intrinsics, distortion, its true place on the robot), the boards at their
//! TRUE poses, then blur, noise and JPEG/PNG as the marker renderer does.
//!
//! Frames: `map` has z up, the corner at its origin, one wall the plane y = 0 (x > 0, the
//! "left" board's), the other x = 0 (y > 0, the "right" board's). A board's frame has its
//! origin at its first inner corner (top-left as seen from the front), x along a row, y down
//! the columns, z into the wall: OpenCV's object frame of a planar target. `base_link` is
//! x forward, y left, z up; `camera_optical_frame` x right, y down, z forward.

use nalgebra::{Isometry3, Point3, Rotation3, Translation3, UnitQuaternion, Vector2, Vector3};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use rayon::prelude::*;
use serde::Deserialize;

use super::effects::MountEffects;
use super::marker::{CameraEffects, RayCache};
use crate::marker::camera::Camera;

/// The DTU camera (setups.toml `[dtu_field_robot]`): 1024×768, f = 1000 px, no distortion
/// modelled.
pub const DTU_K: [[f64; 3]; 3] = [
    [1000.0, 0.0, 511.13],
    [0.0, 1000.0, 371.68],
    [0.0, 0.0, 1.0],
];
/// r_c: the robot centre in the camera frame (x, y, z), eq. 2.4 of the seed.
pub const ROBOT_CENTRE_IN_CAMERA_M: [f64; 3] = [-0.035, 0.0, -0.315];

/// The `[vision_pose]` section of a scenario: where the robot starts, the boards, the image
/// chain. Every start is one segment.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct ChessboardConfig {
    /// Starts (segments); each is drawn around the nominal start.
    pub starts: u32,
    /// Images per start.
    pub images_per_start: u32,
    /// The nominal start of the robot centre (the seed's (0.9, 0.9) m) …
    pub start_m: [f64; 2],
    /// … facing the corner (the seed's −135°).
    pub start_heading_deg: f64,
    /// Starts are moved back along the heading by these distances in turn (different
    /// distances to the boards separate a lateral offset from a yaw).
    pub back_offs_m: Vec<f64>,
    /// Scatter of a start about its nominal place (SD per axis) and heading.
    pub start_scatter_m: f64,
    pub start_scatter_deg: f64,
    /// Height of the camera's optical centre above the floor on its nominal mount.
    pub camera_height_m: f64,
    /// Each board's centre: its distance from the corner along its wall, and its height.
    pub board_offset_m: f64,
    pub board_height_m: f64,
    /// Square size and inner corners (cols along a row, rows down).
    pub square_m: f64,
    pub cols: u32,
    pub rows: u32,
    /// `jpeg` or `png`.
    pub format: String,
    pub jpeg_quality: u8,
    /// Sensor noise (digital numbers, one SD) and optical blur (Gaussian SD, px).
    pub noise_dn: f64,
    pub blur_px: f64,
    /// Illumination (1 = the lab's normal light).
    pub lighting: f64,
    /// How well the rig knows the robot's start (tape): the recorded `/ground_truth/pose`
    /// is the true one moved by this SD per axis …
    pub reference_noise_mm: f64,
    /// … and turned by this SD about the vertical.
    pub reference_noise_deg: f64,
    /// The floor is not flat: the robot truly stands pitched and rolled by this SD at each
    /// start (deg), which the planar recorded pose does not know.
    pub floor_tilt_deg: f64,
}

impl Default for ChessboardConfig {
    fn default() -> Self {
        ChessboardConfig {
            starts: 12,
            images_per_start: 2,
            start_m: [0.9, 0.9],
            start_heading_deg: -135.0,
            back_offs_m: vec![0.0, 0.45],
            start_scatter_m: 0.03,
            start_scatter_deg: 2.0,
            camera_height_m: 0.30,
            board_offset_m: 0.25,
            board_height_m: 0.30,
            square_m: 0.03,
            cols: 7,
            rows: 5,
            format: "jpeg".into(),
            jpeg_quality: 92,
            noise_dn: 2.0,
            blur_px: 0.7,
            lighting: 1.0,
            reference_noise_mm: 1.0,
            reference_noise_deg: 0.05,
            floor_tilt_deg: 0.03,
        }
    }
}

impl ChessboardConfig {
    pub fn check(&self) -> std::result::Result<(), String> {
        super::check_numbers(
            super::effects::VISION_POSE,
            &[
                ("camera_height_m", self.camera_height_m),
                ("board_offset_m", self.board_offset_m),
                ("board_height_m", self.board_height_m),
                ("square_m", self.square_m),
                ("lighting", self.lighting),
            ],
            &[
                ("start_scatter_m", self.start_scatter_m),
                ("start_scatter_deg", self.start_scatter_deg),
                ("noise_dn", self.noise_dn),
                ("blur_px", self.blur_px),
                ("reference_noise_mm", self.reference_noise_mm),
                ("reference_noise_deg", self.reference_noise_deg),
                ("floor_tilt_deg", self.floor_tilt_deg),
            ],
        )?;
        let finite = self.start_m.iter().all(|v| v.is_finite())
            && self.start_heading_deg.is_finite()
            && self.back_offs_m.iter().all(|v| v.is_finite());
        if !finite {
            return Err(
                "[vision_pose] start_m, start_heading_deg and back_offs_m must be finite".into(),
            );
        }
        if self.starts == 0 || self.images_per_start == 0 || self.back_offs_m.is_empty() {
            return Err(
                "[vision_pose] starts, images_per_start and back_offs_m must be non-empty".into(),
            );
        }
        if self.cols < 2 || self.rows < 2 || self.cols > 40 || self.rows > 40 {
            return Err("[vision_pose] cols and rows (inner corners) must be 2–40".into());
        }
        if self.format != "jpeg" && self.format != "png" {
            return Err(format!(
                "[vision_pose] format is `{}`, expected `jpeg` or `png`",
                self.format
            ));
        }
        if !(1..=100).contains(&self.jpeg_quality) {
            return Err("[vision_pose] jpeg_quality must be 1–100".into());
        }
        Ok(())
    }
}

/// One printed board: its inner-corner grid and its pose in `map`.
#[derive(Debug, Clone, PartialEq)]
pub struct Board {
    pub id: String,
    pub cols: u32,
    pub rows: u32,
    pub square_m: f64,
    pub map_from_board: Isometry3<f64>,
}

impl Board {
    /// Inner corner (i along the row, j down), in the board frame.
    pub fn corner_in_board(&self, i: u32, j: u32) -> Point3<f64> {
        Point3::new(i as f64 * self.square_m, j as f64 * self.square_m, 0.0)
    }

    /// Every inner corner in `map`, row-major (the order detectors return).
    pub fn corners_in_map(&self) -> Vec<Point3<f64>> {
        (0..self.rows)
            .flat_map(|j| (0..self.cols).map(move |i| (i, j)))
            .map(|(i, j)| self.map_from_board * self.corner_in_board(i, j))
            .collect()
    }

    /// The board's centre (the middle of its inner-corner grid) in the board frame.
    pub fn centre_in_board(&self) -> Point3<f64> {
        Point3::new(
            (self.cols - 1) as f64 * self.square_m / 2.0,
            (self.rows - 1) as f64 * self.square_m / 2.0,
            0.0,
        )
    }

    /// The board moved by (dx, dy) in `map` and turned by `dyaw` about the vertical through
    /// its centre.
    pub fn moved(&self, dx_m: f64, dy_m: f64, dyaw_rad: f64) -> Board {
        let c = self.map_from_board * self.centre_in_board();
        let turn = Isometry3::from_parts(
            Translation3::new(c.x + dx_m, c.y + dy_m, c.z),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), dyaw_rad),
        ) * Isometry3::from_parts(
            Translation3::new(-c.x, -c.y, -c.z),
            UnitQuaternion::identity(),
        );
        Board {
            map_from_board: turn * self.map_from_board,
            ..self.clone()
        }
    }
}

/// The two boards as placed (nominal: what `environment.json` records).
pub fn nominal_boards(cfg: &ChessboardConfig) -> Vec<Board> {
    let w = (cfg.cols - 1) as f64 * cfg.square_m / 2.0;
    let h = (cfg.rows - 1) as f64 * cfg.square_m / 2.0;
    let d = cfg.board_offset_m;
    let z = cfg.board_height_m;
    // (id, centre, board x axis in map); y is down, z = x × y into the wall.
    let specs = [
        (
            "left",
            Vector3::new(d, 0.0, z),
            Vector3::new(-1.0, 0.0, 0.0),
        ),
        (
            "right",
            Vector3::new(0.0, d, z),
            Vector3::new(0.0, 1.0, 0.0),
        ),
    ];
    specs
        .iter()
        .map(|(id, centre, x)| {
            let y = -Vector3::z();
            let zb = x.cross(&y);
            let r = Rotation3::from_basis_unchecked(&[*x, y, zb]);
            let origin = centre - x * w - y * h;
            Board {
                id: id.to_string(),
                cols: cfg.cols,
                rows: cfg.rows,
                square_m: cfg.square_m,
                map_from_board: Isometry3::from_parts(
                    Translation3::from(origin),
                    UnitQuaternion::from_rotation_matrix(&r),
                ),
            }
        })
        .collect()
}

/// The boards where they truly are, given where they were recorded (`board_pose_error`
/// moves one).
pub fn true_boards(recorded: &[Board], m: &MountEffects) -> Vec<Board> {
    let mut b = recorded.to_vec();
    if let Some(x) = b.get_mut(m.board) {
        *x = x.moved(m.board_dx_m, m.board_dy_m, m.board_dyaw_rad);
    }
    b
}

/// The nominal mount: `base_link` → `camera_optical_frame` (r_c and the camera's height).
pub fn base_from_camera(camera_height_m: f64) -> Isometry3<f64> {
    let r = ROBOT_CENTRE_IN_CAMERA_M;
    // Optical axes in base_link: x right = −y, y down = −z, z forward = x.
    let rot = Rotation3::from_basis_unchecked(&[-Vector3::y(), -Vector3::z(), Vector3::x()]);
    // The robot centre sits at r_c in the camera: the camera at −r_c (x, z) from it.
    Isometry3::from_parts(
        Translation3::new(-r[2], r[0], camera_height_m),
        UnitQuaternion::from_rotation_matrix(&rot),
    )
}

/// The true mount: the nominal one (`n`) moved by the lateral/height offsets (in base_link)
/// and turned by the camera's pitch/yaw (in its optical frame).
pub fn true_mount(n: &Isometry3<f64>, cam: &CameraEffects, m: &MountEffects) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(n.translation.vector + Vector3::new(0.0, m.lateral_m, m.height_m)),
        n.rotation * UnitQuaternion::from_rotation_matrix(&cam.nominal_from_true()),
    )
}

/// The robot's `base_link` in `map` at (x, y, heading).
pub fn map_from_base(x_m: f64, y_m: f64, heading_rad: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(x_m, y_m, 0.0),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), heading_rad),
    )
}

/// The DTU camera as calibrated (no distortion).
pub fn dtu_camera() -> Camera {
    Camera::new(1024, 768, DTU_K, [0.0; 5]).expect("the seed's calibration is valid")
}

/// One board as the renderer sees it: pose and the per-corner print displacement of this
/// image (board metres; empty: none).
struct Printed<'a> {
    board: &'a Board,
    board_from_map: Isometry3<f64>,
    normal_in_map: Vector3<f64>,
    origin_in_map: Vector3<f64>,
    displacement_m: Vec<[f64; 2]>,
}

impl Printed<'_> {
    /// Is the print black at board coordinates (s, u)? `None` outside the paper.
    fn black(&self, s: f64, u: f64) -> Option<bool> {
        let b = self.board;
        let sq = b.square_m;
        let (cols, rows) = (b.cols as i64, b.rows as i64);
        // The paper: one square of white margin around the (cols+1)×(rows+1) squares.
        if s < -2.0 * sq
            || u < -2.0 * sq
            || s > (cols + 1) as f64 * sq
            || u > (rows + 1) as f64 * sq
        {
            return None;
        }
        if s < -sq || u < -sq || s >= cols as f64 * sq || u >= rows as f64 * sq {
            return Some(false);
        }
        let (a0, b0) = ((s / sq).floor() as i64, (u / sq).floor() as i64);
        let (fs, fu) = (s / sq - a0 as f64, u / sq - b0 as f64);
        let (mut a, mut bb) = (a0, b0);
        if !self.displacement_m.is_empty() {
            let d = |i: i64, j: i64| -> [f64; 2] {
                if (0..cols).contains(&i) && (0..rows).contains(&j) {
                    self.displacement_m[(j * cols + i) as usize]
                } else {
                    [0.0, 0.0]
                }
            };
            let lerp = |p: f64, q: f64, t: f64| p + (q - p) * t;
            let xl = a0 as f64 * sq + lerp(d(a0, b0)[0], d(a0, b0 + 1)[0], fu);
            let xr = (a0 + 1) as f64 * sq + lerp(d(a0 + 1, b0)[0], d(a0 + 1, b0 + 1)[0], fu);
            let yt = b0 as f64 * sq + lerp(d(a0, b0)[1], d(a0 + 1, b0)[1], fs);
            let yb = (b0 + 1) as f64 * sq + lerp(d(a0, b0 + 1)[1], d(a0 + 1, b0 + 1)[1], fs);
            a += i64::from(s >= xr) - i64::from(s < xl);
            bb += i64::from(u >= yb) - i64::from(u < yt);
        }
        Some((a + bb).rem_euclid(2) == 0)
    }
}

/// Render one image as packed linear RGB rows (0–255 before noise): the true camera at
/// `map_from_camera` (its rays in `cache`), the boards, the two walls and the floor.
fn render(
    cache: &RayCache,
    map_from_camera: &Isometry3<f64>,
    printed: &[Printed<'_>],
    gain: f64,
) -> Vec<f32> {
    let cam = &cache.camera;
    let (w, h) = (cam.width_px as usize, cam.height_px as usize);
    let rot = map_from_camera.rotation;
    let o = map_from_camera.translation.vector;
    // Nearest hit along a ray from the camera: (grey level, on a board's squares).
    let shade = |dir_cam: &Vector3<f64>| -> (f64, bool) {
        let d = rot * dir_cam;
        let mut best = f64::INFINITY;
        let mut value = 0.55;
        let mut on_board = false;
        for p in printed {
            let den = d.dot(&p.normal_in_map);
            if den.abs() < 1e-9 {
                continue;
            }
            let t = (p.origin_in_map - o).dot(&p.normal_in_map) / den;
            if t <= 0.0 || t >= best {
                continue;
            }
            let q = p.board_from_map * Point3::from(o + d * t);
            let sq = p.board.square_m;
            let (cols, rows) = (p.board.cols as f64, p.board.rows as f64);
            if q.x < -2.0 * sq
                || q.y < -2.0 * sq
                || q.x > (cols + 1.0) * sq
                || q.y > (rows + 1.0) * sq
            {
                continue;
            }
            best = t;
            on_board = true;
            value = match p.black(q.x, q.y) {
                Some(true) => 0.07,
                _ => 0.86,
            };
        }
        // Walls y = 0 (x > 0) and x = 0 (y > 0), floor z = 0: behind the boards (a board
        // turned on its wall is printed on it, never hidden in it).
        if on_board {
            return (value, true);
        }
        let mut consider = |t: f64, v: f64| {
            if t > 0.0 && t < best {
                best = t;
                value = v;
                on_board = false;
            }
        };
        if d.y.abs() > 1e-9 {
            let t = -o.y / d.y;
            let p = o + d * t;
            if p.x >= 0.0 && p.z >= 0.0 {
                consider(t, 0.62 + 0.06 * (super::marker::texture(p.x, p.z) - 0.5));
            }
        }
        if d.x.abs() > 1e-9 {
            let t = -o.x / d.x;
            let p = o + d * t;
            if p.y >= 0.0 && p.z >= 0.0 {
                consider(t, 0.58 + 0.06 * (super::marker::texture(p.y, p.z) - 0.5));
            }
        }
        if d.z < -1e-9 {
            let t = -o.z / d.z;
            let p = o + d * t;
            consider(t, 0.40 + 0.12 * (super::marker::texture(p.x, p.y) - 0.5));
        }
        (value, on_board)
    };
    let mut img = vec![0f32; w * h * 3];
    img.par_chunks_mut(w * 3).enumerate().for_each(|(v, row)| {
        for u in 0..w {
            let dir = cache.ray_at(u, v);
            let (mut value, on_board) = shade(&dir);
            if on_board {
                // Anti-aliased: 3×3 samples with their own rays.
                let mut acc = 0.0;
                for sy in 0..3 {
                    for sx in 0..3 {
                        let px = Vector2::new(
                            u as f64 + (sx as f64 - 1.0) / 3.0,
                            v as f64 + (sy as f64 - 1.0) / 3.0,
                        );
                        acc += shade(&cam.ray(px)).0;
                    }
                }
                value = acc / 9.0;
            }
            let g = (value * gain) as f32;
            row[u * 3..u * 3 + 3].copy_from_slice(&[g, g, g]);
        }
    });
    img
}

/// The `environment.json` of a `vision_pose` trial: the boards as tape-measured.
pub fn environment_json(cfg: &ChessboardConfig) -> serde_json::Value {
    let boards: Vec<serde_json::Value> = nominal_boards(cfg)
        .iter()
        .map(|b| {
            let t = b.map_from_board.translation.vector;
            let q = b.map_from_board.rotation.quaternion();
            serde_json::json!({
                "id": b.id,
                "type": "chessboard",
                "cols": b.cols,
                "rows": b.rows,
                "square_m": b.square_m,
                "position_m": [t.x, t.y, t.z],
                "orientation_xyzw": [q.i, q.j, q.k, q.w],
            })
        })
        .collect();
    serde_json::json!({
        "frame": "map",
        "walls": [
            {"id": "left", "a": [0.0, 0.0], "b": [3.0, 0.0]},
            {"id": "right", "a": [0.0, 0.0], "b": [0.0, 3.0]}
        ],
        "landmarks": boards,
    })
}

fn pose_msg(m: &Isometry3<f64>) -> fieldcal_ingest::msgs::Pose {
    use fieldcal_ingest::msgs::{Point, Pose, Quaternion};
    let q = m.rotation.quaternion();
    Pose {
        position: Point {
            x: m.translation.x,
            y: m.translation.y,
            z: m.translation.z,
        },
        orientation: Quaternion {
            x: q.i,
            y: q.j,
            z: q.k,
            w: q.w,
        },
    }
}

/// Start `k` of a trial: the robot's true `base_link` in `map` (scattered about the nominal
/// start moved back by `back_offs_m[k]`, standing pitched and rolled by the floor), the pose
/// the rig records (planar, with the tape's error), and the back-off.
pub fn draw_start(
    cfg: &ChessboardConfig,
    k: u32,
    rng: &mut ChaCha8Rng,
) -> (Isometry3<f64>, Isometry3<f64>, f64) {
    let mut g = |sd: f64| {
        if sd > 0.0 {
            Normal::new(0.0, sd).expect("finite sd").sample(rng)
        } else {
            0.0
        }
    };
    let h0 = cfg.start_heading_deg.to_radians();
    let back = cfg.back_offs_m[k as usize % cfg.back_offs_m.len()];
    let heading = h0 + g(cfg.start_scatter_deg.to_radians());
    let (x, y) = (
        cfg.start_m[0] - back * h0.cos() + g(cfg.start_scatter_m),
        cfg.start_m[1] - back * h0.sin() + g(cfg.start_scatter_m),
    );
    let floor = cfg.floor_tilt_deg.to_radians();
    let (pitch, roll) = (g(floor), g(floor));
    let truth = map_from_base(x, y, heading) * UnitQuaternion::from_euler_angles(roll, pitch, 0.0);
    let (tn, rn) = (
        cfg.reference_noise_mm / 1000.0,
        cfg.reference_noise_deg.to_radians(),
    );
    let recorded = map_from_base(x + g(tn), y + g(tn), heading + g(rn));
    (truth, recorded, back)
}

/// Simulate a `vision_pose` trial: `/tf_static` (the nominal mount), then per start a
/// `segment_start`, the recorded `base_link` pose on `/ground_truth/pose`, `images_per_start`
/// images at 5 fps each with its (nominal) `camera_info`, and `segment_end`.
pub fn simulate(
    cfg: &ChessboardConfig,
    cam_fx: &CameraEffects,
    mount: &MountEffects,
    rng: &mut ChaCha8Rng,
    t0_ns: u64,
    out: &mut dyn FnMut(fieldcal_ingest::record::Item),
) {
    use super::{event, message, NS};
    use fieldcal_ingest::msgs::{Header, PoseStamped, TfMessage, Transform, TransformStamped};
    use fieldcal_ingest::trial::{topics, TrialEvent};
    let nominal = dtu_camera();
    let cache = RayCache::new(cam_fx.true_camera(&nominal));
    let (w, h) = (nominal.width_px, nominal.height_px);
    let boards = true_boards(&nominal_boards(cfg), mount);
    let mount_nominal = base_from_camera(cfg.camera_height_m);
    let base_from_true = true_mount(&mount_nominal, cam_fx, mount);
    let mut t = t0_ns + NS / 2;
    let p = pose_msg(&mount_nominal);
    out(message(
        topics::TF_STATIC,
        t,
        &TfMessage {
            transforms: vec![TransformStamped {
                header: Header::new(t, "base_link"),
                child_frame_id: "camera_optical_frame".into(),
                transform: Transform {
                    translation: fieldcal_ingest::msgs::Vector3 {
                        x: p.position.x,
                        y: p.position.y,
                        z: p.position.z,
                    },
                    rotation: p.orientation,
                },
            }],
        },
    ));
    t += NS / 2;
    let gain = 255.0 * cfg.lighting * (1.0 + cam_fx.lighting_gain);
    let frame_dt = NS / 5;
    for k in 0..cfg.starts {
        let segment = k + 1;
        let (truth, recorded, back) = draw_start(cfg, k, rng);
        let mut start = TrialEvent::start(segment);
        if let TrialEvent::SegmentStart { extra, .. } = &mut start {
            extra.insert("start".into(), k.into());
            extra.insert("back_off_m".into(), back.into());
        }
        out(event(t, &start));
        out(message(
            topics::GROUND_TRUTH,
            t + NS / 10,
            &PoseStamped {
                header: Header::new(t + NS / 10, "map"),
                pose: pose_msg(&recorded),
            },
        ));
        let map_from_camera = truth * base_from_true;
        let camera_from_map = map_from_camera.inverse();
        let mut ts = t + NS / 5;
        for _ in 0..cfg.images_per_start {
            let noise_px = mount.corner_noise_px;
            let printed: Vec<Printed<'_>> = boards
                .iter()
                .map(|b| {
                    let depth = (camera_from_map * (b.map_from_board * b.centre_in_board()))
                        .coords
                        .norm();
                    let sd_m = noise_px * depth / nominal.fx_px;
                    let displacement_m = if sd_m > 0.0 {
                        let n = Normal::new(0.0, sd_m).expect("finite sd");
                        (0..b.cols * b.rows)
                            .map(|_| [n.sample(rng), n.sample(rng)])
                            .collect()
                    } else {
                        Vec::new()
                    };
                    Printed {
                        board: b,
                        board_from_map: b.map_from_board.inverse(),
                        normal_in_map: b.map_from_board.rotation * Vector3::z(),
                        origin_in_map: b.map_from_board.translation.vector,
                        displacement_m,
                    }
                })
                .collect();
            let mut img = render(&cache, &map_from_camera, &printed, gain);
            let rgb = super::marker::finish(
                &mut img,
                w as usize,
                h as usize,
                cfg.blur_px,
                cfg.noise_dn,
                rng,
            );
            let data = super::marker::encode(&rgb, w, h, &cfg.format, cfg.jpeg_quality);
            super::marker::emit_frame(out, &nominal, ts, &cfg.format, data);
            ts += frame_dt;
        }
        out(event(ts, &TrialEvent::SegmentEnd { segment }));
        t = ts + NS / 2;
        let _: f64 = rng.gen(); // one draw between starts keeps streams apart
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_mount_puts_the_robot_centre_at_r_c_and_boards_face_the_start() {
        let m = base_from_camera(0.3);
        let centre_in_camera = m.inverse() * Point3::origin();
        let r = ROBOT_CENTRE_IN_CAMERA_M;
        assert!(
            (centre_in_camera.x - r[0]).abs() < 1e-12,
            "{centre_in_camera}"
        );
        assert!(
            (centre_in_camera.z - r[2]).abs() < 1e-12,
            "{centre_in_camera}"
        );
        // From the nominal start every corner of both boards projects inside the image.
        let cfg = ChessboardConfig::default();
        let cam = dtu_camera();
        let map_from_camera = map_from_base(0.9, 0.9, (-135f64).to_radians()) * m;
        for b in nominal_boards(&cfg) {
            for p in b.corners_in_map() {
                let px = cam
                    .project(&(map_from_camera.inverse() * p).coords)
                    .expect("in front");
                assert!(
                    px.x > 20.0 && px.x < 1004.0 && px.y > 20.0 && px.y < 748.0,
                    "{} {px}",
                    b.id
                );
            }
            // The board's z axis points into its wall (away from the robot).
            let n = b.map_from_board.rotation * Vector3::z();
            let to_board = (b.map_from_board * b.centre_in_board()).coords
                - map_from_camera.translation.vector;
            assert!(n.dot(&to_board) > 0.0, "{}", b.id);
        }
    }

    #[test]
    fn a_moved_board_turns_about_its_centre() {
        let cfg = ChessboardConfig::default();
        let b = &nominal_boards(&cfg)[1];
        let m = b.moved(0.01, -0.02, 0.1);
        let c0 = b.map_from_board * b.centre_in_board();
        let c1 = m.map_from_board * m.centre_in_board();
        assert!(((c1 - c0) - Vector3::new(0.01, -0.02, 0.0)).norm() < 1e-12);
        let yaw = (m.map_from_board.rotation * b.map_from_board.rotation.inverse()).scaled_axis();
        assert!((yaw - Vector3::new(0.0, 0.0, 0.1)).norm() < 1e-12, "{yaw}");
    }
}
