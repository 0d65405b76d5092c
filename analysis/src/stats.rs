//! Small-sample statistics shared by the domains: the Student t quantile and a sample
//! summary with its 95 % interval.

use serde::Serialize;

/// Two-sided 95 % Student t quantile: exact for ν = 1, 2; a third-order Cornish–Fisher
/// expansion above (within 0.03 at ν = 3, 0.005 from ν = 5).
pub fn t95(dof: f64) -> f64 {
    let z: f64 = 1.959964;
    if dof < 1.0 {
        return f64::NAN;
    }
    if dof < 1.5 {
        return 12.706;
    }
    if dof < 2.5 {
        return 4.303;
    }
    let v = dof;
    z + (z.powi(3) + z) / (4.0 * v)
        + (5.0 * z.powi(5) + 16.0 * z.powi(3) + 3.0 * z) / (96.0 * v * v)
        + (3.0 * z.powi(7) + 19.0 * z.powi(5) + 17.0 * z.powi(3) - 15.0 * z) / (384.0 * v.powi(3))
}

/// Mean, standard deviation, count and 95 % t interval of a sample.
#[derive(Debug, Clone, Serialize)]
pub struct Summary {
    pub mean: f64,
    pub sd: f64,
    pub n: usize,
    pub ci95: [f64; 2],
}

pub fn summary(v: &[f64]) -> Summary {
    let n = v.len() as f64;
    let mean = v.iter().sum::<f64>() / n;
    let sd = if n > 1.0 {
        (v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt()
    } else {
        f64::NAN
    };
    let h = t95(n - 1.0) * sd / n.sqrt();
    Summary {
        mean,
        sd,
        n: v.len(),
        ci95: [mean - h, mean + h],
    }
}

/// The median of `v` (reordered in place); NaN when empty.
/// Robust sd of the finite values (1.4826 × the median absolute deviation about the median),
/// at least `floor`; `None` with fewer than 3 finite values.
pub fn robust_sd(values: impl Iterator<Item = f64>, floor: f64) -> Option<f64> {
    let mut r: Vec<f64> = values.filter(|v| v.is_finite()).collect();
    if r.len() < 3 {
        return None;
    }
    let med = median(&mut r);
    let mut dev: Vec<f64> = r.iter().map(|v| (v - med).abs()).collect();
    Some((1.4826 * median(&mut dev)).max(floor))
}

pub fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        (v[n / 2 - 1] + v[n / 2]) / 2.0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn t_quantiles_match_tables() {
        for (dof, t, tol) in [
            (1.0, 12.706, 1e-3),
            (3.0, 3.182, 0.03),
            (5.0, 2.571, 0.005),
            (10.0, 2.228, 0.005),
            (30.0, 2.042, 0.005),
            (1000.0, 1.962, 0.005),
        ] {
            assert!((t95(dof) - t).abs() < tol, "{dof}: {}", t95(dof));
        }
    }

    #[test]
    fn summary_of_a_small_sample() {
        let s = summary(&[1.0, 2.0, 3.0]);
        assert_eq!((s.mean, s.n), (2.0, 3));
        assert!((s.sd - 1.0).abs() < 1e-12);
        assert!((s.ci95[1] - 2.0 - 4.303 / 3f64.sqrt()).abs() < 1e-9);
        assert!(summary(&[5.0]).ci95[0].is_nan());
    }
}
