//! The catalogue of candidate effects: named, parametrised terms, off by default. The
//! simulator injects them; the analysis issues fit exactly these names and keys. Equations are
//! in `docs/effects.md`; keep names, signs and units in step with it.

use std::collections::BTreeMap;
use std::fmt;
use std::str::FromStr;

use crate::discovery::{Candidate, ParamSpec};
use crate::{AnalysisError, Result};

/// The domain names of the built-in catalogue (`Domain::name` of the laser and odometry
/// domains).
pub const LASER: &str = "laser";
pub const ODOMETRY: &str = "odometry";
/// The initial-pose domain (estimator heading biases in the published tables).
pub const INITIAL_POSE: &str = "initial_pose";
/// The camera catalogue (intrinsics and the optical axis: constants `camera.*`), shared by
/// every domain that sees through a camera (the two-sphere marker, the chessboard pose).
pub const CAMERA: &str = "camera";
/// The chessboard pose domain's own terms (the camera's place on the robot, the boards'
/// places in the world, the corner detector; constants `vision_pose.*`).
/// The domain is named after its trial kind.
pub const VISION_POSE: &str = crate::vision_pose::extract::KIND;
/// The topological localization domain's own terms (the map's panoramas, the scene between
/// mapping and runs; constants `topological.*`). Named after its trial kind.
pub const TOPOLOGICAL: &str = crate::topological::extract::KIND;

/// How the engine fits one parameter: where it starts, its step scale, and its physical
/// bounds (a fit that needs more is not that effect).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Fit {
    /// Bounded to `[lo, hi]`.
    Bounded {
        initial: f64,
        scale: f64,
        lo: f64,
        hi: f64,
    },
    /// A time constant only observable inside the trial: bounded to `[lo, hi]` × the longest
    /// time in the data (at least 60 s), starting at `initial` × it; each factor a fraction
    /// (numerator, denominator).
    TrialTime {
        initial: (f64, f64),
        lo: (f64, f64),
        hi: (f64, f64),
    },
}

/// One parameter of an effect. Invariant: the key names its unit (`_m`, `_pct`, `_deg`, …).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Param {
    pub key: &'static str,
    pub unit: &'static str,
    pub fit: Fit,
    /// Must be positive when given (a simulator input).
    pub positive: bool,
    /// A calibration constant robots fetch when found. False for a parameter that names
    /// what changed in the world (which door, which board, how many people): the finding
    /// and the report say it, the constants do not serve it.
    pub served: bool,
}

const fn sym(key: &'static str, unit: &'static str, limit: f64, scale: f64) -> Param {
    Param {
        key,
        unit,
        fit: Fit::Bounded {
            initial: 0.0,
            scale,
            lo: -limit,
            hi: limit,
        },
        positive: false,
        served: true,
    }
}

/// The terms every built-in effect writes into (zero = off): what the simulator injects and
/// what the estimators fit are these same fields.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Terms {
    pub laser: LaserEffects,
    pub odometry: OdometryEffects,
    pub initial_pose: PoseBiases,
    pub camera: super::marker::CameraEffects,
    pub vision_pose: MountEffects,
    pub topological: SceneEffects,
}

/// The topological trial's terms (zero = off): what differs between the mapping and the runs.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SceneEffects {
    /// The panoramas were started this far (rad, CCW) off the map's zero direction.
    pub compass_offset_rad: f64,
    /// The camera sits this much higher during the runs than while mapping (m).
    pub camera_dz_m: f64,
    /// A door of the plan (index) is open during the runs, closed while mapping.
    pub door_changed: bool,
    pub door: usize,
    /// People walking about during the runs.
    pub people: usize,
}

/// The chessboard scene's terms (zero = off): the camera's position on the robot off its
/// nominal mount, one board's true pose off its tape-measured one, extra corner scatter.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MountEffects {
    /// The camera sits this far to the robot's left of its nominal mount (base_link +y).
    pub lateral_m: f64,
    /// … and this far above it (base_link +z).
    pub height_m: f64,
    /// Which board of the environment's `landmarks` is off (index).
    pub board: usize,
    /// That board's true centre off the recorded one, in `map` (m) …
    pub board_dx_m: f64,
    pub board_dy_m: f64,
    /// … and turned about the vertical through its centre (rad).
    pub board_dyaw_rad: f64,
    /// Each inner corner printed off its place by this SD, in pixels at its distance.
    pub corner_noise_px: f64,
}

/// Heading biases of the two initial-pose estimators, as a difference and a common part
/// (degrees; each estimator's bias is `common ± difference/2`).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct PoseBiases {
    pub laser_minus_vision_deg: f64,
    pub common_deg: f64,
}

impl PoseBiases {
    /// (laser bias, vision bias) in degrees.
    pub fn per_estimator_deg(&self) -> (f64, f64) {
        (
            self.common_deg + self.laser_minus_vision_deg / 2.0,
            self.common_deg - self.laser_minus_vision_deg / 2.0,
        )
    }
}

impl Default for Terms {
    fn default() -> Self {
        Terms {
            laser: LaserEffects {
                warmup_time_constant_s: 1.0,
                ..Default::default()
            },
            odometry: OdometryEffects::default(),
            initial_pose: PoseBiases::default(),
            camera: Default::default(),
            vision_pose: Default::default(),
            topological: Default::default(),
        }
    }
}

/// The values of one effect's parameters, by key, for a cause sentence.
pub type Values<'a> = &'a dyn Fn(&str) -> f64;

/// One catalogue entry: everything about an effect, in one place. The simulator and the
/// estimators both apply it through `apply`; the report explains it through `cause`; the
/// engine separates and nests it through `separate` and `nests_in`.
#[derive(Clone, Copy)]
pub struct EffectSpec {
    pub name: &'static str,
    /// The name of the domain whose model has this term.
    pub domain: &'static str,
    pub params: &'static [Param],
    /// What the sensor reports, in words (the equation is in `docs/effects.md`).
    pub summary: &'static str,
    /// Write the parameter values (in `params` order, catalogue units) into the terms.
    pub apply: fn(&mut Terms, &[f64]),
    /// A sentence a field engineer understands, from the fitted values.
    pub cause: fn(Values<'_>) -> String,
    /// The effect changes where beams go (the laser model must re-cast them).
    pub geometric: bool,
    /// More general effects this one is a special case of.
    pub nests_in: &'static [&'static str],
    /// What tells it apart from another effect: (other effect, design that separates them).
    pub separate: &'static [(&'static str, &'static str)],
    /// What tells it apart from any other effect (when no pair hint applies).
    pub separate_any: Option<&'static str>,
    /// Why a design cannot observe it, when its parameters are not identifiable.
    pub unobservable: Option<&'static str>,
}

impl fmt::Debug for EffectSpec {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("EffectSpec")
            .field("name", &self.name)
            .field("domain", &self.domain)
            .field("params", &self.params)
            .finish()
    }
}

impl PartialEq for EffectSpec {
    fn eq(&self, other: &Self) -> bool {
        self.name == other.name && self.domain == other.domain
    }
}

fn no_terms(_: &mut Terms, _: &[f64]) {}

fn plain_cause(_: Values<'_>) -> String {
    String::new()
}

impl EffectSpec {
    /// An entry for a domain outside the built-in terms (its simulator reads the effect's
    /// values itself): no terms, no sentence, no hints.
    pub const fn basic(
        name: &'static str,
        domain: &'static str,
        params: &'static [Param],
        summary: &'static str,
    ) -> Self {
        EffectSpec {
            name,
            domain,
            params,
            summary,
            apply: no_terms,
            cause: plain_cause,
            geometric: false,
            nests_in: &[],
            separate: &[],
            separate_any: None,
            unobservable: None,
        }
    }

    /// The parameter keys, in order.
    pub fn keys(&self) -> Vec<&'static str> {
        self.params.iter().map(|p| p.key).collect()
    }

    /// The engine's candidate for this effect; `t_max_s` is the longest time in the data.
    pub fn candidate(&self, t_max_s: f64) -> Candidate {
        let t = t_max_s.max(60.0);
        let params = self
            .params
            .iter()
            .map(|p| match p.fit {
                Fit::Bounded {
                    initial,
                    scale,
                    lo,
                    hi,
                } => ParamSpec {
                    key: p.key.into(),
                    initial,
                    scale,
                    bounds: Some((lo, hi)),
                },
                Fit::TrialTime { initial, lo, hi } => {
                    let f = |(num, den): (f64, f64)| num * t / den;
                    ParamSpec::bounded(p.key, f(initial), f(lo), f(hi))
                }
            })
            .collect();
        Candidate {
            name: self.name.into(),
            params,
        }
    }
}

/// A parameter key as a `Param` with the unit its suffix names, bounded to ±1000 (for domains
/// whose fits do not go through the engine's candidates).
pub const fn param(key: &'static str, unit: &'static str) -> Param {
    sym(key, unit, 1000.0, 1.0)
}

/// The catalogue, in the order of `docs/effects.md`.
pub const CATALOGUE: &[EffectSpec] = &[
    EffectSpec {
        name: "range_offset",
        domain: LASER,
        params: &[sym("offset_m", "m", 0.2, 0.1)],
        summary: "r = r_true + offset_m",
        apply: |t, p| t.laser.range_offset_m = p[0],
        cause: |v| format!("Every beam reads {:.1} mm {}: a constant range offset (zero-point calibration of the time of flight).", v("offset_m").abs() * 1e3, if v("offset_m") >= 0.0 { "long" } else { "short" }),
        geometric: false,
        nests_in: &[],
        separate: &[
            ("reference_pose_offset", "poses facing each wall of the box in turn (the 19-heading sweep): an offset box moves opposite walls in opposite directions, a range offset lengthens every beam"),
            ("range_scale", "poses at clearly different distances: close to one wall and across the box from it"),
            ("incidence_bias", "poses where long beams hit a wall head-on and short beams hit it at grazing angles (face a far wall from near a side wall)"),
        ],
        separate_any: None,
        unobservable: None,
    },
    EffectSpec {
        name: "range_scale",
        domain: LASER,
        params: &[sym("scale_pct", "%", 10.0, 5.0)],
        summary: "r = r_true * (1 + scale_pct/100)",
        apply: |t, p| t.laser.range_scale_pct = p[0],
        cause: |v| format!("Ranges are {:.2} % {} than true: the range scale (clock) calibration is off; the error grows with distance.", v("scale_pct").abs(), if v("scale_pct") >= 0.0 { "longer" } else { "shorter" }),
        geometric: false,
        nests_in: &[],
        separate: &[
            ("reference_pose_offset", "poses at clearly different distances from the same wall, or facing other walls: a range scale grows with distance, a misplaced pose shifts each wall by a constant"),
            ("incidence_bias", "poses where long beams hit a wall head-on and short beams hit it at grazing angles (face a far wall from near a side wall)"),
        ],
        separate_any: None,
        unobservable: None,
    },
    EffectSpec {
        name: "mount_yaw",
        domain: LASER,
        params: &[sym("yaw_deg", "deg", 10.0, 5.0)],
        summary: "beam reported at theta travels at theta + yaw_deg",
        apply: |t, p| t.laser.mount_yaw_rad = p[0].to_radians(),
        cause: |v| format!("The scanner is turned {:.2}° to the {} of its nominal mounting: beams travel that much off the reported angle (a constant heading error of every reference pose would look the same).", v("yaw_deg").abs(), if v("yaw_deg") >= 0.0 { "left" } else { "right" }),
        geometric: true,
        nests_in: &[],
        separate: &[
            ("angular_scale", "poses close to a side wall, so beams near ±90° hit it steeply: angular scale grows with |θ|, mount yaw does not"),
            ("reference_pose_offset", "the same position at several headings (±20° and facing a wall head-on)"),
            ("side_asymmetry", "the same position at several headings (±20° and facing a wall head-on)"),
        ],
        separate_any: None,
        unobservable: None,
    },
    EffectSpec {
        name: "angular_scale",
        domain: LASER,
        params: &[sym("scale_pct", "%", 5.0, 2.5)],
        summary: "beam reported at theta travels at theta * (1 + scale_pct/100)",
        apply: |t, p| t.laser.angular_scale_pct = p[0],
        cause: |v| format!("Beam angles are stretched by {:.2} %: the angular encoder scale is off, so beams near ±90° point furthest from where they are reported.", v("scale_pct")),
        geometric: true,
        nests_in: &[],
        separate: &[],
        separate_any: None,
        unobservable: None,
    },
    EffectSpec {
        name: "incidence_bias",
        domain: LASER,
        params: &[sym("bias_at_60deg_m", "m", 0.1, 0.05)],
        summary: "r = r_true + bias_at_60deg_m * (1/cos(alpha) - 1)",
        apply: |t, p| t.laser.incidence_bias_at_60deg_m = p[0],
        cause: |v| format!("Beams that strike a wall obliquely read long ({:.1} mm at 60° incidence): an incidence-angle bias of the spot on the wall, which bends straight walls in the scan and rotates RANSAC lines.", v("bias_at_60deg_m") * 1e3),
        geometric: false,
        nests_in: &[],
        separate: &[],
        separate_any: None,
        unobservable: None,
    },
    EffectSpec {
        name: "side_asymmetry",
        domain: LASER,
        params: &[sym("left_minus_right_m", "m", 0.1, 0.05)],
        summary: "r = r_true +/- left_minus_right_m/2 for theta >/< 0",
        apply: |t, p| t.laser.side_left_minus_right_m = p[0],
        cause: |v| format!("The {} half of the scan reads {:.1} mm longer than the other: a left/right asymmetry of the scanner itself, not a misplaced box midpoint.", if v("left_minus_right_m") >= 0.0 { "left (θ > 0)" } else { "right (θ < 0)" }, v("left_minus_right_m").abs() * 1e3),
        geometric: false,
        nests_in: &[],
        separate: &[],
        separate_any: None,
        unobservable: None,
    },
    EffectSpec {
        name: "warmup_drift",
        domain: LASER,
        params: &[
            Param { key: "amplitude_m", unit: "m", fit: Fit::Bounded { initial: 0.005, scale: 0.05, lo: -0.1, hi: 0.1 }, positive: false, served: true },
            Param { key: "time_constant_s", unit: "s", fit: Fit::TrialTime { initial: (1.0, 3.0), lo: (1.0, 20.0), hi: (3.0, 1.0) }, positive: true, served: true },
        ],
        summary: "r = r_true + amplitude_m * exp(-t/time_constant_s)",
        apply: |t, p| {
            t.laser.warmup_amplitude_m = p[0];
            t.laser.warmup_time_constant_s = p[1];
        },
        cause: |v| format!("Ranges drift by {:.1} mm after power-on, decaying with a {:.0} min time constant: warm the scanner up for about {:.0} min before calibrating.", v("amplitude_m") * 1e3, v("time_constant_s") / 60.0, 3.0 * v("time_constant_s") / 60.0),
        geometric: false,
        nests_in: &[],
        separate: &[],
        separate_any: Some("a trial that starts scanning right at power-on and lasts several time constants"),
        unobservable: None,
    },
    EffectSpec {
        name: "reference_pose_offset",
        domain: LASER,
        params: &[sym("dx_m", "m", 0.5, 0.25), sym("dy_m", "m", 0.5, 0.25)],
        summary: "true position = recorded reference position + (dx_m, dy_m)",
        apply: |t, p| {
            t.laser.reference_dx_m = p[0];
            t.laser.reference_dy_m = p[1];
        },
        cause: |v| format!("The robot stood ({:.1}, {:.1}) mm from where the trial records it: the reference positions (box or midpoint) are offset, not the scanner.", v("dx_m") * 1e3, v("dy_m") * 1e3),
        geometric: true,
        nests_in: &[],
        separate: &[],
        separate_any: None,
        unobservable: None,
    },
    EffectSpec {
        name: "distance_scale",
        domain: ODOMETRY,
        params: &[sym("scale_pct", "%", 20.0, 5.0)],
        summary: "odometric distance = d * (1 + scale_pct/100)",
        apply: |t, p| t.odometry.distance_scale_pct = p[0],
        cause: |v| format!("The odometry over-reports distance by {:.2} % (wheel radius or encoder scale): the robot falls {:.1} cm short per 7 m commanded.", v("scale_pct"), 7.0 * v("scale_pct") / (100.0 + v("scale_pct")) * 100.0),
        geometric: false,
        nests_in: &["direction_asymmetry"],
        separate: &[
            ("start_stop_offset", "runs of clearly different lengths (e.g. 3, 7 and 15 m): a scale error grows with distance, a start/stop offset does not"),
            ("direction_asymmetry", "runs in both directions"),
        ],
        separate_any: None,
        unobservable: None,
    },
    EffectSpec {
        name: "direction_asymmetry",
        domain: ODOMETRY,
        params: &[sym("forward_scale_pct", "%", 20.0, 5.0), sym("backward_scale_pct", "%", 20.0, 5.0)],
        summary: "distance_scale with one value per direction",
        apply: |t, p| {
            t.odometry.forward_scale_pct = p[0];
            t.odometry.backward_scale_pct = p[1];
        },
        cause: |v| format!("Odometric distance is off by {:.2} % driving forward and {:.2} % backward: a direction-dependent error (wheel slip or steering geometry), so one compensation per direction is needed.", v("forward_scale_pct"), v("backward_scale_pct")),
        geometric: false,
        nests_in: &[],
        separate: &[("start_stop_offset", "runs of clearly different lengths (e.g. 3, 7 and 15 m): a scale error grows with distance, a start/stop offset does not")],
        separate_any: None,
        unobservable: Some("runs in one direction only"),
    },
    EffectSpec {
        name: "start_stop_offset",
        domain: ODOMETRY,
        params: &[sym("offset_m", "m", 1.0, 0.25)],
        summary: "odometric distance = d + offset_m, once per run",
        apply: |t, p| t.odometry.start_stop_offset_m = p[0],
        cause: |v| {
            if v("offset_m") >= 0.0 {
                format!("Each run's odometry counts {:.1} cm that the robot does not travel, whatever the run length (wheel slip when starting and braking): a percentage compensation fixed at one length fails at others.", v("offset_m") * 100.0)
            } else {
                format!("Each run the robot travels {:.1} cm that its odometry does not count, whatever the run length (coasting after the stop command, or counting that starts late): a percentage compensation fixed at one length fails at others.", -v("offset_m") * 100.0)
            }
        },
        geometric: false,
        nests_in: &[],
        separate: &[],
        separate_any: None,
        unobservable: None,
    },
    EffectSpec {
        name: "heading_drift",
        domain: ODOMETRY,
        params: &[sym("curvature_deg_per_m", "deg/m", 5.0, 1.25)],
        summary: "true heading turns left by curvature_deg_per_m per metre relative to odometry",
        apply: |t, p| t.odometry.heading_drift_rad_per_m = p[0].to_radians(),
        cause: |v| format!("The robot curves {:.3}°/m to the {} while the odometry believes it drives straight (toe-in or unequal tyres).", v("curvature_deg_per_m").abs(), if v("curvature_deg_per_m") >= 0.0 { "left" } else { "right" }),
        geometric: false,
        nests_in: &[],
        separate: &[("gyro_bias", "rest periods inside each run's segment (the gyro shows its bias at rest) and runs at different speeds")],
        separate_any: None,
        unobservable: None,
    },
    EffectSpec {
        name: "gyro_bias",
        domain: ODOMETRY,
        params: &[sym("bias_deg_per_s", "deg/s", 1.0, 0.25)],
        summary: "gyro rate = true rate + bias_deg_per_s",
        apply: |t, p| t.odometry.gyro_bias_rad_per_s = p[0].to_radians(),
        cause: |v| format!("The gyro reads {:.4}°/s when the robot stands still: a rate bias that turns the robot by that much per second of driving; subtract it (estimate at rest before each run).", v("bias_deg_per_s")),
        geometric: false,
        nests_in: &[],
        separate: &[],
        separate_any: None,
        unobservable: None,
    },
    EffectSpec {
        name: "gyro_scale",
        domain: ODOMETRY,
        params: &[sym("scale_pct", "%", 20.0, 5.0)],
        summary: "gyro rate = true rate * (1 + scale_pct/100)",
        apply: |t, p| t.odometry.gyro_scale_pct = p[0],
        cause: |v| format!("The gyro scale is off by {:.2} %: every turn is {} than the gyro reports (visible only in turning runs such as UMBmark squares).", v("scale_pct"), if v("scale_pct") >= 0.0 { "smaller" } else { "larger" }),
        geometric: false,
        nests_in: &[],
        separate: &[],
        separate_any: Some("UMBmark squares driven both clockwise and counter-clockwise"),
        unobservable: Some("no run turns (straight runs only): a gyro scale error needs turns, e.g. UMBmark squares"),
    },
    // The initial-pose causes also read `offset_per_deg_m` and `drive_m` (the geometry).
    EffectSpec {
        name: "heading_bias_difference",
        domain: INITIAL_POSE,
        params: &[Param { key: "laser_minus_vision_deg", unit: "deg", fit: Fit::Bounded { initial: 0.0, scale: 10.0, lo: -20.0, hi: 20.0 }, positive: false, served: true }],
        summary: "laser heading estimate = true + common + d/2, vision = true + common - d/2",
        apply: |t, p| t.initial_pose.laser_minus_vision_deg = p[0],
        cause: |v| {
            let b = v("laser_minus_vision_deg");
            format!("The laser and the vision estimates disagree on the heading by {b:+.2}° (laser − vision) at the same start: at least one is biased, and drives planned on one alone end {:.1} cm apart after {:.1} m. Averaging the two cancels the difference only, not a common bias.", (b * v("offset_per_deg_m")).abs() * 100.0, v("drive_m"))
        },
        geometric: false,
        nests_in: &[],
        separate: &[],
        separate_any: Some("drives on each estimator alone (tables 5.1 and 5.2) as well as on their mean"),
        unobservable: None,
    },
    EffectSpec {
        name: "common_heading_bias",
        domain: INITIAL_POSE,
        params: &[Param { key: "bias_deg", unit: "deg", fit: Fit::Bounded { initial: 0.0, scale: 5.0, lo: -10.0, hi: 10.0 }, positive: false, served: true }],
        summary: "both heading estimates (and every drive) = true + bias_deg",
        apply: |t, p| t.initial_pose.common_deg = p[0],
        cause: |v| {
            let b = v("bias_deg");
            format!("Every drive, whichever estimate it used, turns {:.2}° to the {} of the plan ({:.1} cm at the goal): a bias both estimators share, or a heading error of the drive itself (odometry); these tables cannot tell the two apart.", b.abs(), if b >= 0.0 { "right" } else { "left" }, (b * v("offset_per_deg_m")).abs() * 100.0)
        },
        geometric: false,
        nests_in: &[],
        separate: &[],
        separate_any: Some("drives on each estimator alone (tables 5.1 and 5.2) as well as on their mean"),
        unobservable: None,
    },
    EffectSpec {
        name: "radius_bias",
        domain: CAMERA,
        params: &[sym("bias_px", "px", 10.0, 1.0)],
        summary: "detected outline radius = true outline radius + bias_px",
        apply: |t, p| t.camera.radius_bias_px = p[0],
        cause: |v| format!("Each sphere's outline is found {:.2} px {} than it is (threshold, blur or bloom at the sphere's edge): distances from the apparent size come out {} and the error grows with the square of the distance.", v("bias_px").abs(), if v("bias_px") >= 0.0 { "wider" } else { "narrower" }, if v("bias_px") >= 0.0 { "short" } else { "long" }),
        geometric: true,
        nests_in: &[],
        separate: &[("focal_error", "poses at clearly different distances (160 mm to 1 m): a radius bias grows with distance², a focal error with distance")],
        separate_any: None,
        unobservable: None,
    },
    EffectSpec {
        name: "focal_error",
        domain: CAMERA,
        params: &[sym("scale_pct", "%", 20.0, 2.0)],
        summary: "true fx, fy = nominal * (1 + scale_pct/100)",
        apply: |t, p| t.camera.focal_scale_pct = p[0],
        cause: |v| format!("The lens's focal length is {:.2} % {} than the calibration says: every distance from apparent size is off by that fraction, and off-centre directions scale with it.", v("scale_pct").abs(), if v("scale_pct") >= 0.0 { "longer" } else { "shorter" }),
        geometric: true,
        nests_in: &[],
        separate: &[],
        separate_any: None,
        unobservable: None,
    },
    EffectSpec {
        name: "principal_point_offset",
        domain: CAMERA,
        params: &[sym("dx_px", "px", 100.0, 10.0), sym("dy_px", "px", 100.0, 10.0)],
        summary: "true (cx, cy) = nominal + (dx_px, dy_px)",
        apply: |t, p| {
            t.camera.principal_dx_px = p[0];
            t.camera.principal_dy_px = p[1];
        },
        cause: |v| format!("The optical centre sits ({:.1}, {:.1}) px from the calibrated one: directions are off by a fixed angle near the image centre, and differently towards the edges.", v("dx_px"), v("dy_px")),
        geometric: true,
        nests_in: &[],
        separate: &[
            ("camera_yaw_offset", "the marker seen at several places across the image (camera angles or distances that move it from the centre to the edges): a yaw offset shifts every direction alike, a principal-point offset does not"),
            ("camera_tilt", "the marker seen at several heights in the image"),
        ],
        separate_any: None,
        unobservable: None,
    },
    EffectSpec {
        name: "camera_tilt",
        domain: CAMERA,
        params: &[sym("pitch_deg", "deg", 20.0, 2.0)],
        summary: "true optical axis pitched up by pitch_deg about the camera x axis",
        apply: |t, p| t.camera.pitch_rad = p[0].to_radians(),
        cause: |v| format!("The camera is pitched {:.2}° {} relative to its nominal mounting: the marker appears {} than it is, and a marker turned by θ about the vertical seems to roll by about −pitch·tan θ (the seed's Z error that grows with |Y|, with opposite signs on either side).", v("pitch_deg").abs(), if v("pitch_deg") >= 0.0 { "up" } else { "down" }, if v("pitch_deg") >= 0.0 { "lower" } else { "higher" }),
        geometric: true,
        nests_in: &[],
        separate: &[],
        separate_any: None,
        unobservable: None,
    },
    EffectSpec {
        name: "camera_yaw_offset",
        domain: CAMERA,
        params: &[sym("yaw_deg", "deg", 20.0, 2.0)],
        summary: "true optical axis yawed right by yaw_deg about the camera y axis",
        apply: |t, p| t.camera.yaw_rad = p[0].to_radians(),
        cause: |v| format!("The camera is turned {:.2}° to the {} of its nominal mounting: every bearing to what it sees (marker, board corners) is off by that angle.", v("yaw_deg").abs(), if v("yaw_deg") >= 0.0 { "right" } else { "left" }),
        geometric: true,
        nests_in: &[],
        separate: &[],
        separate_any: None,
        unobservable: None,
    },
    EffectSpec {
        name: "unmodelled_distortion",
        domain: CAMERA,
        params: &[sym("k1", "", 0.5, 0.05)],
        summary: "true k1 = nominal k1 + k1",
        apply: |t, p| t.camera.k1_extra = p[0],
        cause: |v| format!("The lens bends rays {} than its calibration (radial k1 off by {:+.3}): positions and sizes near the image edges are off, the centre is right.", if v("k1") >= 0.0 { "more outward" } else { "more inward" }, v("k1")),
        geometric: true,
        nests_in: &[],
        separate: &[],
        separate_any: Some("the marker seen both near the image centre and near its edges"),
        unobservable: None,
    },
    EffectSpec {
        name: "lighting_gain",
        domain: CAMERA,
        params: &[sym("gain", "", 0.9, 0.2)],
        summary: "image brightness = nominal * (1 + gain)",
        apply: |t, p| t.camera.lighting_gain = p[0],
        cause: |v| format!("The scene is {:.0} % {} than the set-up's normal light: a nuisance for detection (HSV thresholds), not for geometry.", v("gain").abs() * 100.0, if v("gain") >= 0.0 { "brighter" } else { "darker" }),
        geometric: false,
        nests_in: &[],
        separate: &[],
        separate_any: None,
        unobservable: Some("geometry: brightness changes which images detect, not where the spheres are"),
    },
    EffectSpec {
        name: "camera_lateral_offset",
        domain: VISION_POSE,
        params: &[sym("dy_m", "m", 0.5, 0.02)],
        summary: "true camera position = nominal mount + dy_m along base_link +y (left)",
        apply: |t, p| t.vision_pose.lateral_m = p[0],
        cause: |v| format!("The camera sits {:.0} mm to the robot's {} of where the mount drawing puts it: every position the robot computes from the boards is off sideways by that much, and bearings to near boards turn more than to far ones.", v("dy_m").abs() * 1e3, if v("dy_m") >= 0.0 { "left" } else { "right" }),
        geometric: true,
        nests_in: &[],
        separate: &[
            ("camera_yaw_offset", "starts at clearly different distances from the boards: a lateral offset shifts the image by f·dy/distance, a yaw by a constant"),
            ("board_pose_error", "boards at other places (or one board seen from both sides): a lateral camera offset moves both boards alike"),
        ],
        separate_any: None,
        unobservable: None,
    },
    EffectSpec {
        name: "camera_height_offset",
        domain: VISION_POSE,
        params: &[sym("dz_m", "m", 0.5, 0.02)],
        summary: "true camera position = nominal mount + dz_m along base_link +z (up)",
        apply: |t, p| t.vision_pose.height_m = p[0],
        cause: |v| format!("The camera sits {:.0} mm {} its nominal mount: the boards appear {} in the image, more so when they are near.", v("dz_m").abs() * 1e3, if v("dz_m") >= 0.0 { "above" } else { "below" }, if v("dz_m") >= 0.0 { "lower" } else { "higher" }),
        geometric: true,
        nests_in: &[],
        separate: &[],
        separate_any: Some("starts at clearly different distances from the boards (a height offset shifts the image by f·dz/distance, a tilt by a constant)"),
        unobservable: None,
    },
    EffectSpec {
        name: "board_pose_error",
        domain: VISION_POSE,
        params: &[
            Param {
                key: "board",
                unit: "",
                fit: Fit::Bounded { initial: 1.0, scale: 1.0, lo: 0.0, hi: 1.0 },
                positive: false,
                served: true,
            },
            sym("dx_m", "m", 0.3, 0.01),
            sym("dy_m", "m", 0.3, 0.01),
            sym("dyaw_deg", "deg", 30.0, 1.0),
        ],
        summary: "board `board` (index in `landmarks`) truly sits (dx_m, dy_m) off its recorded centre in map, turned dyaw_deg about the vertical",
        apply: |t, p| {
            t.vision_pose.board = p[0].round().max(0.0) as usize;
            t.vision_pose.board_dx_m = p[1];
            t.vision_pose.board_dy_m = p[2];
            t.vision_pose.board_dyaw_rad = p[3].to_radians();
        },
        cause: |v| format!("The {} board is not where the tape measure put it: ({:+.0}, {:+.0}) mm in the map and turned {:+.1}°: a pose computed from both boards is pulled towards a compromise between them.", if v("board") >= 0.5 { "second" } else { "first" }, v("dx_m") * 1e3, v("dy_m") * 1e3, v("dyaw_deg")),
        geometric: true,
        nests_in: &[],
        separate: &[],
        separate_any: Some("a pose from each board alone (per-board IPPE): a board that is off disagrees with the other"),
        unobservable: None,
    },
    EffectSpec {
        name: "corner_noise",
        domain: VISION_POSE,
        params: &[Param {
            key: "sigma_px",
            unit: "px",
            fit: Fit::Bounded { initial: 0.0, scale: 0.1, lo: 0.0, hi: 5.0 },
            positive: false,
            served: true,
        }],
        summary: "each inner corner of each image lands off its place by N(0, sigma_px) in each axis (print, flatness, detector)",
        apply: |t, p| t.vision_pose.corner_noise_px = p[0].abs(),
        cause: |v| format!("Corners scatter by {:.2} px about where the geometry puts them (print quality, board flatness or the detector): a random error per image, which averaging images removes.", v("sigma_px")),
        geometric: false,
        nests_in: &[],
        separate: &[],
        separate_any: None,
        unobservable: Some("the mean model: a scatter moves no corner on average; it is read from the residuals' scatter within images"),
    },
    EffectSpec {
        name: "compass_offset",
        domain: TOPOLOGICAL,
        params: &[sym("yaw_deg", "deg", 180.0, 2.0)],
        summary: "every panorama starts yaw_deg (CCW) off the map's zero direction: visual compass = true heading - yaw_deg",
        apply: |t, p| t.topological.compass_offset_rad = p[0].to_radians(),
        cause: |v| format!("The panoramas were started {:.1}° {} of the map's zero direction: the visual compass reads every heading {:.1}° {} and would turn the odometry by that much at each heading reset.", v("yaw_deg").abs(), if v("yaw_deg") >= 0.0 { "left (counter-clockwise)" } else { "right (clockwise)" }, v("yaw_deg").abs(), if v("yaw_deg") >= 0.0 { "low" } else { "high" }),
        geometric: true,
        nests_in: &[],
        separate: &[],
        separate_any: Some("the compass heading against the reference heading at the node centres"),
        unobservable: None,
    },
    EffectSpec {
        name: "camera_height_change",
        domain: TOPOLOGICAL,
        params: &[sym("dz_m", "m", 0.5, 0.05)],
        summary: "during the runs the camera is dz_m higher than while the panoramas were taken",
        apply: |t, p| t.topological.camera_dz_m = p[0],
        cause: |v| format!("The camera sits {:.0} mm {} during the runs than when the map was made: every view is shifted vertically against its panorama and matches less well.", v("dz_m").abs() * 1e3, if v("dz_m") >= 0.0 { "higher" } else { "lower" }),
        geometric: true,
        nests_in: &[],
        separate: &[],
        separate_any: None,
        unobservable: None,
    },
    EffectSpec {
        name: "door_state_change",
        domain: TOPOLOGICAL,
        params: &[Param {
            key: "door",
            unit: "",
            fit: Fit::Bounded { initial: 0.0, scale: 1.0, lo: 0.0, hi: 1.0 },
            positive: false,
            served: false,
        }],
        summary: "door `door` of the plan (index) is closed in the panoramas and open during the runs",
        apply: |t, p| {
            t.topological.door_changed = true;
            t.topological.door = p[0].round().max(0.0) as usize;
        },
        cause: |v| format!("Door {} was closed when the panoramas were taken and is open now: the nodes that see it match worse and are confused with their neighbours.", v("door").round()),
        geometric: false,
        nests_in: &[],
        separate: &[],
        separate_any: None,
        unobservable: Some("the heading and odometry models: a door changes which places match, read from where the failures fall"),
    },
    EffectSpec {
        name: "occluders",
        domain: TOPOLOGICAL,
        params: &[Param {
            key: "people",
            unit: "",
            fit: Fit::Bounded { initial: 0.0, scale: 1.0, lo: 0.0, hi: 20.0 },
            positive: false,
            served: false,
        }],
        summary: "`people` people walk about the laboratory during the runs (not in the panoramas)",
        apply: |t, p| t.topological.people = p[0].round().max(0.0) as usize,
        cause: |v| format!("{:.0} people walked about during the runs: views are partly blocked, matches drop and single updates fail.", v("people")),
        geometric: false,
        nests_in: &[],
        separate: &[],
        separate_any: None,
        unobservable: Some("the heading and odometry models: occlusion lowers matches at random places and times"),
    },
];

/// The cause sentence of a kept effect (built-in catalogue; the name when unknown).
pub fn cause(effect: &str, p: &[(String, f64)]) -> String {
    cause_with(effect, p, &[])
}

/// [`cause`] with context values the sentence may read besides the parameters.
pub fn cause_with(effect: &str, p: &[(String, f64)], context: &[(&str, f64)]) -> String {
    let v = |k: &str| {
        p.iter()
            .map(|(n, v)| (n.as_str(), *v))
            .chain(context.iter().copied())
            .find(|(n, _)| *n == k)
            .map_or(f64::NAN, |(_, v)| v)
    };
    match spec(effect) {
        Some(s) => (s.cause)(&v),
        None => effect.to_string(),
    }
}

/// What separates two effects, from the catalogue: a pair hint of either, else a hint of
/// either for any other effect.
pub fn separation_hint(a: &str, b: &str) -> Option<&'static str> {
    let pair = |x: &str, y: &str| {
        spec(x).and_then(|s| s.separate.iter().find(|(o, _)| *o == y).map(|(_, h)| *h))
    };
    pair(a, b)
        .or_else(|| pair(b, a))
        .or_else(|| spec(a).and_then(|s| s.separate_any))
        .or_else(|| spec(b).and_then(|s| s.separate_any))
}

/// Is `special` a special case of `general` (catalogue `nests_in`)?
pub fn nests(general: &str, special: &str) -> bool {
    spec(special).is_some_and(|s| s.nests_in.contains(&general))
}

/// A fitted model as simulator effect strings (`name:key=value,...`), for simulating with it.
pub fn effect_strings(cands: &[Candidate], effects: &[usize], params: &[f64]) -> Vec<String> {
    let mut out = Vec::new();
    let mut o = 0;
    for &e in effects {
        let n = cands[e].params.len();
        let vals: Vec<String> = cands[e]
            .params
            .iter()
            .zip(&params[o..o + n])
            .map(|(p, v)| format!("{}={v}", p.key))
            .collect();
        out.push(format!("{}:{}", cands[e].name, vals.join(",")));
        o += n;
    }
    out
}

/// The terms of a model with its `k`-th parameter moved down and up by `h` (a thousandth of
/// its scale) and that `h`: the catalogue's terms are cheap and linear, so `(up − down)/2h` is
/// their derivative, what a domain's closed-form Jacobian chains through.
pub fn terms_around(
    cands: &[Candidate],
    effects: &[usize],
    params: &[f64],
    k: usize,
) -> (Terms, Terms, f64) {
    let spec = effects
        .iter()
        .flat_map(|&e| cands[e].params.iter())
        .nth(k)
        .expect("k indexes the model's parameters");
    let h = (spec.scale.abs() * 1e-3).max(1e-9);
    let mut p = params.to_vec();
    p[k] = params[k] - h;
    let down = terms_of(cands, effects, &p).0;
    p[k] = params[k] + h;
    let up = terms_of(cands, effects, &p).0;
    (down, up, h)
}

/// Terms of a model: candidate indices into `cands` and their concatenated parameters, each
/// applied through its catalogue entry. Also says whether any term is geometric.
pub fn terms_of(cands: &[Candidate], effects: &[usize], params: &[f64]) -> (Terms, bool) {
    let mut t = Terms::default();
    let mut geometric = false;
    let mut k = 0;
    for &e in effects {
        let n = cands[e].params.len();
        if let Some(s) = spec(&cands[e].name) {
            (s.apply)(&mut t, &params[k..k + n]);
            geometric |= s.geometric;
        }
        k += n;
    }
    (t, geometric)
}

/// Look an effect up by name in the built-in catalogue.
pub fn spec(name: &str) -> Option<&'static EffectSpec> {
    CATALOGUE.iter().find(|s| s.name == name)
}

/// The built-in catalogue entries of one domain.
pub fn of_domain(domain: &str) -> Vec<&'static EffectSpec> {
    CATALOGUE.iter().filter(|s| s.domain == domain).collect()
}

/// One effect with all its parameters. Invariant: `name` is in the catalogue and `params` has
/// exactly its keys, all finite.
#[derive(Debug, Clone, PartialEq)]
pub struct Effect {
    spec: &'static EffectSpec,
    params: BTreeMap<&'static str, f64>,
}

impl Effect {
    /// Build from a name and key/value pairs (built-in catalogue); errors list the valid
    /// names or keys.
    pub fn new(name: &str, values: &[(&str, f64)]) -> Result<Self> {
        let builtin: Vec<&'static EffectSpec> = CATALOGUE.iter().collect();
        Effect::new_in(name, values, &builtin)
    }

    /// Build from a name and key/value pairs, looked up in `catalogue`.
    pub fn new_in(
        name: &str,
        values: &[(&str, f64)],
        catalogue: &[&'static EffectSpec],
    ) -> Result<Self> {
        let spec = catalogue
            .iter()
            .copied()
            .find(|s| s.name == name)
            .ok_or_else(|| AnalysisError::Effect {
                effect: name.to_string(),
                reason: format!(
                    "unknown effect; known: {}",
                    catalogue
                        .iter()
                        .map(|s| s.name)
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            })?;
        let mut params = BTreeMap::new();
        for (k, v) in values {
            let key = spec
                .params
                .iter()
                .map(|p| p.key)
                .find(|p| p == k)
                .ok_or_else(|| AnalysisError::Effect {
                    effect: name.to_string(),
                    reason: format!(
                        "unknown parameter `{k}`; {name} takes {}",
                        spec.keys().join(", ")
                    ),
                })?;
            if !v.is_finite() {
                return Err(AnalysisError::Effect {
                    effect: name.to_string(),
                    reason: format!("parameter `{k}` must be finite, is {v}"),
                });
            }
            params.insert(key, *v);
        }
        if let Some(missing) = spec.params.iter().find(|p| !params.contains_key(p.key)) {
            return Err(AnalysisError::Effect {
                effect: name.to_string(),
                reason: format!(
                    "missing parameter `{}`; {name} takes {}",
                    missing.key,
                    spec.keys().join(", ")
                ),
            });
        }
        if let Some(p) = spec
            .params
            .iter()
            .find(|p| p.positive && params[p.key] <= 0.0)
        {
            return Err(AnalysisError::Effect {
                effect: name.to_string(),
                reason: format!("{} must be positive", p.key),
            });
        }
        Ok(Effect { spec, params })
    }

    pub fn name(&self) -> &'static str {
        self.spec.name
    }
    pub fn domain(&self) -> &'static str {
        self.spec.domain
    }
    pub fn get(&self, key: &str) -> f64 {
        self.params[key]
    }
    pub fn params(&self) -> &BTreeMap<&'static str, f64> {
        &self.params
    }
}

impl fmt::Display for Effect {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let kv: Vec<String> = self
            .params
            .iter()
            .map(|(k, v)| format!("{k}={v}"))
            .collect();
        write!(f, "{}:{}", self.spec.name, kv.join(","))
    }
}

/// `name:key=value,key=value` as on the command line (`--effect mount_yaw:yaw_deg=0.4`).
impl FromStr for Effect {
    type Err = AnalysisError;
    fn from_str(s: &str) -> Result<Self> {
        let builtin: Vec<&'static EffectSpec> = CATALOGUE.iter().collect();
        Effect::parse_in(s, &builtin)
    }
}

impl Effect {
    /// `name:key=value,...` looked up in `catalogue`.
    pub fn parse_in(s: &str, catalogue: &[&'static EffectSpec]) -> Result<Self> {
        let (name, rest) = s.split_once(':').unwrap_or((s, ""));
        let mut values = Vec::new();
        for kv in rest.split(',').filter(|kv| !kv.trim().is_empty()) {
            let (k, v) = kv.split_once('=').ok_or_else(|| AnalysisError::Effect {
                effect: name.to_string(),
                reason: format!("`{kv}` is not key=value"),
            })?;
            let v: f64 = v.trim().parse().map_err(|_| AnalysisError::Effect {
                effect: name.to_string(),
                reason: format!("`{v}` for `{k}` is not a number"),
            })?;
            values.push((k.trim(), v));
        }
        Effect::new_in(name.trim(), &values, catalogue)
    }
}

/// The laser warm-up's decay `exp(−t/τ)`, `t_powered_s` after power-on.
pub fn warmup_decay(t_powered_s: f64, time_constant_s: f64) -> f64 {
    (-t_powered_s / time_constant_s).exp()
}

/// Laser effects in effect (zero = off). Angles in radians inside.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LaserEffects {
    pub range_offset_m: f64,
    pub range_scale_pct: f64,
    pub mount_yaw_rad: f64,
    pub angular_scale_pct: f64,
    pub incidence_bias_at_60deg_m: f64,
    pub side_left_minus_right_m: f64,
    pub warmup_amplitude_m: f64,
    pub warmup_time_constant_s: f64,
    pub reference_dx_m: f64,
    pub reference_dy_m: f64,
}

impl LaserEffects {
    /// Measured range for a beam reported at `theta_reported_rad`, true range `r_true_m`,
    /// incidence `alpha_rad` on the wall, `t_powered_s` after power-on.
    pub fn range_m(
        &self,
        r_true_m: f64,
        theta_reported_rad: f64,
        alpha_rad: f64,
        t_powered_s: f64,
    ) -> f64 {
        self.range_from_secant_m(
            r_true_m,
            theta_reported_rad,
            1.0 / alpha_rad.cos() - 1.0,
            t_powered_s,
        )
    }

    /// [`Self::range_m`] with the incidence given as `1/cos α − 1` (precomputed per beam by
    /// the estimator, which evaluates the model many times on the same geometry).
    pub fn range_from_secant_m(
        &self,
        r_true_m: f64,
        theta_reported_rad: f64,
        secant_minus_1: f64,
        t_powered_s: f64,
    ) -> f64 {
        let decay = if self.warmup_amplitude_m != 0.0 {
            warmup_decay(t_powered_s, self.warmup_time_constant_s)
        } else {
            0.0
        };
        self.range_from_decay_m(r_true_m, theta_reported_rad, secant_minus_1, decay)
    }

    /// [`Self::range_from_secant_m`] with the warm-up's decay `exp(−t/τ)` given (see
    /// [`warmup_decay`]; the estimator computes it once per distinct time).
    pub fn range_from_decay_m(
        &self,
        r_true_m: f64,
        theta_reported_rad: f64,
        secant_minus_1: f64,
        warmup_decay: f64,
    ) -> f64 {
        let mut r = r_true_m * (1.0 + self.range_scale_pct / 100.0) + self.range_offset_m;
        r += self.incidence_bias_at_60deg_m * secant_minus_1;
        if theta_reported_rad > 0.0 {
            r += self.side_left_minus_right_m / 2.0;
        } else if theta_reported_rad < 0.0 {
            r -= self.side_left_minus_right_m / 2.0;
        }
        if self.warmup_amplitude_m != 0.0 {
            r += self.warmup_amplitude_m * warmup_decay;
        }
        r
    }

    /// Direction the beam reported at `theta_reported_rad` really travels, in the laser frame.
    pub fn true_beam_angle_rad(&self, theta_reported_rad: f64) -> f64 {
        theta_reported_rad * (1.0 + self.angular_scale_pct / 100.0) + self.mount_yaw_rad
    }
}

/// Odometry effects in effect (zero = off).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct OdometryEffects {
    pub distance_scale_pct: f64,
    pub forward_scale_pct: f64,
    pub backward_scale_pct: f64,
    pub start_stop_offset_m: f64,
    pub heading_drift_rad_per_m: f64,
    pub gyro_bias_rad_per_s: f64,
    pub gyro_scale_pct: f64,
}

impl OdometryEffects {
    /// Total fractional scale of odometric over true distance for a run in this direction.
    pub fn scale(&self, forward: bool) -> f64 {
        let dir = if forward {
            self.forward_scale_pct
        } else {
            self.backward_scale_pct
        };
        (1.0 + self.distance_scale_pct / 100.0) * (1.0 + dir / 100.0)
    }

    /// True distance of a run whose odometry counted `odometric_m` (the inverse of the
    /// odometric terms; the run noise aside, what the simulator drives).
    pub fn true_distance_m(&self, odometric_m: f64, forward: bool) -> f64 {
        ((odometric_m - self.start_stop_offset_m) / self.scale(forward)).max(0.0)
    }

    /// True heading change over a step of `dt_s` in which the gyro read `gyro_rad_per_s` and
    /// the robot truly travelled `ds_true_m` (the inverse of the gyro terms plus the drift).
    pub fn true_heading_change_rad(&self, gyro_rad_per_s: f64, dt_s: f64, ds_true_m: f64) -> f64 {
        (gyro_rad_per_s - self.gyro_bias_rad_per_s) * dt_s / (1.0 + self.gyro_scale_pct / 100.0)
            + self.heading_drift_rad_per_m * ds_true_m
    }
}

/// All effects of a scenario, split by domain. Each name may appear once.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EffectSet {
    pub effects: Vec<Effect>,
    pub laser: LaserEffects,
    pub odometry: OdometryEffects,
    pub camera: super::marker::CameraEffects,
    pub vision_pose: MountEffects,
    pub topological: SceneEffects,
}

impl EffectSet {
    pub fn new(effects: Vec<Effect>) -> Result<Self> {
        let mut t = Terms::default();
        for (i, e) in effects.iter().enumerate() {
            if effects[..i].iter().any(|o| o.name() == e.name()) {
                return Err(AnalysisError::Effect {
                    effect: e.name().into(),
                    reason: "given twice".into(),
                });
            }
            // The catalogue's term; another domain's effect has none (its simulator reads it
            // from `effects`).
            let values: Vec<f64> = e.spec.params.iter().map(|p| e.get(p.key)).collect();
            (e.spec.apply)(&mut t, &values);
        }
        let Terms {
            laser,
            odometry: odo,
            camera,
            vision_pose,
            topological,
            ..
        } = t;
        Ok(EffectSet {
            effects,
            laser,
            odometry: odo,
            camera,
            vision_pose,
            topological,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_command_line_form_and_names_mistakes() {
        let e: Effect = "warmup_drift:amplitude_m=0.01,time_constant_s=900"
            .parse()
            .unwrap();
        assert_eq!(
            (e.name(), e.get("amplitude_m"), e.get("time_constant_s")),
            ("warmup_drift", 0.01, 900.0)
        );
        assert_eq!(e.to_string().parse::<Effect>().unwrap(), e);
        let err = |s: &str| s.parse::<Effect>().unwrap_err().to_string();
        assert!(err("mount_pitch:deg=1").contains("unknown effect"));
        assert!(err("mount_yaw:yaw_rad=1").contains("yaw_deg"));
        assert!(err("mount_yaw").contains("missing parameter `yaw_deg`"));
        assert!(err("mount_yaw:yaw_deg=abc").contains("not a number"));
        assert!(err("warmup_drift:amplitude_m=0.01,time_constant_s=0").contains("positive"));
        let twice = EffectSet::new(vec![
            "mount_yaw:yaw_deg=1".parse().unwrap(),
            "mount_yaw:yaw_deg=2".parse().unwrap(),
        ]);
        assert!(twice.is_err());
    }

    #[test]
    fn every_catalogue_entry_has_a_term_and_sane_parameters() {
        assert!(CATALOGUE.len() >= 16, "{} entries", CATALOGUE.len());
        for s in CATALOGUE {
            let ones = vec![1.0; s.params.len()];
            let mut t = Terms::default();
            (s.apply)(&mut t, &ones);
            assert_ne!(t, Terms::default(), "{} has no term", s.name);
            // Through an Effect and the EffectSet the simulator uses, the same terms.
            let values: Vec<(&str, f64)> = s.params.iter().map(|p| (p.key, 1.0)).collect();
            let set = EffectSet::new(vec![Effect::new(s.name, &values).unwrap()]).unwrap();
            assert_eq!(
                (set.laser, set.odometry),
                (t.laser, t.odometry),
                "{}",
                s.name
            );
            for p in s.params {
                assert_eq!(
                    crate::domain::unit_of(p.key),
                    p.unit,
                    "{}.{}: unit and key suffix differ",
                    s.name,
                    p.key
                );
                if let Fit::Bounded {
                    initial,
                    scale,
                    lo,
                    hi,
                } = p.fit
                {
                    assert!(
                        lo < hi && (lo..=hi).contains(&initial) && scale > 0.0,
                        "{}.{}",
                        s.name,
                        p.key
                    );
                }
            }
            assert!(
                !(s.cause)(&|_| 0.5).is_empty(),
                "{} has no cause sentence",
                s.name
            );
            for (other, _) in s
                .separate
                .iter()
                .map(|(o, h)| (o, h))
                .chain(s.nests_in.iter().map(|o| (o, &"")))
            {
                assert!(
                    spec(other).is_some_and(|o| o.domain == s.domain || o.domain == CAMERA),
                    "{} names {other}, not of its domain (or the shared camera catalogue)",
                    s.name
                );
            }
        }
    }
}
