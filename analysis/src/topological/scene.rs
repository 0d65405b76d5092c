//! A changed scene named from where the IMA fails: the views that look at a door.
//!
//! The seed's corridor trips failed most at node 10, inside the entry room, "because the
//! panoramic image of this room was taken with two doors closed, while during the experiment
//! the same doors were open". fieldcal tests that cause: for each door of `environment.json`,
//! the update steps whose camera looks at it (its middle inside the field of view, within
//! 4 m, no wall between) are set against the steps at the same nodes that do not, by how well
//! the image matches its own node's panorama (the best of plain, zoom in and zoom out). A door
//! whose views match worse by at least 0.12 with a 95 % interval below −0.05 is named
//! (a closed door is a plain surface: its views match about 0.05 worse even unchanged):
//! `door_state_change` with that door's index. The failures (wrong node) of both groups are
//! counted beside it.

use serde::Serialize;

use super::ima::Grey;
use super::{Config, Outcome, StepRow, SweepRow};

/// Views of a door against the other views at the same nodes.
#[derive(Debug, Clone, Serialize)]
pub struct DoorViews {
    pub door: String,
    /// Index in environment.json's door list (the `door_state_change` parameter).
    pub index: usize,
    /// The nodes the door was seen from.
    pub nodes: Vec<String>,
    pub views: usize,
    pub other_views: usize,
    /// Mean own-node match, door in view and not, and their difference (95 %, Welch).
    pub match_door: f64,
    pub match_other: f64,
    pub difference: f64,
    pub ci95: [f64; 2],
    /// Wrong-node updates (zoom and Markov) among the door views and the others.
    pub failures_door: usize,
    pub failures_other: usize,
    pub found: bool,
}

/// The match drop that names a door (and the interval's bound).
pub const DOOR_DROP_MIN: f64 = 0.12;
const DOOR_CI_MAX: f64 = -0.05;
const DOOR_RANGE_M: f64 = 4.0;
/// Views of a door, and other views at the same nodes, a comparison needs.
pub const MIN_VIEWS: usize = 5;

fn crosses(p: [f64; 2], q: [f64; 2], a: [f64; 2], b: [f64; 2]) -> bool {
    let d = |u: [f64; 2], v: [f64; 2], w: [f64; 2]| {
        (v[0] - u[0]) * (w[1] - u[1]) - (v[1] - u[1]) * (w[0] - u[0])
    };
    let (d1, d2) = (d(a, b, p), d(a, b, q));
    let (d3, d4) = (d(p, q, a), d(p, q, b));
    d1 * d2 < 0.0 && d3 * d4 < 0.0
}

/// Whether a camera at (x, y) facing `yaw` (rad) sees the middle of door (a, b).
pub fn sees(
    walls: &[([f64; 2], [f64; 2])],
    door: ([f64; 2], [f64; 2]),
    x: f64,
    y: f64,
    yaw: f64,
    half_fov_rad: f64,
) -> bool {
    let m = [(door.0[0] + door.1[0]) / 2.0, (door.0[1] + door.1[1]) / 2.0];
    let (dx, dy) = (m[0] - x, m[1] - y);
    let r = dx.hypot(dy);
    if !(r > 0.05 && r <= DOOR_RANGE_M) {
        return false;
    }
    if super::wrap(dy.atan2(dx) - yaw).abs() > half_fov_rad {
        return false;
    }
    // Stop 5 cm short of the door so that its own wall does not block it.
    let q = [x + dx * (r - 0.05) / r, y + dy * (r - 0.05) / r];
    !walls.iter().any(|(a, b)| crosses([x, y], q, *a, *b))
}

/// Every door's views against the others at the same nodes (trial `k`).
pub fn door_views(
    k: usize,
    steps: &[StepRow],
    sweeps: &[SweepRow],
    walls: &[([f64; 2], [f64; 2])],
    doors: &[(String, [f64; 2], [f64; 2])],
    node_ids: &[String],
    half_fov_rad: f64,
) -> Vec<DoorViews> {
    let best = Config {
        zoom: true,
        markov: true,
    };
    // (own-node match, true node, pose, wrong?) per step of this trial.
    let rows: Vec<(f64, usize, [f64; 3], bool)> = sweeps
        .iter()
        .filter(|w| w.trial == k)
        .filter_map(|w| {
            let s = steps.iter().find(|s| {
                s.trial == k && s.segment == w.segment && s.step == w.step && s.config == best
            })?;
            let m = [w.match_plain, w.match_zoom_in, w.match_zoom_out]
                .into_iter()
                .filter(|v| v.is_finite())
                .fold(f64::NAN, f64::max);
            m.is_finite().then_some((
                m,
                w.node,
                [s.true_x_m, s.true_y_m, s.true_heading_deg.to_radians()],
                s.updated && s.outcome != Outcome::Correct,
            ))
        })
        .collect();
    let mut out = Vec::new();
    for (index, (id, a, b)) in doors.iter().enumerate() {
        let seen: Vec<bool> = rows
            .iter()
            .map(|r| sees(walls, (*a, *b), r.2[0], r.2[1], r.2[2], half_fov_rad))
            .collect();
        let mut nodes: Vec<usize> = rows
            .iter()
            .zip(&seen)
            .filter(|(_, s)| **s)
            .map(|(r, _)| r.1)
            .collect();
        nodes.sort_unstable();
        nodes.dedup();
        let door_m: Vec<f64> = rows
            .iter()
            .zip(&seen)
            .filter(|(_, s)| **s)
            .map(|(r, _)| r.0)
            .collect();
        let other: Vec<&(f64, usize, [f64; 3], bool)> = rows
            .iter()
            .zip(&seen)
            .filter(|(r, s)| !**s && nodes.contains(&r.1))
            .map(|(r, _)| r)
            .collect();
        let other_m: Vec<f64> = other.iter().map(|r| r.0).collect();
        if door_m.len() < MIN_VIEWS || other_m.len() < MIN_VIEWS {
            continue;
        }
        let a = crate::stats::summary(&door_m);
        let b = crate::stats::summary(&other_m);
        let (m1, s1, m2, s2) = (a.mean, a.sd, b.mean, b.sd);
        let (n1, n2) = (door_m.len() as f64, other_m.len() as f64);
        let (v1, v2) = (s1 * s1 / n1, s2 * s2 / n2);
        let se = (v1 + v2).sqrt();
        let dof = (v1 + v2).powi(2) / (v1 * v1 / (n1 - 1.0) + v2 * v2 / (n2 - 1.0)).max(1e-300);
        let h = crate::stats::t95(dof.max(1.0)) * se;
        let diff = m1 - m2;
        let ci = [diff - h, diff + h];
        out.push(DoorViews {
            door: id.clone(),
            index,
            nodes: nodes
                .iter()
                .map(|n| node_ids.get(*n).cloned().unwrap_or_default())
                .collect(),
            views: door_m.len(),
            other_views: other_m.len(),
            match_door: m1,
            match_other: m2,
            difference: diff,
            ci95: ci,
            failures_door: rows.iter().zip(&seen).filter(|(r, s)| **s && r.3).count(),
            failures_other: other.iter().filter(|r| r.3).count(),
            found: diff <= -DOOR_DROP_MIN && ci[1] < DOOR_CI_MAX,
        });
    }
    out
}

/// How many rows the image's scene sits below the panorama's at column `col` (the image's
/// left edge; wrapped), by normalized correlation of the central rows over shifts up to
/// ±`max` rows with a parabolic refinement. `None` when the image is not `max` rows taller
/// than twice `max` or a side has no contrast.
pub fn vertical_shift_px(img: &Grey, pano: &Grey, col: usize, max: usize) -> Option<f64> {
    let (w, h) = (img.w, img.h);
    if pano.w == 0 || pano.h != h || h < 3 * max + 3 || w > pano.w {
        return None;
    }
    let band = max..h - max;
    let ncc = |dy: isize| -> Option<f64> {
        let (mut sa, mut sb, mut saa, mut sbb, mut sab, mut n) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
        for r in band.clone() {
            // Image row r shows what the panorama shows at row r − dy.
            let pr = (r as isize - dy) as usize;
            for c in 0..w {
                let a = f64::from(img.px[r * w + c]);
                let b = f64::from(pano.px[pr * pano.w + (col + c) % pano.w]);
                sa += a;
                sb += b;
                saa += a * a;
                sbb += b * b;
                sab += a * b;
                n += 1.0;
            }
        }
        let va = saa - sa * sa / n;
        let vb = sbb - sb * sb / n;
        (va > 1e-9 && vb > 1e-9).then(|| (sab - sa * sb / n) / (va * vb).sqrt())
    };
    let m = max as isize;
    let scores: Vec<f64> = (-m..=m).map(|d| ncc(d).unwrap_or(f64::NAN)).collect();
    let (i, _) = scores
        .iter()
        .enumerate()
        .filter(|(_, v)| v.is_finite())
        .max_by(|a, b| a.1.total_cmp(b.1))?;
    let mut d = i as f64 - max as f64;
    if i > 0 && i + 1 < scores.len() {
        let (a, b, c) = (scores[i - 1], scores[i], scores[i + 1]);
        let den = a - 2.0 * b + c;
        if den.abs() > 1e-12 && a.is_finite() && c.is_finite() {
            d += (0.5 * (a - c) / den).clamp(-0.5, 0.5);
        }
    }
    Some(d)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_door_is_seen_in_the_field_of_view_and_not_through_a_wall() {
        let door = ([6.0, 2.6], [6.0, 3.4]);
        let walls = vec![([5.0, 0.0], [5.0, 2.9])];
        let h = 22.5f64.to_radians();
        assert!(sees(&[], door, 4.0, 3.0, 0.0, h));
        assert!(!sees(&[], door, 4.0, 3.0, std::f64::consts::PI, h));
        assert!(!sees(&[], door, 1.0, 3.0, 0.0, h), "beyond 4 m");
        // A wall between the camera and the door's middle hides it.
        assert!(!sees(&walls, door, 4.0, 2.0, 0.79, 0.5));
        assert!(sees(&walls, door, 4.0, 3.0, 0.0, h));
    }

    #[test]
    fn a_scene_moved_down_two_rows_is_measured_at_two() {
        let (w, h) = (40, 40);
        let tex =
            |r: i64, c: usize| ((r * 7 + (c as i64) * 13) % 17) as f32 * 10.0 + (r % 5) as f32;
        let pano = Grey {
            w: 100,
            h,
            px: (0..100 * h)
                .map(|i| tex((i / 100) as i64, i % 100))
                .collect(),
        };
        // The image at column 30, its content two rows lower than the panorama's.
        let img = Grey {
            w,
            h,
            px: (0..w * h)
                .map(|i| tex((i / w) as i64 - 2, (i % w + 30) % 100))
                .collect(),
        };
        let d = vertical_shift_px(&img, &pano, 30, 6).unwrap();
        assert!((d - 2.0).abs() < 0.3, "{d}");
        assert!(vertical_shift_px(&img, &pano, 30, 20).is_none());
    }
}
