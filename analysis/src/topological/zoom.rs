//! The digital-zoom model against measurement (section 3.4 and figs. 14–15 of seed 003).
//!
//! A `sweep` segment drives straight through a node facing one way. Each of its images is
//! compared with the node's panorama plain, zoomed in by ρ and zoomed out by ρ_out (eq. 4)
//! for several ρ; the zoomed curves peak where the zoom stands in for the displacement.
//!
//! Eq. 3 puts both peaks `s = D (1 − 1/ρ)` from the node, D being "the distance of the
//! scene". That is the shift at which the *node's* view, zoomed by ρ, would be seen. Table 2
//! zooms the *new* image instead: a robot `d` behind the node sees a surface at depth D
//! smaller by D/(D + d); zooming in by ρ undoes that at `d = D (ρ − 1)`. In front, zooming out
//! by ρ_out undoes D/(D − d) at `d = D (1 − ρ_out) = D (ρ − 1)/(2ρ − 1)`. So the zoom-in peak
//! lies farther out than eq. 3 says and the zoom-out peak nearer, and eq. 4's ρ_out does not
//! make them symmetric ([`side_shift_m`]).
//!
//! A second refinement is tested beside it: the scene has no single depth. Linearizing the
//! NCC's misfit over the image, `D_eff = Σ w/Z / Σ w/Z²` with `w = g (u² + v²)` (texture
//! energy g at image tangents u, v, depth Z of each column from the walls and furniture
//! footprints of `environment.json`). Nothing is fitted to the sweep a model predicts.

use serde::Serialize;

use super::extract::{RunRec, TopoTrial};
use super::ima::{self, Grey, Panorama};
use super::Settings;

/// The zoom factors every sweep is measured at (ρ_in; ρ_out from eq. 4).
pub const RHOS: [f64; 3] = [1.1, 1.2, 1.3];

/// One sweep image at one ρ (a row of the `topological_zoom` table).
#[derive(Debug, Clone, Serialize)]
pub struct ZoomRow {
    pub trial: usize,
    pub segment: u32,
    pub node: usize,
    /// Displacement from the node along the view direction (positive: towards the scene).
    pub along_view_m: f64,
    /// Sideways distance from the sweep's line (m).
    pub across_m: f64,
    pub rho_in: f64,
    pub rho_out: f64,
    pub match_plain: f64,
    pub match_zoom_in: f64,
    pub match_zoom_out: f64,
}

/// Where one zoomed curve peaks, measured and predicted.
#[derive(Debug, Clone, Serialize)]
pub struct ZoomPeak {
    pub segment: u32,
    pub node: String,
    pub rho_in: f64,
    /// `in` (peak behind the node, predicted at −s) or `out` (in front, at +s).
    pub side: String,
    /// Measured: the displacement of the curve's maximum (parabolic refinement) and its value.
    pub measured_m: f64,
    pub peak_match: f64,
    /// The maximum lies at the end of the sweep (the true peak may lie beyond).
    pub at_sweep_end: bool,
    /// Eq. 3 with D = the depth straight ahead; the zoom on the new image's side
    /// ([`side_shift_m`]) with that D (fieldcal's extended model), and with D = D_eff.
    pub eq3_m: f64,
    pub extended_m: f64,
    pub extended_mixed_m: f64,
}

/// One sweep: its scene and the plain curve.
#[derive(Debug, Clone, Serialize)]
pub struct SweepSummary {
    pub trial: usize,
    pub segment: u32,
    pub node: String,
    pub heading_deg: f64,
    pub images: usize,
    /// The first surface straight ahead of the node (eq. 3's D).
    pub depth_ahead_m: f64,
    /// The nearest and farthest surface across the field of view, and D_eff.
    pub depth_min_m: f64,
    pub depth_max_m: f64,
    pub effective_depth_m: f64,
    /// The plain curve's peak (displacement, value) and its width above ε_M (m).
    pub plain_peak_m: f64,
    pub plain_peak_match: f64,
    pub plain_width_m: f64,
    /// The width above ε_M of the best of plain, zoom in and zoom out at each ρ of [`RHOS`].
    pub zoom_width_m: Vec<f64>,
}

/// The seed's own case (ρ = 1.2, D = 4 m, peaks "not further than 0.5 m").
#[derive(Debug, Clone, Serialize)]
pub struct PublishedCase {
    pub rho_in: f64,
    pub depth_m: f64,
    pub published_max_m: f64,
    /// Eq. 3 (both sides), and the extended model's zoom-in and zoom-out peaks.
    pub eq3_m: f64,
    pub extended_in_m: f64,
    pub extended_out_m: f64,
    /// The depth at which each extended peak would lie at the published 0.5 m.
    pub depth_for_published_in_m: f64,
    pub depth_for_published_out_m: f64,
}

/// The whole zoom study.
#[derive(Debug, Clone, Serialize)]
pub struct ZoomStudy {
    pub sweeps: Vec<SweepSummary>,
    pub peaks: Vec<ZoomPeak>,
    /// Peaks inside their sweeps (the others are censored), and the RMS of predicted minus
    /// measured position (m) of each model over them.
    pub peaks_used: usize,
    pub rms_eq3_m: f64,
    pub rms_extended_m: f64,
    pub rms_extended_mixed_m: f64,
    /// Mean of predicted minus measured distance from the node (m), zoom in and zoom out
    /// apart: eq. 3 puts the zoom-in peaks too near and the zoom-out peaks too far.
    pub bias_eq3_in_m: f64,
    pub bias_eq3_out_m: f64,
    pub bias_extended_in_m: f64,
    pub bias_extended_out_m: f64,
    /// 1 − RMS(extended)/RMS(eq. 3), in per cent (nothing is fitted: every sweep is held out).
    pub gain_pct: f64,
    /// Resolution lost in the zoom: the mean peak value of the zoomed curves over the plain
    /// curve's, per ρ of [`RHOS`] (the seed: "the amplitude of the external peaks decreases").
    pub amplitude_ratio: Vec<f64>,
    pub published: PublishedCase,
}

/// Squared-gradient texture of each pixel (central differences, borders 0).
fn texture(img: &Grey) -> Vec<f64> {
    let (w, h) = (img.w, img.h);
    let mut g = vec![0.0; w * h];
    for r in 1..h.saturating_sub(1) {
        for c in 1..w.saturating_sub(1) {
            let p = |rr: usize, cc: usize| f64::from(img.px[rr * w + cc]);
            let gx = p(r, c + 1) - p(r, c - 1);
            let gy = p(r + 1, c) - p(r - 1, c);
            g[r * w + c] = gx * gx + gy * gy;
        }
    }
    g
}

/// D_eff of a view from (x, y) facing `yaw` (map, rad CCW), with focal length `f_px` at the
/// image's width; `None` when no column sees a surface. Returns (D_eff, min, max depth).
pub fn effective_depth(
    walls: &[([f64; 2], [f64; 2])],
    img: &Grey,
    f_px: f64,
    x: f64,
    y: f64,
    yaw: f64,
) -> Option<(f64, f64, f64)> {
    let g = texture(img);
    let (w, h) = (img.w, img.h);
    let (mut num, mut den) = (0.0, 0.0);
    let (mut lo, mut hi) = (f64::INFINITY, 0.0_f64);
    for c in 0..w {
        let u = (c as f64 + 0.5 - w as f64 / 2.0) / f_px;
        // Image x grows to the right: clockwise from the optical axis.
        let th = u.atan();
        let range = super::depth_ahead(walls, x, y, yaw - th);
        if !range.is_finite() {
            continue;
        }
        let z = range * th.cos();
        lo = lo.min(z);
        hi = hi.max(z);
        let mut wc = 0.0;
        for r in 0..h {
            let v = (r as f64 + 0.5 - h as f64 / 2.0) / f_px;
            wc += g[r * w + c] * (u * u + v * v);
        }
        num += wc / z;
        den += wc / (z * z);
    }
    (den > 0.0).then(|| (num / den, lo, hi))
}

/// The mean of the finite values within `half` samples either side of each (NaN where none).
pub fn running_mean(m: &[f64], half: usize) -> Vec<f64> {
    (0..m.len())
        .map(|i| {
            let w = &m[i.saturating_sub(half)..(i + half + 1).min(m.len())];
            let (sum, k) = w
                .iter()
                .filter(|v| v.is_finite())
                .fold((0.0, 0usize), |a, v| (a.0 + v, a.1 + 1));
            if k == 0 {
                f64::NAN
            } else {
                sum / k as f64
            }
        })
        .collect()
}

/// The maximum of a curve sampled at sorted `x` (3-point running mean, parabolic refinement):
/// (x at the maximum, value, whether it is the first or last sample).
pub fn peak(x: &[f64], m: &[f64]) -> Option<(f64, f64, bool)> {
    let n = x.len().min(m.len());
    if n == 0 {
        return None;
    }
    let sm = running_mean(&m[..n], 1);
    let (i, v) = sm
        .iter()
        .enumerate()
        .filter(|(_, v)| v.is_finite())
        .max_by(|a, b| a.1.total_cmp(b.1))
        .map(|(i, v)| (i, *v))?;
    if i == 0 || i == n - 1 {
        return Some((x[i], v, true));
    }
    let (a, b, c) = (sm[i - 1], sm[i], sm[i + 1]);
    let den = a - 2.0 * b + c;
    let t = if den.abs() > 1e-12 {
        (0.5 * (a - c) / den).clamp(-1.0, 1.0)
    } else {
        0.0
    };
    let xi = if t >= 0.0 {
        x[i] + t * (x[i + 1] - x[i])
    } else {
        x[i] + t * (x[i] - x[i - 1])
    };
    Some((xi, v, false))
}

/// The length of `x` where the curve is above `threshold` (sum of sample spacings).
fn width_above(x: &[f64], m: &[f64], threshold: f64) -> f64 {
    let mut total = 0.0;
    for i in 0..x.len().min(m.len()) {
        if m[i] > threshold {
            let lo = if i > 0 { (x[i] - x[i - 1]) / 2.0 } else { 0.0 };
            let hi = if i + 1 < x.len() {
                (x[i + 1] - x[i]) / 2.0
            } else {
                0.0
            };
            total += lo + hi;
        }
    }
    total
}

/// The study over one trial's sweeps: rows for the table, and each sweep's summary and peaks.
#[allow(clippy::too_many_arguments)]
pub fn study_trial(
    k: usize,
    t: &TopoTrial,
    run_images: &[Vec<Option<Grey>>],
    panos: &[Option<Panorama>],
    s: &Settings,
    f_px: f64,
    rows: &mut Vec<ZoomRow>,
    sweeps: &mut Vec<SweepSummary>,
    peaks: &mut Vec<ZoomPeak>,
) {
    use rayon::prelude::*;
    for (ri, run) in t.runs.iter().enumerate() {
        let Some(ni) = sweep_node(run) else { continue };
        let Some(pano) = panos.get(ni).and_then(|p| p.as_ref()) else {
            continue;
        };
        let node = &t.nodes[ni];
        let yaw = run
            .heading_deg
            .map(f64::to_radians)
            .or_else(|| run.truth.first().map(|p| p.yaw_rad))
            .unwrap_or(0.0);
        let (ux, uy) = (yaw.cos(), yaw.sin());
        // Each image with its displacement (from the reference pose nearest its stamp).
        let mut pts: Vec<(f64, f64, &Grey)> = run
            .images
            .iter()
            .zip(&run_images[ri])
            .filter_map(|(im, g)| {
                let g = g.as_ref()?;
                let p = super::nearest(&run.truth, im.stamp_ns)?;
                let (dx, dy) = (p.x_m - node.x_m, p.y_m - node.y_m);
                Some((dx * ux + dy * uy, -dx * uy + dy * ux, g))
            })
            .collect();
        pts.sort_by(|a, b| a.0.total_cmp(&b.0));
        // Keep one image per displacement (the robot rests at the end).
        pts.dedup_by(|a, b| (a.0 - b.0).abs() < 1e-4);
        if pts.len() < 5 {
            continue;
        }
        let hh = pano.height();
        // (plain, [in; 3], [out; 3]) per image.
        let curves: Vec<(f64, [f64; 3], [f64; 3])> = pts
            .par_iter()
            .map(|(_, _, g)| {
                let row0 = (hh - g.h.min(hh)) / 2;
                let plain = pano.ima(g, row0, s.slots).best_match;
                let mut zin = [f64::NAN; 3];
                let mut zout = [f64::NAN; 3];
                for (j, rho) in RHOS.iter().enumerate() {
                    let a = ima::zoom(g, *rho);
                    zin[j] = pano.ima(&a, (hh - a.h.min(hh)) / 2, s.slots).best_match;
                    let b = ima::zoom(g, ima::rho_out(*rho));
                    zout[j] = pano.ima(&b, (hh - b.h.min(hh)) / 2, s.slots).best_match;
                }
                (plain, zin, zout)
            })
            .collect();
        let x: Vec<f64> = pts.iter().map(|p| p.0).collect();
        for ((xa, xc, _), (plain, zin, zout)) in pts.iter().zip(&curves) {
            for (j, rho) in RHOS.iter().enumerate() {
                rows.push(ZoomRow {
                    trial: k,
                    segment: run.segment,
                    node: ni,
                    along_view_m: *xa,
                    across_m: *xc,
                    rho_in: *rho,
                    rho_out: ima::rho_out(*rho),
                    match_plain: *plain,
                    match_zoom_in: zin[j],
                    match_zoom_out: zout[j],
                });
            }
        }
        // The scene at the node: the image nearest it gives the texture.
        let i0 = (0..pts.len())
            .min_by(|a, b| pts[*a].0.abs().total_cmp(&pts[*b].0.abs()))
            .unwrap_or(0);
        let depth_ahead = super::depth_ahead(&t.walls, node.x_m, node.y_m, yaw);
        let (d_eff, d_lo, d_hi) = effective_depth(
            &t.walls, pts[i0].2, f_px, node.x_m, node.y_m, yaw,
        )
        .unwrap_or((f64::NAN, f64::NAN, f64::NAN));
        let plain: Vec<f64> = curves.iter().map(|c| c.0).collect();
        let (pp, pv, _) = peak(&x, &plain).unwrap_or((f64::NAN, f64::NAN, false));
        let mut zoom_width = Vec::new();
        for (j, rho) in RHOS.iter().enumerate() {
            let zin: Vec<f64> = curves.iter().map(|c| c.1[j]).collect();
            let zout: Vec<f64> = curves.iter().map(|c| c.2[j]).collect();
            let best: Vec<f64> = curves.iter().map(|c| c.0.max(c.1[j]).max(c.2[j])).collect();
            zoom_width.push(width_above(&x, &best, s.epsilon_m));
            for (side, m, sign) in [("in", &zin, -1.0), ("out", &zout, 1.0)] {
                let Some((xm, v, edge)) = peak(&x, m) else {
                    continue;
                };
                peaks.push(ZoomPeak {
                    segment: run.segment,
                    node: node.id.clone(),
                    rho_in: *rho,
                    side: side.into(),
                    measured_m: xm,
                    peak_match: v,
                    at_sweep_end: edge,
                    eq3_m: sign * ima::virtual_shift_m(*rho, depth_ahead),
                    extended_m: sign * side_shift_m(*rho, side == "in", depth_ahead),
                    extended_mixed_m: sign * side_shift_m(*rho, side == "in", d_eff),
                });
            }
        }
        sweeps.push(SweepSummary {
            trial: k,
            segment: run.segment,
            node: node.id.clone(),
            heading_deg: yaw.to_degrees(),
            images: pts.len(),
            depth_ahead_m: depth_ahead,
            depth_min_m: d_lo,
            depth_max_m: d_hi,
            effective_depth_m: d_eff,
            plain_peak_m: pp,
            plain_peak_match: pv,
            plain_width_m: width_above(&x, &plain, s.epsilon_m),
            zoom_width_m: zoom_width,
        });
    }
}

/// Where the zoomed NEW image matches the node's view: `D (ρ − 1)` behind the node for the
/// zoom in, `D (ρ − 1)/(2ρ − 1)` in front for the zoom out by ρ_out (eq. 4); unsigned.
pub fn side_shift_m(rho_in: f64, zoom_in: bool, depth_m: f64) -> f64 {
    if zoom_in {
        depth_m * (rho_in - 1.0)
    } else {
        depth_m * (1.0 - ima::rho_out(rho_in))
    }
}

/// The node a sweep passes through (sweeps only).
pub fn sweep_node(run: &RunRec) -> Option<usize> {
    (run.path == fieldcal_ingest::trial::PathType::Sweep)
        .then_some(run.node)
        .flatten()
}

/// The seed's ρ = 1.2, D = 4 m case and its measured "not further than 0.5 m".
pub const PUBLISHED_RHO: f64 = 1.2;
pub const PUBLISHED_DEPTH_M: f64 = 4.0;
pub const PUBLISHED_MAX_M: f64 = 0.5;

/// The summary statistics over every sweep's peaks.
pub fn summarize(sweeps: Vec<SweepSummary>, peaks: Vec<ZoomPeak>) -> ZoomStudy {
    let used: Vec<&ZoomPeak> = peaks
        .iter()
        .filter(|p| !p.at_sweep_end && p.eq3_m.is_finite() && p.extended_m.is_finite())
        .collect();
    let rms = |f: &dyn Fn(&ZoomPeak) -> f64| {
        let v: Vec<f64> = used
            .iter()
            .map(|p| f(p))
            .filter(|v| v.is_finite())
            .collect();
        if v.is_empty() {
            f64::NAN
        } else {
            (v.iter().map(|x| x * x).sum::<f64>() / v.len() as f64).sqrt()
        }
    };
    let bias = |side: &str, f: &dyn Fn(&ZoomPeak) -> f64| {
        let v: Vec<f64> = used
            .iter()
            .filter(|p| p.side == side)
            .map(|p| f(p).abs() - p.measured_m.abs())
            .collect();
        if v.is_empty() {
            f64::NAN
        } else {
            v.iter().sum::<f64>() / v.len() as f64
        }
    };
    let rms_eq3 = rms(&|p| p.eq3_m - p.measured_m);
    let rms_ext = rms(&|p| p.extended_m - p.measured_m);
    let rms_mix = rms(&|p| p.extended_mixed_m - p.measured_m);
    let gain = if rms_eq3 > 0.0 {
        100.0 * (1.0 - rms_ext / rms_eq3)
    } else {
        f64::NAN
    };
    let amplitude_ratio = RHOS
        .iter()
        .map(|rho| {
            let v: Vec<f64> = sweeps
                .iter()
                .filter(|s| s.plain_peak_match > 0.0)
                .flat_map(|s| {
                    peaks
                        .iter()
                        .filter(move |p| {
                            p.segment == s.segment && p.node == s.node && p.rho_in == *rho
                        })
                        .map(move |p| p.peak_match / s.plain_peak_match)
                })
                .collect();
            if v.is_empty() {
                f64::NAN
            } else {
                v.iter().sum::<f64>() / v.len() as f64
            }
        })
        .collect();
    let (r, d) = (PUBLISHED_RHO, PUBLISHED_DEPTH_M);
    let published = PublishedCase {
        rho_in: r,
        depth_m: d,
        published_max_m: PUBLISHED_MAX_M,
        eq3_m: ima::virtual_shift_m(r, d),
        extended_in_m: side_shift_m(r, true, d),
        extended_out_m: side_shift_m(r, false, d),
        depth_for_published_in_m: PUBLISHED_MAX_M / side_shift_m(r, true, 1.0),
        depth_for_published_out_m: PUBLISHED_MAX_M / side_shift_m(r, false, 1.0),
    };
    ZoomStudy {
        peaks_used: used.len(),
        sweeps,
        rms_eq3_m: rms_eq3,
        rms_extended_m: rms_ext,
        rms_extended_mixed_m: rms_mix,
        bias_eq3_in_m: bias("in", &|p| p.eq3_m),
        bias_eq3_out_m: bias("out", &|p| p.eq3_m),
        bias_extended_in_m: bias("in", &|p| p.extended_m),
        bias_extended_out_m: bias("out", &|p| p.extended_m),
        peaks,
        gain_pct: gain,
        amplitude_ratio,
        published,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn peak_refines_between_samples_and_flags_the_ends() {
        let x: Vec<f64> = (0..21).map(|i| -1.0 + 0.1 * i as f64).collect();
        let m: Vec<f64> = x.iter().map(|v| 1.0 - (v - 0.23).powi(2)).collect();
        let (p, _, edge) = peak(&x, &m).unwrap();
        assert!(!edge);
        assert!((p - 0.23).abs() < 0.03, "{p}");
        let rising: Vec<f64> = x.clone();
        // The zoom on the new image: in 4 × 0.2 = 0.8 m, out 4 × 0.2/1.4 = 0.571 m (eq. 3: 0.667).
        assert!((side_shift_m(1.2, true, 4.0) - 0.8).abs() < 1e-12);
        assert!((side_shift_m(1.2, false, 4.0) - 0.8 / 1.4).abs() < 1e-12);
        assert!(peak(&x, &rising).unwrap().2);
        assert!(peak(&[], &[]).is_none());
    }

    #[test]
    fn one_depth_gives_that_depth_and_a_nearer_edge_pulls_it_in() {
        // A wall 4 m ahead across the whole view: D_eff = 4 m (the cosine makes Z constant).
        let wall = vec![([4.0, -10.0], [4.0, 10.0])];
        let img = Grey {
            w: 72,
            h: 58,
            px: (0..72 * 58).map(|i| ((i * 37) % 251) as f32).collect(),
        };
        let f = 36.0 / (22.5f64.to_radians()).tan();
        let (d, lo, hi) = effective_depth(&wall, &img, f, 0.0, 0.0, 0.0).unwrap();
        assert!((d - 4.0).abs() < 1e-9 && (lo - 4.0).abs() < 1e-9 && (hi - 4.0).abs() < 1e-9);
        // A cupboard 2 m ahead covering the right-hand edge: D_eff between 2 and 4 m.
        let mut walls = wall.clone();
        walls.push(([2.0, -0.5], [2.0, -10.0]));
        let (d2, lo2, _) = effective_depth(&walls, &img, f, 0.0, 0.0, 0.0).unwrap();
        assert!(d2 > 2.0 && d2 < 3.6, "{d2}");
        assert!((lo2 - 2.0).abs() < 1e-9);
        // Nothing in view: no depth.
        assert!(effective_depth(&[], &img, f, 0.0, 0.0, 0.0).is_none());
    }
}
