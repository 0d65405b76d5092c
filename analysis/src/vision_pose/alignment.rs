//! DTU table 2.1 (`datasets/measured/dtu_camera_alignment.csv`): two laser pointers on the
//! robot's sides, pointing along its heading, seen on a wall at two distances. The seed
//! compared the left/right ratios of the spots' distances to the optical axis and concluded
//! the camera "must be almost perfectly aligned".
//!
//! What the test sees. With f the focal length (px), D the camera–wall distance, the spots'
//! midpoint lands at `s(D) = f·tan ψ + f·x/D` px from the optical axis (positive: right), for a
//! camera yawed by ψ relative to the pointers and sitting x to the LEFT of their midline; the
//! spots are `f·b/D` px apart (b: pointer separation). So
//! - a yaw gives a constant shift, a lateral offset one that falls as 1/D;
//! - the left ratio is `1/2 − s·D/(f·b)`: constant in D for a pure lateral offset
//!   (`1/2 − x/b`), changing with D for a yaw (`1/2 − D·tan ψ/b`). The seed's "ratios almost
//!   the same" is the yaw test; a ratio far from 50 % is a lateral offset, which the test
//!   does not ask about.
//!
//! Two rows fit the two unknowns exactly; intervals come from the pixel precision of reading
//! a laser spot's centre (`pixel_sd`, 1 px by default, per distance read). The engine's
//! cross-validation needs more rows than parameters, so this table is solved, not searched.

use serde::Serialize;

use crate::measured::Table;
use crate::{AnalysisError, Result};

/// The DTU camera's focal length (px, `setups.toml` `[dtu_field_robot]` camera_matrix).
pub const FOCAL_PX: f64 = 1000.0;
/// Reading precision of a spot's distance to the optical axis (px, one sd).
pub const PIXEL_SD: f64 = 1.0;

/// One image of table 2.1.
#[derive(Debug, Clone, Serialize)]
pub struct AlignmentRow {
    pub image: u32,
    pub distance_m: f64,
    pub left_px: f64,
    pub right_px: f64,
    pub between_px: f64,
    /// (right − left)/2: where the spots' midpoint is, from the optical axis (px, + right).
    pub midpoint_px: f64,
    /// The seed's left ratio (%), recomputed.
    pub ratio_left_pct: f64,
    /// The pointers' separation implied by the spots' distance in pixels (m).
    pub separation_m: f64,
}

/// A value with its 95 % interval.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Ci {
    pub value: f64,
    pub ci95: [f64; 2],
}

impl Ci {
    fn new(v: f64, sd: f64) -> Ci {
        Ci {
            value: v,
            ci95: [v - 1.96 * sd, v + 1.96 * sd],
        }
    }
    pub fn excludes_zero(&self) -> bool {
        self.ci95[0] > 0.0 || self.ci95[1] < 0.0
    }
}

/// One hypothesis about the camera's mount, fitted to the rows.
#[derive(Debug, Clone, Serialize)]
pub struct Hypothesis {
    pub name: &'static str,
    pub yaw_deg: Option<Ci>,
    pub lateral_left_mm: Option<Ci>,
    /// χ² of the midpoints against it (with `pixel_sd`) and its degrees of freedom.
    pub chi2: f64,
    pub dof: usize,
}

#[derive(Debug, Clone, Serialize)]
pub struct AlignmentAnalysis {
    pub focal_px: f64,
    pub pixel_sd: f64,
    pub rows: Vec<AlignmentRow>,
    pub hypotheses: Vec<Hypothesis>,
    /// The seed's ratio change between the two distances and its sd under pixel noise.
    pub ratio_change_pct: Ci,
    /// The pointers' separation change between the distances (mm; toe-in or -out).
    pub separation_change_mm: Ci,
    /// The largest camera yaw the table allows (95 %) and the lateral offset 1 m of drive…
    pub verdict: String,
}

/// Read table 2.1.
pub fn read_rows(t: &Table) -> Result<Vec<AlignmentRow>> {
    let image = t.f64s_required("image")?;
    let d = t.f64s_required("dist_to_wall_cm")?;
    let l = t.f64s_required("left_dist_to_axis_px")?;
    let r = t.f64s_required("right_dist_to_axis_px")?;
    let b = t.f64s_required("dist_between_laser_points_px")?;
    let mut out = Vec::new();
    for i in 0..d.len() {
        let bad = |c: &str, why: &str| AnalysisError::Data {
            origin: t.origin.clone(),
            reason: format!("column `{c}`, data row {}: {why}", i + 1),
        };
        if d[i] <= 0.0 {
            return Err(bad("dist_to_wall_cm", "must be > 0"));
        }
        if b[i] <= 0.0 {
            return Err(bad("dist_between_laser_points_px", "must be > 0"));
        }
        let between = if (l[i] + r[i] - b[i]).abs() <= 1.0 {
            l[i] + r[i]
        } else {
            return Err(bad(
                "dist_between_laser_points_px",
                &format!(
                    "{} px is not left + right ({} px): the spots must lie either side of the axis",
                    b[i],
                    l[i] + r[i]
                ),
            ));
        };
        let distance_m = d[i] / 100.0;
        out.push(AlignmentRow {
            image: image[i] as u32,
            distance_m,
            left_px: l[i],
            right_px: r[i],
            between_px: between,
            midpoint_px: (r[i] - l[i]) / 2.0,
            ratio_left_pct: l[i] / between * 100.0,
            separation_m: between * distance_m / FOCAL_PX,
        });
    }
    if out.len() < 2 {
        return Err(AnalysisError::Data {
            origin: t.origin.clone(),
            reason: "the alignment test needs images at two distances at least".into(),
        });
    }
    Ok(out)
}

/// Weighted least squares of the midpoints on the columns `cols(row)` (equal weights): the
/// parameters, their covariance (σ² (AᵀA)⁻¹) and χ².
fn fit(
    rows: &[AlignmentRow],
    sd: f64,
    cols: &dyn Fn(&AlignmentRow) -> Vec<f64>,
) -> Option<(Vec<f64>, Vec<Vec<f64>>, f64)> {
    let k = cols(&rows[0]).len();
    let mut ata = nalgebra::DMatrix::<f64>::zeros(k, k);
    let mut aty = nalgebra::DVector::<f64>::zeros(k);
    for r in rows {
        let a = nalgebra::DVector::from_vec(cols(r));
        ata += &a * a.transpose();
        aty += &a * r.midpoint_px;
    }
    let inv = ata.try_inverse()?;
    let p = &inv * aty;
    let chi2 = rows
        .iter()
        .map(|r| {
            let a = nalgebra::DVector::from_vec(cols(r));
            ((r.midpoint_px - a.dot(&p)) / sd).powi(2)
        })
        .sum();
    let cov = (0..k)
        .map(|i| (0..k).map(|j| inv[(i, j)] * sd * sd).collect())
        .collect();
    Some((p.iter().copied().collect(), cov, chi2))
}

/// Analyse table 2.1 with focal length `f` and spot precision `pixel_sd` (px).
pub fn analyze(t: &Table, f: f64, pixel_sd: f64) -> Result<AlignmentAnalysis> {
    let rows = read_rows(t)?;
    // The midpoint is (right − left)/2: its sd is pixel_sd/√2.
    let sd = pixel_sd / 2f64.sqrt();
    let n = rows.len();
    let yaw_of = |px: f64| (px / f).atan().to_degrees();
    let mut hypotheses = vec![Hypothesis {
        name: "aligned (no yaw, no lateral offset)",
        yaw_deg: None,
        lateral_left_mm: None,
        chi2: rows.iter().map(|r| (r.midpoint_px / sd).powi(2)).sum(),
        dof: n,
    }];
    if let Some((p, c, chi2)) = fit(&rows, sd, &|_| vec![1.0]) {
        hypotheses.push(Hypothesis {
            name: "yaw only",
            yaw_deg: Some(Ci::new(yaw_of(p[0]), yaw_of(c[0][0].sqrt()))),
            lateral_left_mm: None,
            chi2,
            dof: n - 1,
        });
    }
    if let Some((p, c, chi2)) = fit(&rows, sd, &|r| vec![1.0 / r.distance_m]) {
        hypotheses.push(Hypothesis {
            name: "lateral offset only",
            yaw_deg: None,
            lateral_left_mm: Some(Ci::new(p[0] / f * 1e3, c[0][0].sqrt() / f * 1e3)),
            chi2,
            dof: n - 1,
        });
    }
    if let Some((p, c, chi2)) = fit(&rows, sd, &|r| vec![1.0, 1.0 / r.distance_m]) {
        hypotheses.push(Hypothesis {
            name: "yaw and lateral offset",
            yaw_deg: Some(Ci::new(yaw_of(p[0]), yaw_of(c[0][0].sqrt()))),
            lateral_left_mm: Some(Ci::new(p[1] / f * 1e3, c[1][1].sqrt() / f * 1e3)),
            chi2,
            dof: n - 2,
        });
    }
    // The seed's own test: the ratio's change between the nearest and farthest image, with
    // its sd from the pixel precision (left and between read independently).
    let (near, far) = (
        rows.iter()
            .min_by(|a, b| a.distance_m.total_cmp(&b.distance_m))
            .unwrap(),
        rows.iter()
            .max_by(|a, b| a.distance_m.total_cmp(&b.distance_m))
            .unwrap(),
    );
    let ratio_sd = |r: &AlignmentRow| {
        // ratio = L / (L + R): ∂/∂L = R/(L+R)², ∂/∂R = −L/(L+R)².
        let s2 = (r.left_px + r.right_px).powi(2);
        100.0 * pixel_sd * (r.right_px.powi(2) + r.left_px.powi(2)).sqrt() / s2
    };
    let ratio_change_pct = Ci::new(
        far.ratio_left_pct - near.ratio_left_pct,
        (ratio_sd(near).powi(2) + ratio_sd(far).powi(2)).sqrt(),
    );
    let sep_sd = |r: &AlignmentRow| 2f64.sqrt() * pixel_sd * r.distance_m / f * 1e3;
    let separation_change_mm = Ci::new(
        (far.separation_m - near.separation_m) * 1e3,
        (sep_sd(near).powi(2) + sep_sd(far).powi(2)).sqrt(),
    );
    let both = hypotheses
        .iter()
        .find(|h| h.name == "yaw and lateral offset");
    let verdict = match both {
        Some(h) => {
            let (y, x) = (h.yaw_deg.unwrap(), h.lateral_left_mm.unwrap());
            let yaw_bound = y.ci95[0].abs().max(y.ci95[1].abs());
            format!(
                "The seed's ratio test is a yaw test: the left ratio changed by {:+.2} % [{:+.2}, {:+.2}] between {:.2} and {:.2} m, and a yaw would change it while a lateral offset would not. Solved for both, the camera is yawed {:+.3}° [{:+.3}, {:+.3}] relative to the pointers (|yaw| < {:.2}° at 95 %, {:.1} cm of lateral offset after a 9 m drive) and sits {:+.1} mm [{:+.1}, {:+.1}] to the left of their midline. So \"almost perfectly aligned\" holds for the yaw only; the ratio of {:.1} % instead of 50 % is a lateral offset of {:.0} mm that the test does not ask about (the mount's r_c puts the camera 35 mm from the robot centre: the two agree in size; their sides agree only if the pointers straddle the robot centre and the image is mirrored, which the table cannot tell). A pure yaw is rejected (χ² {:.1} on {} dof) and a pure lateral offset is not ({:.2} on {}). The pointers' separation changed by {:+.1} mm [{:+.1}, {:+.1}] (toe-in or out) between the distances.",
                ratio_change_pct.value,
                ratio_change_pct.ci95[0],
                ratio_change_pct.ci95[1],
                near.distance_m,
                far.distance_m,
                y.value,
                y.ci95[0],
                y.ci95[1],
                yaw_bound,
                9.0 * yaw_bound.to_radians() * 100.0,
                x.value,
                x.ci95[0],
                x.ci95[1],
                near.ratio_left_pct,
                (0.5 - near.ratio_left_pct / 100.0) * near.separation_m * 1e3,
                hypotheses.iter().find(|h| h.name == "yaw only").map_or(f64::NAN, |h| h.chi2),
                n - 1,
                hypotheses.iter().find(|h| h.name == "lateral offset only").map_or(f64::NAN, |h| h.chi2),
                n - 1,
                separation_change_mm.value,
                separation_change_mm.ci95[0],
                separation_change_mm.ci95[1],
            )
        }
        None => {
            "the two distances are the same: yaw and lateral offset cannot be told apart".into()
        }
    };
    Ok(AlignmentAnalysis {
        focal_px: f,
        pixel_sd,
        rows,
        hypotheses,
        ratio_change_pct,
        separation_change_mm,
        verdict,
    })
}

/// Table 2.1 as the seed would have measured it for a camera yawed `yaw_deg` and sitting
/// `left_m` left of the pointers' midline, pointers `b_m` apart, spots read with Gaussian
/// noise `noise_px` (for tests).
pub fn simulate_table(
    yaw_deg: f64,
    left_m: f64,
    b_m: f64,
    noise_px: f64,
    rng: &mut impl rand::Rng,
) -> String {
    use rand_distr::{Distribution, Normal};
    let nz = Normal::new(0.0, noise_px.max(1e-12)).expect("finite sd");
    let mut s = String::from("image,dist_to_wall_cm,left_dist_to_axis_px,right_dist_to_axis_px,dist_between_laser_points_px,ratio_left_pct,ratio_right_pct\n");
    for (i, d) in [1.25f64, 1.75].iter().enumerate() {
        let mid = FOCAL_PX * yaw_deg.to_radians().tan() + FOCAL_PX * left_m / d;
        let half = FOCAL_PX * b_m / d / 2.0;
        let (l, r) = (half - mid + nz.sample(rng), half + mid + nz.sample(rng));
        s.push_str(&format!(
            "{},{:.0},{l:.2},{r:.2},{:.2},{:.2},{:.2}\n",
            i + 1,
            d * 100.0,
            l + r,
            l / (l + r) * 100.0,
            r / (l + r) * 100.0
        ));
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn table(text: &str) -> Table {
        Table::from_csv_bytes("t.csv", text.as_bytes()).unwrap()
    }

    #[test]
    fn a_hidden_yaw_and_lateral_offset_are_recovered_within_their_intervals() {
        let mut rng = ChaCha8Rng::seed_from_u64(0xA11);
        let mut covered = (0, 0);
        for _ in 0..40 {
            let yaw = rng.gen_range(-1.0..1.0);
            let left = rng.gen_range(-0.05..0.05);
            let a = analyze(
                &table(&simulate_table(yaw, left, 0.18, 1.0, &mut rng)),
                FOCAL_PX,
                1.0,
            )
            .unwrap();
            let h = a
                .hypotheses
                .iter()
                .find(|h| h.name == "yaw and lateral offset")
                .unwrap();
            let (y, x) = (h.yaw_deg.unwrap(), h.lateral_left_mm.unwrap());
            covered.0 += usize::from(y.ci95[0] <= yaw && yaw <= y.ci95[1]);
            covered.1 += usize::from(x.ci95[0] <= left * 1e3 && left * 1e3 <= x.ci95[1]);
        }
        // 95 % intervals: at least 34 of 40 each.
        assert!(covered.0 >= 34 && covered.1 >= 34, "{covered:?} of 40");
    }

    #[test]
    fn an_aligned_camera_is_not_called_misaligned() {
        // The null case: no yaw, no offset, 1 px spot noise. The aligned hypothesis passes
        // its χ² test (2 dof, 95 %) and both intervals hold 0, each in ≥ 34 of 40 seeds.
        let mut rng = ChaCha8Rng::seed_from_u64(0xA1);
        let (mut passed, mut zero) = (0, (0, 0));
        for _ in 0..40 {
            let a = analyze(
                &table(&simulate_table(0.0, 0.0, 0.18, 1.0, &mut rng)),
                FOCAL_PX,
                1.0,
            )
            .unwrap();
            passed += usize::from(a.hypotheses[0].chi2 < 5.99);
            let h = a
                .hypotheses
                .iter()
                .find(|h| h.name == "yaw and lateral offset")
                .unwrap();
            zero.0 += usize::from(!h.yaw_deg.unwrap().excludes_zero());
            zero.1 += usize::from(!h.lateral_left_mm.unwrap().excludes_zero());
        }
        assert!(
            passed >= 34 && zero.0 >= 34 && zero.1 >= 34,
            "{passed} {zero:?} of 40"
        );
    }

    #[test]
    fn the_ratio_test_sees_a_yaw_and_not_a_lateral_offset() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let lateral = analyze(
            &table(&simulate_table(0.0, 0.03, 0.18, 0.0, &mut rng)),
            FOCAL_PX,
            1.0,
        )
        .unwrap();
        assert!(
            lateral.ratio_change_pct.value.abs() < 0.05,
            "{:?}",
            lateral.ratio_change_pct
        ); // 0.01 px rounding
        assert!(!lateral.ratio_change_pct.excludes_zero());
        let yaw = analyze(
            &table(&simulate_table(1.0, 0.0, 0.18, 0.0, &mut rng)),
            FOCAL_PX,
            1.0,
        )
        .unwrap();
        assert!(
            yaw.ratio_change_pct.excludes_zero(),
            "{:?}",
            yaw.ratio_change_pct
        );
    }

    #[test]
    fn the_published_table_is_a_lateral_offset_with_a_small_yaw() {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../datasets/measured/dtu_camera_alignment.csv");
        let a = analyze(&Table::read(&path).unwrap(), FOCAL_PX, PIXEL_SD).unwrap();
        let h = a
            .hypotheses
            .iter()
            .find(|h| h.name == "yaw and lateral offset")
            .unwrap();
        let (y, x) = (h.yaw_deg.unwrap(), h.lateral_left_mm.unwrap());
        assert!(!y.excludes_zero() && y.ci95[1] - y.ci95[0] < 1.0, "{y:?}");
        assert!(x.excludes_zero() && x.value > 10.0, "{x:?}");
        let only_yaw = a.hypotheses.iter().find(|h| h.name == "yaw only").unwrap();
        assert!(only_yaw.chi2 > 3.84, "{only_yaw:?}");
    }

    #[test]
    fn spots_that_do_not_add_up_are_refused_with_the_column_and_row() {
        let t = table("image,dist_to_wall_cm,left_dist_to_axis_px,right_dist_to_axis_px,dist_between_laser_points_px\n1,125,50,90,149\n2,175,35,69,104\n");
        let e = analyze(&t, FOCAL_PX, 1.0).unwrap_err().to_string();
        assert!(
            e.contains("dist_between_laser_points_px") && e.contains("row 1"),
            "{e}"
        );
    }
}
