//! Weighted non-linear least squares for one model (Levenberg–Marquardt from the
//! `levenberg-marquardt` crate), with bounded parameters mapped through a logistic function,
//! or one weighted linear least-squares solve for a model the problem declares linear; and
//! the cluster-robust (by group) sandwich covariance of the fitted parameters.

use levenberg_marquardt::{LeastSquaresProblem, LevenbergMarquardt};
use nalgebra::{DMatrix, DVector, Dyn, Owned};

use super::{ParamSpec, Problem};

/// A fitted model.
#[derive(Debug, Clone)]
pub struct Fit {
    /// Parameters in catalogue units, in the order of the effects.
    pub params: Vec<f64>,
    /// Standard errors (cluster-robust by group); NaN when the fit is singular.
    pub se: Vec<f64>,
    pub cov: DMatrix<f64>,
    /// Weighted residual sum of squares over the rows fitted.
    pub wrss: f64,
    /// A bounded parameter ended within 1 % of its bound.
    pub at_bound: bool,
}

fn sigmoid(u: f64) -> f64 {
    1.0 / (1.0 + (-u).exp())
}

/// Internal (unconstrained, scaled) ↔ external (catalogue units).
fn to_external(spec: &ParamSpec, u: f64) -> f64 {
    match spec.bounds {
        Some((lo, hi)) => lo + (hi - lo) * sigmoid(u),
        None => spec.initial + spec.scale * u,
    }
}

/// d external / d internal at `u`.
fn external_per_internal(spec: &ParamSpec, u: f64) -> f64 {
    match spec.bounds {
        Some((lo, hi)) => {
            let s = sigmoid(u);
            (hi - lo) * s * (1.0 - s)
        }
        None => spec.scale,
    }
}

/// The columns of the prediction Jacobian (catalogue units) that `problem` gives in closed
/// form at `params`: column `k` at `[k·n..(k+1)·n]`, and which columns it gave. Nothing is
/// allocated when the model has no parameters.
pub(crate) fn known_columns(
    problem: &dyn Problem,
    effects: &[usize],
    params: &[f64],
) -> (Vec<f64>, Vec<bool>) {
    let mut known = vec![false; params.len()];
    if params.is_empty() {
        return (vec![], known);
    }
    let mut jac = vec![0.0; problem.observed().len() * params.len()];
    problem.jacobian(effects, params, &mut jac, &mut known);
    (jac, known)
}

fn to_internal(spec: &ParamSpec, p: f64) -> f64 {
    match spec.bounds {
        Some((lo, hi)) => {
            let x = ((p - lo) / (hi - lo)).clamp(1e-6, 1.0 - 1e-6);
            (x / (1.0 - x)).ln()
        }
        None => (p - spec.initial) / spec.scale,
    }
}

struct Lm<'a> {
    problem: &'a dyn Problem,
    effects: &'a [usize],
    specs: Vec<&'a ParamSpec>,
    rows: Vec<usize>,
    sqrt_w: Vec<f64>,
    u: DVector<f64>,
}

impl Lm<'_> {
    fn external(&self, u: &DVector<f64>) -> Vec<f64> {
        self.specs
            .iter()
            .zip(u.iter())
            .map(|(s, &v)| to_external(s, v))
            .collect()
    }
    fn residuals_at(&self, u: &DVector<f64>) -> DVector<f64> {
        self.residuals_of(&self.external(u))
    }
    /// Column `c` of `j` (one row per fitted row): the prediction derivatives `col` (one per
    /// observation) of the fitted rows, weighted, times `factor`.
    fn put_column(&self, j: &mut DMatrix<f64>, c: usize, col: &[f64], factor: f64) {
        let mut out = j.column_mut(c);
        for (o, (&i, &sw)) in out.iter_mut().zip(self.rows.iter().zip(&self.sqrt_w)) {
            *o = sw * col[i] * factor;
        }
    }
    /// Weighted residuals of the fitted rows at `params` (catalogue units).
    fn residuals_of(&self, params: &[f64]) -> DVector<f64> {
        let mut pred = vec![0.0; self.problem.observed().len()];
        self.problem.predict(self.effects, params, &mut pred);
        let y = self.problem.observed();
        DVector::from_iterator(
            self.rows.len(),
            self.rows
                .iter()
                .zip(&self.sqrt_w)
                .map(|(&i, &sw)| sw * (pred[i] - y[i])),
        )
    }
}

impl LeastSquaresProblem<f64, Dyn, Dyn> for Lm<'_> {
    type ResidualStorage = Owned<f64, Dyn>;
    type JacobianStorage = Owned<f64, Dyn, Dyn>;
    type ParameterStorage = Owned<f64, Dyn>;

    fn set_params(&mut self, x: &DVector<f64>) {
        self.u.copy_from(x);
    }
    fn params(&self) -> DVector<f64> {
        self.u.clone()
    }
    fn residuals(&self) -> Option<DVector<f64>> {
        let r = self.residuals_at(&self.u);
        r.iter().all(|v| v.is_finite()).then_some(r)
    }
    fn jacobian(&self) -> Option<DMatrix<f64>> {
        self.jacobian_at(&self.u)
    }
}

impl Lm<'_> {
    /// The Jacobian of the weighted residuals by the internal parameters at `u`: the
    /// problem's closed-form columns, chained to internal units; the others by central
    /// differences in internal units (parameters are O(1) there). `None` if not finite.
    fn jacobian_at(&self, u: &DVector<f64>) -> Option<DMatrix<f64>> {
        let (jac, known) = known_columns(self.problem, self.effects, &self.external(u));
        let n = self.problem.observed().len();
        let h = 1e-4;
        let mut j = DMatrix::zeros(self.rows.len(), u.len());
        for k in 0..u.len() {
            if known[k] {
                let d = external_per_internal(self.specs[k], u[k]);
                self.put_column(&mut j, k, &jac[k * n..(k + 1) * n], d);
                continue;
            }
            let mut up = u.clone();
            let mut dn = u.clone();
            up[k] += h;
            dn[k] -= h;
            let col = (self.residuals_at(&up) - self.residuals_at(&dn)) / (2.0 * h);
            j.set_column(k, &col);
        }
        j.iter().all(|v| v.is_finite()).then_some(j)
    }
}

/// [`Lm`] handed to Levenberg–Marquardt as an equivalent problem of `p + 1` residuals
/// instead of one per fitted row, for models whose Jacobian is all in closed form.
///
/// At each point `u` the residuals `r` (m rows) and the Jacobian `J` (m × p) are reduced to
/// `r̃ = [S⁻ᵀ Jᵀr; √(‖r‖² − ‖S⁻ᵀ Jᵀr‖²)]` and `J̃ = [S; 0]`, with `SᵀS = JᵀJ`: from the
/// symmetric eigen-decomposition of the column-equilibrated `JᵀJ`, or, where that is
/// ill-conditioned (λ_min ≤ 1e-10 λ_max, a zero column), `S = R` of a QR of `J`.
/// Then `‖r̃‖ = ‖r‖`, `J̃ᵀJ̃ = JᵀJ`, `J̃ᵀr̃ = Jᵀr` and the column norms of `J̃` are those of `J`:
/// everything the MINPACK iteration reads of the problem (its pivoted QR of `J`, `Qᵀr`, the
/// scaled gradient, the predicted and actual reductions). So the iterates are the same in
/// exact arithmetic, while the crate's QR and norms run over `p + 1` rows, not ~10⁴. The cost
/// is a Jacobian at every evaluation (also at rejected steps), kept for the crate's next call.
struct Reduced<'a> {
    lm: Lm<'a>,
    /// The reduced Jacobian at the parameters it was computed for.
    kept: std::cell::RefCell<Option<(DVector<f64>, ReducedJacobian)>>,
}

/// `J̃`, or `None` where `J` is not finite.
type ReducedJacobian = Option<DMatrix<f64>>;

impl Reduced<'_> {
    /// `r̃` and `J̃` at the current parameters (`J̃` `None` when `J` is not finite, and then
    /// `r̃` carries only the norm); `None` when the residuals are not finite.
    fn reduce(&self) -> Option<(DVector<f64>, ReducedJacobian)> {
        let u = &self.lm.u;
        let r = self.lm.residuals_at(u);
        if !r.iter().all(|v| v.is_finite()) {
            return None;
        }
        let p = u.len();
        let r_norm2 = r.norm_squared();
        let mut r_red = DVector::zeros(p + 1);
        let Some(j) = self.lm.jacobian_at(u) else {
            r_red[p] = r_norm2.sqrt();
            return Some((r_red, None));
        };
        // Equilibrate: J = Jₛ D with D the columns' largest magnitudes (no underflow in the
        // products), then JᵀJ = D (JₛᵀJₛ) D.
        let d: Vec<f64> = (0..p).map(|c| j.column(c).amax()).collect();
        let mut js = j.clone();
        for (c, &dc) in d.iter().enumerate() {
            if dc > 0.0 {
                js.column_mut(c).scale_mut(1.0 / dc);
            }
        }
        let eig = js.tr_mul(&js).symmetric_eigen();
        let jtr = js.tr_mul(&r);
        let (lambda_min, lambda_max) = (eig.eigenvalues.min(), eig.eigenvalues.max());
        // Normal equations square the condition number: a nearly (or exactly) singular JᵀJ,
        // e.g. a zero column, is reduced by a QR of J instead.
        let well_conditioned = lambda_min > 1e-10 * lambda_max
            && eig
                .eigenvalues
                .iter()
                .chain(eig.eigenvectors.iter())
                .all(|v| v.is_finite());
        if !well_conditioned {
            return Some(Self::reduce_by_qr(j, &r, r_norm2));
        }
        let mut j_red = DMatrix::zeros(p + 1, p);
        let mut explained2 = 0.0;
        for k in 0..p {
            let v = eig.eigenvectors.column(k);
            let sqrt_l = eig.eigenvalues[k].sqrt();
            // Row k of S = Λ^½ Vᵀ D; component k of S⁻ᵀ Jᵀr = Λ^-½ Vᵀ (D⁻¹ Jᵀr).
            for c in 0..p {
                j_red[(k, c)] = sqrt_l * v[c] * d[c];
            }
            r_red[k] = v.dot(&jtr) / sqrt_l;
            explained2 += r_red[k] * r_red[k];
        }
        r_red[p] = (r_norm2 - explained2).max(0.0).sqrt();
        Some((r_red, Some(j_red)))
    }

    /// The reduction through a Householder QR of `j` (J = QR, so S = R and S⁻ᵀJᵀr = Qᵀr),
    /// which keeps the conditioning of J itself; for any rank.
    fn reduce_by_qr(
        j: DMatrix<f64>,
        r: &DVector<f64>,
        r_norm2: f64,
    ) -> (DVector<f64>, ReducedJacobian) {
        let p = j.ncols();
        let qr = j.qr();
        let qtr = qr.q().tr_mul(r);
        let mut r_red = DVector::zeros(p + 1);
        r_red.rows_mut(0, p).copy_from(&qtr);
        r_red[p] = (r_norm2 - qtr.norm_squared()).max(0.0).sqrt();
        let mut j_red = DMatrix::zeros(p + 1, p);
        j_red.rows_mut(0, p).copy_from(&qr.r());
        (r_red, Some(j_red))
    }
}

impl LeastSquaresProblem<f64, Dyn, Dyn> for Reduced<'_> {
    type ResidualStorage = Owned<f64, Dyn>;
    type JacobianStorage = Owned<f64, Dyn, Dyn>;
    type ParameterStorage = Owned<f64, Dyn>;

    fn set_params(&mut self, x: &DVector<f64>) {
        self.lm.u.copy_from(x);
    }
    fn params(&self) -> DVector<f64> {
        self.lm.u.clone()
    }
    fn residuals(&self) -> Option<DVector<f64>> {
        let (r, j) = self.reduce()?;
        *self.kept.borrow_mut() = Some((self.lm.u.clone(), j));
        Some(r)
    }
    fn jacobian(&self) -> Option<DMatrix<f64>> {
        if let Some((u, j)) = self.kept.borrow().as_ref() {
            if *u == self.lm.u {
                return j.clone();
            }
        }
        // (Not met in the crate's order of calls; the reduction is deterministic, so it is
        // the one the residuals of this point were reduced with.)
        self.reduce().and_then(|(_, j)| j)
    }
}

/// Fit the model `effects` on the rows where `train` is true (all rows when `None`).
pub fn fit_model(problem: &dyn Problem, effects: &[usize], train: Option<&[bool]>) -> Fit {
    let cands = problem.candidates();
    let specs: Vec<&ParamSpec> = effects
        .iter()
        .flat_map(|&e| cands[e].params.iter())
        .collect();
    let w = problem.weights();
    let rows: Vec<usize> = (0..problem.observed().len())
        .filter(|&i| train.is_none_or(|t| t[i]) && w[i] > 0.0)
        .collect();
    let sqrt_w: Vec<f64> = rows.iter().map(|&i| w[i].sqrt()).collect();
    let u0 = DVector::from_iterator(specs.len(), specs.iter().map(|s| to_internal(s, s.initial)));
    let lm = Lm {
        problem,
        effects,
        specs,
        rows,
        sqrt_w,
        u: u0,
    };
    let linear = (!lm.u.is_empty() && problem.linear(effects))
        .then(|| linear_solution(&lm))
        .flatten();
    let (lm, params) = match linear {
        Some(params) => {
            let mut lm = lm;
            lm.u = DVector::from_iterator(
                params.len(),
                lm.specs
                    .iter()
                    .zip(&params)
                    .map(|(s, &p)| to_internal(s, p)),
            );
            (lm, params)
        }
        None if lm.u.is_empty() => (lm, vec![]),
        None => {
            let lm = if reducible(&lm) {
                let reduced = Reduced {
                    lm,
                    kept: Default::default(),
                };
                let (reduced, _) = LevenbergMarquardt::new()
                    .with_patience(60)
                    .minimize(reduced);
                reduced.lm
            } else {
                LevenbergMarquardt::new().with_patience(60).minimize(lm).0
            };
            let params = lm.external(&lm.u);
            (lm, params)
        }
    };
    let r = lm.residuals_of(&params);
    let wrss = r.norm_squared();
    let at_bound = lm.specs.iter().zip(&params).any(|(s, &p)| {
        s.bounds
            .is_some_and(|(lo, hi)| (p - lo) < 0.01 * (hi - lo) || (hi - p) < 0.01 * (hi - lo))
    });
    let (se, cov) = robust_covariance(&lm, &params, &r);
    Fit {
        params,
        se,
        cov,
        wrss,
        at_bound,
    }
}

/// Levenberg–Marquardt runs on the [`Reduced`] problem when every Jacobian column is in
/// closed form (at the start; a column by differences would cost evaluations) and there are
/// more fitted rows than `p + 1`.
fn reducible(lm: &Lm<'_>) -> bool {
    let p0 = lm.external(&lm.u);
    lm.rows.len() > p0.len() + 1
        && known_columns(lm.problem, lm.effects, &p0)
            .1
            .iter()
            .all(|k| *k)
}

/// The weighted least-squares solution of a model that is affine in its parameters
/// ([`Problem::linear`]): the predictions and closed-form Jacobian at the initial values,
/// one SVD solve. `None` (fit by Levenberg–Marquardt instead) when a column is not given in
/// closed form, the design is rank-deficient, or the solution is not strictly inside every
/// bound (the logistic map cannot reach it; the iterative fit ends near the bound).
fn linear_solution(lm: &Lm<'_>) -> Option<Vec<f64>> {
    let p0: Vec<f64> = lm.specs.iter().map(|s| s.initial).collect();
    let (jac, known) = known_columns(lm.problem, lm.effects, &p0);
    if !known.iter().all(|k| *k) {
        return None;
    }
    let n = lm.problem.observed().len();
    let k = p0.len();
    if lm.rows.len() < k {
        return None;
    }
    let b = -lm.residuals_of(&p0);
    let mut a = DMatrix::zeros(lm.rows.len(), k);
    for c in 0..k {
        lm.put_column(&mut a, c, &jac[c * n..(c + 1) * n], 1.0);
    }
    // (Non-finite entries would keep the SVD from converging.)
    if !a.iter().chain(b.iter()).all(|v| v.is_finite()) {
        return None;
    }
    let svd = a.try_svd(true, true, f64::EPSILON, 1000)?;
    let sv = &svd.singular_values;
    let full_rank = sv.len() == k && sv.min() > 1e-10 * sv.max();
    if !full_rank {
        return None;
    }
    let step = svd.solve(&b, 0.0).ok()?;
    let params: Vec<f64> = p0.iter().zip(step.iter()).map(|(p, d)| p + d).collect();
    let inside = lm
        .specs
        .iter()
        .zip(&params)
        .all(|(s, &p)| p.is_finite() && s.bounds.is_none_or(|(lo, hi)| p > lo && p < hi));
    inside.then_some(params)
}

/// Cluster-robust sandwich covariance in external units:
/// (JᵀJ)⁻¹ (Σ_g J_gᵀ r_g r_gᵀ J_g) (JᵀJ)⁻¹ · G/(G−1), J the Jacobian of the weighted
/// residuals with respect to the external parameters.
fn robust_covariance(lm: &Lm<'_>, params: &[f64], r: &DVector<f64>) -> (Vec<f64>, DMatrix<f64>) {
    let k = params.len();
    if k == 0 {
        return (vec![], DMatrix::zeros(0, 0));
    }
    let (jac, known) = known_columns(lm.problem, lm.effects, params);
    let n = lm.problem.observed().len();
    let mut j = DMatrix::zeros(lm.rows.len(), k);
    for c in 0..k {
        if known[c] {
            lm.put_column(&mut j, c, &jac[c * n..(c + 1) * n], 1.0);
            continue;
        }
        let spec = lm.specs[c];
        let h = 1e-3 * spec.scale.max(1e-12);
        let eval = |delta: f64| {
            let mut u = lm.u.clone();
            u[c] = to_internal(spec, params[c] + delta);
            lm.residuals_at(&u)
        };
        let col = (eval(h) - eval(-h)) / (2.0 * h);
        j.set_column(c, &col);
    }
    let groups = lm.problem.groups();
    let n_groups = lm.problem.n_groups();
    let mut scores = DMatrix::zeros(n_groups, k);
    for (row, &i) in lm.rows.iter().enumerate() {
        let g = groups[i] as usize;
        for c in 0..k {
            scores[(g, c)] += j[(row, c)] * r[row];
        }
    }
    let used = (0..n_groups)
        .filter(|&g| scores.row(g).iter().any(|v| *v != 0.0))
        .count() as f64;
    let meat = scores.transpose() * &scores * (used / (used - 1.0).max(1.0));
    let jtj = j.transpose() * &j;
    let Some(bread) = jtj.try_inverse() else {
        return (vec![f64::NAN; k], DMatrix::from_element(k, k, f64::NAN));
    };
    let cov = &bread * meat * &bread;
    ((0..k).map(|c| cov[(c, c)].max(0.0).sqrt()).collect(), cov)
}

#[cfg(test)]
mod tests {
    use super::super::{Candidate, ParamSpec, Problem, ProblemData};
    use super::*;

    /// y = a + b·x over groups, with a per-group random shift the model does not know.
    struct Line {
        x: Vec<f64>,
        y: Vec<f64>,
        w: Vec<f64>,
        g: Vec<u32>,
        cands: Vec<Candidate>,
        /// Give the Jacobian in closed form (else the fit takes central differences).
        closed_form: bool,
        /// Declare the model linear (the fit solves it directly).
        linear: bool,
    }

    impl Problem for Line {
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
            out.fill(0.0);
            for (k, &e) in effects.iter().enumerate() {
                for (i, o) in out.iter_mut().enumerate() {
                    *o += if e == 0 {
                        params[k]
                    } else {
                        params[k] * self.x[i]
                    };
                }
            }
        }
        fn jacobian(
            &self,
            effects: &[usize],
            _params: &[f64],
            jac: &mut [f64],
            known: &mut [bool],
        ) {
            if !self.closed_form {
                return;
            }
            let n = self.y.len();
            for (k, &e) in effects.iter().enumerate() {
                for i in 0..n {
                    jac[k * n + i] = if e == 0 { 1.0 } else { self.x[i] };
                }
                known[k] = true;
            }
        }
        fn linear(&self, _effects: &[usize]) -> bool {
            self.linear
        }
    }

    /// y = a + b·x + noise in 20 groups of 30, each group shifted at random (0.3 sd), with
    /// candidates `a` and `b` as `specs`; weights 1, 2, 3 in turn when `weighted`.
    fn line(
        rng: &mut impl rand::Rng,
        specs: [ParamSpec; 2],
        a: f64,
        b: f64,
        weighted: bool,
    ) -> Line {
        use rand_distr::{Distribution, Normal};
        let n01 = Normal::new(0.0, 1.0).unwrap();
        let [spec_a, spec_b] = specs;
        let mut p = Line {
            x: vec![],
            y: vec![],
            w: vec![],
            g: vec![],
            cands: vec![
                Candidate {
                    name: "a".into(),
                    params: vec![spec_a],
                },
                Candidate {
                    name: "b".into(),
                    params: vec![spec_b],
                },
            ],
            closed_form: false,
            linear: false,
        };
        for g in 0..20u32 {
            let shift = 0.3 * n01.sample(rng);
            for i in 0..30 {
                let x = i as f64 / 10.0;
                p.x.push(x);
                p.y.push(a + b * x + shift + 0.1 * n01.sample(rng));
                p.w.push(if weighted { 1.0 + (i % 3) as f64 } else { 1.0 });
                p.g.push(g);
            }
        }
        p
    }

    /// [`line`] with both candidates bounded to ±`limit`, the Jacobian in closed form.
    fn bounded_line(seed: u64, a: f64, b: f64, limit: f64) -> Line {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let specs = [
            ParamSpec::bounded("a", 0.1, -limit, limit),
            ParamSpec::bounded("b", -0.1, -limit, limit),
        ];
        let mut p = line(&mut rng, specs, a, b, true);
        p.closed_form = true;
        p
    }

    #[test]
    fn a_linear_model_is_solved_directly_to_the_iterative_optimum() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        for trial in 0..20 {
            let (a, b) = (rng.gen_range(-3.0..3.0), rng.gen_range(-1.0..1.0));
            let mut p = bounded_line(trial, a, b, 10.0);
            let train: Vec<bool> = p.g.iter().map(|&g| g % 6 != (trial % 6) as u32).collect();
            let mut apart = 0;
            for rows in [None, Some(&train[..])] {
                for effects in [&[0, 1][..], &[1], &[1, 0]] {
                    p.linear = false;
                    let iterative = fit_model(&p, effects, rows);
                    p.linear = true;
                    let direct = fit_model(&p, effects, rows);
                    assert!(!direct.at_bound && !iterative.at_bound);
                    // The iterative fit stops within its tolerance of the optimum (here up
                    // to 1e-7 standard errors away); the direct one is the optimum itself.
                    assert!(direct.wrss <= iterative.wrss * (1.0 + 1e-14), "{effects:?}");
                    apart += usize::from(direct.params != iterative.params);
                    for k in 0..direct.params.len() {
                        let (d, i, se) = (direct.params[k], iterative.params[k], direct.se[k]);
                        assert!(
                            (d - i).abs() <= 1e-6 * se,
                            "{effects:?}: {d} vs {i} (se {se})"
                        );
                        let rel = (direct.se[k] - iterative.se[k]).abs() / se;
                        assert!(rel <= 1e-9, "{effects:?}: se {se} vs {}", iterative.se[k]);
                    }
                }
            }
            // The direct solve was taken: it does not stop where the iterations stop.
            assert!(
                apart > 0,
                "trial {trial}: the direct fits equal the iterative ones"
            );
        }
    }

    /// The [`Lm`] of `effects` on every row of `p`, at the internal parameters `u`.
    fn lm_at<'a>(p: &'a Line, effects: &'a [usize], u: &[f64]) -> Lm<'a> {
        Lm {
            problem: p,
            effects,
            specs: effects.iter().map(|&e| &p.cands[e].params[0]).collect(),
            rows: (0..p.y.len()).collect(),
            sqrt_w: p.w.iter().map(|w| w.sqrt()).collect(),
            u: DVector::from_column_slice(u),
        }
    }

    #[test]
    fn the_reduced_problem_keeps_what_levenberg_marquardt_reads() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let p = bounded_line(5, 0.7, -0.3, 10.0);
        // Two parameters (reduced through JᵀJ), and three with the intercept twice (JᵀJ
        // singular: reduced through a QR of J).
        for effects in [&[0, 1][..], &[0, 1, 0]] {
            for _ in 0..10 {
                let u: Vec<f64> = effects.iter().map(|_| rng.gen_range(-1.0..1.0)).collect();
                let lm = lm_at(&p, effects, &u);
                let (r, j) = (lm.residuals_at(&lm.u), lm.jacobian_at(&lm.u).unwrap());
                let reduced = Reduced {
                    lm,
                    kept: Default::default(),
                };
                let (r_red, j_red) = reduced.reduce().unwrap();
                let j_red = j_red.unwrap();
                assert_eq!((r_red.len(), j_red.nrows()), (u.len() + 1, u.len() + 1));
                let close = |a: f64, b: f64, scale: f64| (a - b).abs() <= 1e-10 * scale;
                assert!(close(r_red.norm(), r.norm(), r.norm()), "‖r̃‖ ≠ ‖r‖");
                let (jtj, jtj_red) = (j.tr_mul(&j), j_red.tr_mul(&j_red));
                let (jtr, jtr_red) = (j.tr_mul(&r), j_red.tr_mul(&r_red));
                let jj = jtj.amax();
                for a in 0..u.len() {
                    assert!(close(jtr[a], jtr_red[a], j.norm() * r.norm()), "Jᵀr");
                    for b in 0..u.len() {
                        assert!(close(jtj[(a, b)], jtj_red[(a, b)], jj), "JᵀJ");
                    }
                }
            }
        }
    }

    #[test]
    fn levenberg_marquardt_on_the_reduced_problem_ends_where_it_ends_on_all_rows() {
        // Bounded (logistic-mapped) parameters: the fit is non-linear in them.
        for seed in 0..6 {
            let p = bounded_line(seed, 1.5 - seed as f64 * 0.4, 0.2 * seed as f64, 3.0);
            let effects = [0, 1];
            let start = [0.3, -0.2];
            let lm = lm_at(&p, &effects, &start);
            let (all_rows, all_report) = LevenbergMarquardt::new().with_patience(60).minimize(lm);
            let reduced = Reduced {
                lm: lm_at(&p, &effects, &start),
                kept: Default::default(),
            };
            let (reduced, report) = LevenbergMarquardt::new()
                .with_patience(60)
                .minimize(reduced);
            // The same steps; at the optimum the gradient is rounding, so the stopping test
            // (gradient orthogonal to the residuals, or no relative reduction left) may fire
            // one evaluation apart.
            assert!(
                report
                    .number_of_evaluations
                    .abs_diff(all_report.number_of_evaluations)
                    <= 1,
                "seed {seed}: {} evaluations vs {}",
                report.number_of_evaluations,
                all_report.number_of_evaluations
            );
            // (Rounding differs: the last steps, each a tiny reduction, amplify it.)
            for (a, b) in reduced.lm.u.iter().zip(all_rows.u.iter()) {
                assert!((a - b).abs() <= 1e-7, "seed {seed}: {a} vs {b}");
            }
            assert!(reduced.lm.u != DVector::from_column_slice(&start));
        }
    }

    #[test]
    fn a_linear_model_with_too_few_rows_is_fitted_as_before() {
        // No row to fit (a fold of a one-group design), and one row for two parameters.
        let mut p = bounded_line(4, 0.5, 0.2, 10.0);
        let none = vec![false; p.y.len()];
        let mut one = none.clone();
        one[7] = true;
        for train in [&none, &one] {
            p.linear = false;
            let iterative = fit_model(&p, &[0, 1], Some(train));
            p.linear = true;
            let fallback = fit_model(&p, &[0, 1], Some(train));
            assert_eq!(iterative.params, fallback.params);
            assert_eq!(iterative.wrss, fallback.wrss);
        }
    }

    #[test]
    fn a_linear_solution_outside_the_bounds_is_fitted_as_before() {
        // The slope is 2, its bound ±1: the direct solution is outside, so the fit is the
        // iterative one, ending at the bound.
        let mut p = bounded_line(3, 0.5, 2.0, 1.0);
        p.linear = false;
        let iterative = fit_model(&p, &[0, 1], None);
        p.linear = true;
        let fallback = fit_model(&p, &[0, 1], None);
        assert!(iterative.at_bound && fallback.at_bound);
        assert_eq!(iterative.params, fallback.params);
        assert_eq!(iterative.wrss, fallback.wrss);
    }

    #[test]
    fn recovers_line_parameters_with_honest_intervals() {
        use rand::SeedableRng;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut covered = 0;
        for _trial in 0..40 {
            let specs = [ParamSpec::free("a", 1.0), ParamSpec::free("b", 1.0)];
            let mut p = line(&mut rng, specs, 2.0, 0.5, false);
            let fit = fit_model(&p, &[0, 1], None);
            // The closed-form Jacobian leads to the same fit and the same intervals.
            p.closed_form = true;
            let closed = fit_model(&p, &[0, 1], None);
            for (a, b) in fit
                .params
                .iter()
                .chain(&fit.se)
                .zip(closed.params.iter().chain(&closed.se))
            {
                assert!(
                    (a - b).abs() <= 1e-7 * a.abs().max(1e-3),
                    "{fit:?} vs {closed:?}"
                );
            }
            p.closed_form = false;
            assert!((fit.params[1] - 0.5).abs() < 0.05, "{:?}", fit.params);
            // The intercept's interval must account for the group shifts (0.3/sqrt(20) ≈ 0.07).
            assert!(fit.se[0] > 0.04, "se {:?} ignores the clustering", fit.se);
            if (fit.params[0] - 2.0).abs() <= 1.96 * fit.se[0] {
                covered += 1;
            }
        }
        assert!(
            covered >= 32,
            "95 % intervals covered the truth {covered}/40 times"
        );
    }

    #[test]
    fn bounded_parameters_stay_inside_and_flag_the_bound() {
        let spec = ParamSpec::bounded("tau", 100.0, 10.0, 1000.0);
        for p in [10.5, 100.0, 999.0] {
            assert!((to_external(&spec, to_internal(&spec, p)) - p).abs() < 1e-6 * p);
        }
        assert!(to_external(&spec, 50.0) <= 1000.0 && to_external(&spec, -50.0) >= 10.0);
    }
}
