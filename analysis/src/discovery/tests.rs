//! The engine on a toy problem: two candidates that only help together (greedy forward
//! selection cannot see them one at a time), found by the pairs step; nothing on noise.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};

use super::*;

/// y = a·(u + 0.1·c) + b·u + noise: candidate A alone explains 1 % of a `c` signal, B none,
/// together all of it (a = −b = s / 0.1).
struct Toy {
    y: Vec<f64>,
    w: Vec<f64>,
    g: Vec<u32>,
    u: Vec<f64>,
    c: Vec<f64>,
    cands: Vec<Candidate>,
}

impl Toy {
    fn new(signal: f64, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let n = 200;
        let u: Vec<f64> = (0..n).map(|i| (i as f64 * 0.7).sin()).collect();
        let c: Vec<f64> = (0..n).map(|i| (i as f64 * 2.1).cos()).collect();
        let y = (0..n)
            .map(|i| {
                let z: f64 = StandardNormal.sample(&mut rng);
                signal * c[i] + z
            })
            .collect();
        Toy {
            y,
            w: vec![1.0; n],
            g: (0..n as u32).map(|i| i / 10).collect(),
            u,
            c,
            cands: vec![
                Candidate {
                    name: "a_mixed".into(),
                    params: vec![ParamSpec::bounded("a", 0.0, -100.0, 100.0)],
                },
                Candidate {
                    name: "b_common".into(),
                    params: vec![ParamSpec::bounded("b", 0.0, -100.0, 100.0)],
                },
            ],
        }
    }
}

impl Problem for Toy {
    fn data(&self) -> ProblemData<'_> {
        ProblemData {
            observed: &self.y,
            weights: &self.w,
            groups: &self.g,
            n_groups: 20,
            candidates: &self.cands,
        }
    }
    fn predict(&self, effects: &[usize], params: &[f64], out: &mut [f64]) {
        for (i, o) in out.iter_mut().enumerate() {
            *o = effects
                .iter()
                .zip(params)
                .map(|(&e, &p)| match e {
                    0 => p * (self.u[i] + 0.1 * self.c[i]),
                    _ => p * self.u[i],
                })
                .sum();
        }
    }
}

#[test]
fn effects_that_only_help_together_are_found_as_a_pair() {
    let mut rng = ChaCha8Rng::seed_from_u64(0x9a17);
    for k in 0..3 {
        // |s·c|² ≈ 100 s² against unit noise: 1 % of it (A alone) is within the noise.
        let s: f64 = rng.gen_range(1.5..2.5) * if rng.gen_bool(0.5) { -1.0 } else { 1.0 };
        let toy = Toy::new(s, 100 + k);
        let d = discover(&toy, &Criteria::default());
        let found: Vec<&str> = d.findings.iter().map(|f| f.effect.as_str()).collect();
        assert!(
            d.steps
                .iter()
                .any(|st| st.action.starts_with("add the pair")),
            "case {k}, s {s:.2}: {:?}",
            d.steps
        );
        assert_eq!(found.len(), 2, "case {k}: {found:?}; {:?}", d.steps);
        let a = d.findings.iter().find(|f| f.effect == "a_mixed").unwrap();
        let (_, lo, hi) = a.ci95[0];
        let truth = s / 0.1;
        assert!(
            lo <= truth && truth <= hi,
            "case {k}: a {truth} not in [{lo}, {hi}]"
        );
    }
}

#[test]
fn noise_alone_gives_no_single_and_no_pair() {
    let claims = (0..20)
        .filter(|&k| {
            !discover(&Toy::new(0.0, 200 + k), &Criteria::default())
                .findings
                .is_empty()
        })
        .count();
    // 5 % per analysis: 3 or more of 20 would be unlikely (8 %).
    assert!(
        claims <= 2,
        "{claims} of 20 noise-only problems claimed an effect"
    );
}

/// The search scores each model once and keeps the scores: each one equals a fresh
/// cross-validation of its model, every model met in the steps is among them, none twice.
#[test]
fn each_model_is_scored_once_and_its_kept_score_is_a_fresh_one() {
    let toy = Toy::new(2.0, 300);
    let criteria = Criteria::default();
    let d = discover(&toy, &criteria);
    assert!(d.scored.len() >= 3, "{} models scored", d.scored.len());
    for (i, s) in d.scored.iter().enumerate() {
        assert!(
            d.scored[..i].iter().all(|t| t.effects != s.effects),
            "{:?} scored twice",
            s.effects
        );
        let fresh = cross_validate(&toy, &s.effects, criteria.folds);
        assert_eq!(fresh.rms, s.rms, "{:?}", s.effects);
        assert_eq!(fresh.at_bound, s.at_bound);
        let same = |a: &[f64], b: &[f64]| {
            a.iter()
                .zip(b)
                .all(|(x, y)| x == y || (x.is_nan() && y.is_nan()))
        };
        assert!(same(&fresh.group_mse, &s.group_mse), "{:?}", s.effects);
    }
    let final_model = &d.chosen;
    assert_eq!(
        d.scored(final_model).map(|s| s.rms),
        Some(d.final_heldout_rms)
    );
    assert_eq!(d.scored(&[]).map(|s| s.rms), Some(d.baseline_heldout_rms));
}
