//! The laser forward model for the discovery engine: the simulator's sensor model
//! ([`LaserEffects`]) applied to every (pose, beam) row, with the catalogue as candidates.

use std::sync::{Arc, Mutex};

use nalgebra::{Point2, Vector2};
use rayon::prelude::*;

use super::extract::{BeamTable, LaserTrial};
use crate::discovery::{Candidate, Problem, ProblemData};
use crate::sim::effects::{self, LaserEffects};
use crate::sim::world::{RayHit, World, RAYS};

/// The laser catalogue as discovery candidates, in catalogue order, with the catalogue's
/// physical bounds. `t_max_s` is the longest time since power-on in the data: a warm-up time
/// constant is only a drift if the trial can observe it ([`effects::Fit::TrialTime`]).
pub fn candidates(t_max_s: f64) -> Vec<Candidate> {
    effects::of_domain(effects::LASER)
        .iter()
        .map(|s| s.candidate(t_max_s))
        .collect()
}

/// Effects built from a model (candidate indices) and its parameter vector, through the
/// catalogue's terms; `true` when a term moves the beams (they must be re-cast).
pub fn effects_from(
    cands: &[Candidate],
    effects: &[usize],
    params: &[f64],
) -> (LaserEffects, bool) {
    let (t, geometric) = effects::terms_of(cands, effects, params);
    (t.laser, geometric)
}

/// Incidence beyond which the model holds the incidence term constant.
pub const MAX_INCIDENCE_DEG: f64 = 85.0;

/// Rows = (pose, beam) means of the beam table; weight = number of scans averaged.
pub struct LaserProblem {
    pub y: Vec<f64>,
    pub w: Vec<f64>,
    pub g: Vec<u32>,
    pub n_groups: usize,
    pub beam: Vec<u32>,
    pub theta: Vec<f64>,
    pub t_s: Vec<f64>,
    pub x: Vec<f64>,
    pub y0: Vec<f64>,
    pub yaw: Vec<f64>,
    pub trial: Vec<u32>,
    pub expected: Vec<f64>,
    pub incidence: Vec<f64>,
    /// `1/cos α − 1` of the expected incidence (α capped at [`MAX_INCIDENCE_DEG`]).
    pub secant_minus_1: Vec<f64>,
    /// Unit direction of the reported beam in the map, (cos, sin)(yaw + θ).
    dir_in_map: Vec<(f64, f64)>,
    /// Index of the row's reported beam angle in `angles_rad` (the distinct θ values).
    angle_slot: Vec<u32>,
    angles_rad: Vec<f64>,
    /// Index of the row's time since power-on in `times_s` (the distinct `t_s` values: the
    /// beams of a pose share their scans, so a warm-up term needs one `exp` per pose).
    time_slot: Vec<u32>,
    times_s: Vec<f64>,
    /// The last ray casts, by the geometric parameters they were cast with (the fits vary
    /// the other parameters far more often, e.g. in every Jacobian column).
    casts: Mutex<Vec<(GeometryKey, Casts)>>,
    pub worlds: Vec<World>,
    pub cands: Vec<Candidate>,
}

/// The parameters that move the beams: reference dx, dy, angular scale, mount yaw (bits).
type GeometryKey = [u64; 4];

/// One row's ray cast: the true range, `1/cos α − 1` (α capped at [`MAX_INCIDENCE_DEG`])
/// and their derivatives by the beam's heading and origin in the map, the hit wall held.
#[derive(Debug, Clone, Copy)]
struct Cast {
    range_m: f64,
    secant_minus_1: f64,
    d_range_d_heading: f64,
    d_range_d_x: f64,
    d_range_d_y: f64,
    d_secant_d_heading: f64,
}

type Casts = Arc<Vec<Cast>>;

/// Rows a parallel task of `predict` and `jacobian` takes.
const ROWS_PER_TASK: usize = 2048;

/// Ray casts kept per problem (one per geometry; a fit's folds run in parallel).
const CASTS_KEPT: usize = 8;

impl LaserProblem {
    /// Aggregate `table` into (group, beam) rows, keeping every `beam_stride`-th beam.
    pub fn new(trials: &[LaserTrial], table: &BeamTable, beam_stride: u32) -> Self {
        let n_groups = table.groups.len();
        // Rows are contiguous per group in the table; accumulate per (group, beam).
        let mut index = std::collections::HashMap::new();
        let mut p = LaserProblem {
            y: vec![],
            w: vec![],
            g: vec![],
            n_groups,
            beam: vec![],
            theta: vec![],
            t_s: vec![],
            x: vec![],
            y0: vec![],
            yaw: vec![],
            trial: vec![],
            expected: vec![],
            incidence: vec![],
            secant_minus_1: vec![],
            dir_in_map: vec![],
            angle_slot: vec![],
            angles_rad: vec![],
            time_slot: vec![],
            times_s: vec![],
            casts: Mutex::new(Vec::new()),
            worlds: trials.iter().map(|t| World::new(&t.env)).collect(),
            cands: candidates(table.t_powered_s.iter().copied().fold(0.0, f64::max)),
        };
        for i in 0..table.len() {
            if !table.beam[i].is_multiple_of(beam_stride.max(1)) {
                continue;
            }
            let key = (table.group[i], table.beam[i]);
            let r = *index.entry(key).or_insert_with(|| {
                p.y.push(0.0);
                p.w.push(0.0);
                p.g.push(table.group[i]);
                p.beam.push(table.beam[i]);
                p.theta.push(table.angle_rad[i]);
                p.t_s.push(0.0);
                p.x.push(table.laser_x_m[i]);
                p.y0.push(table.laser_y_m[i]);
                p.yaw.push(table.laser_yaw_rad[i]);
                p.trial.push(table.trial[i]);
                p.expected.push(table.expected_m[i]);
                p.incidence.push(table.incidence_rad[i]);
                p.y.len() - 1
            });
            p.y[r] += table.range_m[i];
            p.t_s[r] += table.t_powered_s[i];
            p.w[r] += 1.0;
        }
        for r in 0..p.y.len() {
            p.y[r] /= p.w[r];
            p.t_s[r] /= p.w[r];
        }
        p.secant_minus_1 = p
            .incidence
            .iter()
            .map(|a| 1.0 / a.min(MAX_INCIDENCE_DEG.to_radians()).cos() - 1.0)
            .collect();
        p.dir_in_map = p
            .yaw
            .iter()
            .zip(&p.theta)
            .map(|(yaw, theta)| {
                let (s, c) = (yaw + theta).sin_cos();
                (c, s)
            })
            .collect();
        (p.angle_slot, p.angles_rad) = distinct(&p.theta);
        (p.time_slot, p.times_s) = distinct(&p.t_s);
        p
    }

    /// The warm-up's `exp(−t/τ)` of every distinct time (`times_s`).
    fn warm_decay(&self, time_constant_s: f64) -> Vec<f64> {
        self.times_s
            .iter()
            .map(|&t| effects::warmup_decay(t, time_constant_s))
            .collect()
    }
}

/// The distinct values of `values` (by bits, in order of appearance) and each one's index.
fn distinct(values: &[f64]) -> (Vec<u32>, Vec<f64>) {
    let mut slot_of = std::collections::HashMap::new();
    let mut distinct = Vec::new();
    let slots = values
        .iter()
        .map(|&v| {
            *slot_of.entry(v.to_bits()).or_insert_with(|| {
                distinct.push(v);
                distinct.len() as u32 - 1
            })
        })
        .collect();
    (slots, distinct)
}

impl LaserProblem {
    /// The [`Cast`] of every row (true range, `1/cos α − 1` and their derivatives) with the
    /// beams moved by `fx`'s geometric parameters: re-cast, or the cast already made for the
    /// same geometry.
    fn casts_for(&self, fx: &LaserEffects) -> Casts {
        let key: GeometryKey = [
            fx.reference_dx_m.to_bits(),
            fx.reference_dy_m.to_bits(),
            fx.angular_scale_pct.to_bits(),
            fx.mount_yaw_rad.to_bits(),
        ];
        let lock = || self.casts.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((_, c)) = lock().iter().find(|(k, _)| *k == key) {
            return Arc::clone(c);
        }

        // The true direction is the reported one turned by θ·scale + mount yaw, so each
        // distinct θ needs one sin/cos, not each row.
        let turn: Vec<(f64, f64)> = self
            .angles_rad
            .iter()
            .map(|&theta| {
                let (s, c) = (fx.true_beam_angle_rad(theta) - theta).sin_cos();
                (c, s)
            })
            .collect();
        let cos_max = MAX_INCIDENCE_DEG.to_radians().cos();
        let ray = |i: usize| {
            let (c0, s0) = self.dir_in_map[i];
            let (c1, s1) = turn[self.angle_slot[i] as usize];
            let dir = Vector2::new(c0 * c1 - s0 * s1, s0 * c1 + c0 * s1);
            let origin = Point2::new(
                self.x[i] + fx.reference_dx_m,
                self.y0[i] + fx.reference_dy_m,
            );
            (origin, dir)
        };
        let cast = |i: usize, hit: Option<RayHit>| match hit {
            // min(α, 85°) through its cosine: cos is decreasing on [0, π/2], and the secant
            // is constant beyond the cap.
            Some(hit) => {
                let cos_a = hit.cos_incidence.max(cos_max);
                let d_secant_d_heading = if hit.cos_incidence > cos_max {
                    -hit.d_cos_d_heading / (cos_a * cos_a)
                } else {
                    0.0
                };
                Cast {
                    range_m: hit.range_m,
                    secant_minus_1: 1.0 / cos_a - 1.0,
                    d_range_d_heading: hit.d_range_d_heading,
                    d_range_d_x: hit.d_range_d_origin.x,
                    d_range_d_y: hit.d_range_d_origin.y,
                    d_secant_d_heading,
                }
            }
            None => Cast {
                range_m: self.expected[i],
                secant_minus_1: self.secant_minus_1[i],
                d_range_d_heading: 0.0,
                d_range_d_x: 0.0,
                d_range_d_y: 0.0,
                d_secant_d_heading: 0.0,
            },
        };
        let n = self.theta.len();
        let unset = Cast {
            range_m: 0.0,
            secant_minus_1: 0.0,
            d_range_d_heading: 0.0,
            d_range_d_x: 0.0,
            d_range_d_y: 0.0,
            d_secant_d_heading: 0.0,
        };
        let mut casts = vec![unset; n];
        // Rays of one trial (one world) are cast [`RAYS`] at a time.
        casts
            .par_chunks_mut(RAYS)
            .enumerate()
            .with_min_len(16)
            .for_each(|(chunk, out)| {
                let rows = chunk * RAYS..chunk * RAYS + out.len();
                let trial = self.trial[rows.start];
                let mut hits = [None; RAYS];
                let hits = &mut hits[..out.len()];
                if self.trial[rows.clone()].iter().all(|&t| t == trial) {
                    let mut xy = [[0.0; RAYS]; 4];
                    for (k, i) in rows.clone().enumerate() {
                        let (o, u) = ray(i);
                        [xy[0][k], xy[1][k], xy[2][k], xy[3][k]] = [o.x, o.y, u.x, u.y];
                    }
                    let m = out.len();
                    let [ox, oy, ux, uy] = &xy;
                    self.worlds[trial as usize].cast_rays_with_derivatives(
                        &ox[..m],
                        &oy[..m],
                        &ux[..m],
                        &uy[..m],
                        hits,
                    );
                } else {
                    for (k, i) in rows.clone().enumerate() {
                        let (o, u) = ray(i);
                        hits[k] =
                            self.worlds[self.trial[i] as usize].cast_dir_cos_with_derivatives(o, u);
                    }
                }
                for ((o, i), h) in out.iter_mut().zip(rows).zip(hits.iter()) {
                    *o = cast(i, *h);
                }
            });
        let casts = Arc::new(casts);
        let mut kept = lock();
        if kept.len() >= CASTS_KEPT {
            kept.remove(0);
        }
        kept.push((key, Arc::clone(&casts)));
        casts
    }
}

impl Problem for LaserProblem {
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
        let (fx, geometric) = effects_from(&self.cands, effects, params);
        let casts = geometric.then(|| self.casts_for(&fx));
        let decay = if fx.warmup_amplitude_m != 0.0 {
            self.warm_decay(fx.warmup_time_constant_s)
        } else {
            Vec::new()
        };
        // In chunks, each a plain loop over slices (a closure per row is not inlined).
        out.par_chunks_mut(ROWS_PER_TASK)
            .enumerate()
            .for_each(|(chunk, out)| {
                let rows = chunk * ROWS_PER_TASK..chunk * ROWS_PER_TASK + out.len();
                let theta = &self.theta[rows.clone()];
                let slot = &self.time_slot[rows.clone()];
                let decay_of = |k: usize| decay.get(slot[k] as usize).copied().unwrap_or(0.0);
                match &casts {
                    Some(c) => {
                        for (k, (o, c)) in out.iter_mut().zip(&c[rows]).enumerate() {
                            *o = fx.range_from_decay_m(
                                c.range_m,
                                theta[k],
                                c.secant_minus_1,
                                decay_of(k),
                            );
                        }
                    }
                    None => {
                        let expected = &self.expected[rows.clone()];
                        let secant = &self.secant_minus_1[rows];
                        for (k, o) in out.iter_mut().enumerate() {
                            *o = fx.range_from_decay_m(
                                expected[k],
                                theta[k],
                                secant[k],
                                decay_of(k),
                            );
                        }
                    }
                }
            });
    }

    /// Every column in closed form. The range model is linear in offset, scale, incidence
    /// and side terms, and its warm-up term is differentiated as written. Mount yaw, angular
    /// scale and the reference offset move the beams: their columns come from the ray's
    /// derivatives by heading and origin ([`World::cast_dir_cos_with_derivatives`]), the hit
    /// wall held (a beam that a small change would move off its wall's end, onto another wall,
    /// has no derivative there).
    fn jacobian(&self, effects: &[usize], params: &[f64], jac: &mut [f64], known: &mut [bool]) {
        let (fx, geometric) = effects_from(&self.cands, effects, params);
        let n = self.y.len();
        let casts = geometric.then(|| self.casts_for(&fx));
        let range_factor = 1.0 + fx.range_scale_pct / 100.0;
        // The warm-up's exp(−t/τ) of every distinct time, once for all columns.
        let mut warm_decay: Vec<f64> = Vec::new();
        for k in 0..params.len() {
            let (dn, up, h) = effects::terms_around(&self.cands, effects, params, k);
            let (dn, up) = (dn.laser, up.laser);
            let q = |u: f64, d: f64| (u - d) / (2.0 * h);
            // The true heading is θ·(1 + scale/100) + mount yaw.
            let d_heading_per_theta = q(up.angular_scale_pct, dn.angular_scale_pct) / 100.0;
            let d_yaw = q(up.mount_yaw_rad, dn.mount_yaw_rad);
            let d_x = q(up.reference_dx_m, dn.reference_dx_m);
            let d_y = q(up.reference_dy_m, dn.reference_dy_m);
            let moves_beams =
                d_heading_per_theta != 0.0 || d_yaw != 0.0 || d_x != 0.0 || d_y != 0.0;
            if moves_beams && casts.is_none() {
                continue;
            }
            let d_scale = q(up.range_scale_pct, dn.range_scale_pct) / 100.0;
            let d_offset = q(up.range_offset_m, dn.range_offset_m);
            let d_incidence = q(up.incidence_bias_at_60deg_m, dn.incidence_bias_at_60deg_m);
            let d_half_side = q(up.side_left_minus_right_m, dn.side_left_minus_right_m) / 2.0;
            let d_amplitude = q(up.warmup_amplitude_m, dn.warmup_amplitude_m);
            let d_tau = q(up.warmup_time_constant_s, dn.warmup_time_constant_s);
            let warm = d_amplitude != 0.0 || (d_tau != 0.0 && fx.warmup_amplitude_m != 0.0);
            let (amplitude, tau) = (fx.warmup_amplitude_m, fx.warmup_time_constant_s);
            if warm && warm_decay.is_empty() {
                warm_decay = self.warm_decay(tau);
            }
            // Per distinct time: d/dA of the range (the decay), and amplitude · d/dτ / (dτ/dp).
            let (d_warm_d_amplitude, d_warm_d_tau): (Vec<f64>, Vec<f64>) = if warm {
                (
                    warm_decay.iter().map(|&e| d_amplitude * e).collect(),
                    warm_decay
                        .iter()
                        .zip(&self.times_s)
                        .map(|(&e, &t)| amplitude * e * t / (tau * tau))
                        .collect(),
                )
            } else {
                (vec![], vec![])
            };
            // In chunks, each a plain loop (a closure per row is not inlined).
            jac[k * n..(k + 1) * n]
                .par_chunks_mut(ROWS_PER_TASK)
                .enumerate()
                .for_each(|(chunk, out)| {
                    let first = chunk * ROWS_PER_TASK;
                    for (i, o) in (first..first + out.len()).zip(out.iter_mut()) {
                        let cast = casts.as_ref().map(|c| &c[i]);
                        let (r_true, secant_minus_1) = match cast {
                            Some(c) => (c.range_m, c.secant_minus_1),
                            None => (self.expected[i], self.secant_minus_1[i]),
                        };
                        let theta = self.theta[i];
                        let side = if theta > 0.0 {
                            d_half_side
                        } else if theta < 0.0 {
                            -d_half_side
                        } else {
                            0.0
                        };
                        let mut d =
                            r_true * d_scale + d_offset + d_incidence * secant_minus_1 + side;
                        if warm {
                            let s = self.time_slot[i] as usize;
                            d += d_warm_d_amplitude[s] + d_warm_d_tau[s] * d_tau;
                        }
                        // (A beam-moving column always has casts: see the `continue` above.)
                        if let Some(c) = cast.filter(|_| moves_beams) {
                            let d_heading = theta * d_heading_per_theta + d_yaw;
                            let d_range = c.d_range_d_heading * d_heading
                                + c.d_range_d_x * d_x
                                + c.d_range_d_y * d_y;
                            d += range_factor * d_range
                                + fx.incidence_bias_at_60deg_m * c.d_secant_d_heading * d_heading;
                        }
                        *o = d;
                    }
                });
            known[k] = true;
        }
    }

    /// Affine when no parameter moves the beams or the warm-up: the range model is then
    /// linear in offset, scale, incidence and side terms, and the casts are the expected ones.
    /// Each parameter must also write those terms linearly (its catalogue `apply`): equal
    /// steps up and down from the initial values move every term by opposite amounts.
    fn linear(&self, effects: &[usize]) -> bool {
        let params: Vec<f64> = effects
            .iter()
            .flat_map(|&e| self.cands[e].params.iter().map(|p| p.initial))
            .collect();
        let mid = effects::terms_of(&self.cands, effects, &params).0.laser;
        (0..params.len()).all(|k| {
            let (dn, up, _) = effects::terms_around(&self.cands, effects, &params, k);
            let (dn, up) = (dn.laser, up.laser);
            let linear_terms_only = LaserEffects {
                range_offset_m: dn.range_offset_m,
                range_scale_pct: dn.range_scale_pct,
                incidence_bias_at_60deg_m: dn.incidence_bias_at_60deg_m,
                side_left_minus_right_m: dn.side_left_minus_right_m,
                ..up
            };
            let straight = |d: f64, m: f64, u: f64| {
                (u + d - 2.0 * m).abs() <= 1e-9 * (u - d).abs().max(f64::MIN_POSITIVE)
            };
            linear_terms_only == dn
                && straight(dn.range_offset_m, mid.range_offset_m, up.range_offset_m)
                && straight(dn.range_scale_pct, mid.range_scale_pct, up.range_scale_pct)
                && straight(
                    dn.incidence_bias_at_60deg_m,
                    mid.incidence_bias_at_60deg_m,
                    up.incidence_bias_at_60deg_m,
                )
                && straight(
                    dn.side_left_minus_right_m,
                    mid.side_left_minus_right_m,
                    up.side_left_minus_right_m,
                )
        })
    }

    fn separation_hint(&self, a: usize, b: usize) -> String {
        let (na, nb) = (self.cands[a].name.as_str(), self.cands[b].name.as_str());
        effects::separation_hint(na, nb).map_or_else(
            || format!("add poses along which {na} and {nb} predict different range errors"),
            str::to_string,
        )
    }
}
