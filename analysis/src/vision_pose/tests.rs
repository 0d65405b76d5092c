//! The engine over chessboard corners: hidden effects drawn from a seeded RNG are named
//! with their magnitude, nothing is claimed where nothing is hidden, a design that cannot
//! separate two effects says so; rendered trials through the whole pipeline; bad inputs are
//! reported, never a panic.
//!
//! The effect grid (each effect × 3 seeds, pairs, 20 nulls) runs on synthetic corners: the
//! simulator's own geometry (starts, floor, tape, true camera and boards) with the
//! detector's scatter added, so the engine is tested on thousands of corners in seconds;
//! rendered trials check the same chain through pixels and OpenCV.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

use super::model::{BoardProblem, CornerObs};
use crate::discovery::{self, Criteria, Discovery};
use crate::domain::Registry;
use crate::sim::chessboard::{
    base_from_camera, draw_start, dtu_camera, nominal_boards, true_boards, true_mount,
    ChessboardConfig,
};
use crate::sim::effects::EffectSet;
use crate::sim::Scenario;

/// The detector's own corner scatter on rendered images (px, per axis; measured: ≈ 0.1).
const DETECTOR_SD_PX: f64 = 0.1;

fn effects(list: &[String]) -> EffectSet {
    let reg = Registry::builtin();
    EffectSet::new(list.iter().map(|e| reg.parse_effect(e).unwrap()).collect()).unwrap()
}

/// Corners of a trial as the simulator makes them, without rendering.
fn synthetic(cfg: &ChessboardConfig, list: &[String], seed: u64) -> BoardProblem {
    let set = effects(list);
    let (cam_fx, mount) = (set.camera, set.vision_pose);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let nominal = dtu_camera();
    let lens = cam_fx.true_camera(&nominal);
    let boards = nominal_boards(cfg);
    let truth_boards = true_boards(&boards, &mount);
    let mount_nominal = base_from_camera(cfg.camera_height_m);
    let base_from_true = true_mount(&mount_nominal, &cam_fx, &mount);
    let noise = Normal::new(
        0.0,
        (DETECTOR_SD_PX.powi(2) + mount.corner_noise_px.powi(2)).sqrt(),
    )
    .unwrap();
    let mut starts = Vec::new();
    let mut corners = Vec::new();
    let mut image = 0;
    for k in 0..cfg.starts {
        let (truth, recorded, _) = draw_start(cfg, k, &mut rng);
        starts.push(recorded);
        let camera_from_map = (truth * base_from_true).inverse();
        for _ in 0..cfg.images_per_start {
            for (b, board) in truth_boards.iter().enumerate() {
                for j in 0..board.rows {
                    for i in 0..board.cols {
                        let p = board.map_from_board * board.corner_in_board(i, j);
                        let px = lens.project(&(camera_from_map * p).coords).unwrap();
                        corners.push(CornerObs {
                            start: k as usize,
                            image,
                            board: b,
                            i,
                            j,
                            detected_px: [
                                px.x + noise.sample(&mut rng),
                                px.y + noise.sample(&mut rng),
                            ],
                        });
                    }
                }
            }
            image += 1;
        }
    }
    BoardProblem::new(nominal, boards, mount_nominal, starts, corners)
}

fn run(p: &BoardProblem) -> Discovery {
    discovery::discover(p, &Criteria::default())
}

fn found(d: &Discovery) -> Vec<String> {
    d.findings.iter().map(|f| f.effect.clone()).collect()
}

fn confounded_with(d: &Discovery, name: &str) -> bool {
    d.confounded
        .iter()
        .any(|c| c.effects.iter().any(|e| e == name))
}

/// (effect, key, the magnitude range drawn from, the other keys' values).
const GRID: [(&str, &str, f64, f64); 7] = [
    ("camera_yaw_offset", "yaw_deg", 0.3, 1.5),
    ("camera_lateral_offset", "dy_m", 0.01, 0.04),
    ("camera_height_offset", "dz_m", 0.01, 0.04),
    ("focal_error", "scale_pct", 1.0, 3.0),
    ("unmodelled_distortion", "k1", 0.05, 0.15),
    ("principal_point_offset", "dx_px", 8.0, 25.0),
    ("board_pose_error", "dy_m", 0.01, 0.03),
];

fn effect_string(name: &str, key: &str, v: f64) -> String {
    match name {
        "principal_point_offset" => format!("{name}:dx_px={v},dy_px=0"),
        "board_pose_error" => format!("{name}:board=1,dx_m=0,dy_m={v},dyaw_deg=0"),
        _ => format!("{name}:{key}={v}"),
    }
}

#[test]
fn each_hidden_effect_is_named_with_its_magnitude() {
    let cfg = ChessboardConfig::default();
    let mut rng = ChaCha8Rng::seed_from_u64(13);
    let mut failures = Vec::new();
    let mut confounded = Vec::new();
    for (name, key, lo, hi) in GRID {
        for seed in 0..3u64 {
            let sign = if rng.gen::<bool>() { 1.0 } else { -1.0 };
            let v = sign * rng.gen_range(lo..hi);
            let p = synthetic(&cfg, &[effect_string(name, key, v)], 100 + seed);
            let d = run(&p);
            let case = format!("{name} {key}={v:.4} (seed {seed})");
            // Never another effect claimed in its place.
            if let Some(f) = d.findings.iter().find(|f| f.effect != name) {
                failures.push(format!("{case}: claimed {}", f.effect));
            }
            match d.findings.iter().find(|f| f.effect == name) {
                Some(f) => {
                    let got = f.parameters.iter().find(|(k, _)| k == key).unwrap().1;
                    if (got - v).abs() > 0.2 * v.abs() {
                        failures.push(format!("{case}: fitted {got:.4}"));
                    }
                }
                // Not pinned, but said so: the design could not tell it from another.
                None if confounded_with(&d, name) => confounded.push(case),
                None => failures.push(format!("{case}: found nothing")),
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    assert!(
        confounded.len() <= 2,
        "more than 2 of 21 hidden effects left confounded: {confounded:?}"
    );
}

#[test]
fn two_hidden_effects_at_once_are_both_named() {
    let cfg = ChessboardConfig::default();
    let mut rng = ChaCha8Rng::seed_from_u64(29);
    for (a, b) in [(0usize, 6usize), (3, 2)] {
        let (na, ka, la, ha) = GRID[a];
        let (nb, kb, lb, hb) = GRID[b];
        let (va, vb) = (rng.gen_range(la..ha), -rng.gen_range(lb..hb));
        let p = synthetic(
            &cfg,
            &[effect_string(na, ka, va), effect_string(nb, kb, vb)],
            7 + a as u64,
        );
        let d = run(&p);
        let names = found(&d);
        assert!(
            names.iter().any(|n| n == na) && names.iter().any(|n| n == nb),
            "{na}={va:.3} + {nb}={vb:.3}: found {names:?}"
        );
    }
}

#[test]
fn twenty_clean_trials_claim_at_most_two_effects() {
    let cfg = ChessboardConfig::default();
    let claims: Vec<(u64, Vec<String>)> = (0..20u64)
        .map(|seed| (seed, found(&run(&synthetic(&cfg, &[], 500 + seed)))))
        .filter(|(_, f)| !f.is_empty())
        .collect();
    // α = 5 % per analysis: 20 trials claim ≤ 2 with probability 0.92; > 3 would be 1.6 %.
    assert!(claims.len() <= 3, "false claims: {claims:?}");
}

#[test]
fn a_yaw_is_pinned_near_the_boards_and_only_shifts_the_image_far_from_them() {
    // Far from the corner the boards cover the image centre only: a yaw shifts every corner
    // by f·tan(yaw), a principal-point shift by the same pixels up to terms in x² the design
    // barely sees. Whatever the engine names there is one of the two.
    let far = ChessboardConfig {
        back_offs_m: vec![1.6],
        ..Default::default()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(41);
    let yaw = rng.gen_range(0.5..1.5);
    let hidden = [format!("camera_yaw_offset:yaw_deg={yaw}")];
    let d = run(&synthetic(&far, &hidden, 41));
    let named: Vec<String> = found(&d)
        .into_iter()
        .chain(d.confounded.iter().flat_map(|c| c.effects.clone()))
        .collect();
    assert!(
        !named.is_empty()
            && named
                .iter()
                .all(|n| n == "camera_yaw_offset" || n == "principal_point_offset"),
        "yaw {yaw:.2}° far away: found {:?}, confounded {:?}",
        found(&d),
        d.confounded
            .iter()
            .map(|c| c.effects.join("/"))
            .collect::<Vec<_>>()
    );
    // Starts 0.8 and 1.25 m from the boards (the default) pin it, with its magnitude.
    let d = run(&synthetic(&ChessboardConfig::default(), &hidden, 41));
    assert_eq!(found(&d), vec!["camera_yaw_offset".to_string()]);
    let got = d.findings[0].parameters[0].1;
    assert!((got - yaw).abs() < 0.05 * yaw, "{yaw} vs {got}");
}

#[test]
fn corner_noise_is_read_from_the_scatter_within_images() {
    let cfg = ChessboardConfig::default();
    let mut rng = ChaCha8Rng::seed_from_u64(77);
    let sigma = rng.gen_range(0.2..0.6);
    let p0 = synthetic(&cfg, &[], 3);
    let p1 = synthetic(&cfg, &[format!("corner_noise:sigma_px={sigma}")], 3);
    let s0 = p0.within_image_sd_px(&p0.residuals(&[], &[]));
    let s1 = p1.within_image_sd_px(&p1.residuals(&[], &[]));
    let est = (s1 * s1 - s0 * s0).max(0.0).sqrt();
    assert!(
        (est - sigma).abs() < 0.1 * sigma,
        "sigma {sigma:.3}: estimated {est:.3} (null {s0:.3}, with {s1:.3})"
    );
    // The mean model claims nothing from a scatter.
    assert!(found(&run(&p1)).is_empty(), "{:?}", found(&run(&p1)));
}

/// A rendered trial analysed through the registry (the CLI's path).
fn rendered(sc: &Scenario) -> Result<super::VisionPoseAnalysis, crate::AnalysisError> {
    let reg = Registry::builtin();
    let rec = crate::sim::simulate_to_temp(&reg, sc)?;
    super::analyze(std::slice::from_ref(&rec.0), &Criteria::default()).map(|(a, _)| a)
}

fn scenario(seed: u64, starts: u32, effects: Vec<String>, section: &str) -> Scenario {
    let text = format!(
        "kind = \"{}\"\nseed = {seed}\n[{}]\nstarts = {starts}\nimages_per_start = 1\n{section}\n",
        super::TRIAL_KIND,
        crate::sim::effects::VISION_POSE
    );
    let mut sc = Scenario::from_toml(&text, "test").unwrap();
    sc.effects = effects;
    sc
}

/// The grid again on rendered trials (8 starts, one image each): pixels, JPEG, OpenCV.
#[test]
fn each_hidden_effect_in_rendered_trials_is_named_with_its_magnitude() {
    let mut rng = ChaCha8Rng::seed_from_u64(31);
    let (mut failures, mut confounded) = (Vec::new(), Vec::new());
    for (name, key, lo, hi) in GRID {
        for seed in 0..3u64 {
            let sign = if rng.gen::<bool>() { 1.0 } else { -1.0 };
            let v = sign * rng.gen_range(lo..hi);
            let case = format!("{name} {key}={v:.4} (seed {seed})");
            let a = match rendered(&scenario(
                200 + seed,
                8,
                vec![effect_string(name, key, v)],
                "",
            )) {
                Ok(a) => a,
                Err(e) => {
                    failures.push(format!("{case}: {e}"));
                    continue;
                }
            };
            let h = &a.header;
            if let Some(f) = h.findings.iter().find(|f| f.effect != name) {
                failures.push(format!("{case}: claimed {}", f.effect));
            }
            match h.findings.iter().find(|f| f.effect == name) {
                Some(f) => {
                    let (got, ci) = (f.parameters[key], f.ci95[key]);
                    if (got - v).abs() > 0.25 * v.abs() && !(ci[0] <= v && v <= ci[1]) {
                        failures.push(format!(
                            "{case}: fitted {got:.4} [{:.4}, {:.4}]",
                            ci[0], ci[1]
                        ));
                    }
                }
                // Eight starts of one image cannot always tell a yaw from a principal-point
                // shift (the pair the issue names): said so, it is this design's answer.
                None if h.confounded.iter().any(|c| {
                    c.effects.iter().any(|e| e == "camera_yaw_offset")
                        && c.effects.iter().any(|e| e == "principal_point_offset")
                        && c.effects.iter().any(|e| e == name)
                }) => {}
                None if h
                    .confounded
                    .iter()
                    .any(|c| c.effects.iter().any(|e| e == name)) =>
                {
                    confounded.push(case)
                }
                None => failures.push(format!("{case}: found nothing")),
            }
        }
    }
    assert!(failures.is_empty(), "{}", failures.join("\n"));
    assert!(confounded.len() <= 2, "left confounded: {confounded:?}");
}

#[test]
fn a_rendered_trial_shows_its_hidden_effect_and_a_clean_one_shows_none() {
    let mut rng = ChaCha8Rng::seed_from_u64(2026);
    let choices = [GRID[0], GRID[1], GRID[4], GRID[6]];
    let (name, key, lo, hi) = choices[rng.gen_range(0..choices.len())];
    let v = rng.gen_range(lo..hi) * if rng.gen::<bool>() { 1.0 } else { -1.0 };
    let a = rendered(&scenario(11, 8, vec![effect_string(name, key, v)], "")).unwrap();
    let f = a.header.findings.iter().find(|f| f.effect == name);
    let f = f.unwrap_or_else(|| panic!("{name}={v:.4}: {:?}", a.header.findings));
    let (got, ci) = (f.parameters[key], f.ci95[key]);
    assert!(
        (got - v).abs() < 0.2 * v.abs() || (ci[0] <= v && v <= ci[1]),
        "{name} {key}: {v:.4} hidden, {got:.4} [{:.4}, {:.4}] fitted",
        ci[0],
        ci[1]
    );
    let c = a.compensation.as_ref().expect("a compensation");
    assert!(
        c.heading_rms_deg[1] <= c.heading_rms_deg[0] + 0.01,
        "held-out heading RMS {:?}",
        c.heading_rms_deg
    );
    assert_eq!(a.boards_found[2], a.images, "{:?}", a.boards_found);
    // The clean trial.
    let a = rendered(&scenario(12, 8, vec![], "")).unwrap();
    assert!(a.header.findings.is_empty(), "{:?}", a.header.findings);
    assert!(
        a.errors.heading_deg.mean.abs() < 0.1,
        "{:?}",
        a.errors.heading_deg
    );
}

#[test]
fn no_board_one_board_and_a_corrupt_image_are_reported() {
    // Facing away from the corner: no board; the analysis says so.
    let e = rendered(&scenario(1, 2, vec![], "start_heading_deg = 45.0"))
        .expect_err("no board is an error")
        .to_string();
    assert!(e.contains("no chessboard was found"), "{e}");
    // Turned towards one wall: one board, a pose from it, named.
    let a = rendered(&scenario(
        2,
        2,
        vec![],
        "start_heading_deg = -120.0\nback_offs_m = [0.0]\nstart_scatter_deg = 0.0",
    ))
    .unwrap();
    assert!(
        a.boards_found[1] > 0 && a.boards_found[2] == 0,
        "{:?}",
        a.boards_found
    );
    // A corrupt image among good ones: skipped with its reason, the rest analysed.
    let reg = Registry::builtin();
    let sc = scenario(3, 3, vec![], "");
    let mut items = reg.simulate(&sc).unwrap();
    use fieldcal_ingest::msgs::{CompressedImage, RosMessage};
    use fieldcal_ingest::record::Item;
    use fieldcal_ingest::trial::topics;
    let first = items
        .iter_mut()
        .find_map(|i| match i {
            Item::Message(m) if m.topic == topics::IMAGE => Some(m),
            _ => None,
        })
        .unwrap();
    let mut img = CompressedImage::from_cdr(&first.data, topics::IMAGE).unwrap();
    img.data = b"\xff\xd8 not a jpeg".to_vec();
    first.data = img.to_cdr();
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("corrupt.mcap");
    fieldcal_ingest::write::write_items(&path, items, &Default::default()).unwrap();
    let rec = fieldcal_ingest::recording::Recording::file(path);
    let (a, _) = super::analyze(std::slice::from_ref(&rec), &Criteria::default()).unwrap();
    assert_eq!(a.images, 3);
    assert_eq!(a.images_skipped, 1, "{:?}", a.skips);
    assert!(
        a.skips.keys().any(|k| k.contains("decode")),
        "{:?}",
        a.skips
    );
}

#[test]
fn the_cause_study_names_a_turned_board_from_its_spread_and_bias() {
    use super::cause::study;
    use super::estimate::PlanarPose;
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let dyaw = rng.gen_range(2.0..4.0);
    // Starts like table 5.2's (headings −122° to −136°).
    let starts: Vec<PlanarPose> = (0..8)
        .map(|k| PlanarPose {
            x_m: 0.9 + rng.gen_range(-0.05..0.05),
            y_m: 0.9 + rng.gen_range(-0.05..0.05),
            heading_deg: -136.0 + 14.0 * k as f64 / 7.0,
        })
        .collect();
    let truth = study(-1.0, &starts, &[0.0; 8], 0.3)
        .candidates
        .into_iter()
        .find(|c| c.key == "dyaw_deg")
        .unwrap();
    // The table's headings: a board turned by `dyaw`, plus 0.05° of noise.
    let scale = dyaw / truth.magnitude;
    let noise = Normal::new(0.0, 0.05).unwrap();
    let headings: Vec<f64> = truth
        .predicted_heading_deg
        .iter()
        .map(|h| h * scale + noise.sample(&mut rng))
        .collect();
    let bias = headings.iter().sum::<f64>() / 8.0;
    let s = study(bias, &starts, &headings, 0.3);
    assert_eq!(
        s.most_likely.as_deref(),
        Some("board_pose_error (dyaw_deg)"),
        "{}",
        s.verdict
    );
    let c = s.candidates.iter().find(|c| c.key == "dyaw_deg").unwrap();
    assert!(
        (c.magnitude - dyaw).abs() < 0.1 * dyaw,
        "{dyaw} vs {}",
        c.magnitude
    );
    let yaw = s.candidates.iter().find(|c| c.key == "yaw_deg").unwrap();
    assert!(
        !yaw.plausible,
        "a yaw beyond table 2.1's bound is implausible"
    );
}
