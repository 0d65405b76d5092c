//! Hidden-effect tests for odometry: straight runs of several lengths in both directions and
//! UMBmark squares; effect and magnitude drawn from a seeded RNG; a null test over 20 seeds.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{analyze, OdometryAnalysis};
use crate::discovery::Criteria;
use crate::sim::odometry::RunSpec;
use crate::sim::{simulate, Scenario};
use fieldcal_ingest::trial::{Direction, PathType, TrialKind};
use fieldcal_ingest::write::{write_items, WriterOptions};

/// Realistic magnitudes (UMBmark literature, the DTU runs): (name, [(key, low, high)], signed).
/// (effect, [(parameter, low, high)], sign drawn too).
type Range = (&'static str, &'static [(&'static str, f64, f64)], bool);

const RANGES: &[Range] = &[
    ("distance_scale", &[("scale_pct", 1.0, 3.0)], true),
    (
        "direction_asymmetry",
        &[
            ("forward_scale_pct", 1.5, 3.0),
            ("backward_scale_pct", -1.0, 1.0),
        ],
        false,
    ),
    ("start_stop_offset", &[("offset_m", 0.02, 0.08)], true),
    ("heading_drift", &[("curvature_deg_per_m", 0.05, 0.3)], true),
    ("gyro_bias", &[("bias_deg_per_s", 0.005, 0.03)], true),
    ("gyro_scale", &[("scale_pct", 0.5, 2.0)], true),
];

fn draw(rng: &mut ChaCha8Rng, name: &str) -> (String, Vec<(String, f64)>) {
    let (_, keys, signed) = RANGES.iter().find(|r| r.0 == name).expect("known");
    let vals: Vec<(String, f64)> = keys
        .iter()
        .map(|(k, lo, hi)| {
            (
                k.to_string(),
                rng.gen_range(*lo..*hi)
                    * if *signed && rng.gen_bool(0.5) {
                        -1.0
                    } else {
                        1.0
                    },
            )
        })
        .collect();
    (
        format!(
            "{name}:{}",
            vals.iter()
                .map(|(k, v)| format!("{k}={v}"))
                .collect::<Vec<_>>()
                .join(",")
        ),
        vals,
    )
}

fn plan() -> Vec<RunSpec> {
    use Direction::*;
    vec![
        RunSpec::straight(Forward, 3.0, 2),
        RunSpec::straight(Backward, 3.0, 2),
        RunSpec::straight(Forward, 7.0, 2),
        RunSpec::straight(Backward, 7.0, 2),
        RunSpec::straight(Forward, 12.0, 2),
        RunSpec::straight(Backward, 12.0, 2),
        RunSpec::square(PathType::SquareCw, 4.0, 2),
        RunSpec::square(PathType::SquareCcw, 4.0, 2),
    ]
}

fn run(seed: u64, effects: Vec<String>, runs: Vec<RunSpec>) -> OdometryAnalysis {
    let mut sc = Scenario::new(TrialKind::new(crate::odometry::KIND).unwrap(), seed);
    sc.odometry.runs = runs;
    sc.effects = effects;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("odo.mcap");
    write_items(&path, simulate(&sc).unwrap(), &WriterOptions::default()).unwrap();
    analyze(
        &[fieldcal_ingest::recording::Recording::file(path)],
        &Criteria::default(),
    )
    .unwrap()
}

/// Every hidden effect is found (extra claims are counted, not failed: the rule makes them
/// at its stated rate); returns (intervals covering the truth, parameters, extra claims).
fn check(
    a: &OdometryAnalysis,
    truth: &[(String, Vec<(String, f64)>)],
    what: &str,
) -> (usize, usize, usize) {
    let found: Vec<&str> = a
        .header
        .findings
        .iter()
        .map(|f| f.effect.as_str())
        .collect();
    let want: Vec<&str> = truth
        .iter()
        .map(|(s, _)| s.split(':').next().unwrap())
        .collect();
    assert!(
        want.iter().all(|w| found.contains(w)),
        "{what}: found {found:?}; search {:#?}; confounded {:?}",
        a.header.search,
        a.header.confounded
    );
    let extra = found.iter().filter(|f| !want.contains(f)).count();
    let (mut covered, mut total) = (0, 0);
    for (spec, vals) in truth {
        let f = a
            .header
            .findings
            .iter()
            .find(|f| spec.starts_with(&f.effect))
            .unwrap();
        for (k, v) in vals {
            let [lo, hi] = f.ci95[k];
            total += 1;
            covered += usize::from(lo <= *v && *v <= hi);

            assert!(
                (f.parameters[k] - v).abs() <= 1.5 * (hi - lo)
                    || (f.parameters[k] - v).abs() < 0.1 * v.abs(),
                "{what} {spec}: {k} = {} [{lo}, {hi}]",
                f.parameters[k]
            );
        }
    }
    (covered, total, extra)
}

#[test]
fn every_odometry_effect_is_found_and_measured_blind() {
    let mut rng = ChaCha8Rng::seed_from_u64(0x0d0);
    let (mut covered, mut total, mut extra) = (0, 0, 0);
    // One noise realisation per case (a seed shared by every effect would count one unlucky
    // realisation six times).
    for (i, (name, _, _)) in RANGES.iter().enumerate() {
        for k in 0..3 {
            let t = draw(&mut rng, name);
            let a = run(500 + 3 * i as u64 + k, vec![t.0.clone()], plan());
            let (c, n, e) = check(&a, &[t], &format!("{name} seed {k}"));
            covered += c;
            total += n;
            extra += e;
        }
    }
    eprintln!("95 % intervals covered the hidden truth for {covered} of {total} parameters; {extra} extra claims in 18 cases");
    // 4 % per step: about 0.7 expected in 18 cases; 3 or more would be unlikely (3 %).
    assert!(extra <= 2, "{extra} extra claims");
    assert!(
        covered as f64 >= 0.85 * total as f64,
        "coverage {covered}/{total}"
    );
}

#[test]
fn pairs_of_odometry_effects_are_both_found() {
    let mut rng = ChaCha8Rng::seed_from_u64(0x0d1);
    let mut extra = 0;
    for (k, (a, b)) in [
        ("direction_asymmetry", "start_stop_offset"),
        ("heading_drift", "gyro_bias"),
        ("distance_scale", "gyro_scale"),
    ]
    .iter()
    .enumerate()
    {
        let ta = draw(&mut rng, a);
        let tb = draw(&mut rng, b);
        let res = run(600 + k as u64, vec![ta.0.clone(), tb.0.clone()], plan());
        extra += check(&res, &[ta, tb], &format!("pair {a}+{b}")).2;
    }
    assert!(extra <= 1, "{extra} extra claims in 3 cases");
}

#[test]
fn clean_odometry_trials_claim_nothing() {
    let mut claims = Vec::new();
    for seed in 0..20 {
        let a = run(700 + seed, vec![], plan());
        if !a.header.findings.is_empty() {
            claims.push((
                seed,
                a.header
                    .findings
                    .iter()
                    .map(|f| f.effect.clone())
                    .collect::<Vec<_>>(),
            ));
        }
    }
    // The stated rate is 5 % per analysis (1 of 100 seeds measured by `fieldcal bench
    // power`); 3 or more of 20 would be unlikely (8 %) even at that rate.
    assert!(claims.len() <= 2, "claimed on clean data: {claims:?}");
}

#[test]
fn straight_runs_only_cannot_observe_gyro_scale_and_say_so() {
    let runs: Vec<RunSpec> = plan()
        .into_iter()
        .filter(|r| r.path == PathType::Straight)
        .collect();
    let a = run(
        800,
        vec!["distance_scale:scale_pct=2.5".into()],
        runs.clone(),
    );
    assert!(
        a.unobservable.iter().any(|u| u.effect == "gyro_scale"),
        "{:?}",
        a.unobservable
    );
    // The design advice is computed: squares would make it observable, down to a size…
    let advice = a
        .header
        .design_advice
        .iter()
        .find(|x| x.effect == "gyro_scale")
        .unwrap_or_else(|| panic!("no advice for gyro_scale: {:?}", a.header.design_advice));
    assert!(advice.add.contains("squares"), "{advice:?}");
    assert!(advice.detectable_now.is_none(), "{advice:?}");
    assert!(
        advice.detectable_with > 0.0 && advice.detectable_with < 2.0,
        "{advice:?}"
    );
    // …and the advice holds: those runs added, a gyro scale at 3× the advised limit (the
    // limit counts the test alone, not the search) is found.
    let mut more = runs;
    more.push(RunSpec::square(PathType::SquareCw, 4.0, 2));
    more.push(RunSpec::square(PathType::SquareCcw, 4.0, 2));
    let scale = 3.0 * advice.detectable_with;
    let b = run(
        801,
        vec![
            "distance_scale:scale_pct=2.5".into(),
            format!("gyro_scale:scale_pct={scale}"),
        ],
        more,
    );
    assert!(
        b.header.findings.iter().any(|f| f.effect == "gyro_scale"),
        "gyro_scale {scale} % with the advised squares: {:?}",
        b.header.search
    );
    assert!(a
        .header
        .findings
        .iter()
        .any(|f| f.effect == "distance_scale"));
}

#[test]
fn the_percentage_method_reproduces_the_dtu_arithmetic() {
    // DTU: 7 m forward fell 18.1 cm short → 2.586 %; our simulated equivalent scale.
    let a = run(
        801,
        vec!["direction_asymmetry:forward_scale_pct=2.655,backward_scale_pct=1.612".into()],
        vec![
            RunSpec::straight(Direction::Forward, 7.0, 10),
            RunSpec::straight(Direction::Backward, 7.0, 10),
        ],
    );
    let f = a
        .percentage_method
        .iter()
        .find(|p| p.direction == Direction::Forward)
        .unwrap();
    assert!((f.mean_along_error_m - -0.181).abs() < 0.01, "{f:?}");
    assert!((f.compensation_pct - 2.586).abs() < 0.15, "{f:?}");
    let b = a
        .percentage_method
        .iter()
        .find(|p| p.direction == Direction::Backward)
        .unwrap();
    assert!(
        (b.mean_along_error_m - -0.111).abs() < 0.01 && (b.compensation_pct - 1.587).abs() < 0.15,
        "{b:?}"
    );
}

/// A straight-run table made from a seeded truth (per-direction scale and a per-run offset):
/// the table analysis finds that the report's percentage model fails at long runs and that
/// direction_asymmetry + start_stop_offset fits, with the truth inside its intervals; a table
/// with scale only is fitted by the percentage model.
#[test]
fn straight_table_from_a_hidden_truth() {
    use super::table::analyze as analyze_table;
    let mut rng = ChaCha8Rng::seed_from_u64(31);
    for case in 0..4 {
        let fwd = rng.gen_range(1.5..3.5);
        let bwd = rng.gen_range(0.5..2.0);
        let offset = if case % 2 == 0 {
            0.0
        } else {
            rng.gen_range(0.06..0.12) * if rng.gen_bool(0.5) { 1.0 } else { -1.0 }
        };
        // true = (odo − offset) / (1 + s); the report's layout: 7 m both ways uncompensated,
        // then compensated with its own percentages, then 24 and 30 m forward.
        let err = |odo: f64, cmd: f64, s: f64| (odo - offset) / (1.0 + s / 100.0) - cmd;
        let (e_f, e_b) = (err(7.0, 7.0, fwd), err(7.0, 7.0, bwd));
        let (cf, cb) = (-e_f / 7.0 * 100.0, -e_b / 7.0 * 100.0);
        let rows = [
            ("forward", 7.0, 0.0, "10", e_f, "1.2"),
            ("backward", 7.0, 0.0, "10", e_b, "1.1"),
            (
                "forward",
                7.0,
                cf,
                "10",
                err(7.0 * (1.0 + cf / 100.0), 7.0, fwd),
                "1.2",
            ),
            (
                "backward",
                7.0,
                cb,
                "10",
                err(7.0 * (1.0 + cb / 100.0), 7.0, bwd),
                "1.1",
            ),
            (
                "forward",
                30.0,
                cf,
                "2",
                err(30.0 * (1.0 + cf / 100.0), 30.0, fwd),
                "",
            ),
            (
                "forward",
                24.0,
                cf,
                "2",
                err(24.0 * (1.0 + cf / 100.0), 24.0, fwd),
                "",
            ),
        ];
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("straight.csv");
        let mut csv = String::from(
            "direction,commanded_m,compensation_pct,n_runs,mean_offset_x_cm,spread_cm,note\n",
        );
        for (d, c, comp, n, e, sp) in rows {
            let offset_x_cm = if d == "forward" {
                e * 100.0
            } else {
                -e * 100.0
            };
            csv.push_str(&format!("{d},{c},{comp},{n},{offset_x_cm:.2},{sp},\n"));
        }
        std::fs::write(&path, csv).unwrap();
        let t = crate::measured::Table::read(&path).unwrap();
        let a = analyze_table(&t).unwrap();
        let long_z: Vec<f64> = a
            .percentage_model
            .predictions
            .iter()
            .filter(|p| p.commanded_m > 7.5)
            .map(|p| p.z)
            .collect();
        let ext = a
            .models
            .iter()
            .find(|m| m.effects == ["direction_asymmetry", "start_stop_offset"])
            .unwrap();
        let pct = a
            .models
            .iter()
            .find(|m| m.effects == ["direction_asymmetry"])
            .unwrap();
        assert_eq!(long_z.len(), 2, "case {case}: the table's two long rows");
        if offset == 0.0 {
            assert!(
                long_z.iter().all(|z| z.abs() < 3.0),
                "case {case}: scale only, percentage model should hold: {long_z:?}"
            );
            assert!(pct.fits_all_rows, "case {case}: {pct:?}");
        } else {
            assert!(
                long_z.iter().all(|z| z.abs() > 3.0),
                "case {case}: offset {offset}, percentage model should fail: {long_z:?}"
            );
            assert!(!pct.fits_all_rows && ext.fits_all_rows, "case {case}");
            let o = ext.params.iter().find(|p| p.key == "offset_m").unwrap();
            assert!(
                o.ci95[0] <= offset && offset <= o.ci95[1],
                "case {case}: offset {offset} outside {:?}",
                o.ci95
            );
            assert!(a.verdict.contains("start_stop_offset"), "{}", a.verdict);
        }
    }
}

/// Issue 11's case: 22 straight runs of 3–24 m in both directions, a distance scale and a
/// start/stop offset hidden. The old fixed z ≥ 3 bar rejected the scale (z 2.6, gain 74 %);
/// the calibrated test finds both. The reported case first, then two drawn near it.
#[test]
fn long_straight_runs_find_a_scale_and_an_offset_together() {
    use Direction::*;
    let runs: Vec<RunSpec> = [3.0, 4.0, 5.0, 6.0, 8.0, 10.0, 12.0, 16.0, 20.0, 22.0, 24.0]
        .iter()
        .flat_map(|&l| {
            [
                RunSpec::straight(Forward, l, 1),
                RunSpec::straight(Backward, l, 1),
            ]
        })
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(0x0011);
    let mut cases = vec![(1.5, -0.04)];
    for _ in 0..2 {
        let s: f64 = rng.gen_range(1.0..2.0) * if rng.gen_bool(0.5) { -1.0 } else { 1.0 };
        let o: f64 = rng.gen_range(0.03..0.06) * if rng.gen_bool(0.5) { -1.0 } else { 1.0 };
        cases.push((s, o));
    }
    let (mut covered, mut total) = (0, 0);
    for (k, (scale, offset)) in cases.into_iter().enumerate() {
        let truth = vec![
            (
                format!("distance_scale:scale_pct={scale}"),
                vec![("scale_pct".to_string(), scale)],
            ),
            (
                format!("start_stop_offset:offset_m={offset}"),
                vec![("offset_m".to_string(), offset)],
            ),
        ];
        let a = run(
            900 + k as u64,
            truth.iter().map(|t| t.0.clone()).collect(),
            runs.clone(),
        );
        let (c, n, e) = check(
            &a,
            &truth,
            &format!("case {k}: scale {scale} %, offset {offset} m"),
        );
        covered += c;
        total += n;
        assert_eq!(e, 0, "case {k}: {:?}", a.header.search);
    }
    assert!(
        covered + 1 >= total,
        "intervals covered {covered} of {total}"
    );
}

/// The model's closed-form Jacobian equals central differences of its predictions, for every
/// candidate together at a random point (each effect on), on straight runs both ways and
/// squares both ways: a wrong term in any column fails it.
#[test]
fn closed_form_jacobian_matches_central_differences() {
    use crate::discovery::Problem;
    use crate::odometry::model::OdometryProblem;
    let mut sc = Scenario::new(TrialKind::new(crate::odometry::KIND).unwrap(), 5);
    sc.odometry.runs = plan();
    sc.effects = vec!["gyro_bias:bias_deg_per_s=0.02".into()];
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("odo.mcap");
    write_items(&path, simulate(&sc).unwrap(), &WriterOptions::default()).unwrap();
    let rec = fieldcal_ingest::recording::Recording::file(path);
    let runs = super::extract::load(&rec, 0).unwrap().2;
    let p = OdometryProblem::new(runs);
    let n = p.observed().len();
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let all: Vec<usize> = (0..p.candidates().len()).collect();
    let specs: Vec<_> = all
        .iter()
        .flat_map(|&e| p.candidates()[e].params.iter())
        .collect();
    // Each parameter at a random fifth of its range, either sign.
    let params: Vec<f64> = specs
        .iter()
        .map(|s| s.scale * rng.gen_range(-0.4..0.4))
        .collect();
    let mut jac = vec![0.0; n * params.len()];
    let mut known = vec![false; params.len()];
    p.jacobian(&all, &params, &mut jac, &mut known);
    assert!(known.iter().all(|&k| k), "{known:?}");
    for (k, spec) in specs.iter().enumerate() {
        let fd = crate::discovery::central_difference(&p, &all, &params, k, spec.scale * 1e-4);
        let col = &jac[k * n..(k + 1) * n];
        let size = fd.iter().map(|v| v.abs()).fold(0.0, f64::max);
        assert!(size > 0.0, "{}: predictions do not move", spec.key);
        for i in 0..n {
            let err = (col[i] - fd[i]).abs() / size;
            assert!(
                err < 1e-6,
                "{} row {i}: closed form {} vs differences {}",
                spec.key,
                col[i],
                fd[i]
            );
        }
    }
}
