//! Laser statistics on the beam table: per-beam offsets (the DTU "fixed-value
//! compensation"), the distance-and-angle dependent "flexible compensation", their
//! leave-one-pose-out comparison, the averaging study and RANSAC wall fits.

use nalgebra::{DMatrix, DVector};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;

use super::extract::{BeamTable, LaserTrial};
use super::model::LaserProblem;
use crate::stats::t95;

/// Residual (measured − expected) of each (pose, beam) row of `p`, in metres.
pub fn residuals(p: &LaserProblem) -> Vec<f64> {
    p.y.iter().zip(&p.expected).map(|(y, e)| y - e).collect()
}

/// The fixed compensation of one beam: mean residual over poses with its spread.
#[derive(Debug, Clone, Serialize)]
pub struct BeamOffset {
    pub beam: u32,
    pub angle_deg: f64,
    pub offset_m: f64,
    pub sd_m: f64,
    pub n_poses: usize,
    pub n_scans: f64,
    pub ci95_low_m: f64,
    pub ci95_high_m: f64,
}

/// Per-beam offsets; each pose counts once (its scans are averaged first), so the interval
/// reflects pose-to-pose variation, not just scan noise.
pub fn beam_offsets(p: &LaserProblem) -> Vec<BeamOffset> {
    let res = residuals(p);
    let n_beams = p
        .beam
        .iter()
        .copied()
        .max()
        .map(|b| b as usize + 1)
        .unwrap_or(0);
    let mut acc = vec![(0.0f64, 0.0f64, 0usize, 0.0f64, 0.0f64); n_beams];
    for i in 0..res.len() {
        let a = &mut acc[p.beam[i] as usize];
        a.0 += res[i];
        a.1 += res[i] * res[i];
        a.2 += 1;
        a.3 += p.w[i];
        a.4 = p.theta[i];
    }
    acc.iter()
        .enumerate()
        .filter(|(_, a)| a.2 > 0)
        .map(|(b, &(s, s2, n, scans, theta))| {
            let nf = n as f64;
            let mean = s / nf;
            let sd = if n > 1 {
                ((s2 - nf * mean * mean) / (nf - 1.0)).max(0.0).sqrt()
            } else {
                f64::NAN
            };
            let h = t95(nf - 1.0) * sd / nf.sqrt();
            BeamOffset {
                beam: b as u32,
                angle_deg: theta.to_degrees(),
                offset_m: mean,
                sd_m: sd,
                n_poses: n,
                n_scans: scans,
                ci95_low_m: mean - h,
                ci95_high_m: mean + h,
            }
        })
        .collect()
}

/// Features of the flexible compensation for one row: Legendre P0..P4 of θ/(π/2), each alone
/// and times the expected range, plus the incidence term (1/cos α − 1).
pub const FLEX_TERMS: usize = 11;
pub fn flex_features(theta: f64, expected_m: f64, incidence_rad: f64) -> [f64; FLEX_TERMS] {
    let u = theta / std::f64::consts::FRAC_PI_2;
    let p = [
        1.0,
        u,
        0.5 * (3.0 * u * u - 1.0),
        0.5 * (5.0 * u.powi(3) - 3.0 * u),
        (35.0 * u.powi(4) - 30.0 * u * u + 3.0) / 8.0,
    ];
    let mut f = [0.0; FLEX_TERMS];
    for k in 0..5 {
        f[k] = p[k];
        f[5 + k] = p[k] * expected_m;
    }
    f[10] = 1.0
        / incidence_rad
            .min(super::model::MAX_INCIDENCE_DEG.to_radians())
            .cos()
        - 1.0;
    f
}

/// Held-out predictions of the residual of every row, by leave-one-pose-out, for the fixed
/// and the flexible compensation. Returns (fixed, flexible, flexible coefficients on all data).
pub fn lopo_compensations(p: &LaserProblem) -> (Vec<f64>, Vec<f64>, Vec<f64>) {
    let res = residuals(p);
    let n = res.len();
    let n_beams = p
        .beam
        .iter()
        .copied()
        .max()
        .map(|b| b as usize + 1)
        .unwrap_or(0);
    // Fixed: per-beam sums over poses, minus the held-out pose.
    let mut sum = vec![0.0; n_beams];
    let mut cnt = vec![0.0; n_beams];
    for i in 0..n {
        sum[p.beam[i] as usize] += res[i];
        cnt[p.beam[i] as usize] += 1.0;
    }
    let fixed: Vec<f64> = (0..n)
        .map(|i| {
            let b = p.beam[i] as usize;
            if cnt[b] > 1.0 {
                (sum[b] - res[i]) / (cnt[b] - 1.0)
            } else {
                0.0
            }
        })
        .collect();
    // Flexible: weighted normal equations, minus each pose's contribution.
    let feats: Vec<[f64; FLEX_TERMS]> = (0..n)
        .map(|i| flex_features(p.theta[i], p.expected[i], p.incidence[i]))
        .collect();
    let mut xtx_g = vec![DMatrix::<f64>::zeros(FLEX_TERMS, FLEX_TERMS); p.n_groups];
    let mut xty_g = vec![DVector::<f64>::zeros(FLEX_TERMS); p.n_groups];
    for i in 0..n {
        let g = p.g[i] as usize;
        let f = DVector::from_row_slice(&feats[i]);
        xtx_g[g] += p.w[i] * &f * f.transpose();
        xty_g[g] += p.w[i] * res[i] * &f;
    }
    let xtx: DMatrix<f64> = xtx_g
        .iter()
        .fold(DMatrix::zeros(FLEX_TERMS, FLEX_TERMS), |a, b| a + b);
    let xty: DVector<f64> = xty_g.iter().fold(DVector::zeros(FLEX_TERMS), |a, b| a + b);
    let solve = |a: DMatrix<f64>, b: DVector<f64>| -> DVector<f64> {
        let ridge = DMatrix::identity(FLEX_TERMS, FLEX_TERMS) * 1e-9 * a.trace().max(1e-12);
        (a + ridge)
            .lu()
            .solve(&b)
            .unwrap_or_else(|| DVector::zeros(FLEX_TERMS))
    };
    let coef_all = solve(xtx.clone(), xty.clone());
    let coef_g: Vec<DVector<f64>> = (0..p.n_groups)
        .into_par_iter()
        .map(|g| solve(&xtx - &xtx_g[g], &xty - &xty_g[g]))
        .collect();
    let flexible = (0..n)
        .map(|i| DVector::from_row_slice(&feats[i]).dot(&coef_g[p.g[i] as usize]))
        .collect();
    (fixed, flexible, coef_all.iter().copied().collect())
}

/// Held-out RMS of `residual − predicted` over rows (weights = scans), and per-group MSE.
pub fn heldout(p: &LaserProblem, predicted_residual: &[f64]) -> (f64, Vec<f64>) {
    let res = residuals(p);
    let mut g_sse = vec![0.0; p.n_groups];
    let mut g_w = vec![0.0; p.n_groups];
    for i in 0..res.len() {
        let g = p.g[i] as usize;
        g_sse[g] += p.w[i] * (res[i] - predicted_residual[i]).powi(2);
        g_w[g] += p.w[i];
    }
    let rms = (g_sse.iter().sum::<f64>() / g_w.iter().sum::<f64>().max(1e-300)).sqrt();
    (
        rms,
        g_sse
            .iter()
            .zip(&g_w)
            .map(|(s, w)| if *w > 0.0 { s / w } else { f64::NAN })
            .collect(),
    )
}

/// The averaging study of one pose (DTU section 3.2): point-to-wall distance errors of single
/// scans against the mean of the pose's N scans.
#[derive(Debug, Clone, Serialize)]
pub struct Averaging {
    pub pose: String,
    pub scans: usize,
    pub single_rms_m: f64,
    pub averaged_rms_m: f64,
    pub gain_pct: f64,
    /// Scan-to-scan noise (what averaging removes) and the systematic part (what it cannot).
    pub noise_sd_m: f64,
    pub systematic_rms_m: f64,
    pub predicted_gain_pct: f64,
}

pub fn averaging_study(table: &BeamTable, min_scans: usize) -> Vec<Averaging> {
    let mut out = Vec::new();
    let mut start = 0;
    while start < table.len() {
        let g = table.group[start];
        let end = (start..table.len())
            .find(|&i| table.group[i] != g)
            .unwrap_or(table.len());
        let scans = table.scan[start..end]
            .iter()
            .copied()
            .max()
            .map(|s| s as usize + 1)
            .unwrap_or(0);
        if scans >= min_scans {
            let n_beams = table.beam[start..end]
                .iter()
                .copied()
                .max()
                .map(|b| b as usize + 1)
                .unwrap_or(0);
            let mut s = vec![0.0; n_beams];
            let mut s2 = vec![0.0; n_beams];
            let mut c = vec![0.0; n_beams];
            let (mut single, mut n_single) = (0.0, 0.0);
            for i in start..end {
                let e = (table.range_m[i] - table.expected_m[i]) * table.incidence_rad[i].cos();
                let b = table.beam[i] as usize;
                s[b] += e;
                s2[b] += e * e;
                c[b] += 1.0;
                single += e * e;
                n_single += 1.0;
            }
            let (mut avg, mut within, mut nb) = (0.0, 0.0, 0.0);
            for b in 0..n_beams {
                if c[b] > 1.0 {
                    let m = s[b] / c[b];
                    avg += m * m;
                    within += (s2[b] - c[b] * m * m) / (c[b] - 1.0);
                    nb += 1.0;
                }
            }
            let single_rms = (single / n_single).sqrt();
            let averaged_rms = (avg / nb).sqrt();
            let noise_var = within / nb;
            let nscan = scans as f64;
            let sys2 = (averaged_rms.powi(2) - noise_var / nscan).max(0.0);
            let predicted =
                (1.0 - ((sys2 + noise_var / nscan) / (sys2 + noise_var)).sqrt()) * 100.0;
            let (_, label, _) = &table.groups[g as usize];
            out.push(Averaging {
                pose: label.clone(),
                scans,
                single_rms_m: single_rms,
                averaged_rms_m: averaged_rms,
                gain_pct: (single_rms - averaged_rms) / single_rms * 100.0,
                noise_sd_m: noise_var.sqrt(),
                systematic_rms_m: sys2.sqrt(),
                predicted_gain_pct: predicted,
            });
        }
        start = end;
    }
    out
}

/// RANSAC line fit of one wall in one scan, before or after a compensation.
#[derive(Debug, Clone, Serialize)]
pub struct WallFit {
    pub pose: String,
    pub scan: u32,
    pub wall: String,
    pub compensation: String,
    pub points: usize,
    pub inliers: usize,
    /// Angle of the fitted line against the true wall, degrees (signed, counter-clockwise).
    pub angle_error_deg: f64,
    /// Distance of the fitted line from the wall at the wall point nearest the laser, metres.
    pub offset_error_m: f64,
}

/// Points a RANSAC hypothesis counts between checks that it can still win.
const RANSAC_BLOCK: usize = 32;

/// RANSAC with a documented seed: 200 hypotheses from point pairs drawn by ChaCha8 seeded
/// with `seed`; inlier threshold `threshold_m`; the consensus set is refined by total least
/// squares. Returns (point on line, unit direction, inliers).
pub fn ransac_line(
    pts: &[[f64; 2]],
    threshold_m: f64,
    seed: u64,
) -> Option<([f64; 2], [f64; 2], usize)> {
    if pts.len() < 10 {
        return None;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut best: Option<(usize, [f64; 2], [f64; 2])> = None;
    // Coordinates apart, so the consensus count of each hypothesis vectorizes.
    let (xs, ys): (Vec<f64>, Vec<f64>) = pts.iter().map(|p| (p[0], p[1])).unzip();
    for _ in 0..200 {
        let a = pts[rng.gen_range(0..pts.len())];
        let b = pts[rng.gen_range(0..pts.len())];
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let len = (dx * dx + dy * dy).sqrt();
        if len < 0.05 {
            continue;
        }
        let (ux, uy) = (dx / len, dy / len);
        // Counted in blocks; a hypothesis that can no longer beat the best (a strict `>`)
        // stops early, which changes no result.
        let mut inl = 0usize;
        let mut left = pts.len();
        let beaten = |inl: usize, left: usize| best.is_some_and(|(n, _, _)| inl + left <= n);
        for (bx, by) in xs.chunks(RANSAC_BLOCK).zip(ys.chunks(RANSAC_BLOCK)) {
            inl += bx
                .iter()
                .zip(by)
                .map(|(x, y)| usize::from(((x - a[0]) * uy - (y - a[1]) * ux).abs() < threshold_m))
                .sum::<usize>();
            left -= bx.len();
            if beaten(inl, left) {
                break;
            }
        }
        if best.is_none_or(|(n, _, _)| inl > n) {
            best = Some((inl, a, [ux, uy]));
        }
    }
    let (_, a, u) = best?;
    let inliers: Vec<&[f64; 2]> = pts
        .iter()
        .filter(|p| ((p[0] - a[0]) * u[1] - (p[1] - a[1]) * u[0]).abs() < threshold_m)
        .collect();
    let n = inliers.len() as f64;
    let cx = inliers.iter().map(|p| p[0]).sum::<f64>() / n;
    let cy = inliers.iter().map(|p| p[1]).sum::<f64>() / n;
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for p in &inliers {
        let (x, y) = (p[0] - cx, p[1] - cy);
        sxx += x * x;
        sxy += x * y;
        syy += y * y;
    }
    let phi = 0.5 * (2.0 * sxy).atan2(sxx - syy);
    Some(([cx, cy], [phi.cos(), phi.sin()], inliers.len()))
}

/// RANSAC fits of every wall seen with at least 30 beams in every scan, with the ranges
/// corrected by `offset_of_row` (a per (pose, beam) offset to subtract; `None` = raw).
pub fn wall_fits(
    trials: &[LaserTrial],
    table: &BeamTable,
    name: &str,
    offset_of: &(dyn Fn(u32, u32) -> f64 + Sync),
) -> Vec<WallFit> {
    // Scan boundaries: (start, end) of each (group, scan).
    let mut bounds = Vec::new();
    let mut s = 0;
    for i in 1..=table.len() {
        if i == table.len() || table.group[i] != table.group[s] || table.scan[i] != table.scan[s] {
            bounds.push((s, i));
            s = i;
        }
    }
    bounds
        .par_iter()
        .flat_map_iter(|&(a, b)| {
            let g = table.group[a];
            let trial = &trials[table.trial[a] as usize];
            let (_, label, _) = &table.groups[g as usize];
            let mut by_wall: std::collections::BTreeMap<u32, Vec<[f64; 2]>> = Default::default();
            for i in a..b {
                let r = table.range_m[i] - offset_of(g, table.beam[i]);
                let h = table.laser_yaw_rad[i] + table.angle_rad[i];
                by_wall.entry(table.wall[i]).or_default().push([
                    table.laser_x_m[i] + r * h.cos(),
                    table.laser_y_m[i] + r * h.sin(),
                ]);
            }
            let origin = [table.laser_x_m[a], table.laser_y_m[a]];
            let seed = (g as u64) << 32 | (table.scan[a] as u64) << 8;
            by_wall
                .into_iter()
                .filter(|(_, pts)| pts.len() >= 30)
                .filter_map(move |(w, pts)| {
                    let wall = &trial.env.walls[w as usize];
                    let (c, u, inliers) = ransac_line(&pts, 0.01, seed | w as u64)?;
                    let (wx, wy) = (wall.b[0] - wall.a[0], wall.b[1] - wall.a[1]);
                    let wl = (wx * wx + wy * wy).sqrt();
                    let (wx, wy) = (wx / wl, wy / wl);
                    let mut ang = (u[0] * wy - u[1] * wx)
                        .atan2(u[0] * wx + u[1] * wy)
                        .to_degrees();
                    if ang > 90.0 {
                        ang -= 180.0;
                    } else if ang < -90.0 {
                        ang += 180.0;
                    }
                    // Foot of the laser on the wall, then its distance to the fitted line.
                    let t = (origin[0] - wall.a[0]) * wx + (origin[1] - wall.a[1]) * wy;
                    let foot = [wall.a[0] + t * wx, wall.a[1] + t * wy];
                    let off = (foot[0] - c[0]) * u[1] - (foot[1] - c[1]) * u[0];
                    Some(WallFit {
                        pose: label.clone(),
                        scan: table.scan[a],
                        wall: wall.id.clone(),
                        compensation: name.to_string(),
                        points: pts.len(),
                        inliers,
                        angle_error_deg: -ang,
                        offset_error_m: off.abs(),
                    })
                })
                .collect::<Vec<_>>()
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ransac_finds_a_rotated_line_through_outliers() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let phi: f64 = 0.3;
        let mut pts: Vec<[f64; 2]> = (0..100)
            .map(|i| {
                let s = i as f64 * 0.01;
                [1.0 + s * phi.cos(), 2.0 + s * phi.sin()]
            })
            .collect();
        pts.extend((0..30).map(|_| [rng.gen_range(0.0..2.0), rng.gen_range(1.0..3.0)]));
        let (_, u, inl) = ransac_line(&pts, 0.005, 1).unwrap();
        assert!(inl >= 100);
        assert!((u[1].atan2(u[0]).rem_euclid(std::f64::consts::PI) - phi).abs() < 1e-6);
    }
}
