//! The engine's decision rule: a max-statistic test over the candidates that could be added
//! next, with its null distribution drawn from the current model and the domain's noise model
//! (a parametric or wild-cluster bootstrap), so that the rate of false claims is the stated
//! `alpha` for the design at hand.
//!
//! Linearised around the current model (fitted on all data): with `J₀` its Jacobian and `J_c`
//! the Jacobian of candidate `c` at its null value (effect off), both weighted by `√w`, the
//! statistic of adding `c` is the weighted residual sum of squares it removes,
//! `T_c = ‖Q_cᵀ r‖²`, where `r` is the weighted residual of the current model and `Q_c` an
//! orthonormal basis of `J_c` with `J₀`'s span projected out (a score test: no fit needed, and
//! exactly the same functional on the data and on every replicate). Each `T_c` is divided by
//! its mean under the null (about `σ²` times its rank), so candidates with more parameters do
//! not win the maximum by their count; the p-value of the chosen candidate is the share of
//! replicates whose largest standardised statistic over the whole family reaches its own
//! (max-T: the family's multiplicity is paid in full).

use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use rayon::prelude::*;

use super::Problem;

/// How replicates of the observation noise are drawn (see [`Problem::noise`]).
#[derive(Debug, Clone, Copy)]
pub enum Noise<'a> {
    /// Wild cluster bootstrap: each group's residual vector of the current model times one
    /// draw of Webb's six-point weight (±√½, ±1, ±√1.5) per group. Assumes nothing about the
    /// noise within a group (pose-to-pose errors, correlated beams), only that groups are
    /// independent; needs several groups that the candidate touches.
    WildCluster,
    /// Gaussian and independent per observation, with variance `(a_k + b_k·x²) / w` in class
    /// `k` (e.g. the row kind of an odometry run, `x` its length), `a_k, b_k ≥ 0` fitted to
    /// the squared residuals of the current model. Pools the noise level over all groups of a
    /// class, so an effect seen in few groups can still be tested.
    Gaussian { class: &'a [u8], growth: &'a [f64] },
}

/// The outcome of one test.
#[derive(Debug, Clone)]
pub struct TestOutcome {
    /// p-value of each family member (max-T over the family).
    pub p: Vec<f64>,
    /// Standardised statistic of each member.
    pub statistic: Vec<f64>,
    /// Members whose columns add nothing to the current model (rank 0): not testable.
    pub testable: Vec<bool>,
    /// The (1 − alpha) quantile of the family maximum under the null.
    pub critical: f64,
    pub replicates: usize,
}

/// A linearised comparison: the current model's residual and the projected candidate bases.
pub struct Linear {
    /// Weighted residual of the base model (all data): what the statistic is computed on.
    resid_base_w: Vec<f64>,
    /// Weighted and raw residual of the model the noise is fitted to, leverage-corrected.
    resid_w: Vec<f64>,
    resid: Vec<f64>,
    q0: DMatrix<f64>,
    members: Vec<DMatrix<f64>>,
    /// Each member's projected, weighted direction for a unit change of its first parameter
    /// (for detection limits).
    first_dir: Vec<DVector<f64>>,
}

fn jacobian(
    problem: &dyn Problem,
    effects: &[usize],
    params: &[f64],
    sqrt_w: &[f64],
) -> DMatrix<f64> {
    let cands = problem.candidates();
    let specs: Vec<_> = effects
        .iter()
        .flat_map(|&e| cands[e].params.iter())
        .collect();
    let n = problem.observed().len();
    let mut j = DMatrix::zeros(n, params.len());
    let (jac, known) = super::fit::known_columns(problem, effects, params);
    let (mut plus, mut minus) = (vec![0.0; n], vec![0.0; n]);
    for (k, spec) in specs.iter().enumerate() {
        if known[k] {
            for i in 0..n {
                j[(i, k)] = sqrt_w[i] * jac[k * n + i];
            }
            continue;
        }
        let h = (spec.scale.abs() * 1e-3).max(1e-9);
        let mut p = params.to_vec();
        p[k] += h;
        problem.predict(effects, &p, &mut plus);
        p[k] -= 2.0 * h;
        problem.predict(effects, &p, &mut minus);
        for i in 0..n {
            j[(i, k)] = sqrt_w[i] * (plus[i] - minus[i]) / (2.0 * h);
        }
    }
    j
}

/// An orthonormal basis of the columns of `m` (rank-revealing, relative tolerance `1e-7`).
fn basis(m: DMatrix<f64>) -> DMatrix<f64> {
    if m.ncols() == 0 {
        return m;
    }
    let svd = m.svd(true, false);
    let u = svd.u.expect("computed");
    let max = svd.singular_values.iter().copied().fold(0.0, f64::max);
    let keep: Vec<usize> = svd
        .singular_values
        .iter()
        .enumerate()
        .filter(|(_, s)| max > 0.0 && **s > 1e-7 * max && **s > 1e-12)
        .map(|(i, _)| i)
        .collect();
    DMatrix::from_fn(u.nrows(), keep.len(), |i, k| u[(i, keep[k])])
}

fn project_out(q0: &DMatrix<f64>, m: &DMatrix<f64>) -> DMatrix<f64> {
    if q0.ncols() == 0 {
        return m.clone();
    }
    m - q0 * q0.tr_mul(m)
}

impl Linear {
    /// Linearise around `base` (candidate indices) fitted on all data with `base_params`;
    /// `members` are the sets of candidates to test (each added to `base` at its null value).
    /// The noise model is fitted to the residuals of `noise_from` (a model and its fitted
    /// parameters: the alternative, so that an effect in the data does not pass for noise),
    /// else to the base's.
    pub fn new(
        problem: &dyn Problem,
        base: &[usize],
        base_params: &[f64],
        members: &[Vec<usize>],
        noise_from: Option<(&[usize], &[f64])>,
    ) -> Self {
        let y = problem.observed();
        let n = y.len();
        let sqrt_w: Vec<f64> = problem
            .weights()
            .iter()
            .map(|w| w.max(0.0).sqrt())
            .collect();
        let mut pred = vec![0.0; n];
        problem.predict(base, base_params, &mut pred);
        let resid_base_w: Vec<f64> = (0..n).map(|i| (y[i] - pred[i]) * sqrt_w[i]).collect();
        let (noise_effects, noise_params) = noise_from.unwrap_or((base, base_params));
        problem.predict(noise_effects, noise_params, &mut pred);
        // Residuals scaled by 1/√(1 − leverage): a fitted model shrinks the residuals it has
        // most say over (a gyro scale seen in four turning runs fits their headings), and the
        // noise would be underestimated exactly where the test looks.
        let q_noise = basis(jacobian(problem, noise_effects, noise_params, &sqrt_w));
        let inflate: Vec<f64> = (0..n)
            .map(|i| {
                let h: f64 = (0..q_noise.ncols()).map(|k| q_noise[(i, k)].powi(2)).sum();
                1.0 / (1.0 - h.min(0.99)).sqrt()
            })
            .collect();
        let resid: Vec<f64> = (0..n).map(|i| (y[i] - pred[i]) * inflate[i]).collect();
        let resid_w: Vec<f64> = resid.iter().zip(&sqrt_w).map(|(r, s)| r * s).collect();
        let q0 = basis(jacobian(problem, base, base_params, &sqrt_w));
        let cands = problem.candidates();
        // One Jacobian per candidate, at its null value, the base at its fit.
        let mut per_cand: std::collections::BTreeMap<usize, DMatrix<f64>> = Default::default();
        for &c in members.iter().flatten() {
            if per_cand.contains_key(&c) {
                continue;
            }
            let mut effects = base.to_vec();
            effects.push(c);
            let mut params = base_params.to_vec();
            params.extend(cands[c].params.iter().map(|p| p.initial));
            let j = jacobian(problem, &effects, &params, &sqrt_w);
            let cols = j
                .columns(base_params.len(), cands[c].params.len())
                .into_owned();
            per_cand.insert(c, project_out(&q0, &cols));
        }
        let mut first_dir = Vec::new();
        let members = members
            .iter()
            .map(|m| {
                let ncols: usize = m.iter().map(|c| per_cand[c].ncols()).sum();
                let mut stacked = DMatrix::zeros(n, ncols);
                let mut o = 0;
                for c in m {
                    let cols = &per_cand[c];
                    stacked.columns_mut(o, cols.ncols()).copy_from(cols);
                    o += cols.ncols();
                }
                first_dir.push(if ncols > 0 {
                    stacked.column(0).into_owned()
                } else {
                    DVector::zeros(n)
                });
                basis(stacked)
            })
            .collect();
        Linear {
            resid_base_w,
            resid_w,
            resid,
            q0,
            members,
            first_dir,
        }
    }

    fn stat(q: &DMatrix<f64>, e: &DVector<f64>) -> f64 {
        if q.ncols() == 0 {
            return 0.0;
        }
        q.tr_mul(e).norm_squared()
    }

    /// Draw `replicates` null projections per member, seeded.
    ///
    /// A member's projection of a replicate `e` is linear in `e`:
    /// `Q_kᵀ(e − Q₀Q₀ᵀe) = Q_kᵀe − (Q_kᵀQ₀)(Q₀ᵀe)`. With `B = [Q₀ | Q_1 | … | Q_m]ᵀ` (R rows),
    /// every replicate needs only `Bᵀe`'s R numbers, and those come from R-sized sufficient
    /// statistics instead of the n-row vector: for the wild cluster bootstrap
    /// `e_i = r_i·v_{g(i)}`, so `Be = S v` with `S[:, g] = Σ_{i∈g} B[:, i]·r_i` (R × groups,
    /// built once); for Gaussian noise `e_i = z_i·sd_i`, so `Be = (B·diag(sd)) z`. The random
    /// numbers are drawn in the same order as the row-by-row construction
    /// ([`Self::null_draws_by_rows`], which the tests compare with), so the replicates are the
    /// same up to rounding.
    fn null_draws(
        &self,
        problem: &dyn Problem,
        replicates: usize,
        seed: u64,
    ) -> Vec<Vec<DVector<f64>>> {
        let n = self.resid.len();
        let groups = problem.groups();
        let n_groups = problem.n_groups();
        let p0 = self.q0.ncols();
        // Row offsets of Q₀ and of each member in B.
        let mut offset = vec![p0];
        for q in &self.members {
            offset.push(offset.last().copied().unwrap_or(p0) + q.ncols());
        }
        let r_all = offset.last().copied().unwrap_or(p0);
        let basis_cols = || {
            (0..p0)
                .map(|c| self.q0.column(c))
                .chain(self.members.iter().flat_map(|q| q.column_iter()))
        };
        // Q_kᵀQ₀ per member (zero up to rounding: members are built with Q₀ projected out).
        let cross: Vec<DMatrix<f64>> = self.members.iter().map(|q| q.tr_mul(&self.q0)).collect();
        let noise = problem.noise();
        // The per-replicate map from its random numbers to Be.
        let map: DMatrix<f64> = match noise {
            Noise::WildCluster => {
                let mut s = DMatrix::zeros(r_all, n_groups);
                for (c, col) in basis_cols().enumerate() {
                    for i in 0..n {
                        s[(c, groups[i] as usize)] += col[i] * self.resid_w[i];
                    }
                }
                s
            }
            Noise::Gaussian { .. } => {
                let sd = self.gaussian_sd(problem);
                let mut b = DMatrix::zeros(r_all, n);
                for (c, col) in basis_cols().enumerate() {
                    for i in 0..n {
                        b[(c, i)] = col[i] * sd[i];
                    }
                }
                b
            }
        };
        (0..replicates)
            .into_par_iter()
            .map(|b| {
                let mut rng = ChaCha8Rng::seed_from_u64(replicate_seed(seed, b));
                let draws = match noise {
                    Noise::WildCluster => DVector::from_iterator(
                        n_groups,
                        (0..n_groups).map(|_| WEBB[rng.gen_range(0..6)]),
                    ),
                    Noise::Gaussian { .. } => DVector::from_iterator(
                        n,
                        (0..n).map(|_| -> f64 { StandardNormal.sample(&mut rng) }),
                    ),
                };
                let be = &map * draws;
                let a = be.rows(0, p0);
                self.members
                    .iter()
                    .enumerate()
                    .map(|(k, q)| {
                        let mut d = be.rows(offset[k], q.ncols()).into_owned();
                        if p0 > 0 {
                            d -= &cross[k] * a;
                        }
                        d
                    })
                    .collect()
            })
            .collect()
    }

    /// Per observation, the Gaussian noise model's standard deviation fitted to the residuals.
    fn gaussian_sd(&self, problem: &dyn Problem) -> Vec<f64> {
        match problem.noise() {
            Noise::WildCluster => vec![],
            Noise::Gaussian { class, growth } => {
                let fitted = fit_variance(&self.resid, problem.weights(), class, growth);
                (0..self.resid.len())
                    .map(|i| {
                        let (a, b) = fitted[class[i] as usize];
                        (a + b * growth[i].powi(2)).max(0.0).sqrt()
                    })
                    .collect()
            }
        }
    }

    /// The null draws built row by row (the noise vector, then its projection): what
    /// [`Self::null_draws`] computes from sufficient statistics; kept as its reference.
    #[cfg(test)]
    fn null_draws_by_rows(
        &self,
        problem: &dyn Problem,
        replicates: usize,
        seed: u64,
    ) -> Vec<Vec<DVector<f64>>> {
        let n = self.resid.len();
        let groups = problem.groups();
        let n_groups = problem.n_groups();
        let noise = problem.noise();
        let sd = self.gaussian_sd(problem);
        (0..replicates)
            .map(|b| {
                let mut rng = ChaCha8Rng::seed_from_u64(replicate_seed(seed, b));
                let e = match noise {
                    Noise::WildCluster => {
                        let v: Vec<f64> =
                            (0..n_groups).map(|_| WEBB[rng.gen_range(0..6)]).collect();
                        DVector::from_iterator(
                            n,
                            (0..n).map(|i| self.resid_w[i] * v[groups[i] as usize]),
                        )
                    }
                    Noise::Gaussian { .. } => DVector::from_iterator(
                        n,
                        (0..n).map(|i| {
                            let z: f64 = StandardNormal.sample(&mut rng);
                            z * sd[i]
                        }),
                    ),
                };
                let e0 = if self.q0.ncols() > 0 {
                    &e - &self.q0 * self.q0.tr_mul(&e)
                } else {
                    e
                };
                self.members.iter().map(|q| q.tr_mul(&e0)).collect()
            })
            .collect()
    }

    /// The max-T test of every member at level `alpha`.
    pub fn test(
        &self,
        problem: &dyn Problem,
        alpha: f64,
        replicates: usize,
        seed: u64,
    ) -> (TestOutcome, NullDraws) {
        let draws = self.null_draws(problem, replicates, seed);
        let m = self.members.len();
        let mean: Vec<f64> = (0..m)
            .map(|k| {
                draws.iter().map(|d| d[k].norm_squared()).sum::<f64>() / draws.len().max(1) as f64
            })
            .collect();
        let testable: Vec<bool> = (0..m)
            .map(|k| self.members[k].ncols() > 0 && mean[k] > 0.0)
            .collect();
        let r = DVector::from_column_slice(&self.resid_base_w);
        let statistic: Vec<f64> = (0..m)
            .map(|k| {
                if testable[k] {
                    Self::stat(&self.members[k], &r) / mean[k]
                } else {
                    0.0
                }
            })
            .collect();
        let mut maxima: Vec<f64> = draws
            .iter()
            .map(|d| {
                (0..m)
                    .filter(|&k| testable[k])
                    .map(|k| d[k].norm_squared() / mean[k])
                    .fold(0.0, f64::max)
            })
            .collect();
        maxima.sort_by(f64::total_cmp);
        let b = maxima.len();
        let p = statistic
            .iter()
            .zip(&testable)
            .map(|(t, ok)| {
                if !ok {
                    return 1.0;
                }
                let exceed = b - maxima.partition_point(|x| x < t);
                (1 + exceed) as f64 / (b + 1) as f64
            })
            .collect();
        let critical = quantile_sorted(&maxima, 1.0 - alpha);
        (
            TestOutcome {
                p,
                statistic,
                testable,
                critical,
                replicates: b,
            },
            NullDraws { draws, mean },
        )
    }

    /// The smallest magnitude of member `k`'s first parameter (in its catalogue unit) that
    /// the test finds with probability ≥ `power` at the test's critical value, searched up
    /// to `max`; `None` when even `max` is found less often. The data under the alternative
    /// are the same noise replicates plus the effect's projected direction times the
    /// magnitude, so limits and decisions share one null distribution.
    pub fn detectable(
        &self,
        null: &NullDraws,
        k: usize,
        critical: f64,
        power: f64,
        max: f64,
    ) -> Option<f64> {
        let q = &self.members[k];
        let mean = null.mean[k];
        if q.ncols() == 0 || max <= 0.0 || mean <= 0.0 || null.draws.is_empty() {
            return None;
        }
        let dir = q.tr_mul(&self.first_dir[k]);
        let power_at = |m: f64| {
            let shift = &dir * m;
            null.draws
                .iter()
                .filter(|d| (&d[k] + &shift).norm_squared() / mean >= critical)
                .count() as f64
                / null.draws.len() as f64
        };
        if power_at(max) < power {
            return None;
        }
        let (mut lo, mut hi) = (0.0, max);
        for _ in 0..30 {
            let mid = 0.5 * (lo + hi);
            if power_at(mid) >= power {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        Some(hi)
    }
}

/// Webb's six-point weights of the wild cluster bootstrap.
const WEBB: [f64; 6] = [
    -1.224_744_871_391_589,
    -1.0,
    -std::f64::consts::FRAC_1_SQRT_2,
    std::f64::consts::FRAC_1_SQRT_2,
    1.0,
    1.224_744_871_391_589,
];

/// The seed of replicate `b` of a test seeded with `seed`.
fn replicate_seed(seed: u64, b: usize) -> u64 {
    seed ^ (b as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
}

/// The null draws of a test: per replicate and member, the noise projected on the member's
/// basis (its statistic is the squared norm), and each member's null mean statistic.
pub struct NullDraws {
    pub draws: Vec<Vec<DVector<f64>>>,
    pub mean: Vec<f64>,
}

fn quantile_sorted(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::INFINITY;
    }
    let i = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1;
    sorted[i]
}

/// Per class, `(a, b) ≥ 0` of `w·r² ≈ a + b·x²` by least squares (a non-negative pair: if the
/// unconstrained fit has a negative part, that part is zero and the other refitted).
pub fn fit_variance(resid: &[f64], w: &[f64], class: &[u8], growth: &[f64]) -> Vec<(f64, f64)> {
    let k = class.iter().copied().max().map_or(0, |m| m as usize + 1);
    (0..k)
        .map(|c| {
            let rows: Vec<(f64, f64)> = (0..resid.len())
                .filter(|&i| class[i] as usize == c)
                .map(|i| (growth[i].powi(2), w[i] * resid[i].powi(2)))
                .collect();
            let n = rows.len() as f64;
            if n == 0.0 {
                return (0.0, 0.0);
            }
            let mean_y = rows.iter().map(|r| r.1).sum::<f64>() / n;
            let mean_x = rows.iter().map(|r| r.0).sum::<f64>() / n;
            let sxx = rows.iter().map(|r| (r.0 - mean_x).powi(2)).sum::<f64>();
            let sxy = rows
                .iter()
                .map(|r| (r.0 - mean_x) * (r.1 - mean_y))
                .sum::<f64>();
            if sxx <= 1e-300 {
                return (mean_y, 0.0);
            }
            let b = sxy / sxx;
            let a = mean_y - b * mean_x;
            if b < 0.0 {
                (mean_y, 0.0)
            } else if a < 0.0 {
                let sx2 = rows.iter().map(|r| r.0 * r.0).sum::<f64>();
                let b = rows.iter().map(|r| r.0 * r.1).sum::<f64>() / sx2.max(1e-300);
                (0.0, b.max(0.0))
            } else {
                (a, b)
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::super::{Candidate, ParamSpec, ProblemData};
    use super::*;

    /// Three linear candidates on grouped rows, with either noise model.
    struct Lines {
        y: Vec<f64>,
        w: Vec<f64>,
        g: Vec<u32>,
        x: Vec<[f64; 3]>,
        class: Vec<u8>,
        growth: Vec<f64>,
        gaussian: bool,
        cands: Vec<Candidate>,
    }

    impl Lines {
        fn new(gaussian: bool, seed: u64) -> Self {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let n = 300;
            let x: Vec<[f64; 3]> = (0..n)
                .map(|i| {
                    let t = i as f64;
                    [1.0, (t * 0.37).sin(), (t * 1.3).cos() * (t / 100.0)]
                })
                .collect();
            Lines {
                y: (0..n)
                    .map(|i| {
                        let z: f64 = StandardNormal.sample(&mut rng);
                        0.5 * x[i][1] + z * 0.2
                    })
                    .collect(),
                w: (0..n).map(|i| 1.0 + (i % 3) as f64).collect(),
                g: (0..n as u32).map(|i| i / 15).collect(),
                class: (0..n).map(|i| (i % 2) as u8).collect(),
                growth: (0..n).map(|i| i as f64 / n as f64).collect(),
                x,
                gaussian,
                cands: ["c0", "c1", "c2"]
                    .iter()
                    .map(|s| Candidate {
                        name: s.to_string(),
                        params: vec![ParamSpec::free("p", 1.0)],
                    })
                    .collect(),
            }
        }
    }

    impl Problem for Lines {
        fn data(&self) -> ProblemData<'_> {
            ProblemData {
                observed: &self.y,
                weights: &self.w,
                groups: &self.g,
                n_groups: 20,
                candidates: &self.cands,
            }
        }
        fn predict(&self, effects: &[usize], params: &[f64], out: &mut [f64]) {
            for (i, o) in out.iter_mut().enumerate() {
                *o = effects
                    .iter()
                    .zip(params)
                    .map(|(&e, &p)| p * self.x[i][e])
                    .sum();
            }
        }
        fn noise(&self) -> Noise<'_> {
            if self.gaussian {
                Noise::Gaussian {
                    class: &self.class,
                    growth: &self.growth,
                }
            } else {
                Noise::WildCluster
            }
        }
    }

    #[test]
    fn null_draws_from_sufficient_statistics_equal_the_row_by_row_draws() {
        for gaussian in [false, true] {
            for (base, members) in [
                (vec![], vec![vec![0], vec![1], vec![1, 2]]),
                (vec![0], vec![vec![1], vec![2], vec![1, 2]]),
            ] {
                let p = Lines::new(gaussian, 7);
                let fit = super::super::fit::fit_model(&p, &base, None);
                let lin = Linear::new(&p, &base, &fit.params, &members, None);
                let fast = lin.null_draws(&p, 50, 11);
                let slow = lin.null_draws_by_rows(&p, 50, 11);
                assert_eq!(fast.len(), slow.len());
                let mut worst: f64 = 0.0;
                for (f, s) in fast.iter().zip(&slow) {
                    for (a, b) in f.iter().zip(s) {
                        assert_eq!(a.len(), b.len());
                        worst = worst.max((a - b).norm() / b.norm().max(1e-300));
                    }
                }
                assert!(
                    worst < 1e-12,
                    "gaussian {gaussian}, base {base:?}: relative difference {worst:e}"
                );
                // The draws are not degenerate (a test of equal zeros would pass trivially).
                assert!(slow.iter().flatten().all(|d| d.norm() > 0.0));
            }
        }
    }
}
