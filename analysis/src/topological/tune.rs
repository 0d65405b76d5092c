//! The thresholds and zoom this trial recommends, from its own match distributions (served
//! as `hypothesis` constants beside the settings the counts were obtained with).
//!
//! - ε_M: the IMA value that best tells a run image's own node from the best other node
//!   (Youden's J over the triggers: own-node zoomed match against the best wrong node's).
//! - ε_φ: the lowest threshold (from ε_M up, in 0.05 steps) above which at least 95 % of the
//!   compass readings lie within ±10° of the reference heading (the seed's fig. 12 band).
//! - ρ_in: the largest zoom of [`super::zoom::RHOS`] whose sweeps recognize over one unbroken
//!   interval (the seed: "the internal minimum goes quickly below 0.5 already with 20 %").

use serde::Serialize;

use super::zoom::{ZoomRow, RHOS};
use super::{Config, StepRow, SweepRow};

#[derive(Debug, Clone, Serialize)]
pub struct Recommended {
    pub epsilon_m: Option<f64>,
    /// True- and false-positive rates at the recommended ε_M, and how many triggers.
    pub epsilon_m_tpr: f64,
    pub epsilon_m_fpr: f64,
    pub triggers: usize,
    pub epsilon_phi: Option<f64>,
    /// Share within ±10° above the recommended ε_φ, of how many readings.
    pub epsilon_phi_within_10deg: f64,
    pub compass_readings: usize,
    pub zoom_rho: Option<f64>,
    /// Per ρ of RHOS: sweeps recognized over one unbroken interval, of all sweeps.
    pub zoom_unbroken: Vec<(f64, usize, usize)>,
}

fn youden(own: &[f64], other: &[f64]) -> Option<(f64, f64, f64)> {
    if own.len() < 5 || other.len() < 5 {
        return None;
    }
    let mut best: Option<(f64, f64, f64, f64)> = None;
    for k in 20..=95 {
        let t = k as f64 / 100.0;
        let tpr = own.iter().filter(|v| **v > t).count() as f64 / own.len() as f64;
        let fpr = other.iter().filter(|v| **v > t).count() as f64 / other.len() as f64;
        let j = tpr - fpr;
        if best.is_none_or(|b| j > b.0 + 1e-12) {
            best = Some((j, t, tpr, fpr));
        }
    }
    best.map(|b| (b.1, b.2, b.3))
}

/// Whether the samples above `eps` (sorted by x) form one run.
fn unbroken(x_m: &[(f64, f64)], eps: f64) -> bool {
    let above: Vec<usize> = x_m
        .iter()
        .enumerate()
        .filter(|(_, p)| p.1 > eps)
        .map(|(i, _)| i)
        .collect();
    match (above.first(), above.last()) {
        (Some(a), Some(b)) => b - a + 1 == above.len(),
        _ => false,
    }
}

pub fn recommend(
    steps: &[StepRow],
    sweeps: &[SweepRow],
    zoom: &[ZoomRow],
    epsilon_m: f64,
) -> Recommended {
    let best = Config {
        zoom: true,
        markov: true,
    };
    // ε_M: own node (the sweep row of each trigger) against the best wrong node.
    let mut own = Vec::new();
    let mut other = Vec::new();
    for w in sweeps {
        let Some(s) = steps.iter().find(|s| {
            s.trial == w.trial && s.segment == w.segment && s.step == w.step && s.config == best
        }) else {
            continue;
        };
        let m = [w.match_plain, w.match_zoom_in, w.match_zoom_out]
            .into_iter()
            .filter(|v| v.is_finite())
            .fold(f64::NAN, f64::max);
        if m.is_finite() {
            own.push(m);
        }
        if let Some((_, v)) = s
            .top_matches
            .iter()
            .find(|(n, v)| *n != s.true_node && *n != usize::MAX && v.is_finite())
        {
            other.push(*v);
        }
    }
    let em = youden(&own, &other);
    // ε_φ: compass readings (heading resets) at or above each threshold.
    let readings: Vec<(f64, f64)> = steps
        .iter()
        .filter(|s| s.config == best && s.heading_reset)
        .map(|s| (s.match_value, s.heading_error_deg.abs()))
        .collect();
    let base = em.map_or(epsilon_m, |e| e.0);
    let mut ephi = None;
    for k in 0..=10 {
        let t = (base + 0.05 * k as f64).min(0.99);
        let above: Vec<&(f64, f64)> = readings.iter().filter(|r| r.0 > t).collect();
        if above.len() < 5 {
            break;
        }
        let share = above.iter().filter(|r| r.1 <= 10.0).count() as f64 / above.len() as f64;
        if share >= 0.95 {
            ephi = Some((t, share, above.len()));
            break;
        }
    }
    // ρ: unbroken recognition in every sweep.
    let mut per_rho = Vec::new();
    for rho in RHOS {
        let mut keys: Vec<(usize, u32)> = zoom
            .iter()
            .filter(|r| r.rho_in == rho)
            .map(|r| (r.trial, r.segment))
            .collect();
        keys.sort_unstable();
        keys.dedup();
        let ok = keys
            .iter()
            .filter(|k| {
                let mut pts: Vec<(f64, f64)> = zoom
                    .iter()
                    .filter(|r| r.rho_in == rho && (r.trial, r.segment) == **k)
                    .map(|r| {
                        (
                            r.along_view_m,
                            r.match_plain.max(r.match_zoom_in).max(r.match_zoom_out),
                        )
                    })
                    .collect();
                pts.sort_by(|a, b| a.0.total_cmp(&b.0));
                // A 5-sample running mean (about 10 cm at the sweeps' 2 cm spacing): one
                // noisy image is not a gap.
                let m: Vec<f64> = pts.iter().map(|p| p.1).collect();
                let sm: Vec<(f64, f64)> = pts
                    .iter()
                    .zip(super::zoom::running_mean(&m, 2))
                    .map(|(p, v)| (p.0, v))
                    .collect();
                unbroken(&sm, epsilon_m)
            })
            .count();
        per_rho.push((rho, ok, keys.len()));
    }
    let zoom_rho = per_rho
        .iter()
        .filter(|(_, ok, n)| *n > 0 && ok == n)
        .map(|(r, _, _)| *r)
        .fold(None, |a: Option<f64>, r| Some(a.map_or(r, |a| a.max(r))));
    Recommended {
        epsilon_m: em.map(|e| e.0),
        epsilon_m_tpr: em.map_or(f64::NAN, |e| e.1),
        epsilon_m_fpr: em.map_or(f64::NAN, |e| e.2),
        triggers: own.len(),
        epsilon_phi: ephi.map(|e| e.0),
        epsilon_phi_within_10deg: ephi.map_or(f64::NAN, |e| e.1),
        compass_readings: ephi.map_or(readings.len(), |e| e.2),
        zoom_rho,
        zoom_unbroken: per_rho,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn youden_splits_two_separated_groups_and_gaps_are_seen() {
        let own: Vec<f64> = (0..20).map(|i| 0.7 + 0.01 * i as f64).collect();
        let other: Vec<f64> = (0..20).map(|i| 0.3 + 0.01 * i as f64).collect();
        let (t, tpr, fpr) = youden(&own, &other).unwrap();
        assert!((0.49..0.7).contains(&t), "{t}");
        assert_eq!((tpr, fpr), (1.0, 0.0));
        assert!(youden(&own[..3], &other).is_none());
        let x = |v: &[f64]| -> Vec<(f64, f64)> {
            v.iter().enumerate().map(|(i, m)| (i as f64, *m)).collect()
        };
        assert!(unbroken(&x(&[0.2, 0.6, 0.7, 0.6, 0.3]), 0.5));
        assert!(!unbroken(&x(&[0.6, 0.4, 0.7]), 0.5));
        assert!(!unbroken(&x(&[0.1, 0.2]), 0.5));
    }
}
