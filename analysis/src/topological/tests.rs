//! Tests of the topological domain: hidden effects in rendered trials, bad inputs, and the
//! exact tests the statistics use.

use fieldcal_ingest::msgs::{CompressedImage, RosMessage};
use fieldcal_ingest::record::Item;
use fieldcal_ingest::recording::Recording;
use fieldcal_ingest::trial::{topics, ENVIRONMENT_ATTACHMENT};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::{Config, Outcome, Settings, TopologicalAnalysis, TopologicalData};
use crate::domain::Registry;
use crate::sim::Scenario;

const LAB: &str = "map_nodes = [\"1\", \"2\", \"3\", \"4\", \"5\", \"6\", \"7\", \"8\"]";

fn scenario(seed: u64, effects: Vec<String>, section: &str) -> Scenario {
    let text = format!(
        "kind = \"{}\"\nseed = {seed}\n[{}]\n{section}\n",
        super::TRIAL_KIND,
        crate::sim::effects::TOPOLOGICAL
    );
    let mut sc = Scenario::from_toml(&text, "test").unwrap();
    sc.effects = effects;
    sc
}

/// One lab round through the node centres and a turn in place on node 1, the lab mapped.
fn lab_round(seed: u64, effects: Vec<String>) -> Scenario {
    scenario(
        seed,
        effects,
        &format!("{LAB}\nruns = [{{ route = \"lab_loop\", rounds = 1 }}, {{ route = \"spin\", rounds = 1, node = \"1\" }}]"),
    )
}

fn analysed(sc: &Scenario) -> (TopologicalAnalysis, TopologicalData) {
    let rec = crate::sim::simulate_to_temp(&Registry::builtin(), sc).unwrap();
    super::analyze(std::slice::from_ref(&rec.0), &Settings::default()).unwrap()
}

fn from_items(items: Vec<Item>) -> (tempfile::TempDir, Recording) {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("t.mcap");
    fieldcal_ingest::write::write_items(&path, items, &Default::default()).unwrap();
    (dir, Recording::file(path))
}

#[test]
fn exact_tests_match_their_textbook_values() {
    // McNemar: 0 vs 5 discordant steps, two-sided 2 · 2^-5.
    assert!((super::mcnemar_exact_p(0, 5) - 0.0625).abs() < 1e-12);
    assert!((super::mcnemar_exact_p(3, 3) - 1.0).abs() < 1e-12);
    // Fisher's tea tasting [[3, 1], [1, 3]]: two-sided p = 34/70.
    assert!((super::fisher_exact_p(3, 1, 1, 3) - 34.0 / 70.0).abs() < 1e-9);
    let (p, ci) = super::wilson95(3, 253);
    assert!(
        (p - 3.0 / 253.0).abs() < 1e-12 && ci[0] > 0.0 && ci[1] < 0.04,
        "{ci:?}"
    );
}

/// The hidden compass offset, drawn from a seeded RNG, is found with its magnitude in three
/// trials; a clean trial claims nothing; the localization itself stays correct.
#[test]
fn a_hidden_compass_offset_is_named_with_its_magnitude_and_a_clean_trial_shows_none() {
    let mut rng = ChaCha8Rng::seed_from_u64(2003);
    for seed in 0..3u64 {
        let mag: f64 = rng.gen_range(3.0..12.0);
        let yaw = if rng.gen_bool(0.5) { mag } else { -mag };
        let (a, _) = analysed(&lab_round(
            40 + seed,
            vec![format!("compass_offset:yaw_deg={yaw:.3}")],
        ));
        let f = a
            .header
            .findings
            .iter()
            .find(|f| f.effect == "compass_offset")
            .unwrap_or_else(|| panic!("seed {seed}: hidden {yaw:.2}° not found: {:?}", a.compass));
        let est = f.parameters["yaw_deg"];
        let ci = f.ci95["yaw_deg"];
        assert!(
            (est - yaw).abs() < 1.5 && ci[0] - 0.5 < yaw && yaw < ci[1] + 0.5,
            "seed {seed}: hidden {yaw:.2}°, found {est:.2}° ({ci:?})"
        );
        assert_eq!(a.header.findings.len(), 1, "{:?}", a.header.findings);
        // Held out by node, the offset removes most of the compass error.
        assert!(
            f.gain_pct > 50.0,
            "seed {seed}: gain {:.0} % ({})",
            f.gain_pct,
            f.evidence
        );
    }
    for seed in [70u64, 71] {
        let (a, data) = analysed(&lab_round(seed, vec![]));
        assert!(
            a.header.findings.is_empty(),
            "clean seed {seed}: {:?} ({:?})",
            a.header.findings,
            a.compass
        );
        // The trial recommends an ε_M that tells own nodes from others better than chance.
        let r = &a.recommended;
        assert!(
            r.epsilon_m.is_some_and(|e| (0.3..0.95).contains(&e))
                && r.epsilon_m_tpr > r.epsilon_m_fpr + 0.3,
            "{r:?}"
        );
        // The compass reads the reference heading to within ±10° (fig. 12's band).
        assert!(
            a.compass.n >= 10 && a.compass.within_10deg > 0.9,
            "{:?}",
            a.compass
        );
        // With zoom and Markov most update steps name the right node.
        let best = Config {
            zoom: true,
            markov: true,
        };
        let upd: Vec<_> = data
            .steps
            .iter()
            .filter(|r| r.config == best && r.updated)
            .collect();
        let right = upd.iter().filter(|r| r.outcome == Outcome::Correct).count();
        assert!(
            upd.len() >= 10 && right * 10 >= upd.len() * 7,
            "seed {seed}: {right} of {} right",
            upd.len()
        );
    }
}

/// A node without a panorama, an image of the wrong size and a run without images are
/// reported and the rest analysed; a trial with no run images at all is a clear error.
#[test]
fn a_missing_panorama_a_wrong_image_size_and_a_run_without_images_are_reported() {
    let reg = Registry::builtin();
    let sc = scenario(
        5,
        vec![],
        &format!(
            "{LAB}\nruns = [{{ route = \"lab_loop\", rounds = 1 }}, {{ route = \"spin\", rounds = 1, node = \"1\" }}]"
        ),
    );
    let items = reg.simulate(&sc).unwrap();
    // The environment lists node 9 too, which was never mapped.
    let mut cfg = super::domain::config_of(&sc.sections).unwrap();
    cfg.map_nodes.push("9".into());
    let env = serde_json::to_vec(&crate::sim::topological::environment_json(&cfg)).unwrap();
    // The spin's segment: the last segment_start.
    let mut spin_range = (u64::MAX, 0u64);
    let mut segment_starts = Vec::new();
    for i in &items {
        if let Item::Message(m) = i {
            if m.topic == topics::EVENTS {
                let s =
                    fieldcal_ingest::msgs::StringMsg::from_cdr(&m.data, topics::EVENTS).unwrap();
                if s.data.contains("segment_start") {
                    segment_starts.push((m.stamp_ns, s.data.contains("spin")));
                }
            }
        }
    }
    let spin_start = segment_starts.iter().find(|s| s.1).unwrap().0;
    spin_range.0 = spin_start;
    spin_range.1 = u64::MAX;
    let mut resized_one = false;
    let mut kept = Vec::new();
    for mut i in items {
        match &mut i {
            Item::Attachment { name, data, .. } if name == ENVIRONMENT_ATTACHMENT => {
                *data = env.clone();
            }
            Item::Message(m) if m.topic == topics::IMAGE && m.stamp_ns >= spin_range.0 => {
                // The spin keeps no image.
                continue;
            }
            Item::Message(m)
                if m.topic == topics::IMAGE
                    && !resized_one
                    && segment_starts.len() > 9
                    && m.stamp_ns > segment_starts[8].0 =>
            {
                // The first image of the lab run: 36 × 29 instead of 72 × 58.
                let mut img = CompressedImage::from_cdr(&m.data, topics::IMAGE).unwrap();
                img.data =
                    fieldcal_vision::encode_png_rgb(36, 29, &vec![128u8; 36 * 29 * 3]).unwrap();
                m.data = img.to_cdr();
                resized_one = true;
            }
            _ => {}
        }
        kept.push(i);
    }
    assert!(resized_one);
    let (_dir, rec) = from_items(kept.clone());
    let (a, data) = super::analyze(std::slice::from_ref(&rec), &Settings::default()).unwrap();
    let skipped = &a.header.recordings[0].skipped;
    let has = |s: &str| skipped.iter().any(|k| k.contains(s));
    assert!(has("node 9 has no panorama"), "{skipped:?}");
    assert!(has("is 36x29, the camera_info says 72x58"), "{skipped:?}");
    assert!(has("has no images"), "{skipped:?}");
    assert!(!data.steps.is_empty());
    // No run image at all: an error that says what is missing.
    let none: Vec<Item> = kept
        .into_iter()
        .filter(|i| !matches!(i, Item::Message(m) if m.topic == topics::IMAGE && m.stamp_ns > segment_starts[8].0))
        .collect();
    let (_dir2, rec2) = from_items(none);
    let e = super::analyze(std::slice::from_ref(&rec2), &Settings::default())
        .err()
        .expect("no run image")
        .to_string();
    assert!(e.contains("no update step"), "{e}");
}

/// Sweeps through nodes facing far and near scenes (figs. 14 and 15): the zoomed curves peak
/// where the zoom on the new image says, not where eq. 3 says, on two renders of the lab.
#[test]
fn sweeps_put_the_zoom_peaks_where_the_extended_model_says_and_eq3_misses_them() {
    let sweeps = "map_nodes = [\"2\", \"4\", \"6\", \"7\", \"8\"]\nruns = [\
        { route = \"sweep\", node = \"2\", heading_deg = 90.0, speed_mps = 0.1 }, \
        { route = \"sweep\", node = \"4\", heading_deg = 0.0, speed_mps = 0.1 }, \
        { route = \"sweep\", node = \"6\", heading_deg = -90.0, speed_mps = 0.1 }, \
        { route = \"sweep\", node = \"7\", heading_deg = 90.0, sweep_m = 0.6, speed_mps = 0.1 }, \
        { route = \"sweep\", node = \"8\", heading_deg = 0.0, sweep_m = 0.8, speed_mps = 0.1 }]";
    for seed in [11u64, 12] {
        let (a, data) = analysed(&scenario(seed, Vec::new(), sweeps));
        let z = a.zoom.as_ref().expect("four sweeps give a zoom study");
        assert_eq!(z.sweeps.len(), 5);
        assert!(data.zoom.len() >= 5 * 50 * super::zoom::RHOS.len());
        // The localization runs see none of the sweeps.
        assert!(data.steps.is_empty());
        assert!(z.peaks_used >= 20, "{}", z.peaks_used);
        // Eq. 3 puts the zoom-in peaks too near the node and the zoom-out peaks too far.
        assert!(z.bias_eq3_in_m < -0.04 && z.bias_eq3_out_m > 0.03, "{z:?}");
        assert!(z.bias_extended_out_m.abs() < 0.04, "{z:?}");
        assert!(
            z.rms_extended_m < 0.75 * z.rms_eq3_m,
            "seed {seed}: extended {:.3} m vs eq. 3 {:.3} m",
            z.rms_extended_m,
            z.rms_eq3_m
        );
        // Fig. 15: the closer scene (node 7, 1.6 m) recognizes over a shorter interval with
        // zoom than the far one (node 2, about 3.6 m).
        let w = |n: &str| z.sweeps.iter().find(|s| s.node == n).unwrap().zoom_width_m[0];
        assert!(w("7") < w("2"), "{} vs {}", w("7"), w("2"));
        // Some zoom of RHOS recognizes every sweep over one unbroken interval.
        assert!(a.recommended.zoom_rho.is_some(), "{:?}", a.recommended);
        // Every plain curve peaks at the node.
        for s in &z.sweeps {
            assert!(s.plain_peak_m.abs() < 0.15, "{s:?}");
        }
    }
}

/// The odometry's heading effects, hidden one at a time with a magnitude from a seeded RNG,
/// are named from the compass readings of the update steps (no reference pose used), with
/// the magnitude inside the interval, and no other odometry effect is claimed. The clean
/// trials of the compass test above claim none.
#[test]
fn hidden_gyro_scale_bias_and_drift_are_named_from_the_compass_readings() {
    let mut rng = ChaCha8Rng::seed_from_u64(2004);
    let runs = format!(
        "{LAB}\nruns = [{{ route = \"lab_loop\" }}, {{ route = \"lab_loop\" }}, {{ route = \"spin\", rounds = 3, node = \"1\" }}, {{ route = \"spin\", rounds = 3, node = \"5\", counter_clockwise = true }}]"
    );
    let cases: [(&str, &str, f64, f64); 3] = [
        ("gyro_scale", "scale_pct", 1.5, 4.0),
        ("gyro_bias", "bias_deg_per_s", 0.1, 0.3),
        ("heading_drift", "curvature_deg_per_m", 0.6, 2.0),
    ];
    for (effect, key, lo, hi) in cases {
        for seed in 0..3u64 {
            let mag: f64 = rng.gen_range(lo..hi);
            let v = if rng.gen_bool(0.5) { mag } else { -mag };
            let (a, _) = analysed(&scenario(
                80 + seed,
                vec![format!("{effect}:{key}={v:.4}")],
                &runs,
            ));
            let odo: Vec<_> = a
                .header
                .findings
                .iter()
                .filter(|f| f.effect != "compass_offset")
                .collect();
            let g = a.gyro.as_ref().expect("a gyro fit");
            assert!(
                odo.len() == 1 && odo[0].effect == effect,
                "{effect} {v:.3} seed {seed}: claimed {:?}; fit {g:?}; doors {:?}",
                odo.iter().map(|f| &f.effect).collect::<Vec<_>>(),
                a.doors
            );
            let est = odo[0].parameters[key];
            let ci = odo[0].ci95[key];
            let slack = 0.15 * v.abs();
            assert!(
                ci[0] - slack < v && v < ci[1] + slack && (est - v).abs() < 0.35 * v.abs(),
                "{effect} seed {seed}: hidden {v:.3}, found {est:.3} ({ci:?})"
            );
            assert!(odo[0].gain_pct > 30.0, "{}", odo[0].evidence);
        }
    }
}

/// A door opened between mapping and runs (which one drawn from a seeded RNG) is named from
/// the views that look at it; the same runs with every door as mapped name none.
#[test]
fn a_hidden_door_change_is_named_from_the_views_that_see_it_and_a_clean_trial_names_none() {
    let mut rng = ChaCha8Rng::seed_from_u64(2005);
    let runs = "map_nodes = [\"1\", \"2\", \"3\", \"4\", \"5\", \"6\", \"7\", \"8\", \"9\", \"10\"]\nruns = [{ route = \"lab_loop\" }, { route = \"spin\", node = \"4\" }, { route = \"spin\", node = \"10\", rounds = 2 }]";
    let doors = |a: &TopologicalAnalysis| -> Vec<f64> {
        a.header
            .findings
            .iter()
            .filter(|f| f.effect == "door_state_change")
            .map(|f| f.parameters["door"])
            .collect()
    };
    for seed in 0..3u64 {
        let door = rng.gen_range(0..2usize);
        let (a, _) = analysed(&scenario(
            90 + seed,
            vec![format!("door_state_change:door={door}")],
            runs,
        ));
        assert_eq!(doors(&a), vec![door as f64], "seed {seed}: {:?}", a.doors);
        let d = a.doors.iter().find(|d| d.index == door).unwrap();
        assert!(d.difference < -0.15, "{d:?}");
    }
    for seed in [95u64, 96] {
        let (a, _) = analysed(&scenario(seed, Vec::new(), runs));
        assert!(doors(&a).is_empty(), "clean seed {seed}: {:?}", a.doors);
        assert_eq!(a.doors.len(), 2, "both doors are looked at: {:?}", a.doors);
    }
}

/// One effect hidden in a lab round: the analysis names it and nothing else; its estimate.
fn named_alone(seed: u64, effect: &str, key: &str, v: f64) -> f64 {
    let (a, _) = analysed(&lab_round(seed, vec![format!("{effect}:{key}={v:.4}")]));
    let f: Vec<_> = a
        .header
        .findings
        .iter()
        .map(|f| f.effect.as_str())
        .collect();
    assert_eq!(
        f,
        vec![effect],
        "seed {seed}: hidden {effect} {v:.3}: light {:?}, height {:?}",
        a.light,
        a.height
    );
    a.header.findings[0].parameters[key]
}

/// A light change between mapping and runs (sign and size from a seeded RNG) is named from
/// the images' grey levels against their nodes' snapshots, though the IMA itself is blind to
/// it; the clean trials of the compass and door tests name none.
#[test]
fn a_hidden_lighting_change_is_named_with_its_size() {
    let mut rng = ChaCha8Rng::seed_from_u64(2006);
    for seed in 0..3u64 {
        let mag: f64 = rng.gen_range(0.1..0.3);
        let g = if rng.gen_bool(0.5) { mag } else { -mag };
        let est = named_alone(100 + seed, "lighting_gain", "gain", g);
        // Bright scenes clip at 255: the ratio under-reads a brightening a little.
        let tol = if g > 0.0 { 0.25 } else { 0.1 } * g.abs();
        assert!(
            (est - g).abs() < tol,
            "seed {seed}: hidden {g:.3}, found {est:.3}"
        );
    }
}

/// A camera mounted higher or lower for the runs than for the map (size and sign from a
/// seeded RNG) is named from how far the scenes sit below their panoramas, with its size.
#[test]
fn a_hidden_camera_height_change_is_named_with_its_size() {
    let mut rng = ChaCha8Rng::seed_from_u64(2007);
    for seed in 0..3u64 {
        let mag: f64 = rng.gen_range(0.05..0.15);
        let dz = if rng.gen_bool(0.5) { mag } else { -mag };
        let est = named_alone(110 + seed, "camera_height_change", "dz_m", dz);
        assert!(
            (est - dz).abs() < 0.3 * dz.abs(),
            "seed {seed}: hidden {dz:.3} m, found {est:.3} m"
        );
    }
}

/// The seed's tables 4 and 5 in simulation: off the node centres the zoom gives more update
/// steps (table 4: 22 against 14), the Markov update fewer wrong ones (table 5), and every
/// published row of those tables is set beside this trial's counts with an exact test.
#[test]
fn tables_4_and_5_zoom_widens_recognition_and_markov_removes_errors() {
    let (a, _) = analysed(&scenario(
        120,
        vec!["occluders:people=2".into()],
        &format!("{LAB}\nruns = [{{ route = \"lab_loop\" }}, {{ route = \"lab_loop\", rounds = 3, off_centre_m = 0.25 }}]"),
    ));
    let get = |zoom: bool, markov: bool| {
        a.stats
            .iter()
            .find(|c| c.runs == "lab_loop, off centre" && c.config == Config { zoom, markov })
            .unwrap_or_else(|| panic!("{:?}", a.stats))
    };
    assert!(
        get(true, true).update_steps > get(false, true).update_steps,
        "zoom {} vs no zoom {} update steps",
        get(true, true).update_steps,
        get(false, true).update_steps
    );
    assert!(
        get(true, true).errors_total < get(true, false).errors_total,
        "Markov {} vs none {} errors",
        get(true, true).errors_total,
        get(true, false).errors_total
    );
    for p in a.published.iter().filter(|p| p.table == 4 || p.table == 5) {
        assert!(p.simulated.is_some(), "{p:?}");
        assert!(p.p_value.is_some_and(|v| v > 0.0 && v <= 1.0), "{p:?}");
    }
    assert!(a
        .published
        .iter()
        .any(|p| p.table == 6 && p.simulated.is_none()));
}
