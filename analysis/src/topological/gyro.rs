//! The gyro against the visual compass: the odometry catalogue's heading effects found from the
//! update-step table, without the reference poses.
//!
//! At every update step whose compass is trusted (MATCH > ε_φ: a heading reset), the raw
//! odometry heading minus the compass heading is the odometry's heading error plus a constant
//! per run (the odometry frame's zero and any compass offset). Over a run that error grows as
//! `e = k Ψ + b T − d S` (the simulator's and the catalogue's model, to first order):
//! `gyro_scale` k on the turned angle Ψ, `gyro_bias` b on the time T, `heading_drift` d on the
//! distance S. A least-squares fit with one intercept per run gives k, b, d with intervals;
//! turns both ways separate k from b (the lab loop turns counter-clockwise, a spin clockwise),
//! turns in place separate b from d. Steps whose compass points somewhere else (a wrong node)
//! are dropped as outliers before the final fit. The held-out gain: leave one run out, fit the
//! found effects on the others, predict the left-out run (its own intercept only).

use nalgebra::{DMatrix, DVector};
use serde::Serialize;

/// One trusted compass reading.
#[derive(Debug, Clone, Copy)]
pub struct GyroRow {
    /// (trial, segment) of the run.
    pub run: (usize, u32),
    /// Odometry heading turned since the run's start (rad, CCW), time (s) and distance (m).
    pub turned_rad: f64,
    pub time_s: f64,
    pub distance_m: f64,
    /// Raw odometry heading minus compass heading (rad), unwrapped along the run.
    pub error_rad: f64,
}

impl GyroRow {
    /// The regressor of term `t`: 0 turned angle (rad), 1 time (s), 2 distance (m).
    fn regressor(&self, t: usize) -> f64 {
        match t {
            0 => self.turned_rad,
            1 => self.time_s,
            _ => self.distance_m,
        }
    }
}

/// One effect's estimate.
#[derive(Debug, Clone, Serialize)]
pub struct GyroParam {
    pub effect: String,
    pub key: String,
    pub value: f64,
    pub se: f64,
    pub ci95: [f64; 2],
    /// The smallest magnitude claimed (the compass's resolution over this design).
    pub min_abs: f64,
    /// The largest |correlation| of this estimate with another term's, and whether it is
    /// below 0.995 (a design that cannot tell them apart makes it 1; the interval widens
    /// with it, so a claim rests on the interval, not on this flag).
    pub max_correlation: f64,
    pub separable: bool,
    pub found: bool,
}

/// The fit.
#[derive(Debug, Clone, Serialize)]
pub struct GyroFit {
    pub n: usize,
    pub runs: usize,
    pub dropped: usize,
    pub residual_sd_deg: f64,
    pub params: Vec<GyroParam>,
    /// Leave one run out: RMS odometry-minus-compass heading error after a per-run constant
    /// only, and after the found effects too (deg).
    pub heldout_rms_before_deg: f64,
    pub heldout_rms_after_deg: f64,
}

/// (effect, parameter, unit scale from the model's k/b/d to the parameter, smallest claim).
/// The smallest claims are the compass's own systematic error (about ±0.7° with the heading
/// at a node, from the panorama's seams) over a few turns, a minute and 10 m of driving.
const TERMS: [(&str, &str, f64, f64); 3] = [
    ("gyro_scale", "scale_pct", 100.0, 0.3),
    ("gyro_bias", "bias_deg_per_s", 57.295_779_513_082_32, 0.05),
    (
        "heading_drift",
        "curvature_deg_per_m",
        -57.295_779_513_082_32,
        0.3,
    ),
];

fn design(
    rows: &[&GyroRow],
    runs: &[(usize, u32)],
    terms: &[usize],
) -> (DMatrix<f64>, DVector<f64>) {
    let p = runs.len() + terms.len();
    let mut x = DMatrix::zeros(rows.len(), p);
    let mut y = DVector::zeros(rows.len());
    for (i, r) in rows.iter().enumerate() {
        if let Some(j) = runs.iter().position(|k| *k == r.run) {
            x[(i, j)] = 1.0;
        }
        for (c, t) in terms.iter().enumerate() {
            x[(i, runs.len() + c)] = r.regressor(*t);
        }
        y[i] = r.error_rad;
    }
    (x, y)
}

/// Least squares: (coefficients, covariance, residuals); None when singular.
fn ols(x: &DMatrix<f64>, y: &DVector<f64>) -> Option<(DVector<f64>, DMatrix<f64>, DVector<f64>)> {
    let (n, p) = x.shape();
    if n <= p {
        return None;
    }
    let xtx = x.transpose() * x;
    let inv = xtx.clone().try_inverse()?;
    // Conditioning guard: a near-singular design gives nonsense rather than an error.
    let eig = xtx.symmetric_eigenvalues();
    let (lo, hi) = eig
        .iter()
        .fold((f64::INFINITY, 0.0_f64), |a, v| (a.0.min(*v), a.1.max(*v)));
    if lo.is_nan() || lo <= hi * 1e-12 {
        return None;
    }
    let beta = &inv * (x.transpose() * y);
    let res = y - x * &beta;
    let s2 = res.norm_squared() / (n - p) as f64;
    Some((beta, inv * s2, res))
}

/// The runs present, in order of first appearance.
fn runs_of(rows: &[&GyroRow]) -> Vec<(usize, u32)> {
    let mut v: Vec<(usize, u32)> = Vec::new();
    for r in rows {
        if !v.contains(&r.run) {
            v.push(r.run);
        }
    }
    v
}

/// Fit k, b, d over the rows (None: too few readings or a singular design).
pub fn fit(all: &[GyroRow]) -> Option<GyroFit> {
    let everything: Vec<&GyroRow> = all.iter().collect();
    let mut rows = everything.clone();
    let terms = [0usize, 1, 2];
    let mut fitted = None;
    // Fit, judge every reading by that fit, refit on the ones kept (until the set is stable).
    for _ in 0..4 {
        let runs = runs_of(&rows);
        let (x, y) = design(&rows, &runs, &terms);
        let (beta, cov, res) = ols(&x, &y)?;
        let mut abs: Vec<f64> = res.iter().map(|r| r.abs()).collect();
        abs.sort_by(f64::total_cmp);
        let mad = abs[abs.len() / 2] * 1.4826;
        let cut = (4.0 * mad).max(2f64.to_radians());
        let (xa, ya) = design(&everything, &runs, &terms);
        let all_res = ya - xa * &beta;
        let keep: Vec<&GyroRow> = everything
            .iter()
            .zip(all_res.iter())
            .filter(|(g, r)| r.abs() <= cut && runs.contains(&g.run))
            .map(|(g, _)| *g)
            .collect();
        let stable = keep.len() == rows.len();
        fitted = Some((beta, cov, res, runs.len()));
        if stable {
            break;
        }
        rows = keep;
    }
    let dropped = all.len() - rows.len();
    let (beta, cov, res, nruns) = fitted?;
    let n = rows.len();
    let dof = (n - (nruns + terms.len())) as f64;
    let t = crate::stats::t95(dof);
    let mut params = Vec::new();
    for (c, (effect, key, scale, min_abs)) in TERMS.iter().enumerate() {
        let j = nruns + c;
        let se = cov[(j, j)].sqrt();
        let max_corr = (0..terms.len())
            .filter(|o| *o != c)
            .map(|o| {
                let jo = nruns + o;
                (cov[(j, jo)] / (cov[(j, j)] * cov[(jo, jo)]).sqrt()).abs()
            })
            .fold(0.0_f64, f64::max);
        let separable = max_corr < 0.995;
        let v = beta[j] * scale;
        let half = t * se * scale.abs();
        let ci = [v - half, v + half];
        // Claimed when the interval excludes zero by a margin (three standard errors), the
        // value is above the design's resolution, and the estimate is not a trade-off with
        // another term's (which would show as a wide interval first).
        let found = (ci[0] > 0.0 || ci[1] < 0.0)
            && v.abs() >= *min_abs
            && v.abs() >= 3.0 * se * scale.abs();
        params.push(GyroParam {
            effect: (*effect).into(),
            key: (*key).into(),
            value: v,
            se: se * scale.abs(),
            ci95: ci,
            min_abs: *min_abs,
            max_correlation: max_corr,
            separable,
            found,
        });
    }
    let found: Vec<usize> = params
        .iter()
        .enumerate()
        .filter(|(_, p)| p.found)
        .map(|(c, _)| c)
        .collect();
    let (before, after) = heldout(&rows, &found);
    Some(GyroFit {
        n,
        runs: nruns,
        dropped,
        residual_sd_deg: (res.norm_squared() / dof.max(1.0)).sqrt().to_degrees(),
        params,
        heldout_rms_before_deg: before,
        heldout_rms_after_deg: after,
    })
}

/// The training rows move a term's regressor far enough within some run to fit it:
/// 90° of turn, 10 s, 1 m.
fn spans(rows: &[&GyroRow], term: usize) -> bool {
    // One unit: 90° of turn, 10 s, 1 m.
    let unit = [90f64.to_radians(), 10.0, 1.0][term.min(2)];
    let v = |g: &GyroRow| g.regressor(term) / unit;
    runs_of(rows).iter().any(|r| {
        let (lo, hi) = rows
            .iter()
            .filter(|g| g.run == *r)
            .map(|g| v(g))
            .fold((f64::INFINITY, f64::NEG_INFINITY), |a, x| {
                (a.0.min(x), a.1.max(x))
            });
        hi - lo >= 1.0
    })
}

/// Leave one run out (deg RMS, before and after the `found` terms).
fn heldout(rows: &[&GyroRow], found: &[usize]) -> (f64, f64) {
    let runs = runs_of(rows);
    if runs.len() < 2 {
        return (f64::NAN, f64::NAN);
    }
    let (mut sb, mut sa, mut n) = (0.0, 0.0, 0usize);
    for r in &runs {
        let test: Vec<&GyroRow> = rows.iter().filter(|g| g.run == *r).copied().collect();
        let train: Vec<&GyroRow> = rows.iter().filter(|g| g.run != *r).copied().collect();
        // A fold whose training runs do not span a term (no turn, no drive) cannot fit it.
        if !found.iter().all(|t| spans(&train, *t)) {
            continue;
        }
        let beta = if found.is_empty() {
            Vec::new()
        } else {
            let tr = runs_of(&train);
            let (x, y) = design(&train, &tr, found);
            let Some((b, _, _)) = ols(&x, &y) else {
                continue;
            };
            found
                .iter()
                .enumerate()
                .map(|(c, _)| b[tr.len() + c])
                .collect()
        };
        let model = |g: &GyroRow| -> f64 {
            found
                .iter()
                .zip(&beta)
                .map(|(t, b)| b * g.regressor(*t))
                .sum()
        };
        let m0 = test.iter().map(|g| g.error_rad).sum::<f64>() / test.len() as f64;
        let m1 = test.iter().map(|g| g.error_rad - model(g)).sum::<f64>() / test.len() as f64;
        for g in &test {
            sb += (g.error_rad - m0).powi(2);
            sa += (g.error_rad - model(g) - m1).powi(2);
            n += 1;
        }
    }
    if n == 0 {
        return (f64::NAN, f64::NAN);
    }
    (
        (sb / n as f64).sqrt().to_degrees(),
        (sa / n as f64).sqrt().to_degrees(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two runs (CCW corners with straights, a CW spin), known k, b, d and small noise: the
    /// fit returns them, drops a wrong-node reading, and finds nothing when there is nothing.
    #[test]
    fn the_fit_recovers_scale_bias_and_drift_and_claims_nothing_on_clean_data() {
        let make = |k: f64, b: f64, d: f64| -> Vec<GyroRow> {
            let mut v = Vec::new();
            let mut noise = 0.37_f64;
            let mut next = || {
                noise = (noise * 3.7 + 0.123).fract();
                (noise - 0.5) * 0.01
            };
            // Run 1: legs of 1 m at 0.3 m/s, then a 90° CCW turn at 30°/s.
            let (mut psi, mut t, mut s) = (0.0, 0.0, 0.0);
            for leg in 0..16 {
                s += 1.0;
                t += 1.0 / 0.3;
                v.push((1u32, psi, t, s));
                if leg % 2 == 1 {
                    psi += std::f64::consts::FRAC_PI_2;
                    t += 3.0;
                    v.push((1, psi, t, s));
                }
            }
            // Run 3: the same loop again.
            let n1 = v.len();
            for i in 0..n1 {
                let (_, psi, t, s) = v[i];
                v.push((3, psi, t, s));
            }
            // Run 2: four clockwise turns, a reading every 30°.
            let (mut psi, mut t) = (0.0, 0.0);
            for _ in 0..48 {
                psi -= 30f64.to_radians();
                t += 1.0;
                v.push((2, psi, t, 0.0));
            }
            v.into_iter()
                .map(|(run, psi, t, s)| GyroRow {
                    run: (0, run),
                    turned_rad: psi,
                    time_s: t,
                    distance_m: s,
                    error_rad: 0.3 * f64::from(run) + k * psi + b * t - d * s + next(),
                })
                .collect()
        };
        let mut rows = make(0.02, 0.2f64.to_radians(), 0.5f64.to_radians());
        rows[5].error_rad += 1.5; // a compass reading from the wrong node
        let f = fit(&rows).unwrap();
        assert_eq!(f.dropped, 1);
        let v = |e: &str| f.params.iter().find(|p| p.effect == e).unwrap();
        assert!((v("gyro_scale").value - 2.0).abs() < 0.1, "{f:?}");
        assert!((v("gyro_bias").value - 0.2).abs() < 0.01, "{f:?}");
        assert!((v("heading_drift").value - 0.5).abs() < 0.05, "{f:?}");
        assert!(f.params.iter().all(|p| p.found), "{f:?}");
        assert!(
            f.heldout_rms_after_deg < 0.2 * f.heldout_rms_before_deg,
            "{f:?}"
        );
        let clean = fit(&make(0.0, 0.0, 0.0)).unwrap();
        assert!(clean.params.iter().all(|p| !p.found), "{clean:?}");
        // Only the spin: scale and bias are one column (constant rate): neither is claimed.
        let spin: Vec<GyroRow> = make(0.02, 0.0, 0.0)
            .into_iter()
            .filter(|g| g.run.1 == 2)
            .collect();
        let f = fit(&spin);
        assert!(f.is_none_or(|f| f.params.iter().all(|p| !p.found)));
    }
}
