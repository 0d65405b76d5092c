//! The `topological` trial (seed 003, Bellotto et al.): the office laboratory, entry and
//! corridor of [`super::floorplan`], mapped node by node (12 snapshots turning clockwise on
//! each node: one `panorama` segment per node), then driven (`route` segments among the nodes,
//! `spin` segments turning in place on one) with odometry, gyro, ground truth and images.
//!
//! What differs between mapping and runs is where the catalogue acts: the panoramas start
//! `compass_offset` off the map's zero direction; during the runs the camera may sit
//! `camera_height_change` higher, a door may be open (`door_state_change`), people walk about
//! (`occluders`), the light differs (`lighting_gain`), and chairs are always moved a little
//! (dynamic content the seed met, not an effect). Odometry integrates the true motion through
//! the odometry catalogue (`distance_scale`, `gyro_scale`, `gyro_bias`, `heading_drift`): the
//! robot follows its route truly (it is guided), its odometry errs.

use fieldcal_ingest::msgs::{Header, Imu, Odometry, Pose, PoseStamped};
use fieldcal_ingest::record::Item;
use fieldcal_ingest::trial::{topics, PathType, TrialEvent};
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::{Deserialize, Serialize};

use super::effects::{EffectSet, OdometryEffects, SceneEffects};
use super::floorplan::{self, FloorPlan, Intrinsics, Person, SceneState, View};
use super::{event, message, NS};
use crate::marker::camera::Camera;

/// One drive of the run plan.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct RoutePlan {
    /// `lab_loop` (nodes 1–8 and back to 1, fig. 13a), `lab_corridor` (1 → 15 → 1 through
    /// the entry, fig. 18; both doors open), `spin` (turns in place on `node`, fig. 12) or
    /// `sweep` (straight through `node` facing `heading_deg`, from `sweep_m` behind it to
    /// `sweep_m` in front: the digital-zoom test of figs. 14 and 15; nobody walks about).
    pub route: String,
    /// Rounds of the route (full turns for `spin`).
    #[serde(default = "one")]
    pub rounds: usize,
    /// How far beside the node centres the route passes (m, towards +x +y); 0 = through them.
    #[serde(default)]
    pub off_centre_m: f64,
    /// The node of a `spin` or `sweep`.
    #[serde(default = "first_node")]
    pub node: String,
    /// A spin turns clockwise (as the mapping does) unless this is set.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub counter_clockwise: bool,
    /// A sweep's view direction (map, degrees CCW from +x) and half length (m).
    #[serde(default)]
    pub heading_deg: f64,
    #[serde(default = "one_m")]
    pub sweep_m: f64,
    /// This drive's speed (m/s); the trial's `speed_mps` when not given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub speed_mps: Option<f64>,
}

fn one_m() -> f64 {
    1.0
}

impl Default for RoutePlan {
    fn default() -> Self {
        RoutePlan {
            route: "lab_loop".into(),
            rounds: 1,
            off_centre_m: 0.0,
            node: first_node(),
            counter_clockwise: false,
            heading_deg: 0.0,
            sweep_m: one_m(),
            speed_mps: None,
        }
    }
}

fn one() -> usize {
    1
}
fn first_node() -> String {
    "1".into()
}

/// The nodes of a route, in order.
pub fn route_nodes(route: &str) -> Option<Vec<&'static str>> {
    match route {
        "lab_loop" => Some(vec!["1", "2", "3", "4", "5", "6", "7", "8", "1"]),
        "lab_corridor" => Some(vec![
            "1", "2", "3", "9", "10", "11", "12", "13", "14", "15", "14", "13", "12", "11", "10",
            "9", "3", "2", "1",
        ]),
        "spin" | "sweep" => Some(vec![]),
        _ => None,
    }
}

/// The `[topological]` section of a scenario.
#[derive(Debug, Clone, PartialEq, Deserialize, Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct TopologicalConfig {
    /// Seed of the plan's textures and furniture (the building; the trial's seed draws the rest).
    pub plan_seed: u64,
    pub image_w: usize,
    pub image_h: usize,
    pub hfov_deg: f64,
    /// Rays per pixel along each axis.
    pub supersample: usize,
    /// `png` or `jpeg`.
    pub format: String,
    pub noise_dn: f64,
    pub camera_height_m: f64,
    /// The nodes mapped (ids); empty = every node of the plan.
    pub map_nodes: Vec<String>,
    pub snapshots: usize,
    pub snapshot_step_deg: f64,
    /// Each snapshot after the first stops within ± this of its step mark (uniform).
    pub step_jitter_deg: f64,
    /// How far from the node centre the robot stands while mapping (SD, m), and how far its
    /// first snapshot is turned from the zero direction (SD, deg).
    pub placement_sigma_m: f64,
    pub start_heading_sigma_deg: f64,
    /// Odometry and gyro rate; images and ground truth at `image_hz`.
    pub rate_hz: f64,
    pub image_hz: f64,
    pub speed_mps: f64,
    pub turn_deg_per_s: f64,
    pub gyro_noise_deg_per_s: f64,
    /// Chairs moved between mapping and runs by up to this (m, uniform per axis).
    pub chair_moves_m: f64,
    pub runs: Vec<RoutePlan>,
}

impl Default for TopologicalConfig {
    fn default() -> Self {
        TopologicalConfig {
            plan_seed: 3,
            image_w: 72,
            image_h: 58,
            hfov_deg: 45.0,
            supersample: 3,
            format: "png".into(),
            noise_dn: 1.5,
            camera_height_m: 1.0,
            map_nodes: Vec::new(),
            snapshots: 12,
            snapshot_step_deg: 30.0,
            step_jitter_deg: 3.0,
            placement_sigma_m: 0.02,
            start_heading_sigma_deg: 0.5,
            rate_hz: 50.0,
            image_hz: 5.0,
            speed_mps: 0.3,
            turn_deg_per_s: 30.0,
            gyro_noise_deg_per_s: 0.05,
            chair_moves_m: 0.3,
            runs: vec![
                RoutePlan {
                    route: "lab_loop".into(),
                    rounds: 1,
                    ..RoutePlan::default()
                },
                RoutePlan {
                    route: "lab_loop".into(),
                    rounds: 2,
                    off_centre_m: 0.25,
                    ..RoutePlan::default()
                },
                RoutePlan {
                    route: "spin".into(),
                    rounds: 4,
                    ..RoutePlan::default()
                },
            ],
        }
    }
}

impl TopologicalConfig {
    /// Numbers a simulation can run with; the error names the key.
    pub fn check(&self) -> std::result::Result<(), String> {
        let positive = [
            ("hfov_deg", self.hfov_deg),
            ("camera_height_m", self.camera_height_m),
            ("snapshot_step_deg", self.snapshot_step_deg),
            ("rate_hz", self.rate_hz),
            ("image_hz", self.image_hz),
            ("speed_mps", self.speed_mps),
            ("turn_deg_per_s", self.turn_deg_per_s),
        ];
        let non_negative = [
            ("noise_dn", self.noise_dn),
            ("step_jitter_deg", self.step_jitter_deg),
            ("placement_sigma_m", self.placement_sigma_m),
            ("start_heading_sigma_deg", self.start_heading_sigma_deg),
            ("gyro_noise_deg_per_s", self.gyro_noise_deg_per_s),
            ("chair_moves_m", self.chair_moves_m),
        ];
        super::check_numbers(super::effects::TOPOLOGICAL, &positive, &non_negative)?;
        let bad = |s: String| Err(format!("[topological] {s}"));
        if !(16..=1920).contains(&self.image_w) || !(12..=1080).contains(&self.image_h) {
            return bad(format!(
                "image_w × image_h must be 16–1920 × 12–1080, is {} × {}",
                self.image_w, self.image_h
            ));
        }
        if !(1..=4).contains(&self.supersample) {
            return bad(format!("supersample must be 1–4, is {}", self.supersample));
        }
        if self.hfov_deg >= 170.0 {
            return bad(format!("hfov_deg must be below 170, is {}", self.hfov_deg));
        }
        if self.format != "png" && self.format != "jpeg" {
            return bad(format!("format must be png or jpeg, is {}", self.format));
        }
        if self.snapshots < 2 || self.snapshots > 72 {
            return bad(format!("snapshots must be 2–72, is {}", self.snapshots));
        }
        if self.image_hz > self.rate_hz || self.rate_hz > 1000.0 {
            return bad(format!(
                "image_hz ({}) must not exceed rate_hz ({}), which is at most 1000",
                self.image_hz, self.rate_hz
            ));
        }
        let plan = floorplan::bellotto_lab(self.plan_seed);
        for n in &self.map_nodes {
            if !plan.nodes.iter().any(|p| &p.id == n) {
                return bad(format!("map_nodes: the plan has no node {n}"));
            }
        }
        for (i, r) in self.runs.iter().enumerate() {
            if route_nodes(&r.route).is_none() {
                return bad(format!(
                    "runs[{i}].route must be lab_loop, lab_corridor, spin or sweep, is {}",
                    r.route
                ));
            }
            if r.rounds == 0 || r.rounds > 100 {
                return bad(format!("runs[{i}].rounds must be 1–100, is {}", r.rounds));
            }
            if !(r.off_centre_m.is_finite() && r.off_centre_m.abs() <= 0.6) {
                return bad(format!(
                    "runs[{i}].off_centre_m must be within ±0.6, is {}",
                    r.off_centre_m
                ));
            }
            if (r.route == "spin" || r.route == "sweep")
                && !plan.nodes.iter().any(|p| p.id == r.node)
            {
                return bad(format!("runs[{i}].node: the plan has no node {}", r.node));
            }
            if !(r.heading_deg.is_finite() && r.sweep_m > 0.0 && r.sweep_m <= 2.0) {
                return bad(format!(
                    "runs[{i}]: heading_deg must be finite and sweep_m 0–2 m, are {} and {}",
                    r.heading_deg, r.sweep_m
                ));
            }
            if let Some(v) = r.speed_mps {
                if !(v > 0.0 && v <= 2.0) {
                    return bad(format!("runs[{i}].speed_mps must be 0–2 m/s, is {v}"));
                }
            }
        }
        Ok(())
    }

    /// The camera model of the images (pinhole, square pixels, no distortion).
    pub fn camera(&self) -> Camera {
        let f = (self.image_w as f64 / 2.0) / (self.hfov_deg.to_radians() / 2.0).tan();
        let k = [
            [f, 0.0, self.image_w as f64 / 2.0],
            [0.0, f, self.image_h as f64 / 2.0],
            [0.0, 0.0, 1.0],
        ];
        // Finite, positive focal length by `check`.
        Camera::new(self.image_w as u32, self.image_h as u32, k, [0.0; 5])
            .expect("a checked configuration has a valid camera")
    }

    fn intrinsics(&self) -> Intrinsics {
        Intrinsics {
            w: self.image_w,
            h: self.image_h,
            hfov_deg: self.hfov_deg,
        }
    }
}

/// The `environment.json` of a topological trial: the nodes (id, x, y, area), the walls, and
/// the floor plan the simulator drew (name and seed).
pub fn environment_json(cfg: &TopologicalConfig) -> serde_json::Value {
    let plan = floorplan::bellotto_lab(cfg.plan_seed);
    let nodes: Vec<serde_json::Value> = plan
        .nodes
        .iter()
        .filter(|n| cfg.map_nodes.is_empty() || cfg.map_nodes.contains(&n.id))
        .map(|n| serde_json::json!({ "id": n.id, "x": n.x_m, "y": n.y_m, "area": n.area }))
        .collect();
    let walls: Vec<serde_json::Value> = floorplan::wall_segments(&plan)
        .into_iter()
        .map(|(id, a, b)| serde_json::json!({ "id": id, "a": a, "b": b }))
        .collect();
    serde_json::json!({
        "frame": "map",
        "walls": walls,
        "nodes": nodes,
        "floor_plan": { "name": "bellotto_lab", "seed": cfg.plan_seed,
                        "doors": plan.doors.iter().map(|d| d.id.clone()).collect::<Vec<_>>() },
    })
}

/// Planar pose.
#[derive(Debug, Clone, Copy, Default)]
struct Planar {
    x: f64,
    y: f64,
    yaw: f64,
}

/// A person walking between random points of the laboratory.
struct Walker {
    p: Person,
    target: [f64; 2],
}

const PERSON_SPEED_MPS: f64 = 0.7;

impl Walker {
    fn new(rng: &mut ChaCha8Rng) -> Walker {
        let shade = rng.gen_range(30.0..200.0);
        Walker {
            p: Person {
                x_m: rng.gen_range(0.8..5.2),
                y_m: rng.gen_range(0.8..5.2),
                radius_m: 0.22,
                height_m: rng.gen_range(1.55..1.9),
                shade,
            },
            target: [rng.gen_range(0.8..5.2), rng.gen_range(0.8..5.2)],
        }
    }
    /// Walk `dt_s`, keeping 0.6 m from the robot (waiting when the way is blocked).
    fn step(&mut self, dt_s: f64, robot: &Planar, rng: &mut ChaCha8Rng) {
        let (dx, dy) = (self.target[0] - self.p.x_m, self.target[1] - self.p.y_m);
        let d = dx.hypot(dy);
        if d < 0.1 {
            self.target = [rng.gen_range(0.8..5.2), rng.gen_range(0.8..5.2)];
            return;
        }
        let s = (PERSON_SPEED_MPS * dt_s).min(d);
        let (nx, ny) = (self.p.x_m + s * dx / d, self.p.y_m + s * dy / d);
        if (nx - robot.x).hypot(ny - robot.y) > 0.6 {
            self.p.x_m = nx;
            self.p.y_m = ny;
        }
    }
}

fn wrap(a: f64) -> f64 {
    let t = std::f64::consts::TAU;
    let r = a.rem_euclid(t);
    if r > std::f64::consts::PI {
        r - t
    } else {
        r
    }
}

/// Grey pixels → PNG or JPEG bytes.
fn encode_grey(px: &[u8], w: usize, h: usize, format: &str) -> Vec<u8> {
    if format == "png" {
        let mut buf = Vec::new();
        let mut enc = png::Encoder::new(&mut buf, w as u32, h as u32);
        enc.set_color(png::ColorType::Grayscale);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(png::Compression::Fast);
        // Writing to a Vec cannot fail; the sizes match by construction.
        let mut wr = enc.write_header().expect("png header");
        wr.write_image_data(px).expect("png data");
        drop(wr);
        buf
    } else {
        let rgb: Vec<u8> = px.iter().flat_map(|v| [*v, *v, *v]).collect();
        super::marker::encode(&rgb, w as u32, h as u32, format, 90)
    }
}

/// Everything one simulation works with.
struct Sim<'a> {
    cfg: &'a TopologicalConfig,
    plan: FloorPlan,
    cam: Camera,
    odo_fx: OdometryEffects,
    scene_fx: SceneEffects,
    gain: f64,
    out: &'a mut dyn FnMut(Item),
    rng: &'a mut ChaCha8Rng,
    t_ns: u64,
    segment: u32,
}

impl Sim<'_> {
    fn node(&self, id: &str) -> [f64; 2] {
        self.plan
            .nodes
            .iter()
            .find(|n| n.id == id)
            .map_or([0.0, 0.0], |n| [n.x_m, n.y_m])
    }

    fn image(&mut self, ts: u64, truth: &Planar, state: &SceneState, height_m: f64) {
        let view = View {
            x_m: truth.x,
            y_m: truth.y,
            yaw_rad: truth.yaw,
            height_m,
        };
        let mut px = floorplan::render(
            &self.plan,
            state,
            &view,
            &self.cfg.intrinsics(),
            self.cfg.supersample,
        );
        if self.cfg.noise_dn > 0.0 {
            let n = Normal::new(0.0, self.cfg.noise_dn).expect("finite sd");
            for v in px.iter_mut() {
                *v = (*v as f64 + n.sample(self.rng)).round().clamp(0.0, 255.0) as u8;
            }
        }
        (self.out)(message(
            topics::GROUND_TRUTH,
            ts,
            &PoseStamped {
                header: Header::new(ts, "map"),
                pose: Pose::planar(truth.x, truth.y, truth.yaw),
            },
        ));
        let data = encode_grey(&px, self.cfg.image_w, self.cfg.image_h, &self.cfg.format);
        super::marker::emit_frame(self.out, &self.cam, ts, &self.cfg.format, data);
    }

    fn start(&mut self, path: PathType, extra: &[(&str, serde_json::Value)]) {
        self.segment += 1;
        let mut e = TrialEvent::start(self.segment);
        if let TrialEvent::SegmentStart {
            path: p, extra: x, ..
        } = &mut e
        {
            *p = Some(path);
            for (k, v) in extra {
                x.insert((*k).to_string(), v.clone());
            }
        }
        (self.out)(event(self.t_ns, &e));
        self.t_ns += NS / 10;
    }

    fn end(&mut self) {
        (self.out)(event(
            self.t_ns,
            &TrialEvent::SegmentEnd {
                segment: self.segment,
            },
        ));
        self.t_ns += 5 * NS;
    }

    /// One panorama: snapshots turning clockwise from the (offset) zero direction.
    fn map_node(&mut self, id: &str) {
        let c = self.node(id);
        let unit = Normal::new(0.0, 1.0).expect("finite");
        let truth0 = Planar {
            x: c[0] + self.cfg.placement_sigma_m * unit.sample(self.rng),
            y: c[1] + self.cfg.placement_sigma_m * unit.sample(self.rng),
            yaw: self.scene_fx.compass_offset_rad
                + self.cfg.start_heading_sigma_deg.to_radians() * unit.sample(self.rng),
        };
        self.start(PathType::Panorama, &[("node", id.into())]);
        let state = SceneState {
            doors_open: vec![false; self.plan.doors.len()],
            chair_moves: Vec::new(),
            people: Vec::new(),
            gain: 1.0,
        };
        let mut truth = truth0;
        for k in 0..self.cfg.snapshots {
            // The robot turns to each step mark by its gyro and stops within ± the jitter
            // (errors do not accumulate: the turn still closes on itself).
            let j = self.cfg.step_jitter_deg;
            let e = if j > 0.0 && k > 0 {
                self.rng.gen_range(-j..=j)
            } else {
                0.0
            };
            truth.yaw = wrap(truth0.yaw - (k as f64 * self.cfg.snapshot_step_deg + e).to_radians());
            let ts = self.t_ns;
            self.image(ts, &truth, &state, self.cfg.camera_height_m);
            self.t_ns += NS;
        }
        self.end();
    }

    /// One run: the true motion along `waypoints` (turn in place, then drive straight), or a
    /// spin of `spin_rad` on the spot; odometry and gyro at `rate_hz`, images at `image_hz`.
    fn drive(&mut self, plan: &RoutePlan, run_state: &SceneState, people: usize) {
        let cfg = self.cfg;
        let dt = 1.0 / cfg.rate_hz;
        let dt_ns = (NS as f64 * dt) as u64;
        let image_every = (cfg.rate_hz / cfg.image_hz).round().max(1.0) as u64;
        let off = plan.off_centre_m / std::f64::consts::SQRT_2;
        // The legs: (target x, y) to drive to, or a turn by an angle.
        enum Leg {
            Turn(f64),
            Drive([f64; 2]),
        }
        let mut legs = Vec::new();
        let mut truth;
        if plan.route == "spin" {
            let c = self.node(&plan.node);
            truth = Planar {
                x: c[0] + off,
                y: c[1] + off,
                yaw: 0.0,
            };
            let dir = if plan.counter_clockwise { 1.0 } else { -1.0 };
            legs.push(Leg::Turn(dir * std::f64::consts::TAU * plan.rounds as f64));
        } else if plan.route == "sweep" {
            let c = self.node(&plan.node);
            let h = plan.heading_deg.to_radians();
            let (ux, uy) = (h.cos(), h.sin());
            truth = Planar {
                x: c[0] - plan.sweep_m * ux,
                y: c[1] - plan.sweep_m * uy,
                yaw: wrap(h),
            };
            legs.push(Leg::Drive([
                c[0] + plan.sweep_m * ux,
                c[1] + plan.sweep_m * uy,
            ]));
        } else {
            let ids = route_nodes(&plan.route).unwrap_or_default();
            let pts: Vec<[f64; 2]> = ids
                .iter()
                .map(|id| {
                    let c = self.node(id);
                    [c[0] + off, c[1] + off]
                })
                .collect();
            let first_heading = (pts[1][1] - pts[0][1]).atan2(pts[1][0] - pts[0][0]);
            truth = Planar {
                x: pts[0][0],
                y: pts[0][1],
                yaw: first_heading,
            };
            let mut heading = first_heading;
            for _ in 0..plan.rounds {
                for w in pts.windows(2) {
                    let h = (w[1][1] - w[0][1]).atan2(w[1][0] - w[0][0]);
                    let turn = wrap(h - heading);
                    if turn.abs() > 1e-9 {
                        legs.push(Leg::Turn(turn));
                    }
                    heading = h;
                    legs.push(Leg::Drive(w[1]));
                }
            }
        }
        let sweep = plan.route == "sweep";
        let people = if sweep { 0 } else { people };
        let speed_mps = plan.speed_mps.unwrap_or(cfg.speed_mps);
        let mut walkers: Vec<Walker> = (0..people).map(|_| Walker::new(self.rng)).collect();
        let gyro_noise =
            Normal::new(0.0, cfg.gyro_noise_deg_per_s.to_radians().max(1e-12)).expect("finite");
        // Odometry starts at zero in its own frame, facing along its x axis.
        let mut odo = Planar::default();
        let mut state = run_state.clone();
        let height = cfg.camera_height_m + self.scene_fx.camera_dz_m;
        let w_max = cfg.turn_deg_per_s.to_radians();
        let mut k: u64 = 0;
        let emit_step = |s: &mut Self,
                         truth: &Planar,
                         odo: &Planar,
                         v: f64,
                         g: f64,
                         walkers: &mut Vec<Walker>,
                         state: &mut SceneState,
                         k: &mut u64| {
            let ts = s.t_ns;
            let mut o = Odometry {
                header: Header::new(ts, "odom"),
                child_frame_id: "base_link".into(),
                ..Default::default()
            };
            o.pose.pose = Pose::planar(odo.x, odo.y, odo.yaw);
            o.twist.twist.linear.x = v;
            o.twist.twist.angular.z = g;
            (s.out)(message(topics::ODOM, ts, &o));
            let mut imu = Imu {
                header: Header::new(ts, "base_link"),
                ..Default::default()
            };
            imu.angular_velocity.z = g;
            (s.out)(message(topics::IMU, ts, &imu));
            for w in walkers.iter_mut() {
                w.step(dt, truth, s.rng);
            }
            if (*k).is_multiple_of(image_every) {
                state.people = walkers.iter().map(|w| w.p).collect();
                s.image(ts, truth, state, height);
            }
            *k += 1;
            s.t_ns += dt_ns;
        };
        let extra: Vec<(&str, serde_json::Value)> = vec![
            ("route", plan.route.clone().into()),
            ("rounds", plan.rounds.into()),
            ("off_centre_m", plan.off_centre_m.into()),
        ];
        let (path, extra) = if sweep {
            (
                PathType::Sweep,
                vec![
                    ("node", plan.node.clone().into()),
                    ("heading_deg", plan.heading_deg.into()),
                    ("sweep_m", plan.sweep_m.into()),
                ],
            )
        } else if plan.route == "spin" {
            (
                PathType::Spin,
                vec![
                    ("node", plan.node.clone().into()),
                    ("rounds", plan.rounds.into()),
                    ("counter_clockwise", plan.counter_clockwise.into()),
                ],
            )
        } else {
            (PathType::Route, extra)
        };
        self.start(path, &extra);
        let fx = self.odo_fx;
        for leg in legs {
            // (true forward speed, true yaw rate) per step until the leg is done.
            let (n_steps, v_true, w_true) = match leg {
                Leg::Turn(a) => {
                    let n = (a.abs() / (w_max * dt)).ceil().max(1.0);
                    (n as usize, 0.0, a / (n * dt))
                }
                Leg::Drive(p) => {
                    let d = (p[0] - truth.x).hypot(p[1] - truth.y);
                    let n = (d / (speed_mps * dt)).ceil().max(1.0);
                    (n as usize, d / (n * dt), 0.0)
                }
            };
            for _ in 0..n_steps {
                let ds_true = v_true * dt;
                let true_mid = truth.yaw + 0.5 * w_true * dt;
                truth.x += ds_true * true_mid.cos();
                truth.y += ds_true * true_mid.sin();
                truth.yaw += w_true * dt;
                // The gyro reads the true rate through its scale and bias, less the heading
                // drift (the odometry catalogue's sign: true heading = odometric heading +
                // drift × distance); odometry counts the distance through its scale and
                // integrates along the gyro heading.
                let seen_rate = w_true - fx.heading_drift_rad_per_m * v_true;
                let g = seen_rate * (1.0 + fx.gyro_scale_pct / 100.0)
                    + fx.gyro_bias_rad_per_s
                    + gyro_noise.sample(self.rng);
                let ds_odo = ds_true * fx.scale(true);
                let yaw_mid = odo.yaw + 0.5 * g * dt;
                odo.x += ds_odo * yaw_mid.cos();
                odo.y += ds_odo * yaw_mid.sin();
                odo.yaw += g * dt;
                emit_step(
                    self,
                    &truth,
                    &odo,
                    ds_odo / dt,
                    g,
                    &mut walkers,
                    &mut state,
                    &mut k,
                );
            }
        }
        // A short rest at the end.
        for _ in 0..(cfg.rate_hz as usize / 2) {
            let g = fx.gyro_bias_rad_per_s + gyro_noise.sample(self.rng);
            odo.yaw += g * dt;
            emit_step(self, &truth, &odo, 0.0, g, &mut walkers, &mut state, &mut k);
        }
        self.end();
    }
}

/// Simulate a `topological` trial into `out`, in stamp order, from `t0_ns`: every map node's
/// panorama, then the runs of the plan.
pub fn simulate(
    cfg: &TopologicalConfig,
    effects: &EffectSet,
    rng: &mut ChaCha8Rng,
    t0_ns: u64,
    out: &mut dyn FnMut(Item),
) {
    let plan = floorplan::bellotto_lab(cfg.plan_seed);
    let scene_fx = effects.topological;
    let chairs: Vec<[f64; 2]> = plan
        .chairs
        .iter()
        .map(|_| {
            let m = cfg.chair_moves_m;
            if m > 0.0 {
                [rng.gen_range(-m..=m), rng.gen_range(-m..=m)]
            } else {
                [0.0, 0.0]
            }
        })
        .collect();
    let mut sim = Sim {
        cfg,
        cam: cfg.camera(),
        odo_fx: effects.odometry,
        scene_fx,
        gain: 1.0 + effects.camera.lighting_gain,
        plan,
        out,
        rng,
        t_ns: t0_ns + NS,
        segment: 0,
    };
    let ids: Vec<String> = sim
        .plan
        .nodes
        .iter()
        .filter(|n| cfg.map_nodes.is_empty() || cfg.map_nodes.contains(&n.id))
        .map(|n| n.id.clone())
        .collect();
    for id in &ids {
        sim.map_node(id);
    }
    for r in &cfg.runs {
        let mut doors_open = vec![false; sim.plan.doors.len()];
        if r.route == "lab_corridor" {
            // The robot drives through both doors: they are open.
            for d in doors_open.iter_mut().take(2) {
                *d = true;
            }
        }
        if scene_fx.door_changed {
            if let Some(d) = doors_open.get_mut(scene_fx.door) {
                *d = true;
            }
        }
        let state = SceneState {
            doors_open,
            chair_moves: chairs.clone(),
            people: Vec::new(),
            gain: sim.gain,
        };
        sim.drive(r, &state, scene_fx.people);
    }
}
