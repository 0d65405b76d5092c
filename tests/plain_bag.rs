//! A plain rosbag2 recording (`ros2 bag record -s mcap`: no `fieldcal.trial` metadata) goes
//! through inspect, analyze and the upload with the metadata given on the command line or in
//! the request, and comes out as the same analysis as the trial it was made from.

use fieldcal_ingest::read::read_file;
use fieldcal_ingest::write::{TrialWriter, WriterOptions};
use fieldcal_tests::*;

/// The messages of `trial` rewritten without its metadata and attachments, as rosbag2 would.
fn strip_trial_metadata(trial: &std::path::Path, plain: &std::path::Path) {
    let mut msgs = Vec::new();
    read_file(trial, |m| {
        msgs.push((
            m.channel.topic.clone(),
            m.channel.type_name.clone(),
            m.log_time_ns,
            m.publish_time_ns,
            m.data.to_vec(),
        ))
    })
    .unwrap();
    assert!(msgs.len() > 1000, "{} messages", msgs.len());
    let mut w = TrialWriter::create(plain, &WriterOptions::default()).unwrap();
    for (topic, type_name, log, publish, data) in &msgs {
        let id = w.channel(topic, type_name).unwrap();
        w.write_raw(id, *log, *publish, data).unwrap();
    }
    w.finish().unwrap();
    let c = read_file(plain, |_| {}).unwrap();
    assert!(c.metadata.is_empty() && c.attachments.is_empty());
}

fn findings(doc: &serde_json::Value) -> Vec<(String, String)> {
    let mut f: Vec<(String, String)> = doc["analyses"][0]["findings"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| {
            (
                f["effect"].as_str().unwrap().to_string(),
                f["parameters"].to_string(),
            )
        })
        .collect();
    f.sort();
    f
}

#[test]
fn plain_rosbag2_recordings_take_their_metadata_from_the_command_line_and_the_request() {
    let dir = tempdir();
    let trial = dir.path().join("trial.mcap");
    simulate(
        "odometry_runs",
        21,
        &["direction_asymmetry:forward_scale_pct=2.6,backward_scale_pct=1.6"],
        &trial,
    );
    let plain = dir.path().join("plain.mcap");
    strip_trial_metadata(&trial, &plain);
    let p = plain.to_str().unwrap();
    // Without metadata: a clear error saying what to give.
    let (code, _, err) = run_fieldcal(&[
        "analyze",
        p,
        "--out",
        dir.path().join("a").to_str().unwrap(),
    ]);
    assert_eq!(code, 1);
    assert!(
        err.contains("plain.mcap")
            && err.contains("no fieldcal.trial metadata")
            && err.contains("--kind"),
        "{err}"
    );
    // inspect tells what a kind still needs.
    let given = ["--robot", "r1", "--trial-id", "t1"];
    let (code, out, err) = run_fieldcal(
        &[
            &["inspect", "--json", p, "--kind", "laser_box"][..],
            &given[..],
        ]
        .concat(),
    );
    assert_eq!(code, 2, "{err}");
    let ins: serde_json::Value = serde_json::from_str(&out).unwrap();
    let errors: Vec<String> = ins["recordings"][0]["errors"]
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e.to_string())
        .collect();
    assert!(
        errors
            .iter()
            .any(|e| e.contains("/scan") && e.contains("need this topic")),
        "{errors:?}"
    );
    assert!(
        errors.iter().any(|e| e.contains("environment.json")),
        "{errors:?}"
    );
    let (code, _, err) =
        run_fieldcal(&[&["inspect", p, "--kind", "odometry_runs"][..], &given[..]].concat());
    assert_eq!(code, 0, "{err}");
    // Partial metadata is refused.
    let (code, _, err) = run_fieldcal(&["analyze", p, "--kind", "odometry_runs"]);
    assert_eq!(code, 1);
    assert!(err.contains("--robot"), "{err}");
    // The analysis of the plain file equals that of the trial.
    let (code, out, err) = run_fieldcal(
        &[
            &[
                "analyze",
                "--json",
                p,
                "--out",
                dir.path().join("b").to_str().unwrap(),
                "--kind",
                "odometry_runs",
            ][..],
            &given[..],
        ]
        .concat(),
    );
    assert_eq!(code, 0, "{err}");
    let from_plain: serde_json::Value = serde_json::from_str(&out).unwrap();
    let (code, out, err) = run_fieldcal(&[
        "analyze",
        "--json",
        trial.to_str().unwrap(),
        "--out",
        dir.path().join("c").to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
    let from_trial: serde_json::Value = serde_json::from_str(&out).unwrap();
    assert_eq!(from_plain["analyses"][0]["robot"], "r1");
    let f = findings(&from_plain);
    assert!(!f.is_empty(), "nothing found in the plain bag");
    assert_eq!(f, findings(&from_trial));
    // The service: refused without metadata, stored and analysed with it.
    let s = Server::start(&dir.path().join("data"), None);
    let bytes = std::fs::read(&plain).unwrap();
    let post_bytes = |q: &str, b: &[u8]| {
        s.request(
            "POST",
            &format!("/v1/recordings{q}"),
            Some(TEST_TOKEN),
            Some(b),
            &[("Content-Type", "application/octet-stream")],
        )
    };
    let post = |q: &str| post_bytes(q, &bytes);
    let r = post("");
    assert_eq!(r.status, 422, "{}", String::from_utf8_lossy(&r.bytes));
    assert!(String::from_utf8_lossy(&r.bytes).contains("fieldcal.trial"));
    // Bad metadata is refused before the body is read (a small body, so the client sees it).
    let r = post_bytes("?kind=odometry_runs&robot=r1", b"x");
    assert_eq!(r.status, 400, "{}", String::from_utf8_lossy(&r.bytes));
    let r = post_bytes("?kind=juggling&robot=r1&trial_id=t1", b"x");
    assert_eq!(r.status, 422, "{}", String::from_utf8_lossy(&r.bytes));
    let r = post("?kind=odometry_runs&robot=r1&trial_id=t1");
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.bytes));
    let rec = r.json()["recording"].clone();
    // The same bytes with other metadata: a conflict, not a silent relabel.
    let r = post("?kind=odometry_runs&robot=r2&trial_id=t1");
    assert_eq!(r.status, 409, "{}", String::from_utf8_lossy(&r.bytes));
    // A robot name that is no safe path component is refused.
    let r = post_bytes("?kind=odometry_runs&robot=..%2Fevil&trial_id=t1", b"x");
    assert_eq!(r.status, 422, "{}", String::from_utf8_lossy(&r.bytes));
    assert_eq!(
        (rec["kind"].as_str(), rec["robot"].as_str()),
        (Some("odometry_runs"), Some("r1"))
    );
    let job = s
        .request(
            "POST",
            "/v1/jobs",
            Some(TEST_TOKEN),
            Some(br#"{"robot": "r1"}"#),
            &[("Content-Type", "application/json")],
        )
        .json()["job"]["id"]
        .as_str()
        .unwrap()
        .to_string();
    let t0 = std::time::Instant::now();
    let j = loop {
        let j = s.get(&format!("/v1/jobs/{job}")).json()["job"].clone();
        if j["status"] == "done" || j["status"] == "failed" {
            break j;
        }
        assert!(t0.elapsed().as_secs() < 300, "{j}");
        std::thread::sleep(std::time::Duration::from_millis(100));
    };
    assert_eq!(j["status"], "done", "{j}");
    let c = s.get("/v1/robots/r1/calibration").json();
    let names: Vec<&str> = c["constants"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["name"].as_str().unwrap())
        .collect();
    assert!(
        names.contains(&"odometry.direction_asymmetry.forward_scale_pct"),
        "{names:?}"
    );
}
