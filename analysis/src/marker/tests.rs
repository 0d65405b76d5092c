//! Rendered trials through both pipelines and the engine: accuracy of the improved pipeline
//! on clean renders, hidden camera effects named with intervals covering the truth, a null
//! test, and bad images counted as skips.

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;
use crate::discovery::Criteria;
use crate::domain::Registry;
use crate::sim::{simulate_to_temp, Scenario, TempRecording};
use fieldcal_ingest::trial::TrialKind;

fn scenario(
    seed: u64,
    effects: &[String],
    distances: &[f64],
    angles: &[f64],
    repeats: u32,
) -> Scenario {
    let mut sc = Scenario::new(TrialKind::new(KIND).unwrap(), seed);
    sc.effects = effects.to_vec();
    let mut t = toml::map::Map::new();
    t.insert(
        "distances_mm".into(),
        toml::Value::Array(distances.iter().map(|d| toml::Value::Float(*d)).collect()),
    );
    t.insert(
        "camera_angles_deg".into(),
        toml::Value::Array(angles.iter().map(|d| toml::Value::Float(*d)).collect()),
    );
    t.insert("repeats".into(), toml::Value::Integer(repeats as i64));
    sc.sections.insert("marker".into(), toml::Value::Table(t));
    sc
}

/// Set one key of a scenario's `[marker]` section.
fn set(sc: &mut Scenario, key: &str, v: toml::Value) {
    if let Some(toml::Value::Table(t)) = sc.sections.get_mut("marker") {
        t.insert(key.into(), v);
    }
}

/// One aim: the marker at the image centre.
fn centre_aim() -> toml::Value {
    toml::Value::Array(vec![toml::Value::Array(vec![
        toml::Value::Float(0.0),
        toml::Value::Float(0.0),
    ])])
}

fn run(sc: &Scenario) -> (MarkerAnalysis, MarkerData, TempRecording) {
    let rec = simulate_to_temp(&Registry::builtin(), sc).unwrap();
    let (a, d) = analyze(std::slice::from_ref(&rec.0), &Criteria::default()).unwrap();
    (a, d, rec)
}

#[test]
fn clean_renders_are_measured_to_the_requirement_out_to_a_metre() {
    let (a, _, _) = run(&scenario(
        3,
        &[],
        &[160.0, 360.0, 560.0, 800.0, 1000.0],
        &[-30.0, 0.0, 30.0],
        2,
    ));
    let improved: Vec<_> = a
        .bins
        .iter()
        .filter(|b| b.pipeline == "improved" && b.by == "distance_mm")
        .collect();
    assert_eq!(improved.len(), 5);
    for b in &improved {
        // At 160 mm the off-centre aims cut a sphere at the image border (counted, flagged).
        if b.value > 200.0 {
            assert_eq!(b.both_found, b.images, "{b:?}");
        } else {
            assert!(b.both_found >= b.images / 2, "{b:?}");
        }
        assert!(b.distance_error_mean_mm.abs() < 5.0, "{b:?}");
    }
    let w = a
        .working_range
        .iter()
        .find(|w| w.pipeline == "improved")
        .unwrap();
    assert!(
        w.meets_requirement && w.working_range_mm >= Some(1000.0),
        "{w:?}"
    );
    assert!(a.header.findings.is_empty(), "{:?}", a.header.findings);
}

/// The standard test design: four distances, two camera angles, five aims.
const DISTANCES: [f64; 4] = [200.0, 400.0, 700.0, 1000.0];
const ANGLES: [f64; 2] = [0.0, 30.0];

/// A drawn magnitude of each camera effect: `(effect string, key, value)`.
fn draw(name: &str, rng: &mut ChaCha8Rng) -> (String, &'static str, f64) {
    let sign = if rng.gen::<bool>() { 1.0 } else { -1.0 };
    let mut u = |lo: f64, hi: f64| sign * rng.gen_range(lo..hi);
    match name {
        "radius_bias" => {
            let v = u(0.3, 1.0);
            (format!("radius_bias:bias_px={v}"), "bias_px", v)
        }
        "focal_error" => {
            let v = u(1.0, 4.0);
            (format!("focal_error:scale_pct={v}"), "scale_pct", v)
        }
        "principal_point_offset" => {
            let v = u(5.0, 20.0);
            (
                format!("principal_point_offset:dx_px={v},dy_px={}", -v / 2.0),
                "dx_px",
                v,
            )
        }
        "camera_tilt" => {
            let v = u(0.5, 3.0);
            (format!("camera_tilt:pitch_deg={v}"), "pitch_deg", v)
        }
        "camera_yaw_offset" => {
            let v = u(0.5, 3.0);
            (format!("camera_yaw_offset:yaw_deg={v}"), "yaw_deg", v)
        }
        "unmodelled_distortion" => {
            let v = u(0.02, 0.08);
            (format!("unmodelled_distortion:k1={v}"), "k1", v)
        }
        _ => unreachable!("{name}"),
    }
}

#[test]
fn each_hidden_camera_effect_is_named_with_an_interval_covering_it() {
    let mut rng = ChaCha8Rng::seed_from_u64(0xCA3E);
    let mut misses = Vec::new();
    let mut extra = 0;
    let mut cases = 0;
    for name in [
        "radius_bias",
        "focal_error",
        "principal_point_offset",
        "camera_tilt",
        "camera_yaw_offset",
        "unmodelled_distortion",
    ] {
        for _ in 0..3 {
            let (effect, key, value) = draw(name, &mut rng);
            let seed = rng.gen::<u32>() as u64;
            let (a, _, _) = run(&scenario(
                seed,
                std::slice::from_ref(&effect),
                &DISTANCES,
                &ANGLES,
                1,
            ));
            cases += 1;
            let f = a.header.findings.iter().find(|f| f.effect == name);
            match f {
                Some(f) => {
                    let ci = f.ci95[key];
                    if !(ci[0] <= value && value <= ci[1]) {
                        misses.push(format!(
                            "{effect}: {key} {value} outside [{}, {}]",
                            ci[0], ci[1]
                        ));
                    }
                }
                None => misses.push(format!(
                    "{effect} (seed {seed}): not found; found {:?}",
                    a.header
                        .findings
                        .iter()
                        .map(|f| &f.effect)
                        .collect::<Vec<_>>()
                )),
            }
            extra += a
                .header
                .findings
                .iter()
                .filter(|f| f.effect != name)
                .count();
        }
    }
    // 95 % intervals: at most one of 18 may miss; extra claims at most 2.
    assert!(misses.len() <= 1, "{cases} cases: {misses:#?}");
    assert!(extra <= 2, "{extra} extra findings");
}

#[test]
fn clean_renders_give_no_finding_over_twenty_seeds() {
    let mut claims = Vec::new();
    for seed in 0..20u64 {
        let (a, _, _) = run(&scenario(
            1000 + seed,
            &[],
            &[300.0, 600.0, 1000.0],
            &[0.0],
            1,
        ));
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
    // The engine's stated rate is ≤ 5 % per analysis: 1 of 20 is that rate, 3 would be 15 %.
    assert!(claims.len() <= 2, "{claims:?}");
}

#[test]
fn two_effects_hidden_together_are_both_named() {
    let mut rng = ChaCha8Rng::seed_from_u64(0x9A15);
    for (a_name, b_name) in [
        ("focal_error", "radius_bias"),
        ("camera_tilt", "camera_yaw_offset"),
    ] {
        let (ea, ka, va) = draw(a_name, &mut rng);
        let (eb, kb, vb) = draw(b_name, &mut rng);
        let (a, _, _) = run(&scenario(
            rng.gen::<u32>() as u64,
            &[ea.clone(), eb.clone()],
            &DISTANCES,
            &ANGLES,
            1,
        ));
        for (name, key, value) in [(a_name, ka, va), (b_name, kb, vb)] {
            let f = a
                .header
                .findings
                .iter()
                .find(|f| f.effect == name)
                .unwrap_or_else(|| {
                    panic!(
                        "{ea} + {eb}: {name} not found; findings {:?}, confounded {:?}",
                        a.header.findings, a.header.confounded
                    )
                });
            let ci = f.ci95[key];
            // Within the interval widened by a quarter of the value (two effects share the data).
            let slack = 0.25 * value.abs();
            assert!(
                ci[0] - slack <= value && value <= ci[1] + slack,
                "{ea} + {eb}: {key} {value} vs {ci:?}"
            );
        }
    }
}

#[test]
fn bad_images_are_counted_skips_never_a_panic() {
    use fieldcal_ingest::msgs::{CompressedImage, Header, RosMessage};
    use fieldcal_ingest::record::{Envelope, Item};
    use fieldcal_ingest::trial::topics;
    // A clean trial of 3 poses × 2 images, then rewritten: image 1 corrupt, image 2 the wrong
    // size, image 3 a grey frame without the marker; a second copy has no camera_info at all.
    let sc = scenario(5, &[], &[400.0, 700.0, 1000.0], &[0.0], 2);
    let mut sc = sc;
    set(&mut sc, "aims_deg", centre_aim());
    let items = Registry::builtin().simulate(&sc).unwrap();
    let grey = fieldcal_vision::encode_png_rgb(1280, 720, &vec![128u8; 1280 * 720 * 3]).unwrap();
    let small = fieldcal_vision::encode_png_rgb(64, 48, &vec![128u8; 64 * 48 * 3]).unwrap();
    let mut k = 0;
    let mut infos = 0;
    let mut out = Vec::new();
    for it in items {
        match it {
            Item::Message(Envelope {
                topic,
                type_name,
                stamp_ns,
                data,
            }) if topic == topics::IMAGE => {
                k += 1;
                let mut m = CompressedImage::from_cdr(&data, &topic).unwrap();
                match k {
                    1 => m.data[..16].fill(0), // the JPEG header destroyed
                    2 => {
                        m.data = small.clone();
                        m.format = "png".into()
                    }
                    3 => {
                        m.data = grey.clone();
                        m.format = "png".into()
                    }
                    _ => {}
                }
                m.header = Header::new(stamp_ns, "camera_optical_frame");
                out.push(Item::Message(Envelope {
                    topic,
                    type_name,
                    stamp_ns,
                    data: m.to_cdr(),
                }));
            }
            Item::Message(e) if e.topic == topics::CAMERA_INFO => {
                infos += 1;
                // The first image's camera_info only: every later image has one in force.
                if infos == 1 {
                    out.push(Item::Message(e));
                }
            }
            other => out.push(other),
        }
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.mcap");
    fieldcal_ingest::write::write_items(&path, out, &Default::default()).unwrap();
    let rec = fieldcal_ingest::recording::Recording::file(path);
    let (a, _) = analyze(std::slice::from_ref(&rec), &Criteria::default()).unwrap();
    assert_eq!(a.images, 6);
    assert_eq!(a.images_skipped, 2, "{:?}", a.skips);
    assert!(
        a.skips.keys().any(|k| k.contains("does not decode")),
        "{:?}",
        a.skips
    );
    assert!(a.skips.keys().any(|k| k.contains("64x48")), "{:?}", a.skips);
    // The grey frame is analysed and finds no marker; the other three find it.
    let found = a
        .bins
        .iter()
        .filter(|b| b.pipeline == "improved" && b.by == "distance_mm")
        .map(|b| b.both_found)
        .sum::<usize>();
    assert_eq!(found, 3, "{:?}", a.bins);
    // Without any camera_info nothing can be analysed: a clear error naming the topic.
    let items = Registry::builtin().simulate(&sc).unwrap();
    let items: Vec<Item> = items
        .into_iter()
        .filter(|i| !matches!(i, Item::Message(e) if e.topic == topics::CAMERA_INFO))
        .collect();
    let path = dir.path().join("noinfo.mcap");
    fieldcal_ingest::write::write_items(&path, items, &Default::default()).unwrap();
    let Err(err) = analyze(
        &[fieldcal_ingest::recording::Recording::file(path)],
        &Criteria::default(),
    ) else {
        panic!("a trial without camera_info analysed");
    };
    assert!(err.to_string().contains("/camera/camera_info"), "{err}");
}

#[test]
fn compensation_with_the_findings_brings_the_held_out_distance_error_within_the_requirement() {
    // The demo's two effects: 0.6 px wide outlines and a 1.5° pitch up.
    let effects = [
        "radius_bias:bias_px=0.6".to_string(),
        "camera_tilt:pitch_deg=1.5".to_string(),
    ];
    let (a, _, _) = run(&scenario(21, &effects, &DISTANCES, &ANGLES, 1));
    let c = a.compensation.expect("findings to compensate with");
    assert!(
        c.effects.iter().any(|e| e == "radius_bias")
            && c.effects.iter().any(|e| e == "camera_tilt"),
        "{c:?}"
    );
    // Before: the bias alone puts the metre out by about 4 %; after: within ±10 mm everywhere.
    assert!(
        c.distance_rms_mm[0] > 15.0 && c.distance_rms_mm[1] < 5.0,
        "{c:?}"
    );
    assert!(
        c.by_distance_mm
            .iter()
            .all(|(_, _, after)| after.abs() < 10.0),
        "{c:?}"
    );
    assert!(c.elevation_rms_deg[1] < c.elevation_rms_deg[0], "{c:?}");
}

#[test]
fn a_dark_lighting_level_costs_the_seeds_thresholds_detections_not_geometry() {
    // The seed's lighting test (table 5.12) at two levels: its fixed HSV thresholds lose the
    // spheres in the dark; the improved pipeline's colour blobs keep at least as many, and a
    // sphere found in the dark is measured as well as in the light; per-level bins.
    let mut sc = scenario(21, &[], &[400.0], &[0.0], 2);
    set(
        &mut sc,
        "lighting",
        toml::Value::Array(vec![toml::Value::Float(0.3), toml::Value::Float(1.0)]),
    );
    let (a, _, _) = run(&sc);
    let bin = |p: &str, l: f64| {
        a.bins
            .iter()
            .find(|b| b.pipeline == p && b.by == "lighting" && (b.value - l).abs() < 1e-9)
            .unwrap_or_else(|| panic!("no {p} bin at lighting {l}: {:?}", a.bins))
            .clone()
    };
    let (dark, bright) = (bin("seed", 0.3), bin("seed", 1.0));
    assert!(
        dark.detection_rate < bright.detection_rate,
        "seed: dark {dark:?} bright {bright:?}"
    );
    let improved = bin("improved", 0.3);
    assert!(
        improved.detection_rate >= dark.detection_rate && improved.both_found > 0,
        "{improved:?} vs seed {dark:?}"
    );
    assert!(improved.distance_error_mean_mm.abs() < 5.0, "{improved:?}");
}

#[test]
fn one_pose_with_a_poor_rig_names_the_yaw_offset_or_explains_why_not_and_nothing_else() {
    // One camera pose (400 mm, the marker at the image centre) measured by a tape-and-
    // protractor rig (5 mm, 2° per axis): to first order a yaw offset moves the marker as a
    // principal-point shift would. The engine may name the yaw offset (the renders separate
    // them through the distortion centre, which a principal-point shift moves: ≈ 0.1 px of
    // radius at 400 mm) or say what it cannot separate; it must not name another effect.
    let mut rng = ChaCha8Rng::seed_from_u64(0xC0FF);
    for seed in 0..3u64 {
        let v = if rng.gen::<bool>() { 1.0 } else { -1.0 } * rng.gen_range(2.0..4.0);
        let mut sc = scenario(
            40 + seed,
            &[format!("camera_yaw_offset:yaw_deg={v}")],
            &[400.0; 6],
            &[0.0],
            2,
        );
        set(&mut sc, "aims_deg", centre_aim());
        set(&mut sc, "reference_noise_mm", toml::Value::Float(5.0));
        set(&mut sc, "reference_noise_deg", toml::Value::Float(2.0));
        let (a, _, _) = run(&sc);
        let h = &a.header;
        let wrong: Vec<&str> = h
            .findings
            .iter()
            .map(|f| f.effect.as_str())
            .filter(|e| *e != "camera_yaw_offset")
            .collect();
        assert!(wrong.is_empty(), "yaw {v:+.2}: also found {wrong:?}");
        if let Some(f) = h.findings.iter().find(|f| f.effect == "camera_yaw_offset") {
            let ci = f.ci95["yaw_deg"];
            assert!(ci[0] <= v && v <= ci[1], "yaw {v:+.2} outside {ci:?}");
        } else {
            // Not named: the report says why (a confounded set, or a limit above it).
            let said = h
                .confounded
                .iter()
                .any(|c| c.effects.iter().any(|e| e == "camera_yaw_offset"))
                || h.limits.iter().any(|l| {
                    l.effect == "camera_yaw_offset"
                        && l.detectable_above.is_none_or(|d| d > v.abs())
                });
            assert!(
                said,
                "yaw {v:+.2} neither named nor explained: {:?}",
                h.search
            );
        }
    }
}
