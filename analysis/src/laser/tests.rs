//! Hidden-effect tests: an effect and its magnitude are drawn from a seeded RNG, hidden in a
//! simulated laser-box trial, and the engine runs blind. It must name the effect, recover its
//! magnitude within the reported interval, and claim nothing on clean data.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{analyze, LaserAnalysis, LaserOptions};
use crate::sim::laser::LaserProtocol;
use crate::sim::{simulate, Scenario};
use fieldcal_ingest::trial::TrialKind;
use fieldcal_ingest::write::{write_items, WriterOptions};

/// Realistic magnitudes (characterisation literature of URG/LMS-class scanners): name and
/// (key, low, high); the sign of symmetric effects is drawn too.
/// (effect, [(parameter, low, high)], sign drawn too).
type Range = (&'static str, &'static [(&'static str, f64, f64)], bool);

const RANGES: &[Range] = &[
    ("range_offset", &[("offset_m", 0.005, 0.015)], true),
    ("range_scale", &[("scale_pct", 0.3, 1.0)], true),
    ("mount_yaw", &[("yaw_deg", 0.2, 1.0)], true),
    ("angular_scale", &[("scale_pct", 0.1, 0.5)], true),
    (
        "incidence_bias",
        &[("bias_at_60deg_m", 0.005, 0.015)],
        false,
    ),
    (
        "side_asymmetry",
        &[("left_minus_right_m", 0.005, 0.015)],
        true,
    ),
    (
        "warmup_drift",
        &[
            ("amplitude_m", 0.008, 0.015),
            ("time_constant_s", 900.0, 1800.0),
        ],
        false,
    ),
    (
        "reference_pose_offset",
        &[("dx_m", 0.01, 0.03), ("dy_m", 0.01, 0.03)],
        true,
    ),
];

fn draw(rng: &mut ChaCha8Rng, name: &str) -> (String, Vec<(String, f64)>) {
    let (_, keys, signed) = RANGES.iter().find(|r| r.0 == name).expect("known effect");
    let vals: Vec<(String, f64)> = keys
        .iter()
        .map(|(k, lo, hi)| {
            let v = rng.gen_range(*lo..*hi);
            let flip = *signed && !k.starts_with("time") && rng.gen_bool(0.5);
            (k.to_string(), if flip { -v } else { v })
        })
        .collect();
    let spec = format!(
        "{name}:{}",
        vals.iter()
            .map(|(k, v)| format!("{k}={v}"))
            .collect::<Vec<_>>()
            .join(",")
    );
    (spec, vals)
}

/// The DTU design (27 nine-point poses, 19-heading sweep), fewer sweep scans for speed.
fn scenario(seed: u64, effects: Vec<String>) -> Scenario {
    let mut sc = Scenario::new(TrialKind::new(crate::laser::KIND).unwrap(), seed);
    sc.laser.protocol = LaserProtocol::Both;
    sc.laser.scans_per_pose = 5;
    sc.laser.sweep_scans_per_heading = 5;
    sc.effects = effects;
    sc
}

fn run(sc: &Scenario) -> LaserAnalysis {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("trial.mcap");
    write_items(&path, simulate(sc).unwrap(), &WriterOptions::default()).unwrap();
    let opts = LaserOptions {
        ransac: false,
        beam_stride: 4,
        ..Default::default()
    };
    analyze(&[fieldcal_ingest::recording::Recording::file(path)], &opts)
        .unwrap()
        .0
}

/// Checks one analysis against the hidden truth; returns (covered, total) parameter counts.
fn check(a: &LaserAnalysis, truth: &[(String, Vec<(String, f64)>)], what: &str) -> (usize, usize) {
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
    let mut sorted_found = found.clone();
    sorted_found.sort();
    let mut sorted_want = want.clone();
    sorted_want.sort();
    assert_eq!(
        sorted_found, sorted_want,
        "{what}: engine found {found:?}, hidden {want:?}; search: {:#?}",
        a.header.search
    );
    let (mut covered, mut total) = (0, 0);
    for ((spec, vals), name) in truth.iter().zip(&want) {
        let f = a
            .header
            .findings
            .iter()
            .find(|f| f.effect == *name)
            .unwrap();
        for (k, v) in vals {
            let est = f.parameters[k];
            let [lo, hi] = f.ci95[k];
            total += 1;
            if lo <= *v && *v <= hi {
                covered += 1;
            }
            // Never far off: within three half-widths of the 95 % interval.
            let half = (hi - lo) / 2.0;
            assert!(
                (est - v).abs() <= 3.0 * half || (est - v).abs() < 0.1 * v.abs(),
                "{what} {spec}: {k} = {est} [{lo}, {hi}], truth {v}"
            );
        }
    }
    (covered, total)
}

#[test]
fn every_laser_effect_is_found_and_measured_blind() {
    let mut rng = ChaCha8Rng::seed_from_u64(0x1a5e);
    let (mut covered, mut total) = (0, 0);
    for (name, _, _) in RANGES {
        for k in 0..3 {
            let (spec, vals) = draw(&mut rng, name);
            let a = run(&scenario(100 + k, vec![spec.clone()]));
            let (c, t) = check(&a, &[(spec.clone(), vals)], &format!("{name} seed {k}"));
            covered += c;
            total += t;
        }
    }
    eprintln!("95 % intervals covered the hidden truth for {covered} of {total} parameters");
    // 95 % intervals: allow the expected few misses, not a systematic under-coverage.
    assert!(
        covered as f64 >= 0.85 * total as f64,
        "intervals covered the truth {covered}/{total} times"
    );
}

#[test]
fn pairs_of_effects_are_both_found() {
    let mut rng = ChaCha8Rng::seed_from_u64(0x9a1);
    let pairs = [
        ("incidence_bias", "side_asymmetry"),
        ("range_offset", "mount_yaw"),
        ("warmup_drift", "reference_pose_offset"),
        ("range_scale", "angular_scale"),
    ];
    for (k, (a, b)) in pairs.iter().enumerate() {
        let ta = draw(&mut rng, a);
        let tb = draw(&mut rng, b);
        let res = run(&scenario(200 + k as u64, vec![ta.0.clone(), tb.0.clone()]));
        check(&res, &[ta, tb], &format!("pair {a}+{b}"));
    }
}

#[test]
fn clean_trials_claim_nothing() {
    let mut claims = Vec::new();
    for seed in 0..20 {
        let a = run(&scenario(300 + seed, vec![]));
        if !a.header.findings.is_empty() || !a.header.confounded.is_empty() {
            claims.push((
                seed,
                a.header
                    .findings
                    .iter()
                    .map(|f| f.effect.clone())
                    .collect::<Vec<_>>(),
                a.header.confounded.len(),
            ));
        }
    }
    assert!(
        claims.len() <= 1,
        "effects claimed on clean data: {claims:?}"
    );
}

#[test]
fn a_design_that_cannot_separate_two_effects_says_so() {
    // One long wall straight ahead, the same pose six times: a range scale and a box offset
    // along the wall's normal predict the same ranges at every beam.
    let mut rng = ChaCha8Rng::seed_from_u64(77);
    let scale: f64 = rng.gen_range(0.5..1.0);
    let mut sc = scenario(400, vec![format!("range_scale:scale_pct={scale}")]);
    sc.laser.protocol = LaserProtocol::NinePoint;
    sc.laser.walls = Some(vec![fieldcal_ingest::trial::Wall {
        id: "front".into(),
        a: [2.0, -20.0],
        b: [2.0, 20.0],
    }]);
    sc.laser.nine_point_positions_m = vec![[0.9, 0.9]; 6];
    sc.laser.nine_point_headings_deg = vec![0.0];
    sc.laser.scans_per_pose = 10;
    let a = run(&sc);
    assert!(
        a.header.findings.iter().all(|f| f.effect != "range_scale"),
        "picked range_scale although the design cannot tell: {:?}",
        a.header.findings
    );
    let c = a
        .header
        .confounded
        .iter()
        .find(|c| c.effects.contains(&"range_scale".to_string()))
        .unwrap_or_else(|| panic!("no confounding reported: {:#?}", a.header.search));
    assert!(
        c.effects.contains(&"reference_pose_offset".to_string()),
        "{c:?}"
    );
    assert!(!c.separate_by.is_empty());
    // The design advice is computed: a proposed protocol, simulated with the fitted model and
    // added to this trial, makes an effect this design cannot see observable.
    let gained: Vec<_> = a
        .header
        .design_advice
        .iter()
        .filter(|x| x.detectable_now.is_none() && x.add.contains("nine-point"))
        .collect();
    assert!(
        !gained.is_empty(),
        "no advice: limits {:?}, advice {:?}",
        a.header.limits,
        a.header.design_advice
    );
}

/// The discovery problem of a short clean trial (2 scans per pose and heading), on every
/// `beam_stride`-th beam.
fn clean_problem(seed: u64, beam_stride: u32) -> super::model::LaserProblem {
    let mut sc = scenario(seed, vec![]);
    sc.laser.scans_per_pose = 2;
    sc.laser.sweep_scans_per_heading = 2;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("trial.mcap");
    write_items(&path, simulate(&sc).unwrap(), &WriterOptions::default()).unwrap();
    let trials =
        vec![super::extract::load(&fieldcal_ingest::recording::Recording::file(path)).unwrap()];
    let table = super::extract::beam_table(&trials);
    super::model::LaserProblem::new(&trials, &table, beam_stride)
}

/// The closed-form columns equal central differences of the predictions, with every
/// candidate on at a random point (so the non-geometric columns are taken on re-cast beams),
/// the beam-moving ones included (rows whose beam a step moves across a corner are left out,
/// and must be few). A wrong term fails it.
#[test]
fn closed_form_jacobian_matches_central_differences() {
    use crate::discovery::Problem;
    let p = clean_problem(3, 8);
    let n = p.observed().len();
    let all: Vec<usize> = (0..p.candidates().len()).collect();
    let specs: Vec<_> = all
        .iter()
        .flat_map(|&e| p.candidates()[e].params.iter())
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    let params: Vec<f64> = specs
        .iter()
        .map(|s| match s.bounds {
            // The warm-up time constant: inside its bounds.
            Some((lo, hi)) if lo > 0.0 => rng.gen_range(lo + 0.2 * (hi - lo)..hi - 0.2 * (hi - lo)),
            _ => s.scale * rng.gen_range(-0.4..0.4),
        })
        .collect();
    let mut jac = vec![0.0; n * params.len()];
    let mut known = vec![false; params.len()];
    p.jacobian(&all, &params, &mut jac, &mut known);
    let mut checked = 0;
    for (k, spec) in specs.iter().enumerate() {
        let cand = all
            .iter()
            .scan(0, |seen, &e| {
                *seen += p.candidates()[e].params.len();
                Some((e, *seen))
            })
            .find(|(_, seen)| *seen > k)
            .map(|(e, _)| p.candidates()[e].name.clone())
            .unwrap();
        assert!(known[k], "{cand}.{}: not in closed form", spec.key);
        let step = spec.scale * 1e-4;
        let fd = crate::discovery::central_difference(&p, &all, &params, k, step);
        let size = fd.iter().map(|v| v.abs()).fold(0.0, f64::max);
        assert!(size > 0.0, "{cand}.{}: predictions do not move", spec.key);
        // A beam that the step moves across a corner hits another wall: its differences
        // grow as the step shrinks, and it has no derivative to compare.
        let fine = crate::discovery::central_difference(&p, &all, &params, k, step / 10.0);
        let mut corners = 0;
        for (i, (fd, fine)) in fd.iter().zip(&fine).enumerate() {
            if (fd - fine).abs() > 1e-3 * size {
                corners += 1;
                continue;
            }
            let col = jac[k * n + i];
            assert!(
                (col - fd).abs() <= 1e-6 * size,
                "{cand}.{} row {i}: closed form {col} vs differences {fd}",
                spec.key
            );
        }
        assert!(
            corners * 200 <= n,
            "{cand}.{}: {corners} of {n} rows without a derivative",
            spec.key
        );
        checked += 1;
    }
    assert_eq!(checked, specs.len());
    assert_eq!(
        checked, 10,
        "offset, scale, incidence, side, warm-up amplitude and time constant, mount yaw, \
         angular scale, reference dx and dy"
    );
}

/// The models the laser problem declares linear (the fit then solves them directly) are
/// affine in their parameters: a random step moves every prediction by the Jacobian times
/// the step, exactly. Models with a beam-moving or warm-up effect are not declared linear.
#[test]
fn models_declared_linear_are_affine_and_the_others_are_not_declared() {
    use crate::discovery::Problem;
    let p = clean_problem(5, 4);
    let n = p.observed().len();
    let cands = p.candidates();
    let index = |name: &str| cands.iter().position(|c| c.name == name).unwrap();
    let linear = [
        "range_offset",
        "range_scale",
        "incidence_bias",
        "side_asymmetry",
    ]
    .map(index);
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    for _ in 0..12 {
        // A random non-empty subset of the linear effects, in random order.
        let mut model: Vec<usize> = linear
            .iter()
            .copied()
            .filter(|_| rng.gen_bool(0.6))
            .collect();
        if model.is_empty() {
            model.push(linear[rng.gen_range(0..4)]);
        }
        let k = rng.gen_range(0..model.len());
        model.swap(0, k);
        assert!(p.linear(&model), "{model:?} is linear");
        let specs: Vec<_> = model.iter().flat_map(|&e| cands[e].params.iter()).collect();
        let p0: Vec<f64> = specs.iter().map(|s| s.initial).collect();
        let step: Vec<f64> = specs
            .iter()
            .map(|s| s.scale * rng.gen_range(-0.5..0.5))
            .collect();
        let p1: Vec<f64> = p0.iter().zip(&step).map(|(a, d)| a + d).collect();
        let (mut y0, mut y1) = (vec![0.0; n], vec![0.0; n]);
        p.predict(&model, &p0, &mut y0);
        p.predict(&model, &p1, &mut y1);
        let mut jac = vec![0.0; n * p0.len()];
        let mut known = vec![false; p0.len()];
        p.jacobian(&model, &p0, &mut jac, &mut known);
        assert!(known.iter().all(|k| *k));
        for i in 0..n {
            let moved: f64 = (0..p0.len()).map(|c| jac[c * n + i] * step[c]).sum();
            let err = (y1[i] - y0[i] - moved).abs();
            assert!(
                err < 1e-12 * y1[i].abs().max(1.0),
                "{model:?} row {i}: off by {err}"
            );
        }
    }
    for other in [
        "mount_yaw",
        "angular_scale",
        "warmup_drift",
        "reference_pose_offset",
    ] {
        assert!(!p.linear(&[index(other)]), "{other} is not linear");
        assert!(
            !p.linear(&[linear[0], index(other)]),
            "{other} with an offset is not linear"
        );
    }
}
