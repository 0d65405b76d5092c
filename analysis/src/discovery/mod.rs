//! The effect-discovery engine, shared by every domain.
//!
//! A domain supplies observations (with weights and a group per observation: a pose, a run),
//! a catalogue of candidate effects (named, parametrised, with physical bounds) and a forward
//! model. The engine:
//!
//! 1. scores the baseline (no effect) by grouped K-fold cross-validation: whole groups are
//!    held out, never single observations;
//! 2. greedily adds the candidate that most lowers the held-out RMS, and keeps it only when
//!    all of these hold ([`Criteria`]): held-out RMS gain ≥ `min_gain_pct`; the per-group
//!    held-out MSE improvement is significant (paired z ≥ `min_z` over groups); ΔBIC ≤
//!    `max_delta_bic` on the full data; no parameter ends on a physical bound; every parameter
//!    is identifiable (finite cluster-robust standard error);
//! 3. then tries removing each chosen effect and swapping it for another candidate with no
//!    more parameters, preferring the model with fewer parameters when held-out errors are
//!    within one standard error (forward selection alone lets a flexible term soak up the
//!    residual of an effect not yet added); two effects whose swap changes the held-out error by
//!    less than one standard error (or by less than 0.5 %) are reported as confounded instead of
//!    one being picked, whatever their number of parameters;
//! 4. fits the final model on all data, with 95 % intervals from the cluster-robust (by group)
//!    sandwich covariance, so correlated observations within a pose do not shrink them.

mod fit;
pub mod test;

use std::cell::RefCell;

use rayon::prelude::*;
use serde::Serialize;

pub use fit::{fit_model, Fit};
pub use test::{Linear, Noise, TestOutcome};

/// One parameter of a candidate effect. `scale` is its typical magnitude (the optimiser works
/// in units of it); `bounds` are physical limits (a bounded parameter is fitted through a
/// logistic map, and a fit that ends within 1 % of a bound is not accepted).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ParamSpec {
    pub key: String,
    pub initial: f64,
    pub scale: f64,
    pub bounds: Option<(f64, f64)>,
}

impl ParamSpec {
    pub fn free(key: &str, scale: f64) -> Self {
        ParamSpec {
            key: key.into(),
            initial: 0.0,
            scale,
            bounds: None,
        }
    }
    pub fn bounded(key: &str, initial: f64, lo: f64, hi: f64) -> Self {
        ParamSpec {
            key: key.into(),
            initial,
            scale: (hi - lo) / 4.0,
            bounds: Some((lo, hi)),
        }
    }
}

/// A candidate effect: a catalogue name and its parameters.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Candidate {
    pub name: String,
    pub params: Vec<ParamSpec>,
}

/// What every [`Problem`] hands the engine besides its forward model.
#[derive(Clone, Copy)]
pub struct ProblemData<'a> {
    pub observed: &'a [f64],
    pub weights: &'a [f64],
    pub groups: &'a [u32],
    pub n_groups: usize,
    pub candidates: &'a [Candidate],
}

/// What a domain gives the engine.
pub trait Problem: Sync {
    /// The observations, their weights and groups, and the catalogue (borrowed from the
    /// domain's own columns).
    fn data(&self) -> ProblemData<'_>;
    /// Observed values, one per observation.
    fn observed(&self) -> &[f64] {
        self.data().observed
    }
    /// Weight of each observation (e.g. the number of scans averaged into it).
    fn weights(&self) -> &[f64] {
        self.data().weights
    }
    /// Group of each observation, in `0..n_groups()`.
    fn groups(&self) -> &[u32] {
        self.data().groups
    }
    fn n_groups(&self) -> usize {
        self.data().n_groups
    }
    fn candidates(&self) -> &[Candidate] {
        self.data().candidates
    }
    /// Predict every observation under the model made of `effects` (indices into
    /// `candidates()`), whose parameters are concatenated in that order in `params`.
    fn predict(&self, effects: &[usize], params: &[f64], out: &mut [f64]);
    /// Derivatives of every prediction with respect to the model's parameters (catalogue
    /// units) at `params`, for the columns the model knows in closed form: column `k` goes to
    /// `jac[k·n..(k+1)·n]` (n = `observed().len()`) and sets `known[k]`. The fit takes the
    /// columns left unknown by central differences of [`Problem::predict`]; the default
    /// knows none. One pass through the model that gives every column costs about one
    /// `predict`, where central differences cost two per parameter.
    fn jacobian(&self, _effects: &[usize], _params: &[f64], _jac: &mut [f64], _known: &mut [bool]) {
    }
    /// True when the predictions of the model `effects` are affine in its parameters
    /// (catalogue units) and [`Problem::jacobian`] gives every column in closed form. The fit
    /// is then one weighted linear least-squares solve, not Levenberg–Marquardt: the same
    /// optimum, checked against the bounds (a solution outside them is fitted as before).
    fn linear(&self, _effects: &[usize]) -> bool {
        false
    }
    /// True when candidate `general` contains candidate `special` as a special case (e.g. one
    /// scale per direction contains one scale for both): never a confound, the simpler wins.
    fn nests(&self, _general: usize, _special: usize) -> bool {
        false
    }
    /// The paired test's statistic; the default suits groups with many observations.
    fn paired_statistic(&self) -> PairedStatistic {
        PairedStatistic::LogRatio
    }
    /// How the test draws noise replicates; the default assumes only that groups are
    /// independent ([`Noise::WildCluster`]).
    fn noise(&self) -> Noise<'_> {
        Noise::WildCluster
    }
    /// Which extra measurements would separate two candidates the design cannot tell apart.
    fn separation_hint(&self, a: usize, b: usize) -> String {
        let c = self.candidates();
        format!(
            "add poses or runs along which {} and {} predict different errors",
            c[a].name, c[b].name
        )
    }
}

/// Central differences of `problem`'s predictions by parameter `k` with step `h`: what the
/// domains' closed-form [`Problem::jacobian`] columns are tested against.
#[cfg(test)]
pub(crate) fn central_difference(
    problem: &dyn Problem,
    effects: &[usize],
    params: &[f64],
    k: usize,
    h: f64,
) -> Vec<f64> {
    let n = problem.observed().len();
    let (mut up, mut dn) = (vec![0.0; n], vec![0.0; n]);
    let mut q = params.to_vec();
    q[k] = params[k] + h;
    problem.predict(effects, &q, &mut up);
    q[k] = params[k] - h;
    problem.predict(effects, &q, &mut dn);
    up.iter()
        .zip(&dn)
        .map(|(u, d)| (u - d) / (2.0 * h))
        .collect()
}

/// The decision rule's settings; the defaults are what the findings report states
/// (`docs/discovery.md`).
#[derive(Debug, Clone, Serialize)]
pub struct Criteria {
    pub folds: usize,
    /// The false-claim rate per search step (and so per analysis of data with no effect):
    /// `alpha − alpha_pairs` for single candidates, `alpha_pairs` for pairs.
    pub alpha: f64,
    pub alpha_pairs: f64,
    /// Noise replicates of the test's null distribution.
    pub replicates: usize,
    /// Seed of the replicates (a decision is reproducible).
    pub seed: u64,
    /// Held-out RMS gain a model must also show, in percent (> 0: it must predict held-out
    /// groups better, not only fit the data better).
    pub min_gain_pct: f64,
    /// The power at which detection limits are stated.
    pub power: f64,
    pub max_effects: usize,
}

impl Default for Criteria {
    fn default() -> Self {
        Criteria {
            folds: 6,
            alpha: 0.05,
            alpha_pairs: 0.01,
            replicates: 999,
            seed: 0x5EED,
            min_gain_pct: 0.0,
            power: 0.9,
            max_effects: 4,
        }
    }
}

impl Criteria {
    /// The level single candidates are tested at.
    pub fn alpha_singles(&self) -> f64 {
        self.alpha - self.alpha_pairs
    }
}

/// Held-out score of one model: per-group held-out MSE and the pooled RMS.
#[derive(Debug, Clone)]
pub struct CvScore {
    pub effects: Vec<usize>,
    pub rms: f64,
    pub group_mse: Vec<f64>,
    pub at_bound: bool,
}

/// Paired comparison over groups: mean and standard error of ln(MSE_a / MSE_b) per group
/// (positive: b is better). The log ratio is scale-free, so groups of very different size (a
/// 3 m and a 15 m run, a near and a far pose) weigh alike. Groups whose held-out MSE the
/// change leaves within 1 % carry no evidence either way (a gyro scale does not touch a
/// straight run) and are left out; with fewer than two left the models are indistinguishable.
pub fn paired(a: &CvScore, b: &CvScore) -> (f64, f64) {
    paired_by(a, b, PairedStatistic::LogRatio)
}

/// How groups are compared in the paired test (see [`Problem::paired_statistic`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PairedStatistic {
    /// ln(MSE_a / MSE_b): scale-free, for groups of different size with several
    /// observations each.
    LogRatio,
    /// (MSE_a − MSE_b) / mean MSE_a (Diebold–Mariano): for groups of one observation of
    /// alike scale, where the log of a squared residual ratio is heavy-tailed.
    Difference,
}

/// [`paired`] with a chosen statistic; a group counts as touched when its MSE moves by > 1 %.
pub fn paired_by(a: &CvScore, b: &CvScore, stat: PairedStatistic) -> (f64, f64) {
    let eps = 1e-24;
    let touched = |x: f64, y: f64| ((x + eps).ln() - (y + eps).ln()).abs() > 0.01;
    let pairs = a
        .group_mse
        .iter()
        .zip(&b.group_mse)
        .filter(|(x, y)| x.is_finite() && y.is_finite() && touched(**x, **y));
    let scale = {
        let v: Vec<f64> = a
            .group_mse
            .iter()
            .copied()
            .filter(|x| x.is_finite())
            .collect();
        (v.iter().sum::<f64>() / v.len().max(1) as f64).max(eps)
    };
    let d: Vec<f64> = pairs
        .map(|(x, y)| match stat {
            PairedStatistic::LogRatio => (x + eps).ln() - (y + eps).ln(),
            PairedStatistic::Difference => (x - y) / scale,
        })
        .collect();
    let n = d.len() as f64;
    if n < 2.0 {
        return (0.0, f64::INFINITY);
    }
    let mean = d.iter().sum::<f64>() / n;
    let var = d.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (mean, (var / n).sqrt())
}

/// Every parameter of a fit is identifiable with the design: a finite, positive standard error
/// below a tenth of its physical range (bounded parameters).
pub fn identifiable(problem: &dyn Problem, effects: &[usize], fit: &Fit) -> bool {
    let specs = effects
        .iter()
        .flat_map(|&e| problem.candidates()[e].params.iter());
    specs.zip(&fit.se).all(|(p, &se)| {
        se.is_finite() && se > 0.0 && p.bounds.is_none_or(|(lo, hi)| se < 0.1 * (hi - lo))
    })
}

/// Deterministic assignment of groups to folds (round robin over group ids).
pub fn fold_of_group(n_groups: usize, folds: usize) -> Vec<usize> {
    let k = folds.clamp(2, n_groups.max(2));
    (0..n_groups).map(|g| (g * 7919) % k).collect()
}

/// The model `effects` fitted once per fold without that fold's groups (for held-out
/// compensation): each group's fold, and the fitted parameters of each fold.
pub fn fold_fits(
    problem: &dyn Problem,
    effects: &[usize],
    folds: usize,
) -> (Vec<usize>, Vec<Vec<f64>>) {
    let fold_of = fold_of_group(problem.n_groups(), folds);
    let k = fold_of.iter().copied().max().unwrap_or(0) + 1;
    let fits = (0..k)
        .map(|f| {
            let train: Vec<bool> = problem
                .groups()
                .iter()
                .map(|&g| fold_of[g as usize] != f)
                .collect();
            fit_model(problem, effects, Some(&train)).params
        })
        .collect();
    (fold_of, fits)
}

/// Grouped K-fold cross-validation of the model `effects`.
pub fn cross_validate(problem: &dyn Problem, effects: &[usize], folds: usize) -> CvScore {
    let n_groups = problem.n_groups();
    let fold_of = fold_of_group(n_groups, folds);
    let k = fold_of.iter().copied().max().unwrap_or(0) + 1;
    let groups = problem.groups();
    let y = problem.observed();
    let w = problem.weights();
    let per_fold: Vec<(Vec<f64>, bool)> = (0..k)
        .into_par_iter()
        .map(|f| {
            let train: Vec<bool> = groups.iter().map(|&g| fold_of[g as usize] != f).collect();
            let mut pred = vec![0.0; y.len()];
            let at_bound = if effects.is_empty() {
                problem.predict(&[], &[], &mut pred);
                false
            } else {
                let fit = fit_model(problem, effects, Some(&train));
                problem.predict(effects, &fit.params, &mut pred);
                fit.at_bound
            };
            // (sse, weight) per group, for held-out groups only.
            let mut sse = vec![0.0; 2 * n_groups];
            for i in 0..y.len() {
                if !train[i] {
                    let g = groups[i] as usize;
                    sse[2 * g] += w[i] * (y[i] - pred[i]).powi(2);
                    sse[2 * g + 1] += w[i];
                }
            }
            (sse, at_bound)
        })
        .collect();
    let mut group_mse = vec![f64::NAN; n_groups];
    let (mut tot, mut wt) = (0.0, 0.0);
    for (sse, _) in &per_fold {
        for g in 0..n_groups {
            if sse[2 * g + 1] > 0.0 {
                group_mse[g] = sse[2 * g] / sse[2 * g + 1];
                tot += sse[2 * g];
                wt += sse[2 * g + 1];
            }
        }
    }
    CvScore {
        effects: effects.to_vec(),
        rms: (tot / wt.max(1e-300)).sqrt(),
        group_mse,
        at_bound: per_fold.iter().any(|(_, b)| *b),
    }
}

/// One effect the engine kept.
#[derive(Debug, Clone, Serialize)]
pub struct Finding {
    pub effect: String,
    pub parameters: Vec<(String, f64)>,
    pub ci95: Vec<(String, f64, f64)>,
    /// Held-out RMS reduction from adding this effect to the others, in percent.
    pub gain_pct: f64,
    /// p-value of adding it last to the others (the engine's test, one member).
    pub p_value: f64,
    /// z of the paired per-group held-out improvement, ΔBIC of adding it last (for the
    /// record; the decision is the test's).
    pub z: f64,
    pub delta_bic: f64,
}

/// How small an effect the recording could have shown: for a candidate not in the final
/// model, the smallest magnitude of its first parameter (the others at their null value) that
/// the test at the final step would find with probability `power`.
#[derive(Debug, Clone, Serialize)]
pub struct Limit {
    pub effect: String,
    pub key: String,
    /// `None`: not found with that probability anywhere within the physical range.
    pub detectable_above: Option<f64>,
    pub physical_max: f64,
    pub power: f64,
    /// The design does not observe it at all (its columns add nothing to the model).
    pub observable: bool,
    /// A found effect that contains it as a special case.
    pub contained_in: Option<String>,
}

/// Two or more effects the trial's design cannot tell apart.
#[derive(Debug, Clone, Serialize)]
pub struct Confounded {
    pub effects: Vec<String>,
    pub reason: String,
    pub separate_by: String,
}

/// A step of the search, for the report.
#[derive(Debug, Clone, Serialize)]
pub struct Step {
    pub action: String,
    pub effects: Vec<String>,
    pub heldout_rms: f64,
}

/// What the engine concluded.
#[derive(Debug, Clone, Serialize)]
pub struct Discovery {
    pub baseline_heldout_rms: f64,
    pub final_heldout_rms: f64,
    pub n: usize,
    pub groups: usize,
    pub findings: Vec<Finding>,
    pub confounded: Vec<Confounded>,
    pub steps: Vec<Step>,
    /// Detection limits of the effects not found.
    pub limits: Vec<Limit>,
    pub criteria: Criteria,
    /// Indices of the chosen effects and their fitted parameters (all data).
    #[serde(skip)]
    pub chosen: Vec<usize>,
    #[serde(skip)]
    pub params: Vec<f64>,
    /// The held-out score of every model the search cross-validated.
    #[serde(skip)]
    pub scored: Vec<CvScore>,
}

impl Discovery {
    /// The held-out score of the model `effects` (indices, in order) if the search computed
    /// it: the same as [`cross_validate`] with the criteria's folds.
    pub fn scored(&self, effects: &[usize]) -> Option<&CvScore> {
        self.scored.iter().find(|s| s.effects == effects)
    }
}

fn names(problem: &dyn Problem, effects: &[usize]) -> Vec<String> {
    effects
        .iter()
        .map(|&e| problem.candidates()[e].name.clone())
        .collect()
}

/// A p-value as the report prints it: below the replicates' resolution it is a bound.
pub fn fmt_p(p: f64, replicates: usize) -> String {
    if p <= 1.0 / (replicates + 1) as f64 + 1e-12 {
        format!("< {:.3}", 1.0 / replicates.max(1) as f64)
    } else {
        format!("{p:.3}")
    }
}

/// The search's scores and full-data fits, each model (effect indices, in order) computed
/// once: the search meets the same model again in later steps (a swap rebuilds a model the
/// forward step scored; the final evidence refits the model without each effect), and a fit
/// is deterministic, so the second time is a lookup.
struct Scored<'a> {
    problem: &'a dyn Problem,
    folds: usize,
    cv: RefCell<Vec<CvScore>>,
    fits: RefCell<Vec<(Vec<usize>, f64, Fit)>>,
}

impl<'a> Scored<'a> {
    fn new(problem: &'a dyn Problem, folds: usize) -> Self {
        Scored {
            problem,
            folds,
            cv: RefCell::default(),
            fits: RefCell::default(),
        }
    }

    fn cv(&self, effects: &[usize]) -> CvScore {
        if let Some(s) = self.cv.borrow().iter().find(|s| s.effects == effects) {
            return s.clone();
        }
        let s = cross_validate(self.problem, effects, self.folds);
        self.cv.borrow_mut().push(s.clone());
        s
    }

    /// BIC of the model fitted on all data, and that fit.
    fn bic(&self, effects: &[usize]) -> (f64, Fit) {
        if let Some((_, b, f)) = self.fits.borrow().iter().find(|(e, _, _)| e == effects) {
            return (*b, f.clone());
        }
        let fit = fit_model(self.problem, effects, None);
        let n = self.problem.observed().len() as f64;
        let k = fit.params.len() as f64;
        let b = n * (fit.wrss / n).max(1e-300).ln() + k * n.ln();
        self.fits
            .borrow_mut()
            .push((effects.to_vec(), b, fit.clone()));
        (b, fit)
    }
}

/// Run the search described in the module documentation.
pub fn discover(problem: &dyn Problem, criteria: &Criteria) -> Discovery {
    let cands = problem.candidates();
    let scored = Scored::new(problem, criteria.folds);
    let cv = |effects: &[usize]| scored.cv(effects);
    let bic = |effects: &[usize]| scored.bic(effects);
    let base = cv(&[]);
    let mut steps = vec![Step {
        action: "baseline".into(),
        effects: vec![],
        heldout_rms: base.rms,
    }];
    let mut current = base.clone();
    let (mut current_bic, mut current_fit) = bic(&[]);
    let mut step_no = 0u64;
    // Pairs the test accepted jointly: their parameters are expected to correlate (that is
    // why neither passes alone), so correlation does not make them a confound.
    let mut joint: Vec<(usize, usize)> = Vec::new();
    // Forward selection.
    while current.effects.len() < criteria.max_effects {
        step_no += 1;
        let seed = criteria.seed ^ step_no.wrapping_mul(0x2545_F491_4F6C_DD1D);
        let outside: Vec<usize> = (0..cands.len())
            .filter(|c| !current.effects.contains(c))
            .collect();
        let tries: Vec<CvScore> = outside
            .iter()
            .map(|&c| {
                let mut e = current.effects.clone();
                e.push(c);
                cv(&e)
            })
            .collect();
        let mut tries: Vec<CvScore> = tries.into_iter().filter(|s| !s.at_bound).collect();
        tries.sort_by(|a, b| a.rms.total_cmp(&b.rms));
        // The best candidate whose parameters this design can identify (finite standard
        // errors, not on a physical bound); the ones skipped are logged.
        let mut chosen = None;
        for t in tries {
            let (t_bic, t_fit) = bic(&t.effects);
            let name = &cands[*t.effects.last().expect("one added")].name;
            if identifiable(problem, &t.effects, &t_fit) && !t_fit.at_bound {
                chosen = Some((t, t_bic, t_fit));
                break;
            }
            if t.rms < current.rms {
                steps.push(Step {
                    action: format!(
                        "skip {name} (a parameter is not identifiable with this design)"
                    ),
                    effects: names(problem, &t.effects),
                    heldout_rms: t.rms,
                });
            }
        }
        // The test: max-T over every candidate outside the model.
        let family: Vec<Vec<usize>> = outside.iter().map(|&c| vec![c]).collect();
        let noise_from = chosen
            .as_ref()
            .map(|(t, _, f)| (&t.effects[..], &f.params[..]));
        let lin = Linear::new(
            problem,
            &current.effects,
            &current_fit.params,
            &family,
            noise_from,
        );
        let (outcome, _) = lin.test(problem, criteria.alpha_singles(), criteria.replicates, seed);
        let mut accepted = None;
        if let Some((best, new_bic, new_fit)) = chosen {
            let added_idx = *best.effects.last().expect("one added");
            let k = outside
                .iter()
                .position(|&c| c == added_idx)
                .expect("in family");
            let p = outcome.p[k];
            let gain = (current.rms - best.rms) / current.rms * 100.0;
            let (d, se) = paired_by(&current, &best, problem.paired_statistic());
            let dbic = new_bic - current_bic;
            let accept = p <= criteria.alpha_singles() && gain > criteria.min_gain_pct;
            steps.push(Step {
                action: format!(
                    "{} {} (p {}, max-T over {} candidates; gain {gain:.2} %, z {:.1}, ΔBIC {dbic:.1})",
                    if accept { "add" } else { "reject" },
                    cands[added_idx].name,
                    fmt_p(p, outcome.replicates),
                    outcome.testable.iter().filter(|t| **t).count(),
                    d / se
                ),
                effects: names(problem, &best.effects),
                heldout_rms: best.rms,
            });
            if accept {
                accepted = Some((best, new_bic, new_fit));
            }
        }
        // A general candidate is kept over the special case it contains only when its extra
        // parameters pass the test against that special case.
        if let Some((best, _, best_fit)) = &accepted {
            let general = *best.effects.last().expect("one added");
            let special = outside
                .iter()
                .copied()
                .filter(|&s| s != general && problem.nests(general, s))
                .find(|&s| {
                    let mut e = current.effects.clone();
                    e.push(s);
                    let (_, f) = bic(&e);
                    if !identifiable(problem, &e, &f) || f.at_bound {
                        return false;
                    }
                    let lin = Linear::new(
                        problem,
                        &e,
                        &f.params,
                        &[vec![general]],
                        Some((&best.effects, &best_fit.params)),
                    );
                    let (o, _) = lin.test(
                        problem,
                        criteria.alpha_singles(),
                        criteria.replicates,
                        seed ^ 1,
                    );
                    let keep_special = o.p[0] > criteria.alpha_singles();
                    steps.push(Step {
                        action: format!(
                            "{} {} over {} (p {} for its extra parameters)",
                            if keep_special { "prefer" } else { "keep" },
                            if keep_special {
                                &cands[s].name
                            } else {
                                &cands[general].name
                            },
                            if keep_special {
                                &cands[general].name
                            } else {
                                &cands[s].name
                            },
                            fmt_p(o.p[0], o.replicates)
                        ),
                        effects: names(problem, &e),
                        heldout_rms: f64::NAN,
                    });
                    keep_special
                });
            if let Some(s) = special {
                let mut e = current.effects.clone();
                e.push(s);
                let sc = cv(&e);
                let (b, f) = bic(&e);
                accepted = Some((sc, b, f));
            }
        }
        // No single candidate: the pairs that only help together, at their own share of alpha.
        if accepted.is_none() && current.effects.len() + 2 <= criteria.max_effects {
            let pairs: Vec<Vec<usize>> = outside
                .iter()
                .enumerate()
                .flat_map(|(i, &a)| outside[i + 1..].iter().map(move |&b| vec![a, b]))
                .filter(|pr| !problem.nests(pr[0], pr[1]) && !problem.nests(pr[1], pr[0]))
                .collect();
            if !pairs.is_empty() {
                let lin = Linear::new(problem, &current.effects, &current_fit.params, &pairs, None);
                let (o, _) = lin.test(problem, criteria.alpha_pairs, criteria.replicates, seed ^ 2);
                let best = (0..pairs.len())
                    .filter(|&k| o.testable[k])
                    .max_by(|&a, &b| o.statistic[a].total_cmp(&o.statistic[b]));
                if let Some(k) = best {
                    let mut e = current.effects.clone();
                    e.extend(&pairs[k]);
                    let (b, f) = bic(&e);
                    // Again, with the noise fitted to the residuals of that pair's model.
                    let lin = Linear::new(
                        problem,
                        &current.effects,
                        &current_fit.params,
                        &pairs,
                        Some((&e, &f.params)),
                    );
                    let (o, _) =
                        lin.test(problem, criteria.alpha_pairs, criteria.replicates, seed ^ 2);
                    let sc = cv(&e);
                    let gain = (current.rms - sc.rms) / current.rms * 100.0;
                    let ok = o.p[k] <= criteria.alpha_pairs
                        && gain > criteria.min_gain_pct
                        && !sc.at_bound
                        && !f.at_bound
                        && identifiable(problem, &e, &f);
                    steps.push(Step {
                        action: format!(
                            "{} the pair {} + {} (p {}, max-T over {} pairs; gain {gain:.2} %)",
                            if ok { "add" } else { "reject" },
                            cands[pairs[k][0]].name,
                            cands[pairs[k][1]].name,
                            fmt_p(o.p[k], o.replicates),
                            o.testable.iter().filter(|t| **t).count()
                        ),
                        effects: names(problem, &e),
                        heldout_rms: sc.rms,
                    });
                    if ok {
                        joint.push((pairs[k][0], pairs[k][1]));
                        accepted = Some((sc, b, f));
                    }
                }
            }
        }
        let Some((best, new_bic, new_fit)) = accepted else {
            break;
        };
        current = best;
        current_bic = new_bic;
        current_fit = new_fit;
    }
    // Backward elimination and swaps, one-standard-error rule.
    let mut confounded: Vec<Confounded> = Vec::new();
    let mut changed = true;
    let mut rounds = 0;
    while changed && rounds < 4 && !current.effects.is_empty() {
        changed = false;
        rounds += 1;
        for i in 0..current.effects.len() {
            let without: Vec<usize> = current
                .effects
                .iter()
                .enumerate()
                .filter(|(j, _)| *j != i)
                .map(|(_, e)| *e)
                .collect();
            let s = cv(&without);
            let (d, se) = paired_by(&s, &current, problem.paired_statistic()); // positive: current (with the effect) better
            if d < se || current.rms >= s.rms {
                steps.push(Step {
                    action: format!(
                        "drop {} (within one standard error without it)",
                        cands[current.effects[i]].name
                    ),
                    effects: names(problem, &without),
                    heldout_rms: s.rms,
                });
                current = s;
                current_bic = bic(&current.effects).0;
                changed = true;
                break;
            }
        }
        if changed {
            continue;
        }
        'swap: for i in 0..current.effects.len() {
            let e = current.effects[i];
            for c in 0..cands.len() {
                if current.effects.contains(&c) {
                    continue;
                }
                let mut swapped = current.effects.clone();
                swapped[i] = c;
                let s = cv(&swapped);
                if s.at_bound {
                    continue;
                }
                let (d, se) = paired(&current, &s); // positive: swapped better
                let simpler_or_equal = cands[c].params.len() <= cands[e].params.len();
                if simpler_or_equal
                    && (d > se || (d.abs() <= se && cands[c].params.len() < cands[e].params.len()))
                {
                    steps.push(Step {
                        action: format!("swap {} for {}", cands[e].name, cands[c].name),
                        effects: names(problem, &swapped),
                        heldout_rms: s.rms,
                    });
                    current = s;
                    current_bic = bic(&current.effects).0;
                    changed = true;
                    break 'swap;
                }
                // An alternative the design cannot exclude (with any number of parameters):
                // within one standard error, or a held-out RMS within 0.5 %.
                let indistinguishable =
                    d.abs() <= se || (current.rms - s.rms).abs() < 0.005 * current.rms;
                let nested = problem.nests(c, e) || problem.nests(e, c);
                if indistinguishable
                    && !nested
                    && !confounded.iter().any(|k| {
                        k.effects.contains(&cands[e].name) && k.effects.contains(&cands[c].name)
                    })
                {
                    confounded.push(Confounded {
                        effects: vec![cands[e].name.clone(), cands[c].name.clone()],
                        reason: format!("swapping one for the other changes the held-out RMS by {:.2} % (within one standard error or 0.5 %): this design cannot tell them apart", (current.rms - s.rms).abs() / current.rms * 100.0),
                        separate_by: problem.separation_hint(e, c),
                    });
                }
            }
        }
    }
    let _ = current_bic;
    // Final fit and per-effect evidence.
    let (full_bic, fit) = bic(&current.effects);
    let t_groups = crate::stats::t95((problem.n_groups().max(2) - 1) as f64);
    let mut findings = Vec::new();
    let mut offset = 0;
    for (i, &e) in current.effects.iter().enumerate() {
        let cand = &cands[e];
        let np = cand.params.len();
        let others: Vec<usize> = current
            .effects
            .iter()
            .enumerate()
            .filter(|(j, _)| *j != i)
            .map(|(_, e)| *e)
            .collect();
        let s = cv(&others);
        let (d, se) = paired_by(&s, &current, problem.paired_statistic());
        let gain = (s.rms - current.rms) / s.rms * 100.0;
        let (others_bic, others_fit) = bic(&others);
        let dbic = full_bic - others_bic;
        let p_value = {
            let lin = Linear::new(
                problem,
                &others,
                &others_fit.params,
                &[vec![e]],
                Some((&current.effects, &fit.params)),
            );
            let seed = criteria.seed ^ (0xF1D ^ e as u64).wrapping_mul(0x9E37_79B9);
            lin.test(problem, criteria.alpha_singles(), criteria.replicates, seed)
                .0
                .p[0]
        };
        let parameters = cand
            .params
            .iter()
            .zip(&fit.params[offset..offset + np])
            .map(|(p, v)| (p.key.clone(), *v))
            .collect();
        let ci95 = cand
            .params
            .iter()
            .enumerate()
            .map(|(k, p)| {
                // Student t on (groups − 1) degrees of freedom: the cluster-robust standard
                // error is estimated from the groups (≈ 1.96 with many, wider with few).
                let v = fit.params[offset + k];
                let h = t_groups * fit.se[offset + k];
                (p.key.clone(), v - h, v + h)
            })
            .collect();
        findings.push(Finding {
            effect: cand.name.clone(),
            parameters,
            ci95,
            gain_pct: gain,
            p_value,
            z: d / se,
            delta_bic: dbic,
        });
        offset += np;
    }
    // Confounded effects are reported as such, not as findings.
    findings.retain(|f| !confounded.iter().any(|c| c.effects.contains(&f.effect)));
    // Strongly correlated parameters of two chosen effects are also confounded.
    let mut starts = Vec::new();
    let mut o = 0;
    for &e in &current.effects {
        starts.push(o);
        o += cands[e].params.len();
    }
    for a in 0..current.effects.len() {
        for b in a + 1..current.effects.len() {
            for pa in 0..cands[current.effects[a]].params.len() {
                for pb in 0..cands[current.effects[b]].params.len() {
                    let (i, j) = (starts[a] + pa, starts[b] + pb);
                    let rho = fit.cov[(i, j)] / (fit.cov[(i, i)] * fit.cov[(j, j)]).sqrt();
                    let (ea, eb) = (current.effects[a], current.effects[b]);
                    let together = joint.contains(&(ea, eb)) || joint.contains(&(eb, ea));
                    if rho.abs() > 0.95 && !together {
                        confounded.push(Confounded {
                            effects: vec![cands[ea].name.clone(), cands[eb].name.clone()],
                            reason: format!("their fitted parameters are correlated at {rho:.3}"),
                            separate_by: problem.separation_hint(ea, eb),
                        });
                        findings
                            .retain(|f| f.effect != cands[ea].name && f.effect != cands[eb].name);
                    }
                }
            }
        }
    }
    // Detection limits of what was not found, at the final step's critical value.
    let limits = limits(problem, &current.effects, &fit.params, criteria);
    steps.push(Step {
        action: "final".into(),
        effects: names(problem, &current.effects),
        heldout_rms: current.rms,
    });
    Discovery {
        baseline_heldout_rms: base.rms,
        final_heldout_rms: current.rms,
        n: problem.observed().len(),
        groups: problem.n_groups(),
        findings,
        confounded,
        steps,
        limits,
        criteria: criteria.clone(),
        chosen: current.effects.clone(),
        params: fit.params,
        scored: scored.cv.into_inner(),
    }
}

/// Detection limits of every candidate outside the model `effects` (fitted with `params`) on
/// `problem`'s design, at the critical value of the test that would come next. A domain
/// calls it on its design with proposed extra runs appended (design advice).
pub fn limits(
    problem: &dyn Problem,
    effects: &[usize],
    params: &[f64],
    criteria: &Criteria,
) -> Vec<Limit> {
    let cands = problem.candidates();
    let outside: Vec<usize> = (0..cands.len()).filter(|c| !effects.contains(c)).collect();
    let family: Vec<Vec<usize>> = outside.iter().map(|&c| vec![c]).collect();
    let lin = Linear::new(problem, effects, params, &family, None);
    let seed = criteria.seed ^ 0x0001_1A17_u64;
    let (o, null) = lin.test(problem, criteria.alpha_singles(), criteria.replicates, seed);
    outside
        .iter()
        .enumerate()
        .filter_map(|(k, &c)| {
            let first = cands[c].params.first()?;
            let physical_max = first
                .bounds
                .map_or(first.scale * 10.0, |(lo, hi)| lo.abs().max(hi.abs()));
            let contained_in = effects
                .iter()
                .find(|&&g| problem.nests(g, c))
                .map(|&g| cands[g].name.clone());
            let detectable_above = if contained_in.is_some() {
                None
            } else {
                lin.detectable(&null, k, o.critical, criteria.power, physical_max)
            };
            Some(Limit {
                effect: cands[c].name.clone(),
                key: first.key.clone(),
                detectable_above,
                physical_max,
                power: criteria.power,
                observable: o.testable[k],
                contained_in,
            })
        })
        .collect()
}

/// Held-out predictions of every observation under the model `effects`: each fold's rows are
/// predicted by the model fitted without them (grouped K-fold, as in [`cross_validate`]).
pub fn heldout_predictions(problem: &dyn Problem, effects: &[usize], folds: usize) -> Vec<f64> {
    let fold_of = fold_of_group(problem.n_groups(), folds);
    let k = fold_of.iter().copied().max().unwrap_or(0) + 1;
    let groups = problem.groups();
    let n = problem.observed().len();
    let parts: Vec<(usize, Vec<f64>)> = (0..k)
        .into_par_iter()
        .map(|f| {
            let train: Vec<bool> = groups.iter().map(|&g| fold_of[g as usize] != f).collect();
            let mut pred = vec![0.0; n];
            let params = if effects.is_empty() {
                vec![]
            } else {
                fit_model(problem, effects, Some(&train)).params
            };
            problem.predict(effects, &params, &mut pred);
            (f, pred)
        })
        .collect();
    let mut out = vec![0.0; n];
    for (f, pred) in parts {
        for i in 0..n {
            if fold_of[groups[i] as usize] == f {
                out[i] = pred[i];
            }
        }
    }
    out
}

#[cfg(test)]
mod tests;
