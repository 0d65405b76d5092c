//! Appearance-based topological localization (seed 003, Bellotto et al.): panoramas built
//! from each node's snapshots ([`ima::build_panorama`], CLAHE first), the image-matching
//! algorithm with digital zoom ([`ima`]), the visual compass, and the multiple-hypothesis
//! update ([`markov`]) over every run of a `topological` trial, in each configuration the
//! seed compared (zoom on or off, Markov update on or off), from the same update steps so the
//! configurations can be compared pair by pair.
//!
//! The statistics: error counts per configuration (adjacent < 1.5 m, distant) with Wilson
//! intervals beside the seed's tables 4–6, an exact paired (McNemar) test between
//! configurations, the compass error against the reference heading (a `compass_offset`
//! finding when it is not zero), and the spin test of fig. 12 (compass vs odometry heading).

pub mod domain;
pub mod extract;
pub mod gyro;
pub mod ima;
pub mod markov;
pub mod report;
pub mod scene;
#[cfg(all(test, feature = "vision"))]
mod tests;
pub mod tune;
pub mod zoom;

use std::collections::BTreeMap;

use fieldcal_ingest::recording::Recording;
use fieldcal_ingest::trial::PathType;
use serde::Serialize;

use self::extract::{RunRec, Stamped, TopoTrial};
use self::ima::{Grey, Panorama};
use self::markov::{Displacement, Localizer, Node, Observation, Params};
use crate::report::{AnalysisHeader, Baseline, FindingOut, RecordingUsed};
use crate::{AnalysisError, Result};

pub use domain::TopologicalDomain;
pub use extract::KIND as TRIAL_KIND;

/// The estimation's switches and numbers (the seed's values by default).
#[derive(Debug, Clone, Serialize)]
pub struct Settings {
    /// IMA image size: recorded images are resized to it (area averaging).
    pub ima_w: u32,
    pub ima_h: u32,
    pub slots: usize,
    pub epsilon_m: f64,
    pub epsilon_phi: f64,
    /// ρ_in of the digital zoom (1.1 = the seed's 10 %).
    pub zoom_rho: f64,
    pub update_every_m: f64,
    pub update_every_deg: f64,
    pub max_update_hz: f64,
    /// CLAHE on every image (snapshots and run images) before matching.
    pub clahe: bool,
    pub clahe_clip: f64,
    pub clahe_tiles: i32,
    /// Errors to a node closer than this are "adjacent" (the seed's 1.5 m).
    pub adjacent_m: f64,
    /// How the snapshots are placed in a panorama.
    pub panorama: Builder,
    /// The compass is judged on update steps within this distance of the node's centre
    /// (off centre, parallax turns the heading by up to atan(offset / depth)).
    pub compass_max_offset_m: f64,
}

/// Panorama construction (section 3.2). Both take the width from the turn's closure (the
/// pairwise shifts of consecutive snapshots, the last to the first included, summed).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Builder {
    /// Each snapshot placed by its registration with the one before (fieldcal's default).
    Pairwise,
    /// The seed's: each snapshot placed by the IMA with the black-zone rule of table 1.
    BlackZone,
}

/// How one node's panorama was built.
#[derive(Debug, Clone, Serialize)]
pub struct PanoramaNote {
    pub node: String,
    pub snapshots: usize,
    pub width_px: usize,
    /// Where this node's own turn closes (the sum of its pairwise shifts).
    pub closure_px: usize,
    /// The column of each snapshot (the chosen builder's).
    pub cols: Vec<usize>,
    /// The largest disagreement between the two builders' columns (px), when both built it.
    pub builders_disagree_px: Option<usize>,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            ima_w: 72,
            ima_h: 58,
            slots: 8,
            epsilon_m: 0.5,
            epsilon_phi: 0.6,
            zoom_rho: 1.1,
            update_every_m: 0.5,
            update_every_deg: 10.0,
            max_update_hz: 2.0,
            clahe: true,
            clahe_clip: 2.0,
            clahe_tiles: 4,
            adjacent_m: 1.5,
            panorama: Builder::Pairwise,
            compass_max_offset_m: 0.15,
        }
    }
}

/// One configuration of the localizer (the seed's ablations).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct Config {
    pub zoom: bool,
    pub markov: bool,
}

impl Config {
    pub const ALL: [Config; 4] = [
        Config {
            zoom: true,
            markov: true,
        },
        Config {
            zoom: false,
            markov: true,
        },
        Config {
            zoom: true,
            markov: false,
        },
        Config {
            zoom: false,
            markov: false,
        },
    ];
    pub fn label(&self) -> String {
        format!(
            "{} zoom, {} Markov",
            if self.zoom { "with" } else { "no" },
            if self.markov { "with" } else { "no" }
        )
    }
}

/// Error class of an update step.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Outcome {
    Correct,
    Adjacent,
    Distant,
}

/// One update step of one configuration (a row of the `steps` table).
#[derive(Debug, Clone, Serialize)]
pub struct StepRow {
    pub trial: usize,
    pub segment: u32,
    pub route: String,
    pub off_centre_m: f64,
    pub config: Config,
    pub step: usize,
    pub stamp_ns: u64,
    pub true_x_m: f64,
    pub true_y_m: f64,
    pub true_heading_deg: f64,
    pub true_node: usize,
    pub true_node_distance_m: f64,
    /// The IMA gave destinations (an update step in the seed's sense).
    pub updated: bool,
    pub estimated_node: usize,
    pub estimated_to_true_m: f64,
    pub outcome: Outcome,
    pub match_value: f64,
    /// The best three IMA matches (node, value), best first.
    pub top_matches: [(usize, f64); 3],
    pub activity: f64,
    pub destinations: usize,
    pub heading_reset: bool,
    /// The estimated heading (compass at d*, or odometry) and the odometry's before the step.
    pub estimated_heading_deg: f64,
    pub odometry_heading_deg: f64,
    /// Estimated minus true heading (wrapped, degrees).
    pub heading_error_deg: f64,
    pub odometry_heading_error_deg: f64,
    /// The compass heading when it reset the odometry's (MATCH > ε_φ), NaN otherwise.
    pub compass_deg: f64,
    /// The raw odometry since the run's start: heading turned (unwrapped, deg CCW), distance
    /// driven (m) and time (s).
    pub odometry_turned_deg: f64,
    pub odometry_distance_m: f64,
    pub run_time_s: f64,
    /// The raw odometry heading (its own frame, deg).
    pub odometry_yaw_deg: f64,
    /// With a trusted compass: the image's mean grey level over that of the estimated node's
    /// snapshot nearest in heading (as recorded, before CLAHE), NaN otherwise.
    pub brightness_ratio: f64,
    /// With a trusted compass (zoom and Markov): how many rows (IMA image) the scene sits below
    /// the panorama's at the compass column, and the depth ahead of the node along that
    /// heading (environment.json walls); NaN otherwise.
    pub vertical_shift_px: f64,
    pub depth_ahead_m: f64,
}

/// One IMA comparison of a run image with its true node's panorama (a row of `sweeps`).
#[derive(Debug, Clone, Serialize)]
pub struct SweepRow {
    pub trial: usize,
    pub segment: u32,
    pub step: usize,
    pub node: usize,
    /// Distance from the node's centre (m), and its component along the view direction
    /// (positive: in front of the node, towards the scene).
    pub displacement_m: f64,
    pub along_view_m: f64,
    /// Distance to the first wall straight ahead (environment.json walls), NaN without one.
    pub depth_m: f64,
    pub match_plain: f64,
    pub match_zoom_in: f64,
    pub match_zoom_out: f64,
    pub zoom_rho: f64,
}

/// Error counts of one configuration on one group of runs.
#[derive(Debug, Clone, Serialize)]
pub struct ConfigStats {
    pub config: Config,
    /// `lab, through the node centres`, `lab, off centre`, `corridor`, …
    pub runs: String,
    pub triggers: usize,
    pub update_steps: usize,
    pub errors_adjacent: usize,
    pub errors_distant: usize,
    pub errors_total: usize,
    /// Error rate among update steps with its Wilson 95 % interval.
    pub error_rate: f64,
    pub error_rate_ci95: [f64; 2],
}

/// An exact paired comparison of two configurations on the steps both updated.
#[derive(Debug, Clone, Serialize)]
pub struct PairedTest {
    pub runs: String,
    pub a: String,
    pub b: String,
    pub steps: usize,
    /// Wrong in a only / in b only.
    pub a_only_wrong: usize,
    pub b_only_wrong: usize,
    /// Two-sided exact McNemar p-value (binomial on the discordant steps).
    pub p_value: f64,
}

/// The visual compass against the reference heading, on update steps at the right node
/// with MATCH > ε_φ within `compass_max_offset_m` of its centre (with zoom and Markov).
#[derive(Debug, Clone, Serialize)]
pub struct CompassStats {
    pub n: usize,
    pub mean_error_deg: f64,
    pub ci95_deg: [f64; 2],
    pub sd_deg: f64,
    /// Share of those steps within ±10° (the seed's fig. 12 band).
    pub within_10deg: f64,
    /// RMS compass error as recorded, and after subtracting the mean error fitted on the
    /// OTHER nodes (leave one node out): the held-out gain of a compass-offset constant.
    pub heldout_rms_before_deg: f64,
    pub heldout_rms_after_deg: f64,
}

/// Fig. 12: turns in place on a node, compass and odometry heading error after each turn.
#[derive(Debug, Clone, Serialize)]
pub struct SpinStats {
    pub segment: u32,
    pub counter_clockwise: bool,
    pub turns: usize,
    pub compass_max_abs_error_deg: f64,
    /// Odometry heading error (uncorrected, unwrapped) at the end of each full turn.
    pub odometry_error_per_turn_deg: Vec<f64>,
    /// (true turned angle deg, in the spin's direction; compass error deg; odometry error deg)
    /// per update step.
    pub series: Vec<(f64, f64, f64)>,
}

/// The seed's published counts beside fieldcal's for the matching configuration.
#[derive(Debug, Clone, Serialize)]
pub struct PublishedRow {
    pub table: u32,
    pub case: String,
    pub published_steps: u32,
    pub published_errors: u32,
    pub published_rate: f64,
    pub published_rate_ci95: [f64; 2],
    /// The configuration and runs of this trial it is set beside (None: the trial has none).
    pub simulated: Option<ConfigStats>,
    /// Exact two-sided test of equal error rates (Fisher), when simulated.
    pub p_value: Option<f64>,
}

/// The whole analysis.
#[derive(Debug, Clone, Serialize)]
pub struct TopologicalAnalysis {
    #[serde(flatten)]
    pub header: AnalysisHeader,
    pub settings: Settings,
    pub nodes: Vec<String>,
    pub panoramas: usize,
    pub panorama_width_px: usize,
    pub panorama_notes: Vec<PanoramaNote>,
    pub images: usize,
    pub triggers: usize,
    pub stats: Vec<ConfigStats>,
    pub paired: Vec<PairedTest>,
    pub compass: CompassStats,
    pub spins: Vec<SpinStats>,
    pub published: Vec<PublishedRow>,
    /// Nodes whose update steps fail most (node id, steps there, wrong there) with zoom and
    /// Markov: where to look for a changed scene (a door, furniture, light).
    pub failures_by_node: Vec<(String, usize, usize)>,
    /// The thresholds and zoom this trial's match distributions recommend.
    pub recommended: tune::Recommended,
    /// The camera height of the runs against the map's (None: too few trusted steps).
    pub height: Option<HeightStats>,
    /// The light of the runs against the map's (None: too few trusted steps).
    pub light: Option<LightStats>,
    /// Each door's views against the other views at the same nodes (a changed door).
    pub doors: Vec<scene::DoorViews>,
    /// The odometry's heading effects against the compass (None: too few readings).
    pub gyro: Option<gyro::GyroFit>,
    /// The digital-zoom model against the `sweep` segments (None without sweeps).
    pub zoom: Option<zoom::ZoomStudy>,
}

/// The rows behind the analysis (the tidy tables).
pub struct TopologicalData {
    pub steps: Vec<StepRow>,
    pub sweeps: Vec<SweepRow>,
    /// Every sweep image at every ρ of [`zoom::RHOS`].
    pub zoom: Vec<zoom::ZoomRow>,
    pub nodes: Vec<Node>,
}

pub(crate) fn wrap(a: f64) -> f64 {
    markov::wrap_angle_rad(a)
}

/// A binomial proportion and its Wilson 95 % interval.
pub fn wilson95(k: usize, n: usize) -> (f64, [f64; 2]) {
    let (p, lo, hi) = crate::marker::geometry::wilson95(k, n);
    (p, [lo, hi])
}

fn ln_choose(n: usize, k: usize) -> f64 {
    fn ln_fact(n: usize) -> f64 {
        (1..=n).map(|i| (i as f64).ln()).sum()
    }
    ln_fact(n) - ln_fact(k) - ln_fact(n - k)
}

/// Two-sided exact McNemar test: the discordant counts `b`, `c` under Binomial(b + c, ½).
pub fn mcnemar_exact_p(b: usize, c: usize) -> f64 {
    let n = b + c;
    if n == 0 {
        return 1.0;
    }
    let k = b.min(c);
    let tail: f64 = (0..=k)
        .map(|i| (ln_choose(n, i) - n as f64 * std::f64::consts::LN_2).exp())
        .sum();
    (2.0 * tail).min(1.0)
}

/// Two-sided Fisher exact test of a 2×2 table [[a, b], [c, d]] (sum of the tables no more
/// likely than the observed one, margins fixed).
pub fn fisher_exact_p(a: usize, b: usize, c: usize, d: usize) -> f64 {
    let (r1, r2, c1) = (a + b, c + d, a + c);
    let n = r1 + r2;
    let p =
        |x: usize| -> f64 { (ln_choose(r1, x) + ln_choose(r2, c1 - x) - ln_choose(n, c1)).exp() };
    let lo = c1.saturating_sub(r2);
    let hi = c1.min(r1);
    let p_obs = p(a);
    (lo..=hi)
        .map(p)
        .filter(|v| *v <= p_obs * (1.0 + 1e-9))
        .sum::<f64>()
        .min(1.0)
}

fn nearest_node(nodes: &[Node], x: f64, y: f64) -> (usize, f64) {
    nodes
        .iter()
        .enumerate()
        .map(|(i, n)| (i, (n.x_m - x).hypot(n.y_m - y)))
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap_or((0, f64::INFINITY))
}

fn nearest(v: &[Stamped], t: u64) -> Option<&Stamped> {
    let i = v.partition_point(|s| s.stamp_ns < t);
    let a = i.checked_sub(1).and_then(|k| v.get(k));
    let b = v.get(i);
    match (a, b) {
        (Some(a), Some(b)) => Some(if t - a.stamp_ns <= b.stamp_ns - t {
            a
        } else {
            b
        }),
        (a, b) => a.or(b),
    }
}

/// The update triggers of a run (the seed's rule: the robot moved `update_every_m` or turned
/// `update_every_deg` since the last trigger, at most `max_update_hz`), from the odometry
/// alone, so every configuration updates at the same steps: the image index of each.
fn triggers(run: &RunRec, s: &Settings) -> Vec<usize> {
    let mut out = Vec::new();
    let Some(first) = run.odometry.first() else {
        return out;
    };
    let min_gap_ns = (1e9 / s.max_update_hz.max(1e-3)) as u64;
    let mut last = *first;
    for o in &run.odometry {
        let moved = (o.x_m - last.x_m).hypot(o.y_m - last.y_m);
        let turned = wrap(o.yaw_rad - last.yaw_rad).abs().to_degrees();
        if (moved >= s.update_every_m || turned >= s.update_every_deg)
            && o.stamp_ns - last.stamp_ns >= min_gap_ns
        {
            // The first image at or after the trigger (within half a second).
            let i = run.images.partition_point(|im| im.stamp_ns < o.stamp_ns);
            if let Some(im) = run.images.get(i) {
                if im.stamp_ns - o.stamp_ns <= 500_000_000 {
                    out.push(i);
                }
            }
            last = *o;
        }
    }
    out
}

/// What the IMA says of one run image against every panorama.
struct Looks {
    /// Per node: plain (match, heading) and zoomed (match, heading); None without a panorama.
    plain: Vec<Option<(f64, f64)>>,
    zoom: Vec<Option<(f64, f64)>>,
    sweep: Option<(f64, f64, f64)>,
}

/// The compass: heading (map, CCW) of a camera whose image's left edge matches at `col`,
/// the panorama's column 0 being map heading 0 (the mapping protocol's zero direction).
fn heading_of(col: usize, w: usize) -> f64 {
    wrap(-ima::compass_rad(col, w))
}

fn look(img: &Grey, panos: &[Option<Panorama>], s: &Settings, true_node: usize) -> Looks {
    let z = ima::Zoomed::new(img, s.zoom_rho);
    let present: Vec<&Panorama> = panos.iter().flatten().collect();
    let mut found = ima::ima_zoomed_all(&present, &z, s.slots).into_iter();
    let parts: Vec<Option<ima::ZoomParts>> = panos
        .iter()
        .map(|p| p.as_ref().and_then(|_| found.next()))
        .collect();
    let w = |k: usize| panos[k].as_ref().map_or(1, |p| p.width());
    let sweep = parts.get(true_node).copied().flatten().map(|p| {
        (
            p.plain.best_match,
            p.zoom_in.map_or(f64::NAN, |o| o.best_match),
            p.zoom_out.map_or(f64::NAN, |o| o.best_match),
        )
    });
    Looks {
        plain: parts
            .iter()
            .enumerate()
            .map(|(k, p)| p.map(|p| (p.plain.best_match, heading_of(p.plain.col, w(k)))))
            .collect(),
        zoom: parts
            .iter()
            .enumerate()
            .map(|(k, p)| p.map(|p| (p.best.best_match, heading_of(p.best.col, w(k)))))
            .collect(),
        sweep,
    }
}

/// Decoded, resized and (optionally) equalized grey images, each with its mean grey level
/// as recorded (before equalization: the light of the scene).
#[cfg(feature = "vision")]
fn decode_all(
    images: &[extract::ImageRec],
    s: &Settings,
    expected: Option<(u32, u32)>,
) -> Vec<std::result::Result<(Grey, f64), String>> {
    use fieldcal_vision::GreyImage;
    use rayon::prelude::*;
    images
        .par_iter()
        .map(|im| {
            let g = GreyImage::decode(&im.data, &im.format).map_err(|e| e.to_string())?;
            if let Some((w, h)) = expected {
                if (g.width, g.height) != (w, h) {
                    return Err(format!(
                        "image at {} ns is {}x{}, the camera_info says {w}x{h}",
                        im.stamp_ns, g.width, g.height
                    ));
                }
            }
            let g = g.resized(s.ima_w, s.ima_h).map_err(|e| e.to_string())?;
            let mean = g.px.iter().map(|v| f64::from(*v)).sum::<f64>() / g.px.len().max(1) as f64;
            let g = if s.clahe {
                g.clahe(s.clahe_clip, s.clahe_tiles)
                    .map_err(|e| e.to_string())?
            } else {
                g
            };
            Ok((
                Grey {
                    w: g.width as usize,
                    h: g.height as usize,
                    px: g.px.iter().map(|v| *v as f32).collect(),
                },
                mean,
            ))
        })
        .collect()
}

/// Distance to the first wall along `yaw` from (x, y), from environment.json walls.
fn depth_ahead(walls: &[([f64; 2], [f64; 2])], x: f64, y: f64, yaw: f64) -> f64 {
    let (dx, dy) = (yaw.cos(), yaw.sin());
    let mut best = f64::NAN;
    for (a, b) in walls {
        let (ex, ey) = (b[0] - a[0], b[1] - a[1]);
        let den = dx * ey - dy * ex;
        if den.abs() < 1e-12 {
            continue;
        }
        let (wx, wy) = (a[0] - x, a[1] - y);
        let t = (wx * ey - wy * ex) / den;
        let u = (wx * dy - wy * dx) / den;
        if t > 1e-6 && (0.0..=1.0).contains(&u) && (best.is_nan() || t < best) {
            best = t;
        }
    }
    best
}

/// The mean grey level of every run image and of every snapshot (with its heading), per node.
struct Light<'a> {
    runs: &'a [Vec<f64>],
    snapshots: &'a [Vec<(f64, f64)>],
}

impl Light<'_> {
    /// Run image over the snapshot of `node` nearest in heading to `heading` (rad).
    fn ratio(&self, run: usize, image: usize, node: usize, heading: f64) -> f64 {
        let Some(m) = self.runs.get(run).and_then(|v| v.get(image)) else {
            return f64::NAN;
        };
        let snap = self.snapshots.get(node).and_then(|v| {
            v.iter().min_by(|a, b| {
                wrap(a.0 - heading)
                    .abs()
                    .total_cmp(&wrap(b.0 - heading).abs())
            })
        });
        match snap {
            Some((_, sm)) if *sm > 1.0 => m / sm,
            _ => f64::NAN,
        }
    }
}

/// Localize every run of one trial in every configuration.
#[allow(clippy::too_many_arguments)]
fn localize_trial(
    k: usize,
    t: &TopoTrial,
    run_images: &[Vec<Option<Grey>>],
    panos: &[Option<Panorama>],
    light: &Light,
    s: &Settings,
    steps: &mut Vec<StepRow>,
    sweeps: &mut Vec<SweepRow>,
) -> usize {
    let params = |c: &Config| Params {
        epsilon_m: s.epsilon_m,
        epsilon_phi: s.epsilon_phi,
        markov: c.markov,
    };
    let mut n_triggers = 0;
    for (ri, run) in t.runs.iter().enumerate() {
        // Sweeps are the zoom study's (`zoom`), not localization runs.
        if run.path == PathType::Sweep {
            continue;
        }
        let Some(t0) = run.truth.first() else {
            continue;
        };
        let Some(o0) = nearest(&run.odometry, t0.stamp_ns).copied() else {
            continue;
        };
        let (start_node, _) = nearest_node(&t.nodes, t0.x_m, t0.y_m);
        let odo_turn = unwrapped(&run.odometry);
        let mut odo_dist = Vec::with_capacity(run.odometry.len());
        let mut acc = 0.0;
        for (i, o) in run.odometry.iter().enumerate() {
            if i > 0 {
                let p = &run.odometry[i - 1];
                acc += (o.x_m - p.x_m).hypot(o.y_m - p.y_m);
            }
            odo_dist.push((o.stamp_ns, acc));
        }
        let run_t0 = run.odometry.first().map_or(0, |o| o.stamp_ns);
        // Per configuration: the localizer, the odometry pose at the last reset and the
        // correction from odometric to map heading.
        let mut state: Vec<(Config, Localizer, Stamped, f64)> = Config::ALL
            .iter()
            .map(|c| {
                (
                    *c,
                    Localizer::new(t.nodes.clone(), params(c), start_node, t0.yaw_rad),
                    o0,
                    t0.yaw_rad - o0.yaw_rad,
                )
            })
            .collect();
        for (step, im) in triggers(run, s).into_iter().enumerate() {
            let Some(img) = run_images[ri].get(im).and_then(|g| g.as_ref()) else {
                continue;
            };
            let stamp = run.images[im].stamp_ns;
            let (Some(truth), Some(o)) =
                (nearest(&run.truth, stamp), nearest(&run.odometry, stamp))
            else {
                continue;
            };
            n_triggers += 1;
            let (true_node, true_d) = nearest_node(&t.nodes, truth.x_m, truth.y_m);
            let looks = look(img, panos, s, true_node);
            if let Some((plain, zin, zout)) = looks.sweep {
                let n = &t.nodes[true_node];
                let (dx, dy) = (truth.x_m - n.x_m, truth.y_m - n.y_m);
                sweeps.push(SweepRow {
                    trial: k,
                    segment: run.segment,
                    step,
                    node: true_node,
                    displacement_m: dx.hypot(dy),
                    along_view_m: dx * truth.yaw_rad.cos() + dy * truth.yaw_rad.sin(),
                    depth_m: depth_ahead(&t.walls, truth.x_m, truth.y_m, truth.yaw_rad),
                    match_plain: plain,
                    match_zoom_in: zin,
                    match_zoom_out: zout,
                    zoom_rho: s.zoom_rho,
                });
            }
            for (cfg, loc, reset, corr) in state.iter_mut() {
                let obs_src = if cfg.zoom { &looks.zoom } else { &looks.plain };
                let obs: Vec<Observation> = obs_src
                    .iter()
                    .enumerate()
                    .filter_map(|(node, v)| {
                        v.map(|(m, h)| Observation {
                            node,
                            match_value: m,
                            heading_rad: h,
                        })
                    })
                    .collect();
                let (dx, dy) = (o.x_m - reset.x_m, o.y_m - reset.y_m);
                let (c, sn) = (reset.yaw_rad.cos(), reset.yaw_rad.sin());
                let odometry_heading = o.yaw_rad + *corr;
                let a = Displacement {
                    forward_m: c * dx + sn * dy,
                    left_m: -sn * dx + c * dy,
                    dyaw_rad: wrap(o.yaw_rad - reset.yaw_rad),
                    odometry_heading_rad: odometry_heading,
                };
                let st = loc.update(&a, &obs);
                // The scene's vertical offset against the panorama the compass read (with zoom
                // and Markov only: the camera height of the runs).
                let (vshift, vdepth) = match (cfg.zoom && cfg.markov, st.heading_reset_rad) {
                    (true, Some(h)) => {
                        let pano = panos.get(st.node).and_then(|p| p.as_ref());
                        let n = &t.nodes[st.node];
                        let v = pano.and_then(|p| {
                            let w = p.width();
                            let col = (((-h).rem_euclid(std::f64::consts::TAU)
                                / std::f64::consts::TAU)
                                * w as f64)
                                .round() as usize
                                % w.max(1);
                            scene::vertical_shift_px(img, p.image(), col, VERTICAL_MAX_PX)
                        });
                        (
                            v.unwrap_or(f64::NAN),
                            depth_ahead(&t.walls, n.x_m, n.y_m, h),
                        )
                    }
                    _ => (f64::NAN, f64::NAN),
                };
                if st.reset_odometry {
                    *reset = *o;
                }
                if let Some(h) = st.heading_reset_rad {
                    *corr = h - o.yaw_rad;
                }
                let mut top: Vec<(usize, f64)> =
                    obs.iter().map(|o| (o.node, o.match_value)).collect();
                top.sort_by(|a, b| b.1.total_cmp(&a.1));
                let top3 = [0, 1, 2].map(|i| top.get(i).copied().unwrap_or((usize::MAX, f64::NAN)));
                let est = &t.nodes[st.node];
                let tn = &t.nodes[true_node];
                let dist = (est.x_m - tn.x_m).hypot(est.y_m - tn.y_m);
                let outcome = if st.node == true_node {
                    Outcome::Correct
                } else if dist < s.adjacent_m {
                    Outcome::Adjacent
                } else {
                    Outcome::Distant
                };
                steps.push(StepRow {
                    trial: k,
                    segment: run.segment,
                    route: run.route.clone(),
                    off_centre_m: run.off_centre_m.unwrap_or(f64::NAN),
                    config: *cfg,
                    step,
                    stamp_ns: stamp,
                    true_x_m: truth.x_m,
                    true_y_m: truth.y_m,
                    true_heading_deg: truth.yaw_rad.to_degrees(),
                    true_node,
                    true_node_distance_m: true_d,
                    updated: st.reset_odometry,
                    estimated_node: st.node,
                    estimated_to_true_m: dist,
                    outcome,
                    match_value: st.match_value,
                    top_matches: top3,
                    activity: st.destinations.first().map_or(f64::NAN, |d| d.activity),
                    destinations: st.destinations.len(),
                    heading_reset: st.heading_reset_rad.is_some(),
                    estimated_heading_deg: st.heading_rad.to_degrees(),
                    odometry_heading_deg: odometry_heading.to_degrees(),
                    heading_error_deg: wrap(st.heading_rad - truth.yaw_rad).to_degrees(),
                    odometry_heading_error_deg: wrap(odometry_heading - truth.yaw_rad).to_degrees(),
                    compass_deg: st.heading_reset_rad.map_or(f64::NAN, f64::to_degrees),
                    vertical_shift_px: vshift,
                    depth_ahead_m: vdepth,
                    brightness_ratio: st
                        .heading_reset_rad
                        .map_or(f64::NAN, |h| light.ratio(ri, im, st.node, h)),
                    odometry_turned_deg: at(&odo_turn, o.stamp_ns).to_degrees(),
                    odometry_distance_m: at(&odo_dist, o.stamp_ns),
                    run_time_s: o.stamp_ns.saturating_sub(run_t0) as f64 * 1e-9,
                    odometry_yaw_deg: o.yaw_rad.to_degrees(),
                });
            }
        }
    }
    n_triggers
}

/// The runs' group label of a step (which published table it compares with).
fn group_of(route: &str, off_centre_m: f64) -> String {
    match route {
        "spin" => "spins on a node".into(),
        "lab_corridor" => "lab and corridor".into(),
        r => {
            if off_centre_m.abs() < 0.05 {
                format!("{r}, through the node centres")
            } else {
                format!("{r}, off centre")
            }
        }
    }
}

fn stats_of(rows: &[&StepRow], config: Config, runs: &str) -> ConfigStats {
    let mine: Vec<&&StepRow> = rows.iter().filter(|r| r.config == config).collect();
    let upd: Vec<&&&StepRow> = mine.iter().filter(|r| r.updated).collect();
    let adj = upd
        .iter()
        .filter(|r| r.outcome == Outcome::Adjacent)
        .count();
    let dist = upd.iter().filter(|r| r.outcome == Outcome::Distant).count();
    let (rate, ci) = wilson95(adj + dist, upd.len());
    ConfigStats {
        config,
        runs: runs.into(),
        triggers: mine.len(),
        update_steps: upd.len(),
        errors_adjacent: adj,
        errors_distant: dist,
        errors_total: adj + dist,
        error_rate: rate,
        error_rate_ci95: ci,
    }
}

fn paired(rows: &[&StepRow], a: Config, b: Config, runs: &str) -> PairedTest {
    let key = |r: &StepRow| (r.trial, r.segment, r.step);
    let bs: BTreeMap<_, &StepRow> = rows
        .iter()
        .filter(|r| r.config == b && r.updated)
        .map(|r| (key(r), *r))
        .collect();
    let (mut n, mut ao, mut bo) = (0, 0, 0);
    for r in rows.iter().filter(|r| r.config == a && r.updated) {
        if let Some(o) = bs.get(&key(r)) {
            n += 1;
            let (wa, wb) = (r.outcome != Outcome::Correct, o.outcome != Outcome::Correct);
            ao += usize::from(wa && !wb);
            bo += usize::from(wb && !wa);
        }
    }
    PairedTest {
        runs: runs.into(),
        a: a.label(),
        b: b.label(),
        steps: n,
        a_only_wrong: ao,
        b_only_wrong: bo,
        p_value: mcnemar_exact_p(ao, bo),
    }
}

fn compass_stats(rows: &[StepRow], s: &Settings) -> CompassStats {
    let best = Config {
        zoom: true,
        markov: true,
    };
    let used: Vec<&StepRow> = rows
        .iter()
        .filter(|r| {
            r.config == best
                && r.updated
                && r.outcome == Outcome::Correct
                && r.match_value > s.epsilon_phi
                && r.true_node_distance_m <= s.compass_max_offset_m
        })
        .collect();
    let errs: Vec<f64> = used.iter().map(|r| r.heading_error_deg).collect();
    if errs.len() < 3 {
        return CompassStats {
            n: errs.len(),
            mean_error_deg: f64::NAN,
            ci95_deg: [f64::NAN, f64::NAN],
            sd_deg: f64::NAN,
            within_10deg: f64::NAN,
            heldout_rms_before_deg: f64::NAN,
            heldout_rms_after_deg: f64::NAN,
        };
    }
    let sm = crate::stats::summary(&errs);
    // The steps at one node share its panorama's placement errors: the interval is the wider
    // of the per-step one and the one over node means (when three or more nodes count).
    let mut by_node: BTreeMap<(usize, usize), Vec<f64>> = BTreeMap::new();
    for r in &used {
        by_node
            .entry((r.trial, r.true_node))
            .or_default()
            .push(r.heading_error_deg);
    }
    let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt();
    let mut after = Vec::new();
    for (key, v) in &by_node {
        let others: Vec<f64> = by_node
            .iter()
            .filter(|(k, _)| *k != key)
            .flat_map(|(_, o)| o.iter().copied())
            .collect();
        if others.is_empty() {
            continue;
        }
        let m = others.iter().sum::<f64>() / others.len() as f64;
        after.extend(v.iter().map(|e| e - m));
    }
    let (before_rms, after_rms) = if after.is_empty() {
        (f64::NAN, f64::NAN)
    } else {
        (rms(&errs), rms(&after))
    };
    let mut ci = sm.ci95;
    if by_node.len() >= 3 {
        let means: Vec<f64> = by_node
            .values()
            .map(|v| v.iter().sum::<f64>() / v.len() as f64)
            .collect();
        let half = crate::stats::summary(&means);
        let h = (half.ci95[1] - half.ci95[0]) / 2.0;
        if h > (ci[1] - ci[0]) / 2.0 {
            ci = [sm.mean - h, sm.mean + h];
        }
    }
    CompassStats {
        n: errs.len(),
        mean_error_deg: sm.mean,
        ci95_deg: ci,
        sd_deg: sm.sd,
        within_10deg: errs.iter().filter(|e| e.abs() <= 10.0).count() as f64 / errs.len() as f64,
        heldout_rms_before_deg: before_rms,
        heldout_rms_after_deg: after_rms,
    }
}

/// Runs declared farther than this beside the node centres do not calibrate the gyro: off
/// centre, parallax turns the compass by up to atan(offset / depth) (7° at 0.25 m and 2 m),
/// and that error follows the route's turns.
pub const GYRO_MAX_OFF_CENTRE_M: f64 = 0.05;

/// The trusted compass readings of the zoom + Markov configuration as the gyro fit's rows:
/// spins and runs through the node centres (sweeps are not localized).
fn gyro_rows(rows: &[StepRow]) -> Vec<gyro::GyroRow> {
    let best = Config {
        zoom: true,
        markov: true,
    };
    let mut out: Vec<gyro::GyroRow> = Vec::new();
    for r in rows.iter().filter(|r| {
        r.config == best
            && r.compass_deg.is_finite()
            // NaN (not stated, spins) counts as through the centre.
            && (r.off_centre_m.is_nan() || r.off_centre_m.abs() < GYRO_MAX_OFF_CENTRE_M)
    }) {
        let raw = (r.odometry_yaw_deg - r.compass_deg).to_radians();
        let run = (r.trial, r.segment);
        // Unwrapped along the run (the previous reading of the same run).
        let e = match out.iter().rev().find(|g| g.run == run) {
            Some(p) => p.error_rad + wrap(raw - p.error_rad),
            None => wrap(raw),
        };
        out.push(gyro::GyroRow {
            run,
            turned_rad: r.odometry_turned_deg.to_radians(),
            time_s: r.run_time_s,
            distance_m: r.odometry_distance_m,
            error_rad: e,
        });
    }
    out
}

/// The light of the runs against the map's: the mean log brightness ratio of the trusted
/// update steps (outliers beyond 4 MAD dropped: people in view, a wrong node).
#[derive(Debug, Clone, Serialize)]
pub struct LightStats {
    pub n: usize,
    pub dropped: usize,
    /// exp(mean log ratio) − 1 with its 95 % interval (the catalogue's `gain`).
    pub gain: f64,
    pub ci95: [f64; 2],
    /// RMS log ratio as recorded and after the gain fitted on the other runs (leave one run
    /// out), in per cent of brightness.
    pub heldout_rms_before_pct: f64,
    pub heldout_rms_after_pct: f64,
}

/// The items whose value lies within 4 robust SDs (1.4826 MAD) of the median, the cut at
/// least `floor`.
fn within_4_mad<T>(items: &[T], value: impl Fn(&T) -> f64, floor: f64) -> Vec<&T> {
    let mut v: Vec<f64> = items.iter().map(&value).collect();
    let med = crate::stats::median(&mut v);
    let Some(sd) = crate::stats::robust_sd(v.into_iter(), floor / 4.0) else {
        return items.iter().collect();
    };
    items
        .iter()
        .filter(|x| (value(x) - med).abs() <= 4.0 * sd)
        .collect()
}

/// The largest vertical offset searched (IMA rows; 6 rows = 0.2 m at 3 m with f 87 px).
pub const VERTICAL_MAX_PX: usize = 6;

/// The camera height of the runs against the map's: dz = shift × depth / f over the trusted
/// steps (outliers beyond 4 MAD dropped).
#[derive(Debug, Clone, Serialize)]
pub struct HeightStats {
    pub n: usize,
    pub dropped: usize,
    pub shift_px: f64,
    pub dz_m: f64,
    pub ci95: [f64; 2],
    pub sd_m: f64,
}

/// The smallest camera height change claimed (m; a third of a row at 3 m).
pub const HEIGHT_MIN_M: f64 = 0.02;

fn height_stats(rows: &[StepRow], f_px: f64) -> Option<HeightStats> {
    let all: Vec<(f64, f64)> = rows
        .iter()
        .filter(|r| r.vertical_shift_px.is_finite() && r.depth_ahead_m.is_finite())
        .map(|r| {
            (
                r.vertical_shift_px,
                r.vertical_shift_px * r.depth_ahead_m / f_px,
            )
        })
        .collect();
    if all.len() < 5 || f_px.is_nan() || f_px <= 0.0 {
        return None;
    }
    let kept = within_4_mad(&all, |x| x.1, 0.01);
    if kept.len() < 5 {
        return None;
    }
    let dz: Vec<f64> = kept.iter().map(|x| x.1).collect();
    let sm = crate::stats::summary(&dz);
    Some(HeightStats {
        n: kept.len(),
        dropped: all.len() - kept.len(),
        shift_px: kept.iter().map(|x| x.0).sum::<f64>() / kept.len() as f64,
        dz_m: sm.mean,
        ci95: sm.ci95,
        sd_m: sm.sd,
    })
}

/// The smallest light change claimed (views from off the node centre differ by a few per cent).
pub const LIGHT_MIN_GAIN: f64 = 0.05;

fn light_stats(rows: &[StepRow]) -> Option<LightStats> {
    let best = Config {
        zoom: true,
        markov: true,
    };
    let all: Vec<(u32, usize, f64)> = rows
        .iter()
        .filter(|r| r.config == best && r.brightness_ratio > 0.0)
        .map(|r| (r.segment, r.trial, r.brightness_ratio.ln()))
        .collect();
    if all.len() < 5 {
        return None;
    }
    let kept = within_4_mad(&all, |x| x.2, 0.02);
    let logs: Vec<f64> = kept.iter().map(|x| x.2).collect();
    if logs.len() < 5 {
        return None;
    }
    let sm = crate::stats::summary(&logs);
    let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt();
    let mut after = Vec::new();
    let mut before = Vec::new();
    let mut runs: Vec<(usize, u32)> = kept.iter().map(|x| (x.1, x.0)).collect();
    runs.sort_unstable();
    runs.dedup();
    if runs.len() >= 2 {
        for r in &runs {
            let other: Vec<f64> = kept
                .iter()
                .filter(|x| (x.1, x.0) != *r)
                .map(|x| x.2)
                .collect();
            let m = other.iter().sum::<f64>() / other.len() as f64;
            for x in kept.iter().filter(|x| (x.1, x.0) == *r) {
                before.push(x.2);
                after.push(x.2 - m);
            }
        }
    }
    let pct = |v: f64| (v.exp() - 1.0) * 100.0;
    Some(LightStats {
        n: logs.len(),
        dropped: all.len() - logs.len(),
        gain: sm.mean.exp() - 1.0,
        ci95: [sm.ci95[0].exp() - 1.0, sm.ci95[1].exp() - 1.0],
        heldout_rms_before_pct: if before.is_empty() {
            f64::NAN
        } else {
            pct(rms(&before))
        },
        heldout_rms_after_pct: if after.is_empty() {
            f64::NAN
        } else {
            pct(rms(&after))
        },
    })
}

/// Unwrapped heading (rad, CCW) of each sample from the first.
fn unwrapped(v: &[Stamped]) -> Vec<(u64, f64)> {
    let mut out = Vec::with_capacity(v.len());
    let mut acc = 0.0;
    for (i, s) in v.iter().enumerate() {
        if i > 0 {
            acc += wrap(s.yaw_rad - v[i - 1].yaw_rad);
        }
        out.push((s.stamp_ns, acc));
    }
    out
}

fn at(series: &[(u64, f64)], t: u64) -> f64 {
    let i = series.partition_point(|s| s.0 < t);
    series
        .get(i)
        .or_else(|| series.last())
        .map_or(f64::NAN, |s| s.1)
}

fn spin_stats(rows: &[StepRow], t: &[TopoTrial]) -> Vec<SpinStats> {
    let best = Config {
        zoom: true,
        markov: true,
    };
    let mut out = Vec::new();
    for (k, trial) in t.iter().enumerate() {
        for run in trial.runs.iter().filter(|r| r.path == PathType::Spin) {
            if run.truth.is_empty() || run.odometry.is_empty() {
                continue;
            }
            let truth = unwrapped(&run.truth);
            let odo = unwrapped(&run.odometry);
            // Clockwise (the mapping's way, -1) or counter-clockwise (+1).
            let dir = if truth.last().map_or(0.0, |s| s.1) < 0.0 {
                -1.0
            } else {
                1.0
            };
            let mut series = Vec::new();
            let mut max_c: f64 = 0.0;
            for r in rows
                .iter()
                .filter(|r| r.config == best && r.trial == k && r.segment == run.segment)
            {
                let (tt, ot) = (at(&truth, r.stamp_ns), at(&odo, r.stamp_ns));
                let c = if r.updated {
                    r.heading_error_deg
                } else {
                    f64::NAN
                };
                if c.is_finite() {
                    max_c = max_c.max(c.abs());
                }
                series.push(((dir * tt).to_degrees(), c, (ot - tt).to_degrees()));
            }
            let total = truth.last().map_or(0.0, |s| dir * s.1);
            let turns = (total / std::f64::consts::TAU).round() as usize;
            let per_turn = (1..=turns)
                .filter_map(|n| {
                    let target = n as f64 * std::f64::consts::TAU;
                    let ts = truth.iter().find(|s| dir * s.1 >= target - 1e-3)?.0;
                    Some((at(&odo, ts) - at(&truth, ts)).to_degrees())
                })
                .collect();
            out.push(SpinStats {
                segment: run.segment,
                counter_clockwise: dir > 0.0,
                turns,
                compass_max_abs_error_deg: max_c,
                odometry_error_per_turn_deg: per_turn,
                series,
            });
        }
    }
    out
}

/// The seed's tables 4–6 (embedded from `datasets/measured/bellotto_localization_errors.csv`).
const PUBLISHED: &str = include_str!("../../../datasets/measured/bellotto_localization_errors.csv");

/// Which configuration and runs of this trial each published row is set beside.
fn published_rows(stats: &[ConfigStats]) -> Vec<PublishedRow> {
    let zm = Config {
        zoom: true,
        markov: true,
    };
    let nm = Config {
        zoom: false,
        markov: true,
    };
    let zn = Config {
        zoom: true,
        markov: false,
    };
    let mut out = Vec::new();
    for line in PUBLISHED.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        if f.len() < 6 {
            continue;
        }
        let (Ok(table), Ok(steps), Ok(errors)) = (
            f[0].parse::<u32>(),
            f[2].parse::<u32>(),
            f[5].parse::<u32>(),
        ) else {
            continue;
        };
        let case = f[1].to_string();
        let (cfg, runs_prefix) = match (table, case.as_str()) {
            (4, c) if c.starts_with("no zoom & node") => (nm, "through the node centres"),
            (4, c) if c.starts_with("no zoom") => (nm, "off centre"),
            (4, _) => (zm, "off centre"),
            (5, c) if c.starts_with("with Markov") => (zm, "off centre"),
            (5, _) => (zn, "off centre"),
            _ => (zm, "lab and corridor"),
        };
        let sim = stats
            .iter()
            .find(|s| s.config == cfg && s.runs.ends_with(runs_prefix) && s.update_steps > 0)
            .cloned();
        let (rate, ci) = wilson95(errors as usize, steps as usize);
        let p = sim.as_ref().map(|s| {
            fisher_exact_p(
                errors as usize,
                (steps - errors) as usize,
                s.errors_total,
                s.update_steps - s.errors_total,
            )
        });
        out.push(PublishedRow {
            table,
            case,
            published_steps: steps,
            published_errors: errors,
            published_rate: rate,
            published_rate_ci95: ci,
            simulated: sim,
            p_value: p,
        });
    }
    out
}

/// One node's panorama from its snapshots: the width from the turn's closure, the columns
/// by the chosen builder (and the other's, to say how far they disagree).
pub fn build(snaps: &[Grey], s: &Settings) -> std::result::Result<(Grey, PanoramaNote), String> {
    let shifts = ima::register_pairwise(snaps)?;
    let width: usize = shifts.iter().sum();
    build_with(snaps, &shifts, width, s)
}

/// [`build`] with the shifts already registered and the width given (a node's own closure, once
/// it agrees with the other nodes'; see `analyze`).
pub fn build_with(
    snaps: &[Grey],
    shifts: &[usize],
    width: usize,
    s: &Settings,
) -> std::result::Result<(Grey, PanoramaNote), String> {
    let pairwise: Vec<usize> = std::iter::once(0)
        .chain(shifts.iter().scan(0, |acc, d| {
            *acc += d;
            Some(*acc % width.max(1))
        }))
        .take(snaps.len())
        .collect();
    let black = ima::build_panorama(snaps, width, s.slots);
    let (img, cols) = match s.panorama {
        Builder::Pairwise => (
            ima::place_snapshots(snaps, &pairwise, width)?,
            pairwise.clone(),
        ),
        Builder::BlackZone => black.clone()?,
    };
    let disagree = black.ok().map(|(_, b)| {
        b.iter()
            .zip(&pairwise)
            .map(|(a, p)| {
                let d = a.abs_diff(*p) % width;
                d.min(width - d)
            })
            .max()
            .unwrap_or(0)
    });
    Ok((
        img,
        PanoramaNote {
            node: String::new(),
            snapshots: snaps.len(),
            width_px: width,
            closure_px: shifts.iter().sum(),
            cols,
            builders_disagree_px: disagree,
        },
    ))
}

/// The shortest compass offset the engine claims (degrees): below this a mean error is
/// within the compass's own resolution (one panorama column is about 0.66° at 72 px, 45°).
pub const COMPASS_MIN_DEG: f64 = 1.0;

/// The held-out gain (per cent less compass RMS, leave one node out) a compass offset needs.
pub const COMPASS_MIN_GAIN_PCT: f64 = 10.0;

/// Analyse `topological` recordings: each trial's own panoramas localize its own runs.
#[cfg(feature = "vision")]
pub fn analyze(
    recordings: &[Recording],
    s: &Settings,
) -> Result<(TopologicalAnalysis, TopologicalData)> {
    let origin = recordings
        .first()
        .map(|p| p.path.display().to_string())
        .unwrap_or_default();
    let mut trials = Vec::new();
    for r in recordings {
        trials.push(extract::load(r, TRIAL_KIND)?);
    }
    let mut steps = Vec::new();
    let mut sweeps = Vec::new();
    let mut n_images = 0;
    let mut n_triggers = 0;
    let mut n_panos = 0;
    let mut pano_w = 0;
    let mut notes = Vec::new();
    let (mut zoom_rows, mut zoom_sweeps, mut zoom_peaks) = (Vec::new(), Vec::new(), Vec::new());
    let mut door_views = Vec::new();
    for (k, t) in trials.iter_mut().enumerate() {
        let bad = |reason: String| AnalysisError::Data {
            origin: t.source.clone(),
            reason,
        };
        let cam = t.camera.ok_or_else(|| {
            bad("no /camera/camera_info: the panorama width needs the focal length".into())
        })?;
        if t.panoramas.is_empty() {
            return Err(bad(
                "no panorama segment (path \"panorama\"): the map has no images to match against"
                    .into(),
            ));
        }
        let expected = Some((cam.width_px, cam.height_px));
        let mut panos: Vec<Option<Panorama>> = (0..t.nodes.len()).map(|_| None).collect();
        // Pass 1: each node's snapshots and their pairwise shifts.
        let mut registered = Vec::new();
        for p in &t.panoramas {
            let decoded = decode_all(&p.images, s, expected);
            n_images += decoded.len();
            let mut snaps = Vec::new();
            let mut means = Vec::new();
            for (i, d) in decoded.into_iter().enumerate() {
                match d {
                    Ok((g, m)) => {
                        snaps.push(g);
                        means.push(m);
                    }
                    Err(e) => t.skipped.push(format!(
                        "panorama of node {} (segment {}), snapshot {i}: {e}",
                        t.nodes[p.node].id, p.segment
                    )),
                }
            }
            match ima::register_pairwise(&snaps) {
                Ok(shifts) => registered.push((p, snaps, shifts, means)),
                Err(e) => t.skipped.push(format!(
                    "panorama of node {} (segment {}): {e}",
                    t.nodes[p.node].id, p.segment
                )),
            }
        }
        // One camera: the median closure is what every node's turn should close at.
        let mut closures: Vec<usize> = registered.iter().map(|r| r.2.iter().sum()).collect();
        // Per node: (heading, mean grey level) of each snapshot, for the light of the runs.
        let mut snap_light: Vec<Vec<(f64, f64)>> = vec![Vec::new(); t.nodes.len()];
        closures.sort_unstable();
        let width = closures.get(closures.len() / 2).copied().unwrap_or(0);
        pano_w = width;
        let mut all_shifts: Vec<usize> = registered
            .iter()
            .flat_map(|r| r.2.iter().copied())
            .collect();
        all_shifts.sort_unstable();
        let step = all_shifts.get(all_shifts.len() / 2).copied().unwrap_or(0);
        // Pass 2: a node whose own turn does not close near the median is registered again
        // with each step within ±25 % of the others' median step.
        for (p, snaps, shifts, means) in &mut registered {
            let id = t.nodes[p.node].id.clone();
            let closure: usize = shifts.iter().sum();
            if closure.abs_diff(width) * 100 > 3 * width {
                if let Ok(again) =
                    ima::register_pairwise_in(snaps, step - step / 4, step + step / 4)
                {
                    let c2: usize = again.iter().sum();
                    t.skipped.push(format!(
                        "panorama of node {id}: its turn closed at {closure} px, the other nodes' at {width} px (few features?); registered again within ±25 % of their {step} px step: closes at {c2} px"
                    ));
                    *shifts = again;
                }
            }
            let (p, snaps, shifts) = (&*p, &*snaps, &*shifts);
            // Each panorama closes at its own turn (the column ↔ angle scale of its own
            // shifts), once those agree with the other nodes'.
            let own: usize = shifts.iter().sum();
            match build_with(snaps, shifts, own, s) {
                Ok((img, note)) => {
                    snap_light[p.node] = note
                        .cols
                        .iter()
                        .zip(means.iter())
                        .map(|(c, m)| (heading_of(*c, own), *m))
                        .collect();
                    panos[p.node] = Some(Panorama::new(img));
                    n_panos += 1;
                    notes.push(PanoramaNote { node: id, ..note });
                }
                Err(e) => t.skipped.push(format!(
                    "panorama of node {id} (segment {}): {e}",
                    p.segment
                )),
            }
        }
        for (i, p) in panos.iter().enumerate() {
            if p.is_none() {
                t.skipped.push(format!(
                    "node {} has no panorama: it cannot be recognised, only reached by odometry",
                    t.nodes[i].id
                ));
            }
        }
        if panos.iter().all(|p| p.is_none()) {
            return Err(bad("no panorama could be built (see skipped)".into()));
        }
        let mut run_images = Vec::new();
        let mut run_means = Vec::new();
        for run in &t.runs {
            let decoded = decode_all(&run.images, s, expected);
            n_images += decoded.len();
            let mut v = Vec::new();
            let mut mv = Vec::new();
            for (i, d) in decoded.into_iter().enumerate() {
                match d {
                    Ok((g, m)) => {
                        v.push(Some(g));
                        mv.push(m);
                    }
                    Err(e) => {
                        t.skipped
                            .push(format!("run segment {}, image {i}: {e}", run.segment));
                        v.push(None);
                        mv.push(f64::NAN);
                    }
                }
            }
            run_means.push(mv);
            if run.images.is_empty() {
                t.skipped.push(format!(
                    "run segment {} has no images: nothing to localize",
                    run.segment
                ));
            }
            run_images.push(v);
        }
        let light = Light {
            runs: &run_means,
            snapshots: &snap_light,
        };
        n_triggers += localize_trial(
            k,
            t,
            &run_images,
            &panos,
            &light,
            s,
            &mut steps,
            &mut sweeps,
        );
        let half_fov = (f64::from(cam.width_px) / 2.0 / cam.fx_px).atan();
        let ids: Vec<String> = t.nodes.iter().map(|n| n.id.clone()).collect();
        door_views.extend(scene::door_views(
            k, &steps, &sweeps, &t.walls, &t.doors, &ids, half_fov,
        ));
        let f_px = cam.fx_px * f64::from(s.ima_w) / f64::from(cam.width_px.max(1));
        zoom::study_trial(
            k,
            t,
            &run_images,
            &panos,
            s,
            f_px,
            &mut zoom_rows,
            &mut zoom_sweeps,
            &mut zoom_peaks,
        );
    }
    let zoom_study = (!zoom_sweeps.is_empty()).then(|| zoom::summarize(zoom_sweeps, zoom_peaks));
    if steps.is_empty() && zoom_study.is_none() {
        return Err(AnalysisError::Data {
            origin,
            reason: "no update step and no sweep: the runs have no images, odometry or ground truth (route, spin or sweep segments)".into(),
        });
    }
    let all: Vec<&StepRow> = steps.iter().collect();
    let mut groups: Vec<String> = steps
        .iter()
        .map(|r| group_of(&r.route, r.off_centre_m))
        .collect();
    groups.sort();
    groups.dedup();
    let mut stats = Vec::new();
    let mut paired_tests = Vec::new();
    for g in &groups {
        let rows: Vec<&StepRow> = all
            .iter()
            .filter(|r| &group_of(&r.route, r.off_centre_m) == g)
            .copied()
            .collect();
        for c in Config::ALL {
            stats.push(stats_of(&rows, c, g));
        }
        let [zm, nm, zn, _] = Config::ALL;
        paired_tests.push(paired(&rows, zm, nm, g));
        paired_tests.push(paired(&rows, zm, zn, g));
    }
    let compass = compass_stats(&steps, s);
    let gyro_fit = gyro::fit(&gyro_rows(&steps));
    let light = light_stats(&steps);
    let f_ima = trials.iter().find_map(|t| t.camera).map_or(f64::NAN, |c| {
        c.fx_px * f64::from(s.ima_w) / f64::from(c.width_px.max(1))
    });
    let height = height_stats(&steps, f_ima);
    let spins = spin_stats(&steps, &trials);
    let published = published_rows(&stats);
    let best = Config {
        zoom: true,
        markov: true,
    };
    let nodes_all: Vec<Node> = trials.first().map(|t| t.nodes.clone()).unwrap_or_default();
    let mut failures: Vec<(String, usize, usize)> = nodes_all
        .iter()
        .enumerate()
        .map(|(i, n)| {
            let here: Vec<&StepRow> = steps
                .iter()
                .filter(|r| r.config == best && r.updated && r.true_node == i)
                .collect();
            (
                n.id.clone(),
                here.len(),
                here.iter()
                    .filter(|r| r.outcome != Outcome::Correct)
                    .count(),
            )
        })
        .filter(|f| f.1 > 0)
        .collect();
    failures.sort_by_key(|f| std::cmp::Reverse(f.2 * 1000 / f.1.max(1)));
    // The compass finding: the mean compass error at the right node, when its interval
    // excludes zero and it exceeds the compass's resolution.
    let mut findings = Vec::new();
    let mut constants = BTreeMap::new();
    let name = domain::NAME;
    // Held out by node, the offset must also predict the other nodes' compass better (by
    // COMPASS_MIN_GAIN_PCT): a few nodes' own placement errors are not an offset of all.
    if compass.n >= 3
        && (compass.ci95_deg[0] > 0.0 || compass.ci95_deg[1] < 0.0)
        && compass.mean_error_deg.abs() >= COMPASS_MIN_DEG
        && compass.heldout_rms_after_deg
            < compass.heldout_rms_before_deg * (1.0 - COMPASS_MIN_GAIN_PCT / 100.0)
    {
        // compass = true − yaw_deg: the offset is minus the mean error.
        let v = -compass.mean_error_deg;
        let ci = [-compass.ci95_deg[1], -compass.ci95_deg[0]];
        let ps = vec![("yaw_deg".to_string(), v)];
        let gain = if compass.heldout_rms_before_deg > 0.0 {
            100.0 * (1.0 - compass.heldout_rms_after_deg / compass.heldout_rms_before_deg)
        } else {
            0.0
        };
        let evidence = format!(
            "{} update steps at the right node with MATCH > ε_φ: compass minus reference heading {:+.2}° (95 % {:+.2} to {:+.2}°, SD {:.2}°); held out by node, the compass RMS goes {:.2}° → {:.2}° ({gain:.0} % less)",
            compass.n, compass.mean_error_deg, compass.ci95_deg[0], compass.ci95_deg[1], compass.sd_deg,
            compass.heldout_rms_before_deg, compass.heldout_rms_after_deg
        );
        findings.push(FindingOut {
            effect: "compass_offset".into(),
            parameters: ps.iter().cloned().collect(),
            ci95: [("yaw_deg".to_string(), ci)].into_iter().collect(),
            gain_pct: gain,
            evidence,
            cause: crate::sim::effects::cause("compass_offset", &ps),
        });
    }
    if let Some(g) = &gyro_fit {
        for p in g.params.iter().filter(|p| p.found) {
            let ps = vec![(p.key.clone(), p.value)];
            let gain = if g.heldout_rms_before_deg > 0.0 {
                100.0 * (1.0 - g.heldout_rms_after_deg / g.heldout_rms_before_deg)
            } else {
                0.0
            };
            findings.push(FindingOut {
                effect: p.effect.clone(),
                parameters: ps.iter().cloned().collect(),
                ci95: [(p.key.clone(), p.ci95)].into_iter().collect(),
                gain_pct: gain,
                evidence: format!(
                    "{} trusted compass readings in {} runs ({} dropped as another node's): odometry minus compass heading grows by {} {:.4} (95 % {:.4} to {:.4}) {}; held out by run, the heading error goes {:.2}° → {:.2}° RMS with the effects found",
                    g.n, g.runs, g.dropped, p.key, p.value, p.ci95[0], p.ci95[1],
                    match p.effect.as_str() { "gyro_scale" => "of every turn", "gyro_bias" => "per second", _ => "per metre" },
                    g.heldout_rms_before_deg, g.heldout_rms_after_deg
                ),
                cause: crate::sim::effects::cause(&p.effect, &ps),
            });
        }
    }
    if let Some(l) = light
        .as_ref()
        .filter(|l| l.gain.abs() >= LIGHT_MIN_GAIN && (l.ci95[0] > 0.0 || l.ci95[1] < 0.0))
    {
        let ps = vec![("gain".to_string(), l.gain)];
        let gain = if l.heldout_rms_before_pct > 0.0 {
            100.0 * (1.0 - l.heldout_rms_after_pct / l.heldout_rms_before_pct)
        } else {
            0.0
        };
        findings.push(FindingOut {
            effect: "lighting_gain".into(),
            parameters: ps.iter().cloned().collect(),
            ci95: [("gain".to_string(), l.ci95)].into_iter().collect(),
            gain_pct: gain,
            evidence: format!(
                "{} trusted update steps ({} dropped): each image's mean grey level over its node's snapshot nearest in heading, as recorded, averages {:+.1} % (95 % {:+.1} to {:+.1} %); the IMA's normalized correlation does not see it, CLAHE evens it out",
                l.n, l.dropped, l.gain * 100.0, l.ci95[0] * 100.0, l.ci95[1] * 100.0
            ),
            cause: crate::sim::effects::cause("lighting_gain", &ps),
        });
    }
    if let Some(hs) = height
        .as_ref()
        .filter(|h| h.dz_m.abs() >= HEIGHT_MIN_M && (h.ci95[0] > 0.0 || h.ci95[1] < 0.0))
    {
        let ps = vec![("dz_m".to_string(), hs.dz_m)];
        findings.push(FindingOut {
            effect: "camera_height_change".into(),
            parameters: ps.iter().cloned().collect(),
            ci95: [("dz_m".to_string(), hs.ci95)].into_iter().collect(),
            gain_pct: 0.0,
            evidence: format!(
                "{} trusted update steps ({} dropped): the scene sits {:+.2} rows below its panorama's at the compass column, {:+.3} m of camera height at the depth ahead (95 % {:+.3} to {:+.3} m, SD {:.3} m)",
                hs.n, hs.dropped, hs.shift_px, hs.dz_m, hs.ci95[0], hs.ci95[1], hs.sd_m
            ),
            cause: crate::sim::effects::cause("camera_height_change", &ps),
        });
    }
    // A camera height change lowers every match, the plain door views most: with one found,
    // a door's drop is not told apart from it.
    let height_found = findings.iter().any(|f| f.effect == "camera_height_change");
    let mut confounded = Vec::new();
    if height_found {
        for d in door_views.iter_mut().filter(|d| d.found) {
            d.found = false;
            confounded.push(crate::discovery::Confounded {
                effects: vec!["door_state_change".into(), "camera_height_change".into()],
                reason: format!(
                    "door {} ({}): its views match {:+.3} worse, but the camera height changed too, which lowers the plain door views most",
                    d.index, d.door, d.difference
                ),
                separate_by: "runs with the camera at its mapping height".into(),
            });
        }
    }
    for d in door_views.iter().filter(|d| d.found) {
        let ps = vec![("door".to_string(), d.index as f64)];
        findings.push(FindingOut {
            effect: "door_state_change".into(),
            parameters: ps.iter().cloned().collect(),
            ci95: [("door".to_string(), [d.index as f64, d.index as f64])]
                .into_iter()
                .collect(),
            gain_pct: 0.0,
            evidence: format!(
                "door {} ({}): the {} views that look at it from node(s) {} match their own node's panorama {:.3} against {:.3} for the {} other views there ({:+.3}, 95 % {:+.3} to {:+.3}); wrong-node updates {} of {} against {} of {}",
                d.index, d.door, d.views, d.nodes.join(", "), d.match_door, d.match_other,
                d.other_views, d.difference, d.ci95[0], d.ci95[1], d.failures_door, d.views,
                d.failures_other, d.other_views
            ),
            cause: crate::sim::effects::cause("door_state_change", &ps),
        });
    }
    let vf = serde_json::json!({ "kind": TRIAL_KIND, "recordings": recordings.len(), "slots": s.slots, "image_px": [s.ima_w, s.ima_h] });
    for (key, v) in [
        ("epsilon_m", s.epsilon_m),
        ("epsilon_phi", s.epsilon_phi),
        ("zoom_rho", s.zoom_rho),
    ] {
        constants.insert(
            format!("{name}.settings.{key}"),
            serde_json::json!({ "value": v, "ci95": [v, v], "valid_for": vf, "status": crate::domain::HYPOTHESIS, "evidence": "the setting the error counts were obtained with (the seed's value)" }),
        );
    }
    let recommended = tune::recommend(&steps, &sweeps, &zoom_rows, s.epsilon_m);
    let rec = |key: &str, v: Option<f64>, evidence: String| {
        v.map(|v| {
            (
                format!("{name}.recommended.{key}"),
                serde_json::json!({ "value": v, "ci95": [v, v], "valid_for": vf, "status": crate::domain::HYPOTHESIS, "evidence": evidence }),
            )
        })
    };
    let r = &recommended;
    constants.extend(
        [
            rec(
                "epsilon_m",
                r.epsilon_m,
                format!(
                    "Youden's J over {} triggers, own node against the best wrong node: {:.0} % of own-node matches above it, {:.0} % of wrong-node ones",
                    r.triggers,
                    r.epsilon_m_tpr * 100.0,
                    r.epsilon_m_fpr * 100.0
                ),
            ),
            rec(
                "epsilon_phi",
                r.epsilon_phi,
                format!(
                    "the lowest threshold from ε_M up with ≥ 95 % of compass readings within ±10° ({:.0} % of {})",
                    r.epsilon_phi_within_10deg * 100.0,
                    r.compass_readings
                ),
            ),
            rec(
                "zoom_rho",
                r.zoom_rho,
                format!(
                    "the largest zoom whose sweeps recognize over one unbroken interval above ε_M: {}",
                    r.zoom_unbroken
                        .iter()
                        .map(|(rho, ok, n)| format!("ρ {rho}: {ok} of {n}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            ),
        ]
        .into_iter()
        .flatten(),
    );
    let recordings_used = trials
        .iter()
        .map(|t| RecordingUsed {
            path: t.source.clone(),
            trial_id: t.trial_id.clone(),
            segments: t.panoramas.len() + t.runs.len(),
            messages: t.messages.clone(),
            scans: 0,
            skipped: t.skipped.clone(),
        })
        .collect();
    let best_stats = stats
        .iter()
        .filter(|x| x.config == best)
        .fold((0, 0), |a, x| (a.0 + x.errors_total, a.1 + x.update_steps));
    let header = AnalysisHeader {
        kind: TRIAL_KIND.into(),
        robot: trials.first().map(|t| t.robot.clone()).unwrap_or_default(),
        recordings: recordings_used,
        engine_version: env!("CARGO_PKG_VERSION").into(),
        baseline: Baseline {
            model: "the map's panoramas as taken, the compass's zero at map heading 0".into(),
            heldout_rms: compass.heldout_rms_before_deg,
            unit: "deg (compass minus reference heading, SD)".into(),
            heldout_rms_m: f64::NAN,
            n: best_stats.1,
            groups: groups.len(),
        },
        findings,
        confounded,
        constants,
        search: Vec::new(),
        limits: Vec::new(),
        design_advice: Vec::new(),
        criteria: Default::default(),
        tables: Default::default(),
    };
    let a = TopologicalAnalysis {
        header,
        settings: s.clone(),
        nodes: nodes_all.iter().map(|n| n.id.clone()).collect(),
        panoramas: n_panos,
        panorama_width_px: pano_w,
        panorama_notes: notes,
        images: n_images,
        triggers: n_triggers,
        stats,
        paired: paired_tests,
        compass,
        spins,
        published,
        failures_by_node: failures,
        zoom: zoom_study,
        gyro: gyro_fit,
        doors: door_views,
        light,
        height,
        recommended,
    };
    Ok((
        a,
        TopologicalData {
            steps,
            sweeps,
            zoom: zoom_rows,
            nodes: nodes_all,
        },
    ))
}
