//! `fieldcal analyze` as a user runs it: a recorded laser-box trial with hidden effects in,
//! findings in the documented JSON shape and readable tables out.

use fieldcal_tests::*;

#[test]
fn analyze_json_names_the_hidden_laser_effects_and_writes_tables() {
    let dir = tempdir();
    let rec = dir.path().join("laser.mcap");
    record_demo("laser_box", &rec);
    let out = dir.path().join("analysis");
    let (code, stdout, err) = run_fieldcal(&[
        "analyze",
        "--json",
        "--out",
        out.to_str().unwrap(),
        rec.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let doc: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let a = &doc["analyses"][0];
    assert_eq!(a["kind"], "laser_box");
    assert_eq!(a["robot"], "dtu-field-1");
    assert_eq!(a["recordings"][0]["path"], rec.to_str().unwrap());
    for k in ["model", "heldout_rms_m", "n"] {
        assert!(!a["baseline"][k].is_null(), "baseline.{k}");
    }
    // The common head names units and counts every topic, whatever the domain.
    assert_eq!(a["baseline"]["unit"], "m");
    assert_eq!(a["baseline"]["heldout_rms"], a["baseline"]["heldout_rms_m"]);
    let scans = a["recordings"][0]["messages"]["/scan"].as_u64().unwrap();
    // Every simulated scan lies inside a segment.
    assert_eq!(scans, a["recordings"][0]["scans"].as_u64().unwrap());
    assert!(
        a["recordings"][0]["messages"]["/ground_truth/pose"]
            .as_u64()
            .unwrap()
            > 0
    );
    // The demo hides incidence_bias 12 mm and side_asymmetry -10 mm (datasets/scenarios).
    let findings = a["findings"].as_array().unwrap();
    let mut names: Vec<&str> = findings
        .iter()
        .map(|f| f["effect"].as_str().unwrap())
        .collect();
    names.sort();
    assert_eq!(
        names,
        ["incidence_bias", "side_asymmetry"],
        "{}",
        serde_json::to_string_pretty(&a["search"]).unwrap()
    );
    for f in findings {
        for k in ["parameters", "ci95", "gain_pct", "evidence", "cause"] {
            assert!(!f[k].is_null(), "finding.{k}");
        }
        let (key, truth) = if f["effect"] == "incidence_bias" {
            ("bias_at_60deg_m", 0.012)
        } else {
            ("left_minus_right_m", -0.010)
        };
        let ci = f["ci95"][key].as_array().unwrap();
        assert!(
            ci[0].as_f64().unwrap() <= truth && truth <= ci[1].as_f64().unwrap(),
            "{key}: {ci:?} misses {truth}"
        );
        assert!(f["cause"].as_str().unwrap().len() > 40);
    }
    assert!(a["confounded"].as_array().unwrap().is_empty());
    assert!(
        a["constants"]["laser.model"]["side_asymmetry"]["parameters"]["left_minus_right_m"]
            .is_number()
    );
    // Compensation and RANSAC on held-out poses: the model beats doing nothing.
    let h = &a["compensation"]["heldout_rms_m"];
    assert!(
        h["model"].as_f64().unwrap() < h["fixed"].as_f64().unwrap()
            && h["fixed"].as_f64().unwrap() < h["none"].as_f64().unwrap(),
        "{h}"
    );
    let ransac = a["ransac"].as_array().unwrap();
    let angle = |c: &str| {
        ransac.iter().find(|r| r["compensation"] == c).unwrap()["mean_abs_angle_error_deg"]
            .as_f64()
            .unwrap()
    };
    assert!(
        angle("model") < 0.5 * angle("none"),
        "RANSAC angle error {} → {}",
        angle("none"),
        angle("model")
    );
    // The DTU guess is tested, not assumed.
    assert!(a["hypotheses"][0]["verdict"]
        .as_str()
        .unwrap()
        .starts_with("not supported"));
    // Tables: Parquet for each, CSV beside the small ones (the per-beam table, 600k rows,
    // and the 13k RANSAC fits are Parquet only unless --csv), plus findings.json.
    for (name, small) in [
        ("laser_beams", false),
        ("laser_beam_offsets", true),
        ("laser_averaging", true),
        ("laser_wall_fits", false),
    ] {
        let pq = a["tables"][name].as_str().unwrap();
        let bytes = std::fs::read(pq).unwrap();
        assert_eq!(&bytes[..4], b"PAR1", "{pq}");
        if !small {
            assert!(
                a["tables"][format!("{name}_csv")].is_null(),
                "{}",
                a["tables"]
            );
            assert!(!std::path::Path::new(pq).with_extension("csv").exists());
            continue;
        }
        let csv =
            std::fs::read_to_string(a["tables"][format!("{name}_csv")].as_str().unwrap()).unwrap();
        assert!(csv.lines().count() > 2, "{name}.csv is empty");
    }
    // The bytes written are the group's files, as on disk.
    let group_dir = out.join("dtu-field-1-laser_box");
    let on_disk: u64 = std::fs::read_dir(&group_dir)
        .unwrap()
        .map(|e| e.unwrap().metadata().unwrap().len())
        .sum();
    assert_eq!(a["bytes_written"].as_u64(), Some(on_disk));
    assert!(err.contains("written to"), "{err}");
    let header =
        std::fs::read_to_string(a["tables"]["laser_beam_offsets_csv"].as_str().unwrap()).unwrap();
    assert!(
        header.starts_with("beam,angle_deg,offset_m,sd_m,n_poses,n_scans,ci95_low_m,ci95_high_m"),
        "{}",
        header.lines().next().unwrap()
    );
    assert!(out.join("dtu-field-1-laser_box/findings.json").exists());
}

#[test]
fn analyze_refuses_what_it_cannot_analyse_with_a_clear_reason() {
    let dir = tempdir();
    let junk = dir.path().join("junk.mcap");
    std::fs::write(&junk, b"not a recording").unwrap();
    let (code, _, err) = run_fieldcal(&["analyze", junk.to_str().unwrap()]);
    assert_eq!(code, 1);
    assert!(
        err.contains("junk.mcap") && err.contains("not an MCAP file"),
        "{err}"
    );
}

/// The published DTU tables go through `fieldcal analyze` like recordings and come out in the
/// same JSON shape.
#[test]
fn analyze_published_dtu_tables() {
    let dir = tempdir();
    let m = workspace_root().join("datasets/measured");
    let files: Vec<String> = [
        "dtu_odometry_straight.csv",
        "dtu_initial_pose_laser.csv",
        "dtu_initial_pose_vision.csv",
        "dtu_initial_pose_combined.csv",
    ]
    .iter()
    .map(|f| m.join(f).display().to_string())
    .collect();
    let mut args = vec!["analyze", "--json", "--out", dir.path().to_str().unwrap()];
    args.extend(files.iter().map(String::as_str));
    let (code, stdout, err) = run_fieldcal(&args);
    assert_eq!(code, 0, "{err}");
    let doc: serde_json::Value = serde_json::from_str(&stdout).unwrap();
    let analyses = doc["analyses"].as_array().unwrap();
    assert_eq!(analyses.len(), 2);
    for a in analyses {
        for k in [
            "kind",
            "robot",
            "recordings",
            "engine_version",
            "baseline",
            "findings",
            "confounded",
            "constants",
            "search",
            "criteria",
        ] {
            assert!(!a[k].is_null(), "{}: {k}", a["kind"]);
        }
    }
    let s = &analyses[0];
    assert_eq!(s["kind"], "odometry_straight_table");
    // The report's percentage model, fitted at 7 m, misses both long rows by far.
    for p in s["percentage_model"]["predictions"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|p| p["commanded_m"].as_f64().unwrap() > 7.5)
    {
        assert!(p["z"].as_f64().unwrap() < -3.0, "{p}");
    }
    // Six rows cannot split a forward scale from a per-run offset (only the forward rows
    // have more than one length): the engine finds both but reports them as confounded, and
    // the model that fits every row is served as a hypothesis, saying why.
    assert!(
        s["confounded"].as_array().unwrap().iter().any(|c| {
            let e = c["effects"].to_string();
            e.contains("direction_asymmetry") && e.contains("start_stop_offset")
        }),
        "{}",
        s["confounded"]
    );
    let forward = &s["constants"]["odometry.direction_asymmetry.forward_scale_pct"];
    assert_eq!(forward["status"], "hypothesis", "{forward}");
    assert!(forward["evidence"]
        .as_str()
        .unwrap()
        .contains("fits every row"));
    assert!(s["verdict"]
        .as_str()
        .unwrap()
        .contains("percentage model fails"));
    let p = &analyses[1];
    assert_eq!(p["kind"], "initial_pose_table");
    assert_eq!(p["drives"].as_array().unwrap().len(), 24);
    assert!(
        p["estimator_biases_deg"]["laser"]["value"]
            .as_f64()
            .unwrap()
            > 0.0
    );
    assert!(
        p["estimator_biases_deg"]["vision"]["value"]
            .as_f64()
            .unwrap()
            < 0.0
    );
    assert_eq!(p["difference_check"]["consistent"], true);
    // The laser − vision difference is a finding now (p < 0.001; the old z ≥ 3 bar rejected
    // it at z 2.8), the per-estimator biases are hypotheses: their common part is not found.
    assert!(p["findings"]
        .as_array()
        .unwrap()
        .iter()
        .any(|f| f["effect"] == "heading_bias_difference"));
    let laser = &p["constants"]["initial_pose.laser.heading_bias_deg"];
    assert_eq!(laser["status"], "hypothesis", "{laser}");
    assert!(
        laser["evidence"]
            .as_str()
            .unwrap()
            .contains("common_heading_bias"),
        "{laser}"
    );
    // A table fieldcal does not know is refused by name.
    let unknown = dir.path().join("lap_times.csv");
    std::fs::write(&unknown, "lap,split_s\n1,62.5\n2,61.9\n").unwrap();
    let (code, _, err) = run_fieldcal(&[
        "analyze",
        "--out",
        dir.path().to_str().unwrap(),
        unknown.to_str().unwrap(),
    ]);
    assert_ne!(code, 0);
    assert!(
        err.contains("lap_times.csv") && err.contains("not a table"),
        "{err}"
    );
}
