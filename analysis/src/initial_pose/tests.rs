//! Hidden-bias tests: estimator heading biases drawn from a seeded RNG, found with their
//! magnitude; a null test over 100 seeds claims at the stated rate; the analysis of the
//! published tables reproduces the report's signs.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::sim::{simulate, PoseSimConfig};
use super::*;

fn run(cfg: &PoseSimConfig, seed: u64) -> InitialPoseAnalysis {
    analyze(
        simulate(cfg, seed),
        vec!["sim".into()],
        cfg.geometry,
        &Criteria::default(),
    )
    .unwrap()
}

#[test]
fn implied_error_inverts_the_drive() {
    let geo = Geometry::default();
    let est = PoseEstimate {
        x_m: 0.93,
        y_m: 0.87,
        theta_deg: -133.0,
    };
    for e in [-2.0, -0.3, 0.0, 1.1, 3.0] {
        let oy = offset_y_for(&geo, &est, e);
        // x offset of that drive (planned from est, driven from the start)
        let (dx, dy) = (geo.goal_m[0] - est.x_m, geo.goal_m[1] - est.y_m);
        let h = dy.atan2(dx) - f64::to_radians(e);
        let ox = geo.start_m[0] + dx.hypot(dy) * h.cos() - geo.goal_m[0];
        assert!((implied_heading_error_deg(&geo, &est, ox, oy) - e).abs() < 1e-9);
    }
    assert!(
        (geo.offset_per_deg_m() - 0.157).abs() < 0.001,
        "the report's 15 cm per degree"
    );
}

#[test]
fn hidden_biases_are_found_with_their_magnitude() {
    let mut rng = ChaCha8Rng::seed_from_u64(4242);
    // 95 % intervals miss 1 time in 20: over 12 bias intervals and 6 checks allow one miss each.
    let (mut misses, mut inconsistent) = (Vec::new(), 0);
    for seed in 0..6u64 {
        let sign = |r: &mut ChaCha8Rng| if r.gen_bool(0.5) { 1.0 } else { -1.0 };
        let cfg = PoseSimConfig {
            drives_per_table: 10,
            laser_bias_deg: sign(&mut rng) * rng.gen_range(1.0..2.5),
            vision_bias_deg: sign(&mut rng) * rng.gen_range(1.0..2.5),
            laser_sd_deg: rng.gen_range(0.2..0.6),
            vision_sd_deg: rng.gen_range(0.2..0.6),
            ..Default::default()
        };
        let a = run(&cfg, seed);
        let diff = cfg.laser_bias_deg - cfg.vision_bias_deg;
        if diff.abs() > 1.5 {
            let f = a
                .header
                .findings
                .iter()
                .find(|f| f.effect == "heading_bias_difference")
                .unwrap_or_else(|| {
                    panic!(
                        "seed {seed}: difference {diff:.2}° not found: {:?}",
                        a.header.search
                    )
                });
            let [lo, hi] = f.ci95["laser_minus_vision_deg"];
            assert!(
                lo <= diff && diff <= hi,
                "seed {seed}: difference {diff:.3} outside [{lo:.3}, {hi:.3}]"
            );
        }
        for (name, truth) in [
            ("laser", cfg.laser_bias_deg),
            ("vision", cfg.vision_bias_deg),
        ] {
            let b = &a.estimator_biases_deg[name];
            if !(b.ci95[0] <= truth && truth <= b.ci95[1]) {
                misses.push(format!(
                    "seed {seed}: {name} bias {truth:.3} outside {:?}",
                    b.ci95
                ));
            }
            assert!(
                (b.value - truth).abs() < 0.5,
                "seed {seed}: {name} {:.3} vs {truth:.3}",
                b.value
            );
        }
        inconsistent += usize::from(!a.difference_check.as_ref().unwrap().consistent);
        assert!(a.gain_pct > 20.0, "seed {seed}: gain {:.1} %", a.gain_pct);
    }
    assert!(misses.len() <= 1, "{misses:?}");
    assert!(
        inconsistent <= 1,
        "{inconsistent} of 6 laser − vision checks inconsistent"
    );
}

#[test]
fn a_shared_bias_is_named_common_not_difference() {
    let mut rng = ChaCha8Rng::seed_from_u64(77);
    let mut extra_claims = 0;
    for seed in 0..4u64 {
        let b = if rng.gen_bool(0.5) { 1.0 } else { -1.0 } * rng.gen_range(1.5..3.0);
        let cfg = PoseSimConfig {
            drives_per_table: 10,
            laser_bias_deg: b,
            vision_bias_deg: b,
            laser_sd_deg: 0.4,
            vision_sd_deg: 0.4,
            ..Default::default()
        };
        let a = run(&cfg, 100 + seed);
        let names: Vec<&str> = a
            .header
            .findings
            .iter()
            .map(|f| f.effect.as_str())
            .collect();
        assert_eq!(
            names.first(),
            Some(&"common_heading_bias"),
            "seed {seed}, bias {b:.2}: {:?}",
            a.header.search
        );
        // The rule claims a further effect that is not there at its stated rate (4 % per
        // step; 2 of 200 seeds of this design): one in four seeds at most.
        extra_claims += names.len() - 1;
        assert!((a.header.findings[0].parameters["bias_deg"] - b).abs() < 0.3);
    }
    assert!(
        extra_claims <= 1,
        "{extra_claims} of 4 seeds claimed a difference"
    );
}

#[test]
fn null_finds_no_bias_over_100_seeds() {
    // The stated rate is 5 % per analysis; each analysis is cheap, so the rate is measured
    // here over 100 unbiased simulations (9 or more would be unlikely, 6 %, even at 5 %).
    let claims = (0..100u64)
        .filter(|&seed| {
            !run(&PoseSimConfig::default(), 1000 + seed)
                .header
                .findings
                .is_empty()
        })
        .count();
    eprintln!("{claims} of 100 unbiased simulations claimed a bias");
    assert!(
        claims <= 8,
        "{claims} of 100 unbiased simulations claimed a bias"
    );
}

#[test]
fn published_tables_reproduce_the_report() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../datasets/measured");
    let mut drives = Vec::new();
    for f in [
        "dtu_initial_pose_laser.csv",
        "dtu_initial_pose_vision.csv",
        "dtu_initial_pose_combined.csv",
    ] {
        let p = dir.join(f);
        drives.extend(read_drives(&crate::measured::Table::read(&p).unwrap(), &p).unwrap());
    }
    assert_eq!(drives.len(), 24);
    let a = analyze(drives, vec![], Geometry::default(), &Criteria::default()).unwrap();
    let l = a
        .estimators
        .iter()
        .find(|e| e.estimator == "laser")
        .unwrap();
    let v = a
        .estimators
        .iter()
        .find(|e| e.estimator == "vision")
        .unwrap();
    // The report: laser-only drives end to the right, vision-only to the left.
    assert!(l.mean_offset_y_m < -0.1 && v.mean_offset_y_m > 0.2);
    assert!(l.heading_error_deg.mean > 0.0 && v.heading_error_deg.mean < 0.0);
    let c = a.difference_check.unwrap();
    assert!(
        c.direct_deg.mean > 2.5 && c.direct_deg.mean < 4.5,
        "{}",
        c.direct_deg.mean
    );
    assert!(a.gain_pct > 0.0);
}
