//! The service end to end: the real `fieldcal serve` process against real SQLite and real
//! PostgreSQL (`.ci/run` and `make test` start a local server and set
//! `FIELDCAL_TEST_PG_URL`), uploads good and bad, jobs, versions and `at=`, ETags, tables,
//! a restart during a job, and the report in headless Chromium.

use std::time::{Duration, Instant};

use fieldcal_tests::*;

fn wait_job(s: &Server, id: &str, timeout_s: u64) -> serde_json::Value {
    let t0 = Instant::now();
    loop {
        let j = s.get(&format!("/v1/jobs/{id}")).json()["job"].clone();
        if j["status"] == "done" || j["status"] == "failed" {
            return j;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(timeout_s),
            "job {id} still {}: {}",
            j["status"],
            s.log.lock().unwrap()
        );
        std::thread::sleep(Duration::from_millis(100));
    }
}

fn upload(s: &Server, bytes: &[u8]) -> Reply {
    s.request(
        "POST",
        "/v1/recordings",
        Some(TEST_TOKEN),
        Some(bytes),
        &[("Content-Type", "application/octet-stream")],
    )
}

fn post_job(s: &Server, body: &str) -> Reply {
    s.request(
        "POST",
        "/v1/jobs",
        Some(TEST_TOKEN),
        Some(body.as_bytes()),
        &[("Content-Type", "application/json")],
    )
}

fn stored_files(data: &std::path::Path) -> Vec<String> {
    let mut v = Vec::new();
    for d in ["recordings", "incoming"] {
        if let Ok(rd) = std::fs::read_dir(data.join(d)) {
            v.extend(rd.map(|e| e.unwrap().file_name().to_string_lossy().into_owned()));
        }
    }
    v
}

/// Everything a robot team does in a day, against one store.
fn exercise(database_url: Option<&str>) {
    let dir = tempdir();
    let data = dir.path().join("data");
    let a = dir.path().join("a.mcap");
    let b = dir.path().join("b.mcap");
    simulate(
        "odometry_runs",
        11,
        &["direction_asymmetry:forward_scale_pct=2.6,backward_scale_pct=1.6"],
        &a,
    );
    simulate(
        "odometry_runs",
        12,
        &["direction_asymmetry:forward_scale_pct=4.0,backward_scale_pct=1.6"],
        &b,
    );
    let s = Server::start(&data, database_url);

    // The OpenAPI document lists every route.
    let doc = s.get("/v1/openapi.json").json();
    for p in [
        "/v1/recordings",
        "/v1/recordings/{id}",
        "/v1/jobs",
        "/v1/jobs/{id}",
        "/v1/robots/{robot}/calibration",
        "/v1/robots/{robot}/calibration/{name}",
        "/v1/robots/{robot}/calibration/{name}/history",
        "/v1/tables/{name}",
        "/v1/findings",
        "/report",
    ] {
        assert!(doc["paths"][p].is_object(), "openapi misses {p}");
    }

    // Writes need the token (refused before the body is read, so send a small one).
    let good = std::fs::read(&a).unwrap();
    let r = s.request("POST", "/v1/recordings", None, Some(b"MCAP?"), &[]);
    assert_eq!(r.status, 401);
    assert_eq!(r.json()["field"], "Authorization");
    assert_eq!(
        s.request("POST", "/v1/recordings", Some("wrong"), Some(b"MCAP?"), &[])
            .status,
        401
    );
    assert_eq!(
        s.request("POST", "/v1/jobs", None, Some(br#"{"all": true}"#), &[])
            .status,
        401
    );

    // A non-MCAP file and a truncated one are refused with a clear 4xx, and nothing stays.
    let r = upload(&s, b"this is not an MCAP file at all, just text\n");
    assert_eq!(r.status, 422, "{}", String::from_utf8_lossy(&r.bytes));
    assert!(
        r.json()["error"].as_str().unwrap().contains("MCAP"),
        "{}",
        r.json()
    );
    let r = upload(&s, &good[..good.len() * 6 / 10]);
    assert_eq!(r.status, 422);
    assert!(
        r.json()["error"].as_str().unwrap().contains("truncated"),
        "{}",
        r.json()
    );
    assert_eq!(r.json()["field"], "body");
    assert!(s.get("/v1/recordings").json()["recordings"]
        .as_array()
        .unwrap()
        .is_empty());
    assert!(stored_files(&data).is_empty(), "{:?}", stored_files(&data));

    // A good file is stored once (content hash).
    let r = upload(&s, &good);
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.bytes));
    let rec = r.json()["recording"].clone();
    assert_eq!(rec["kind"], "odometry_runs");
    let robot = rec["robot"].as_str().unwrap().to_string();
    let id_a = rec["id"].as_str().unwrap().to_string();
    let r = upload(&s, &good);
    assert_eq!(
        (r.status, r.json()["new"].clone()),
        (200, serde_json::Value::Bool(false))
    );
    assert_eq!(
        s.get("/v1/recordings").json()["recordings"]
            .as_array()
            .unwrap()
            .len(),
        1
    );
    assert_eq!(
        s.get(&format!("/v1/recordings/{id_a}")).json()["validation"]["errors"]
            .as_array()
            .unwrap()
            .len(),
        0
    );

    // Bad job bodies name the field.
    let r = post_job(&s, "{not json");
    assert_eq!(
        (r.status, r.json()["field"].as_str().unwrap()),
        (400, "body")
    );
    let r = post_job(&s, r#"{"recordings": ["nope"]}"#);
    assert_eq!(
        (r.status, r.json()["field"].as_str().unwrap()),
        (422, "recordings[0]")
    );
    let r = post_job(&s, r#"{"robots": "x"}"#);
    assert_eq!(
        (r.status, r.json()["field"].as_str().unwrap()),
        (400, "robots")
    );

    // Job 1: the first trial → version 1.
    let r = post_job(&s, &format!(r#"{{"recordings": ["{id_a}"]}}"#));
    assert_eq!(r.status, 202);
    let j = wait_job(&s, r.json()["job"]["id"].as_str().unwrap(), 300);
    assert_eq!(j["status"], "done", "{j}\n{}", s.log.lock().unwrap());
    assert_eq!(j["progress"], 1.0);
    let name = "odometry.direction_asymmetry.forward_scale_pct";
    let cal = s.get(&format!("/v1/robots/{robot}/calibration"));
    assert_eq!(cal.status, 200);
    let etag = cal.etag.clone().expect("ETag");
    let c = cal.json()["constants"]
        .as_array()
        .unwrap()
        .iter()
        .find(|c| c["name"] == name)
        .cloned()
        .unwrap_or_else(|| panic!("{}", cal.json()));
    assert_eq!(c["version"], 1);
    let v1 = c["value"].as_f64().unwrap();
    assert!((v1 - 2.6).abs() < 0.3, "{c}");
    assert_eq!(c["provenance"]["recordings"][0], id_a.as_str());
    assert!(c["provenance"]["engine_version"].is_string() && c["provenance"]["job_id"].is_string());
    // Polling robots: unchanged → 304.
    assert_eq!(
        s.request(
            "GET",
            &format!("/v1/robots/{robot}/calibration"),
            None,
            None,
            &[("If-None-Match", &etag)]
        )
        .status,
        304
    );

    // Re-analysing the same data moves nothing: no new version, drift recorded.
    let j = wait_job(
        &s,
        post_job(&s, &format!(r#"{{"robot": "{robot}"}}"#)).json()["job"]["id"]
            .as_str()
            .unwrap(),
        300,
    );
    assert_eq!(j["status"], "done", "{j}\n{}", s.log.lock().unwrap());
    assert_eq!(
        s.get(&format!("/v1/robots/{robot}/calibration/{name}"))
            .json()["version"],
        1
    );
    assert_eq!(
        s.request(
            "GET",
            &format!("/v1/robots/{robot}/calibration"),
            None,
            None,
            &[("If-None-Match", &etag)]
        )
        .status,
        304
    );

    // Job 3: a second trial whose forward scale moved (4.0 %): version 2.
    let r = upload(&s, &std::fs::read(&b).unwrap());
    assert_eq!(r.status, 201);
    let j = wait_job(
        &s,
        post_job(&s, r#"{"all": true}"#).json()["job"]["id"]
            .as_str()
            .unwrap(),
        300,
    );
    assert_eq!(j["status"], "done", "{j}\n{}", s.log.lock().unwrap());
    let hist = s
        .get(&format!("/v1/robots/{robot}/calibration/{name}/history"))
        .json();
    let versions = hist["versions"].as_array().unwrap();
    assert_eq!(versions.len(), 2, "{hist}");
    assert_eq!(hist["drift"].as_array().unwrap().len(), 3, "{hist}");
    assert_eq!(hist["drift"][1]["moved_beyond_interval"], false);
    assert_eq!(hist["drift"][2]["moved_beyond_interval"], true);
    let (t1, t2) = (
        versions[0]["valid_from"].as_str().unwrap(),
        versions[1]["valid_from"].as_str().unwrap(),
    );
    assert!(versions[1]["value"].as_f64().unwrap() > v1 + 0.3);
    let cal2 = s.request(
        "GET",
        &format!("/v1/robots/{robot}/calibration"),
        None,
        None,
        &[("If-None-Match", &etag)],
    );
    assert_eq!(cal2.status, 200, "a new version changes the ETag");

    // at= across the two versions.
    let at = |t: &str| s.get(&format!("/v1/robots/{robot}/calibration/{name}?at={t}"));
    assert_eq!(at(t1).json()["version"], 1);
    assert_eq!(at(t2).json()["version"], 2);
    let between = humantime::format_rfc3339_nanos(
        humantime::parse_rfc3339(t2).unwrap() - Duration::from_nanos(1),
    )
    .to_string();
    assert_eq!(at(&between).json()["version"], 1);
    assert_eq!(at("2001-01-01T00:00:00Z").status, 404);
    let r = at("yesterday");
    assert_eq!((r.status, r.json()["field"].as_str().unwrap()), (400, "at"));

    // Tables in three formats, findings.
    let csv = s.get("/v1/tables/odometry_runs?format=csv");
    assert_eq!(csv.status, 200);
    assert!(String::from_utf8_lossy(&csv.bytes).starts_with("trial,segment,direction"));
    assert!(s
        .get("/v1/tables/odometry_runs?format=parquet")
        .bytes
        .starts_with(b"PAR1"));
    let rows = s.get("/v1/tables/odometry_runs?format=json").json();
    assert!(
        rows["rows"].as_array().unwrap().len() >= 20 && rows["rows"][0]["commanded_m"].is_number(),
        "{}",
        rows["rows"][0]
    );
    assert_eq!(
        s.get("/v1/tables/odometry_runs?format=xml").json()["field"],
        "format"
    );
    assert_eq!(s.get("/v1/tables/nope").status, 404);
    let f = s.get("/v1/findings").json();
    assert!(
        f["findings"]
            .as_array()
            .unwrap()
            .iter()
            .any(|f| f["effect"] == "direction_asymmetry"),
        "{f}"
    );
    assert_eq!(s.get("/v1/nothing-here").status, 404);
}

#[test]
fn service_on_sqlite() {
    exercise(None);
}

/// A fresh database on the PostgreSQL server `make test` starts; dropped with the guard.
struct PgDatabase {
    admin: String,
    name: String,
    url: String,
}

impl PgDatabase {
    fn new() -> Self {
        let admin = std::env::var("FIELDCAL_TEST_PG_URL").expect("FIELDCAL_TEST_PG_URL is not set: `make test` (and .ci/run) start a local PostgreSQL server and set it");
        assert!(
            admin.starts_with("postgres://") && !admin.contains(char::is_whitespace),
            "FIELDCAL_TEST_PG_URL must be one postgres:// URL, got {admin:?}"
        );
        let name = format!(
            "fieldcal_test_{}_{}",
            std::process::id(),
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .unwrap()
                .as_nanos()
        );
        let out = std::process::Command::new("psql")
            .args([
                admin.as_str(),
                "-v",
                "ON_ERROR_STOP=1",
                "-c",
                &format!("CREATE DATABASE {name}"),
            ])
            .output()
            .expect("psql");
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let url = match admin.rfind('/') {
            Some(i) => format!("{}/{name}", &admin[..i]),
            None => panic!("FIELDCAL_TEST_PG_URL needs a database path"),
        };
        PgDatabase { admin, name, url }
    }
}

impl Drop for PgDatabase {
    fn drop(&mut self) {
        let _ = std::process::Command::new("psql")
            .args([
                self.admin.as_str(),
                "-c",
                &format!("DROP DATABASE IF EXISTS {} WITH (FORCE)", self.name),
            ])
            .output();
    }
}

#[test]
fn service_on_postgresql() {
    let db = PgDatabase::new();
    exercise(Some(&db.url));
}

/// A job of two groups hands them to child jobs; the child that is running when the service
/// dies is retried after the restart, and the job ends when both children have; a recording
/// damaged on disk fails alone; then the report renders its plots in headless Chromium.
#[test]
fn restart_during_a_job_then_the_report_in_chromium() {
    let dir = tempdir();
    let data = dir.path().join("data");
    let laser = dir.path().join("laser.mcap");
    let odo = dir.path().join("odo.mcap");
    let spare = dir.path().join("spare.mcap");
    simulate(
        "laser_box",
        5,
        &["incidence_bias:bias_at_60deg_m=0.012"],
        &laser,
    );
    simulate(
        "odometry_runs",
        6,
        &["direction_asymmetry:forward_scale_pct=2.6,backward_scale_pct=1.6"],
        &odo,
    );
    simulate(
        "odometry_runs",
        7,
        &["start_stop_offset:offset_m=0.03"],
        &spare,
    );
    let s = Server::start(&data, None);
    let mut ids = Vec::new();
    for f in [&laser, &odo, &spare] {
        let r = upload(&s, &std::fs::read(f).unwrap());
        assert_eq!(r.status, 201);
        ids.push(r.json()["recording"]["id"].as_str().unwrap().to_string());
    }
    // The disk loses one stored recording's bytes: that recording fails, the rest is analysed.
    std::fs::write(data.join(format!("recordings/{}.mcap", ids[2])), b"garbage").unwrap();
    let job = post_job(
        &s,
        &format!(
            r#"{{"recordings": ["{}", "{}", "{}"]}}"#,
            ids[0], ids[1], ids[2]
        ),
    )
    .json()["job"]["id"]
        .as_str()
        .unwrap()
        .to_string();
    // Two groups: the job hands them to the worker as two child jobs and waits; the service
    // is killed while the laser group's child analyses.
    let t0 = Instant::now();
    let child = loop {
        let j = s.get(&format!("/v1/jobs/{job}")).json()["job"].clone();
        assert!(
            j["status"] == "queued" || j["status"] == "running" || j["status"] == "waiting",
            "the job ended before the service could be killed: {j}"
        );
        let running = j["result"]["children"]
            .as_array()
            .into_iter()
            .flatten()
            .filter_map(|c| c.as_str())
            .map(|c| s.get(&format!("/v1/jobs/{c}")).json()["job"].clone())
            .find(|c| {
                c["status"] == "running" && c["stage"].as_str().unwrap_or("").contains("laser_box")
            });
        if let Some(c) = running {
            assert_eq!(c["parent"], job.as_str(), "{c}");
            break c["id"].as_str().unwrap().to_string();
        }
        assert!(t0.elapsed() < Duration::from_secs(120), "{j}");
        std::thread::sleep(Duration::from_millis(20));
    };
    s.kill();
    let s = Server::start(&data, None);
    assert!(
        s.log.lock().unwrap().contains("will be retried")
            || wait_job(&s, &child, 1)["attempts"] == 2
    );
    let j = wait_job(&s, &job, 600);
    assert_eq!(j["status"], "done", "{j}\n{}", s.log.lock().unwrap());
    assert_eq!(j["attempts"], 1, "{j}");
    let c = wait_job(&s, &child, 1);
    assert_eq!(
        (&c["status"], &c["attempts"]),
        (&"done".into(), &2.into()),
        "{c}"
    );
    let failed = j["result"]["failed_recordings"].as_array().unwrap();
    assert_eq!(failed.len(), 1, "{j}");
    assert_eq!(failed[0]["id"], ids[2].as_str());
    let groups = j["result"]["groups"].as_array().unwrap();
    assert_eq!(
        groups.iter().filter(|g| g["status"] == "analysed").count(),
        2,
        "{j}"
    );
    assert!(
        groups
            .iter()
            .any(|g| g["kind"] == "laser_box" && g["job"] == child.as_str()),
        "{j}"
    );

    // The report, rendered by a real browser.
    let html = s.get("/report");
    assert_eq!(html.status, 200);
    assert!(html
        .content_type
        .unwrap_or_default()
        .starts_with("text/html"));
    let chromium = ["/usr/bin/chromium", "/usr/bin/chromium-browser"]
        .into_iter()
        .find(|p| std::path::Path::new(p).exists())
        .expect("Debian chromium is not installed: `make test` installs it");
    let profile = dir.path().join("chromium-profile");
    let flags = [
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--hide-scrollbars",
    ];
    let out = std::process::Command::new(chromium)
        .args(flags)
        .arg(format!("--user-data-dir={}", profile.display()))
        .args(["--virtual-time-budget=5000", "--dump-dom"])
        .arg(s.url("/report"))
        .output()
        .expect("running chromium");
    let dom = String::from_utf8_lossy(&out.stdout);
    // Two domain plots, and one history plot per constant in force.
    let mut robots: Vec<String> = s.get("/v1/recordings").json()["recordings"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["robot"].as_str().unwrap().to_string())
        .collect();
    robots.sort();
    robots.dedup();
    let constants: usize = robots
        .iter()
        .map(|r| {
            s.get(&format!("/v1/robots/{r}/calibration")).json()["constants"]
                .as_array()
                .map_or(0, |c| c.len())
        })
        .sum();
    assert!(constants >= 2, "{constants} constants in force");
    assert!(
        dom.contains(&format!("data-plots-rendered=\"{}\"", 2 + constants)),
        "chromium did not run the page's script or found not {} plots: {}\n{}",
        2 + constants,
        String::from_utf8_lossy(&out.stderr),
        &dom[..dom.len().min(2000)]
    );
    for id in [
        "plot-laser-offsets-",
        "plot-odometry-error-",
        "plot-constant-",
    ] {
        let at = dom
            .find(&format!("id=\"{id}"))
            .unwrap_or_else(|| panic!("no {id} plot"));
        let tag = &dom[at..at + dom[at..].find('>').unwrap()];
        let attr = |k: &str| {
            tag.split(&format!("{k}=\""))
                .nth(1)
                .and_then(|r| r.split('"').next())
                .and_then(|v| v.parse::<f64>().ok())
                .unwrap_or(0.0)
        };
        assert!(
            attr("data-rendered-width") > 300.0 && attr("data-rendered-height") > 100.0,
            "{id} not laid out: {tag}"
        );
        assert!(attr("data-marks") >= 2.0, "{id} has no marks: {tag}");
    }
    // Every domain section states the decision rule with this recording's detection limits,
    // and what the domain's standard design was measured to find (`bench power`).
    for words in [
        "Decision rule: an effect is found when",
        "this design finds",
        "standard design (datasets/scenarios/demo_odometry_runs.toml",
        "standard design (datasets/scenarios/demo_laser_box.toml",
    ] {
        assert!(dom.contains(words), "the report does not say: {words}");
    }
    assert!(
        dom.contains("incidence_bias") && dom.contains("direction_asymmetry"),
        "findings table"
    );
    let png = dir.path().join("report.png");
    let out = std::process::Command::new(chromium)
        .args(flags)
        .arg(format!("--user-data-dir={}", profile.display()))
        .args(["--window-size=1100,1600"])
        .arg(format!("--screenshot={}", png.display()))
        .arg(s.url("/report"))
        .output()
        .expect("running chromium");
    let size = std::fs::metadata(&png).map(|m| m.len()).unwrap_or(0);
    assert!(
        size > 20_000,
        "screenshot of {size} bytes: {}",
        String::from_utf8_lossy(&out.stderr)
    );
}

/// Uploads beyond the configured limit are refused with 413 and leave nothing behind, whether
/// the client announces the length or streams it.
#[test]
fn uploads_beyond_the_limit_are_refused() {
    let dir = tempdir();
    let data = dir.path().join("data");
    let big = dir.path().join("big.mcap");
    simulate("odometry_runs", 3, &[], &big);
    let bytes = std::fs::read(&big).unwrap();
    assert!(
        bytes.len() > 2 * 1024 * 1024,
        "the test file must exceed the 1 MiB limit"
    );
    let s = Server::start_with(&data, None, &["--max-upload-mb", "1"]);
    // Announced length (as curl does for large bodies, with `Expect: 100-continue`): refused
    // before a byte of the body is sent.
    {
        use std::io::{Read, Write};
        let addr = s.base.trim_start_matches("http://");
        let mut c = std::net::TcpStream::connect(addr).unwrap();
        write!(c, "POST /v1/recordings HTTP/1.1\r\nHost: {addr}\r\nAuthorization: Bearer {TEST_TOKEN}\r\nContent-Length: {}\r\nExpect: 100-continue\r\nConnection: close\r\n\r\n", bytes.len()).unwrap();
        let mut reply = String::new();
        c.read_to_string(&mut reply).unwrap();
        assert!(reply.starts_with("HTTP/1.1 413"), "{reply}");
        assert!(reply.contains("\"field\":\"Content-Length\""), "{reply}");
    }
    // Chunked (no Content-Length): counted while streaming.
    let resp = ureq::post(&s.url("/v1/recordings"))
        .set("Authorization", &format!("Bearer {TEST_TOKEN}"))
        .send(std::io::Cursor::new(bytes.clone()));
    // The service reads and drops the rest of the body, so the client reads the error.
    let status = match resp {
        Ok(r) => r.status(),
        Err(ureq::Error::Status(c, r)) => {
            let body = r.into_string().unwrap_or_default();
            assert!(body.contains("exceeds the limit"), "{body}");
            c
        }
        Err(e) => panic!("the connection was closed under the upload: {e}"),
    };
    assert_eq!(status, 413);
    assert!(s.get("/v1/recordings").json()["recordings"]
        .as_array()
        .unwrap()
        .is_empty());
    assert!(stored_files(&data).is_empty(), "{:?}", stored_files(&data));
}

fn copy_dir(from: &std::path::Path, to: &std::path::Path) {
    std::fs::create_dir_all(to).unwrap();
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), &target).unwrap();
        }
    }
}

/// A store made by the previous schema version, kept as `tests/fixtures/store_v1` (migration
/// 0001 only: no `unit` column; analysis documents without `report_section`, as the engine
/// then wrote them): it opens, migrates, serves what it held, renders the report and takes new
/// work, whose versions carry their unit.
#[test]
fn a_store_of_the_previous_schema_version_opens_and_migrates() {
    let dir = tempdir();
    let data = dir.path().join("data");
    copy_dir(&workspace_root().join("tests/fixtures/store_v1"), &data);
    let s = Server::start(&data, None);
    let cal = s.get("/v1/robots/dtu_field_robot/calibration");
    assert_eq!(cal.status, 200);
    let constants = cal.json()["constants"].as_array().unwrap().clone();
    assert_eq!(constants.len(), 2, "{constants:?}");
    for c in &constants {
        assert_eq!(c["version"], 1, "{c}");
        assert_eq!(
            c["unit"], "",
            "versions stored before 0002 have no unit: {c}"
        );
        assert!(c["value"].as_f64().unwrap() > 1.0, "{c}");
    }
    assert_eq!(s.get("/v1/recordings").status, 200);
    let report = s.get("/report");
    assert_eq!(report.status, 200);
    let html = String::from_utf8_lossy(&report.bytes).into_owned();
    assert!(
        html.contains("dtu_field_robot") && html.contains("sim-field-1"),
        "the old analyses are in the report"
    );
    // New work on the migrated store: a constant whose value stays inside its interval and
    // whose status is unchanged keeps its version (the versioning rule); one this engine
    // estimates elsewhere or with another status (issue 11: the straight-run table's
    // direction asymmetry is now a hypothesis fitted with the start/stop offset) gets
    // version 2 with its status, and the old version stays in its history.
    let job = post_job(&s, r#"{"all": true}"#);
    assert_eq!(job.status, 202, "{}", String::from_utf8_lossy(&job.bytes));
    let id = job.json()["job"]["id"].as_str().unwrap().to_string();
    let done = wait_job(&s, &id, 120);
    assert_eq!(done["status"], "done", "{done}");
    let after = s.get("/v1/robots/dtu_field_robot/calibration").json();
    let after = after["constants"].as_array().unwrap();
    for old in &constants {
        let new = after
            .iter()
            .find(|c| c["name"] == old["name"])
            .unwrap_or_else(|| panic!("{} no longer served: {after:?}", old["name"]));
        let status = new["status"].as_str().unwrap();
        assert!(["finding", "hypothesis"].contains(&status), "{new}");
        let [lo, hi] = [0, 1].map(|i| old["ci95"][i].as_f64().unwrap());
        let v = new["value"].as_f64().unwrap();
        let moved = v < lo || v > hi || status != "finding";
        assert_eq!(new["version"], if moved { 2 } else { 1 }, "{old} → {new}");
        let name = old["name"].as_str().unwrap();
        let history = s
            .get(&format!(
                "/v1/robots/dtu_field_robot/calibration/{name}/history"
            ))
            .json();
        assert_eq!(
            history["versions"].as_array().map(Vec::len),
            Some(if moved { 2 } else { 1 }),
            "{history}"
        );
    }
}

/// A full disk, as a file-size limit on the service: an upload that cannot be written gets 507
/// and leaves nothing (no part file, no row); the store stays consistent and takes the next
/// upload that fits.
#[test]
fn an_upload_onto_a_full_disk_is_a_507_and_stores_nothing() {
    let dir = tempdir();
    let data = dir.path().join("data");
    let big = dir.path().join("big.mcap");
    simulate("odometry_runs", 5, &[], &big);
    let big = std::fs::read(&big).unwrap();
    let limit_kib = 512;
    assert!(big.len() as u64 > limit_kib * 1024);
    let s = Server::start_with_file_size_limit(&data, limit_kib);
    let r = upload(&s, &big);
    assert_eq!(r.status, 507, "{}", String::from_utf8_lossy(&r.bytes));
    assert!(r.json()["error"].as_str().unwrap().contains("disk is full"));
    assert!(stored_files(&data).is_empty(), "{:?}", stored_files(&data));
    assert_eq!(
        s.get("/v1/recordings").json()["recordings"],
        serde_json::json!([])
    );
    let small =
        std::fs::read(workspace_root().join("fuzz/corpus/mcap_reader/odometry_runs.mcap")).unwrap();
    let r = upload(&s, &small);
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.bytes));
    assert_eq!(stored_files(&data).len(), 1);
    assert_eq!(
        s.get("/v1/recordings").json()["recordings"]
            .as_array()
            .unwrap()
            .len(),
        1
    );
}

/// `n` small, distinct odometry trials recorded with `fieldcal record` (robots PREFIX-0..2),
/// one forward straight run (`run`: the rest of its inline table), `extra` more `[odometry]`
/// keys.
fn small_trials(
    dir: &std::path::Path,
    n: usize,
    prefix: &str,
    run: &str,
    extra: &str,
) -> Vec<Vec<u8>> {
    let runs = format!("{{ path = \"straight\", direction = \"forward\", {run} }}");
    trials_with(dir, n, prefix, "", &runs, extra)
}

/// [`small_trials`] with `head` (top-level scenario keys, e.g. `effects = [...]`) and `runs`
/// (the inline tables of the runs array).
fn trials_with(
    dir: &std::path::Path,
    n: usize,
    prefix: &str,
    head: &str,
    runs: &str,
    extra: &str,
) -> Vec<Vec<u8>> {
    (0..n)
        .map(|i| {
            let toml = dir.join(format!("{prefix}{i}.toml"));
            std::fs::write(&toml, format!("kind = \"odometry_runs\"\nseed = {i}\nrobot = \"{prefix}-{}\"\ntrial_id = \"t{i}\"\n{head}[odometry]\n{extra}runs = [{runs}]\n", i % 3)).unwrap();
            let out = dir.join(format!("{prefix}{i}.mcap"));
            let (code, _, err) = run_fieldcal(&["record", "--source", &format!("sim:{}", toml.display()), "--speed", "0", "--out", out.to_str().unwrap()]);
            assert_eq!(code, 0, "{err}");
            std::fs::read(&out).unwrap()
        })
        .collect()
}

/// The store's invariant: the files under `recordings/` are exactly the rows' paths, and
/// nothing is left in `incoming/`. Returns the number of rows.
fn rows_match_files(s: &Server, data: &std::path::Path) -> usize {
    let rows = s.get("/v1/recordings").json()["recordings"]
        .as_array()
        .unwrap()
        .clone();
    let paths: std::collections::BTreeSet<String> = rows
        .iter()
        .map(|r| r["path"].as_str().unwrap().to_string())
        .collect();
    let on_disk: std::collections::BTreeSet<String> = std::fs::read_dir(data.join("recordings"))
        .map(|rd| {
            rd.map(|e| format!("recordings/{}", e.unwrap().file_name().to_string_lossy()))
                .collect()
        })
        .unwrap_or_default();
    assert_eq!(paths, on_disk, "rows and files differ");
    let incoming: Vec<_> = std::fs::read_dir(data.join("incoming"))
        .map(|rd| rd.collect::<Vec<_>>())
        .unwrap_or_default();
    assert!(incoming.is_empty(), "left in incoming/: {incoming:?}");
    rows.len()
}

/// The service SIGKILLed again and again while uploads stream in and jobs run
/// (`FIELDCAL_SERVICE_KILLS` times, 10 by default): after the last restart every acknowledged
/// upload is stored, no file is without its row nor a row without its file, nothing is left in
/// `incoming/`, every acknowledged job ends (none lost) and none finishes twice.
#[test]
fn sigkill_during_uploads_and_jobs_loses_nothing_and_does_nothing_twice() {
    use rand::{Rng, SeedableRng};
    use std::collections::{BTreeMap, BTreeSet};
    use std::sync::Mutex;
    let kills: usize = std::env::var("FIELDCAL_SERVICE_KILLS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(10);
    let dir = tempdir();
    let data = dir.path().join("data");
    // Ten small, distinct odometry trials.
    let files = small_trials(dir.path(), 10, "storm", "length_m = 3.0, repeats = 2", "");
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(20261216);
    let uploads = Mutex::new(BTreeSet::new());
    let jobs = Mutex::new(BTreeSet::new());
    let mut logs = Vec::new();
    for round in 0..kills {
        let s = Server::start(&data, None);
        let pid = s.child.id().to_string();
        let wait = Duration::from_millis(rng.gen_range(200..1200));
        std::thread::scope(|scope| {
            // Uploads until the kill: the first round stores them, later ones stream them again
            // (into incoming/, refused as already stored only after the whole body).
            scope.spawn(|| {
                for k in 0.. {
                    let f = &files[(round * 3 + k) % files.len()];
                    match s.try_request(
                        "POST",
                        "/v1/recordings",
                        Some(TEST_TOKEN),
                        Some(f),
                        &[("Content-Type", "application/octet-stream")],
                    ) {
                        Ok(r) if r.status == 201 || r.status == 200 => {
                            uploads
                                .lock()
                                .unwrap()
                                .insert(r.json()["recording"]["id"].as_str().unwrap().to_string());
                        }
                        Ok(r) => {
                            panic!("upload: {} {}", r.status, String::from_utf8_lossy(&r.bytes))
                        }
                        Err(_) => break, // killed
                    }
                }
            });
            scope.spawn(|| loop {
                match s.try_request(
                    "POST",
                    "/v1/jobs",
                    Some(TEST_TOKEN),
                    Some(br#"{"all": true}"#),
                    &[("Content-Type", "application/json")],
                ) {
                    Ok(r) if r.status == 202 => {
                        jobs.lock()
                            .unwrap()
                            .insert(r.json()["job"]["id"].as_str().unwrap().to_string());
                    }
                    Ok(r) => panic!("job: {} {}", r.status, String::from_utf8_lossy(&r.bytes)),
                    Err(_) => break,
                }
                std::thread::sleep(Duration::from_millis(300));
            });
            std::thread::sleep(wait);
            let status = std::process::Command::new("kill")
                .args(["-KILL", &pid])
                .status()
                .unwrap();
            assert!(status.success());
        });
        logs.push(s.log.lock().unwrap().clone());
        drop(s);
    }
    // The last restart: let every job end.
    let s = Server::start(&data, None);
    let t0 = Instant::now();
    let all_jobs = loop {
        let js = s.get("/v1/jobs").json()["jobs"].as_array().unwrap().clone();
        if js
            .iter()
            .all(|j| j["status"] == "done" || j["status"] == "failed")
        {
            break js;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(300),
            "jobs still pending: {js:?}"
        );
        std::thread::sleep(Duration::from_millis(200));
    };
    logs.push(s.log.lock().unwrap().clone());
    let status: BTreeMap<String, (String, String, String)> = all_jobs
        .iter()
        .map(|j| {
            (
                j["id"].as_str().unwrap().to_string(),
                (
                    j["status"].as_str().unwrap().to_string(),
                    j["error"].as_str().unwrap_or("").to_string(),
                    // The groups with their own errors, so that a failure says why.
                    j["result"]["groups"].to_string(),
                ),
            )
        })
        .collect();
    let jobs = jobs.into_inner().unwrap();
    for id in &jobs {
        let (st, err, groups) = status
            .get(id)
            .unwrap_or_else(|| panic!("acknowledged job {id} is lost"));
        assert!(
            st == "done" || err.contains("gave up"),
            "job {id}: {st} {err}; groups {groups}"
        );
        let finished = logs
            .iter()
            .map(|l| l.matches(&format!("job {id}: finished")).count())
            .sum::<usize>();
        assert!(finished <= 1, "job {id} finished {finished} times");
    }
    let stored = rows_match_files(&s, &data);
    let row_ids: BTreeSet<String> = s.get("/v1/recordings").json()["recordings"]
        .as_array()
        .unwrap()
        .iter()
        .map(|r| r["id"].as_str().unwrap().to_string())
        .collect();
    let uploads = uploads.into_inner().unwrap();
    assert!(
        uploads.is_subset(&row_ids),
        "acknowledged uploads lost: {:?}",
        uploads.difference(&row_ids).collect::<Vec<_>>()
    );
    let done = status.values().filter(|(st, _, _)| st == "done").count();
    let retried = logs
        .iter()
        .map(|l| l.matches("(attempt 2)").count())
        .sum::<usize>();
    let swept = logs.iter().filter(|l| l.contains("incoming")).count();
    eprintln!(
        "service kill storm: {kills} SIGKILLs; {} distinct uploads acknowledged, {} stored; {} jobs acknowledged, {done} done ({retried} re-run after a kill), {} given up; {swept} starts swept incoming/; no orphan file, no job lost or finished twice",
        uploads.len(),
        stored,
        jobs.len(),
        status.len() - done
    );
}

/// What the issue asks of every response: no 5xx, and status, content type, body and headers
/// as `/v1/openapi.json` declares them.
const SCHEMATHESIS_CHECKS: &str = "not_a_server_error,status_code_conformance,content_type_conformance,response_schema_conformance,response_headers_conformance";

/// schemathesis (PyPI; `make test` installs it) against a running service that holds a
/// recording, the DTU table and the job that analysed them: bounded examples per operation,
/// a fixed seed.
fn schemathesis_against(database_url: Option<&str>) {
    let dir = tempdir();
    let data = dir.path().join("data");
    let s = Server::start(&data, database_url);
    let rec =
        std::fs::read(workspace_root().join("fuzz/corpus/mcap_reader/odometry_runs.mcap")).unwrap();
    assert_eq!(upload(&s, &rec).status, 201);
    let table = std::fs::read(workspace_root().join("datasets/measured/dtu_odometry_straight.csv"))
        .unwrap();
    let r = s.request(
        "POST",
        "/v1/recordings?name=dtu_odometry_straight.csv",
        Some(TEST_TOKEN),
        Some(&table),
        &[("Content-Type", "text/csv")],
    );
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.bytes));
    let job = post_job(&s, r#"{"all": true}"#).json()["job"]["id"]
        .as_str()
        .unwrap()
        .to_string();
    assert_eq!(wait_job(&s, &job, 120)["status"], "done");
    let st = python().parent().unwrap().join("st");
    let out = std::process::Command::new(&st)
        .args([
            "run",
            &s.url("/v1/openapi.json"),
            "-H",
            &format!("Authorization: Bearer {TEST_TOKEN}"),
        ])
        .args([
            "-n",
            "25",
            "--seed",
            "20261216",
            "-c",
            SCHEMATHESIS_CHECKS,
            "--request-timeout",
            "30",
            "--no-color",
        ])
        .current_dir(dir.path())
        .output()
        .unwrap_or_else(|e| {
            panic!(
                "{}: {e} (make test installs schemathesis into .venv)",
                st.display()
            )
        });
    let report = String::from_utf8_lossy(&out.stdout);
    let tail: Vec<&str> = report
        .lines()
        .rev()
        .take(60)
        .collect::<Vec<_>>()
        .into_iter()
        .rev()
        .collect();
    assert!(
        out.status.success(),
        "schemathesis found failures:\n{}\n{}",
        tail.join("\n"),
        String::from_utf8_lossy(&out.stderr)
    );
    let cases = report
        .lines()
        .skip_while(|l| !l.starts_with("Test cases:"))
        .nth(1)
        .unwrap_or("")
        .trim()
        .to_string();
    assert!(cases.contains("passed"), "{}", tail.join("\n"));
    eprintln!(
        "schemathesis ({}): {cases}",
        if database_url.is_some() {
            "PostgreSQL"
        } else {
            "SQLite"
        }
    );
}

#[test]
fn schemathesis_finds_no_5xx_and_every_response_matches_the_schema_on_sqlite() {
    schemathesis_against(None);
}

#[test]
fn schemathesis_finds_no_5xx_and_every_response_matches_the_schema_on_postgresql() {
    let db = PgDatabase::new();
    schemathesis_against(Some(&db.url));
}

/// The load benchmark's small, bounded twin (`make bench-api` is the full one): 50 clients
/// polling the calibration with and without `If-None-Match` while 5 clients upload, all at
/// once. Every request must succeed; the latencies are printed, not asserted.
#[test]
fn concurrent_polls_and_uploads_all_succeed() {
    let dir = tempdir();
    let data = dir.path().join("data");
    let s = Server::start(&data, None);
    let table = std::fs::read(workspace_root().join("datasets/measured/dtu_odometry_straight.csv"))
        .unwrap();
    let r = s.request(
        "POST",
        "/v1/recordings?name=dtu_odometry_straight.csv",
        Some(TEST_TOKEN),
        Some(&table),
        &[("Content-Type", "text/csv")],
    );
    assert_eq!(r.status, 201);
    let job = post_job(&s, r#"{"all": true}"#).json()["job"]["id"]
        .as_str()
        .unwrap()
        .to_string();
    assert_eq!(wait_job(&s, &job, 120)["status"], "done");
    let cal = "/v1/robots/dtu_field_robot/calibration";
    let etag = s.get(cal).etag.expect("an ETag");
    let recording =
        std::fs::read(workspace_root().join("fuzz/corpus/mcap_reader/laser_box.mcap")).unwrap();
    let results = std::sync::Mutex::new(Vec::new());
    std::thread::scope(|scope| {
        for c in 0..50 {
            let (s, results, etag) = (&s, &results, &etag);
            scope.spawn(move || {
                for i in 0..20 {
                    let conditional = (c + i) % 2 == 0;
                    let headers: &[(&str, &str)] = if conditional {
                        &[("If-None-Match", etag.as_str())]
                    } else {
                        &[]
                    };
                    let t = Instant::now();
                    let r = s.try_request("GET", cal, None, None, headers);
                    let want = if conditional { 304 } else { 200 };
                    results.lock().unwrap().push((
                        "GET",
                        r.map(|r| r.status == want).unwrap_or(false),
                        t.elapsed(),
                    ));
                }
            });
        }
        for _ in 0..5 {
            let (s, results, recording) = (&s, &results, &recording);
            scope.spawn(move || {
                for _ in 0..4 {
                    let t = Instant::now();
                    let r = s.try_request(
                        "POST",
                        "/v1/recordings",
                        Some(TEST_TOKEN),
                        Some(recording),
                        &[("Content-Type", "application/octet-stream")],
                    );
                    results.lock().unwrap().push((
                        "POST",
                        r.map(|r| r.status == 201 || r.status == 200)
                            .unwrap_or(false),
                        t.elapsed(),
                    ));
                }
            });
        }
    });
    let results = results.into_inner().unwrap();
    let failed = results.iter().filter(|(_, ok, _)| !ok).count();
    assert_eq!(failed, 0, "{failed} of {} requests failed", results.len());
    assert_eq!(
        s.get("/v1/recordings").json()["recordings"]
            .as_array()
            .unwrap()
            .len(),
        2
    );
    for what in ["GET", "POST"] {
        let mut ms: Vec<f64> = results
            .iter()
            .filter(|r| r.0 == what)
            .map(|r| r.2.as_secs_f64() * 1e3)
            .collect();
        ms.sort_by(f64::total_cmp);
        eprintln!("{what}: {} requests, p50 {:.1} ms, p99 {:.1} ms (debug build, tests running beside it)", ms.len(), ms[ms.len() / 2], ms[ms.len() * 99 / 100]);
    }
}

/// The store itself cannot grow (its write-ahead log reaches the file-size limit): uploads
/// are refused with 507 from then on, never 500; every stored file keeps its row and no row
/// lacks its file; and once there is room again (a restart without the limit) the store opens
/// and takes the next upload.
#[test]
fn a_store_that_cannot_grow_refuses_uploads_with_507_and_stays_consistent() {
    let dir = tempdir();
    let data = dir.path().join("data");
    let files = small_trials(
        dir.path(),
        30,
        "full",
        "length_m = 1.0, repeats = 1",
        "rate_hz = 5.0\n",
    );
    let (stored, refused) = {
        let s = Server::start_with_file_size_limit(&data, 200);
        let mut statuses = Vec::new();
        for f in &files[..29] {
            statuses.push(upload(&s, f).status);
        }
        assert!(
            statuses.iter().all(|&c| c == 201 || c == 507),
            "{statuses:?}"
        );
        let stored = statuses.iter().filter(|&&c| c == 201).count();
        let refused = statuses.len() - stored;
        assert!(
            stored > 0 && refused > 0,
            "the limit never bit: {statuses:?}"
        );
        assert_eq!(rows_match_files(&s, &data), stored);
        (stored, refused)
    };
    let s = Server::start(&data, None);
    assert_eq!(rows_match_files(&s, &data), stored, "after the restart");
    assert_eq!(upload(&s, &files[29]).status, 201);
    assert_eq!(rows_match_files(&s, &data), stored + 1);
    eprintln!("store at its file-size limit: {stored} uploads stored, {refused} refused with 507, rows and files agree");
}

/// A `fieldcal worker --drain` process on a shared store, its stderr collected.
struct Worker {
    child: std::process::Child,
    log: std::sync::Arc<std::sync::Mutex<String>>,
}

impl Worker {
    fn start(data: &std::path::Path, database_url: &str, lease: &str) -> Worker {
        use std::io::BufRead;
        let mut child = std::process::Command::new(fieldcal_bin())
            // (Polling every 50 ms: a child job of a second or two is then taken by an idle
            // worker before the busy one comes back for it.)
            .args([
                "worker", "--drain", "--poll", "50ms", "--lease", lease, "--data",
            ])
            .arg(data)
            .env("DATABASE_URL", database_url)
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("starting fieldcal worker");
        let log = std::sync::Arc::new(std::sync::Mutex::new(String::new()));
        let (err, l) = (child.stderr.take().unwrap(), log.clone());
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(err).lines().map_while(Result::ok) {
                let mut l = l.lock().unwrap();
                l.push_str(&line);
                l.push('\n');
            }
        });
        Worker { child, log }
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The process id in a job's worker name (`host~pidns:pid:nonce`).
fn worker_pid(job: &serde_json::Value) -> u32 {
    let name = job["worker"].as_str().expect("a worker name");
    name.split(':')
        .nth(1)
        .and_then(|p| p.parse().ok())
        .unwrap_or_else(|| panic!("worker name {name}"))
}

/// A robot's job of two groups on two worker processes and an API process without a worker
/// (PostgreSQL): the job hands its groups to child jobs and waits; each worker runs one of
/// them; the job ends done, once, with both groups, when the last child ends, and the
/// draining workers stop only then.
#[test]
fn a_robot_job_of_two_groups_is_spread_over_two_worker_processes() {
    let db = PgDatabase::new();
    let dir = tempdir();
    let data = dir.path().join("data");
    let api = Server::start_with(&data, Some(&db.url), &["--no-worker"]);
    for (kind, seed, effect) in [
        ("laser_box", 21, "incidence_bias:bias_at_60deg_m=0.012"),
        ("odometry_runs", 22, "distance_scale:scale_pct=2.5"),
    ] {
        let f = dir.path().join(format!("{kind}.mcap"));
        simulate(kind, seed, &[effect], &f);
        assert_eq!(upload(&api, &std::fs::read(&f).unwrap()).status, 201);
    }
    let robot = api.get("/v1/recordings").json()["recordings"][0]["robot"]
        .as_str()
        .unwrap()
        .to_string();
    let r = post_job(&api, &format!(r#"{{"robot": "{robot}"}}"#));
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.bytes));
    let job = r.json()["job"]["id"].as_str().unwrap().to_string();
    let mut workers: Vec<Worker> = (0..2)
        .map(|_| Worker::start(&data, &db.url, "30s"))
        .collect();
    for w in &mut workers {
        let t = Instant::now();
        while w.child.try_wait().unwrap().is_none() {
            assert!(
                t.elapsed() < Duration::from_secs(300),
                "a worker did not drain: {}",
                w.log.lock().unwrap()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }
    let logs: Vec<String> = workers
        .iter()
        .map(|w| w.log.lock().unwrap().clone())
        .collect();
    let j = api.get(&format!("/v1/jobs/{job}")).json()["job"].clone();
    assert_eq!(j["status"], "done", "{j}\n{logs:#?}");
    let children: Vec<String> = j["result"]["children"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_str().unwrap().to_string())
        .collect();
    assert_eq!(children, [format!("{job}-g1"), format!("{job}-g2")], "{j}");
    let mut pids = std::collections::BTreeSet::new();
    for (c, kind) in children.iter().zip(["laser_box", "odometry_runs"]) {
        let cj = api.get(&format!("/v1/jobs/{c}")).json()["job"].clone();
        assert_eq!(
            (&cj["status"], &cj["parent"]),
            (&"done".into(), &job.as_str().into()),
            "{cj}"
        );
        assert_eq!(cj["request"]["group"]["kind"], kind, "{cj}");
        pids.insert(worker_pid(&cj));
        let finished: usize = logs
            .iter()
            .map(|l| l.matches(&format!("job {c}: finished")).count())
            .sum();
        assert_eq!(finished, 1, "{c}: {logs:#?}");
    }
    assert_eq!(pids.len(), 2, "both children ran in one worker: {logs:#?}");
    let groups = j["result"]["groups"].as_array().unwrap();
    let by: Vec<(&str, &str, &str)> = groups
        .iter()
        .map(|g| {
            (
                g["kind"].as_str().unwrap(),
                g["status"].as_str().unwrap(),
                g["job"].as_str().unwrap(),
            )
        })
        .collect();
    assert_eq!(
        by,
        [
            ("laser_box", "analysed", children[0].as_str()),
            ("odometry_runs", "analysed", children[1].as_str())
        ],
        "{j}"
    );
    // The constants of both groups are served, each from its child job.
    let cal = api.get(&format!("/v1/robots/{robot}/calibration")).json();
    let names: Vec<&str> = cal["constants"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["name"].as_str().unwrap())
        .collect();
    assert!(
        names.iter().any(|n| n.starts_with("laser."))
            && names.iter().any(|n| n.starts_with("odometry.")),
        "{cal}"
    );
}

/// Three worker processes on one PostgreSQL store and an API process without a worker; 30
/// jobs (3 robots), one worker SIGKILLed while it analyses and another stopped (SIGSTOP)
/// while it analyses until its job is taken over: every job ends done exactly once, each of
/// the two jobs is finished by another worker after its lease ran out, the stopped worker
/// notices when it resumes, no job writes a constant version twice, progress shows through
/// the API process, and a cancelled job is never run. The lease is short (4 s), so on a loaded
/// machine another job may be taken over from a worker that renewed too late: allowed, if
/// that worker noticed and stopped.
#[test]
fn three_workers_on_postgresql_one_killed_mid_job_every_job_done_once() {
    use std::collections::{BTreeMap, BTreeSet};
    let db = PgDatabase::new();
    let dir = tempdir();
    let data = dir.path().join("data");
    // A distance scale hidden in every trial, so every job re-estimates a constant.
    let files = trials_with(
        dir.path(),
        6,
        "fleet",
        "effects = [\"distance_scale:scale_pct=3\"]\n",
        "{ path = \"straight\", direction = \"forward\", length_m = 3.0, repeats = 2 }, \
         { path = \"straight\", direction = \"forward\", length_m = 7.0, repeats = 2 }",
        "",
    );
    let api = Server::start_with(&data, Some(&db.url), &["--no-worker"]);
    for f in &files {
        assert_eq!(upload(&api, f).status, 201);
    }
    let cancelled = post_job(&api, r#"{"all": true}"#).json()["job"]["id"]
        .as_str()
        .unwrap()
        .to_string();
    let r = api.request(
        "DELETE",
        &format!("/v1/jobs/{cancelled}"),
        Some(TEST_TOKEN),
        None,
        &[],
    );
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.bytes));
    assert_eq!(r.json()["job"]["status"], "cancelled");
    let jobs: Vec<String> = (0..30)
        .map(|i| {
            let r = post_job(&api, &format!(r#"{{"robot": "fleet-{}"}}"#, i % 3));
            assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.bytes));
            r.json()["job"]["id"].as_str().unwrap().to_string()
        })
        .collect();
    let lease = "4s";
    let mut workers: Vec<Option<Worker>> = (0..3)
        .map(|_| Some(Worker::start(&data, &db.url, lease)))
        .collect();
    // Kill the worker of a job seen analysing through the API process: stopped first
    // (SIGSTOP), then killed only if the job is still its, so the kill lands mid-job.
    let signal = |sig: &str, pid: u32| {
        let st = std::process::Command::new("kill")
            .args([sig, &pid.to_string()])
            .status()
            .unwrap();
        assert!(st.success(), "kill {sig} {pid}");
    };
    let t0 = Instant::now();
    // A job seen analysing, its worker (not `other`) stopped while the job is still its.
    let pause_one = |other: Option<u32>| loop {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "no job was seen running"
        );
        std::thread::sleep(Duration::from_millis(20));
        let js = api.get("/v1/jobs").json()["jobs"]
            .as_array()
            .unwrap()
            .clone();
        let Some(j) = js.iter().find(|j| {
            j["status"] == "running"
                && j["stage"].as_str().unwrap_or("").starts_with("analysing")
                && Some(worker_pid(j)) != other
        }) else {
            continue;
        };
        let id = j["id"].as_str().unwrap().to_string();
        let worker = j["worker"].as_str().unwrap().to_string();
        let pid = worker_pid(j);
        signal("-STOP", pid);
        let now = api.get(&format!("/v1/jobs/{id}")).json()["job"].clone();
        if now["status"] == "running" && now["worker"] == worker.as_str() {
            break (
                id,
                pid,
                now["progress"].as_f64().unwrap(),
                now["attempts"].as_i64().unwrap(),
            );
        }
        signal("-CONT", pid);
    };
    let (victim_job, victim_pid, progress_seen, victim_attempt) = pause_one(None);
    assert!(
        progress_seen > 0.0 && progress_seen < 1.0,
        "progress {progress_seen} of a running job"
    );
    let k = workers
        .iter()
        .position(|w| w.as_ref().unwrap().child.id() == victim_pid)
        .expect("the job's worker is one of ours");
    let mut victim = workers[k].take().unwrap();
    victim.child.kill().unwrap(); // SIGKILL
    victim.child.wait().unwrap();
    // A second worker stopped mid-job until its lease has run out and another worker has
    // taken the job over, then let go: it must notice and write nothing more of that job.
    let (stale_job, stale_pid, _, stale_attempt) = pause_one(Some(victim_pid));
    let t = Instant::now();
    loop {
        let j = api.get(&format!("/v1/jobs/{stale_job}")).json()["job"].clone();
        if j["attempts"].as_i64().unwrap() > stale_attempt && worker_pid(&j) != stale_pid {
            break;
        }
        assert!(
            t.elapsed() < Duration::from_secs(120),
            "{stale_job} was not taken over: {j}"
        );
        std::thread::sleep(Duration::from_millis(50));
    }
    signal("-CONT", stale_pid);
    // The others drain the queue, the killed job included once its lease has run out.
    for w in workers.iter_mut().flatten() {
        let t = Instant::now();
        loop {
            if let Some(st) = w.child.try_wait().unwrap() {
                assert!(st.success(), "worker: {st}\n{}", w.log.lock().unwrap());
                break;
            }
            assert!(
                t.elapsed() < Duration::from_secs(300),
                "a worker did not drain: {}",
                w.log.lock().unwrap()
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }
    let all: BTreeMap<String, serde_json::Value> = api.get("/v1/jobs").json()["jobs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|j| (j["id"].as_str().unwrap().to_string(), j.clone()))
        .collect();
    let logs: Vec<String> = workers
        .iter()
        .flatten()
        .map(|w| w.log.lock().unwrap().clone())
        .chain([victim.log.lock().unwrap().clone()])
        .collect();
    assert_eq!(all[&cancelled]["status"], "cancelled");
    assert!(
        logs.iter()
            .all(|l| !l.contains(&format!("job {cancelled}:"))),
        "the cancelled job ran"
    );
    let mut late_renewals = 0;
    for id in &jobs {
        let j = &all[id];
        assert_eq!(j["status"], "done", "job {id}: {j}");
        let finished: usize = logs
            .iter()
            .map(|l| l.matches(&format!("job {id}: finished")).count())
            .sum();
        assert_eq!(finished, 1, "job {id} finished {finished} times");
        let attempts = j["attempts"].as_i64().unwrap();
        if *id == victim_job || *id == stale_job {
            let lost_in = if *id == victim_job {
                victim_attempt
            } else {
                stale_attempt
            };
            assert!(attempts > lost_in, "{j}");
            let by = worker_pid(j);
            assert!(
                by != victim_pid && by != stale_pid,
                "job {id} was finished by the worker that lost it"
            );
        } else if attempts > 1 {
            // On a loaded machine a worker may miss its renewals for a whole (short) lease:
            // the job is then taken over, which is right, and the worker that lost it must
            // have noticed and stopped.
            assert!(
                logs.iter()
                    .any(|l| l.contains(&format!("job {id}: stopped"))),
                "job {id} ran {attempts} times and no worker stopped it: {j}"
            );
            late_renewals += 1;
        }
    }
    // Every constant version was written by one job, once; every job re-estimated each
    // constant of its robot once.
    let mut versions = 0;
    for robot in ["fleet-0", "fleet-1", "fleet-2"] {
        let cal = api.get(&format!("/v1/robots/{robot}/calibration")).json();
        let names: Vec<String> = cal["constants"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c["name"].as_str().unwrap().to_string())
            .collect();
        assert!(!names.is_empty(), "{robot}: no constants");
        for name in names {
            let h = api
                .get(&format!("/v1/robots/{robot}/calibration/{name}/history"))
                .json();
            let by_job: Vec<String> = h["versions"]
                .as_array()
                .unwrap()
                .iter()
                .map(|v| v["provenance"]["job_id"].as_str().unwrap().to_string())
                .collect();
            let distinct: BTreeSet<&String> = by_job.iter().collect();
            assert_eq!(distinct.len(), by_job.len(), "{robot} {name}: {by_job:?}");
            versions += by_job.len();
            let drift_jobs: Vec<&str> = h["drift"]
                .as_array()
                .unwrap()
                .iter()
                .map(|d| d["job_id"].as_str().unwrap())
                .collect();
            assert_eq!(drift_jobs.len(), 10, "{robot} {name}: {drift_jobs:?}");
        }
    }
    let stale_log = workers
        .iter()
        .flatten()
        .find(|w| w.child.id() == stale_pid)
        .map(|w| w.log.lock().unwrap().clone())
        .expect("the stopped worker is one of ours");
    assert!(
        stale_log.contains(&format!("job {stale_job}: stopped")),
        "the worker that lost {stale_job} did not notice: {stale_log}"
    );
    let retaken = logs
        .iter()
        .any(|l| l.contains(&format!("job {victim_job}: started (attempt 2)")));
    assert!(retaken, "no worker took over {victim_job}: {logs:?}");
    eprintln!(
        "3 workers, 30 jobs, worker {victim_pid} SIGKILLed during {victim_job} (progress {progress_seen:.2}), worker {stale_pid} stopped during {stale_job} until it was taken over; lease {lease}; {late_renewals} other job(s) taken over after late renewals; {:.1} s in all; every job done once, {versions} constant versions, none twice",
        t0.elapsed().as_secs_f64()
    );
}

/// The two-sphere marker demo trial (11.8 MB), recorded into `dir`: large enough for a
/// multipart upload (parts of 8 MiB).
fn multipart_marker_trial(dir: &std::path::Path) -> Vec<u8> {
    let path = dir.join("marker.mcap");
    record_demo("marker_sphere", &path);
    let marker = std::fs::read(&path).unwrap();
    assert!(
        marker.len() > 9 << 20,
        "{} bytes: too small for a multipart upload",
        marker.len()
    );
    marker
}

/// Recordings in S3-compatible object storage: a real S3 server (moto's, on loopback) behind
/// `FIELDCAL_STORAGE=s3://…`. A camera trial large enough for a multipart upload is stored as
/// one object and no local copy; the same bytes again are deduplicated by their hash; a
/// refused upload (cut mid-way, past its first part) leaves no object, no row and no spool;
/// the analysis reads the object by ranged requests (the summary, then its chunks), each byte
/// about once; and a service killed and started again loses nothing it had committed.
#[test]
fn recordings_in_s3_are_stored_once_read_by_ranges_and_kept_across_a_restart() {
    let s3 = S3Server::start("fieldcal-test");
    let env = s3.env("fleet");
    let dir = tempdir();
    let data = dir.path().join("data");
    let marker = multipart_marker_trial(dir.path());
    let odometry = dir.path().join("odometry.mcap");
    simulate("odometry_runs", 6, &[], &odometry);
    let odometry = std::fs::read(&odometry).unwrap();
    let s = Server::start_env(&data, None, &env);
    assert!(
        s.log
            .lock()
            .unwrap()
            .contains("recordings:  s3://fieldcal-test/fleet"),
        "{}",
        s.log.lock().unwrap()
    );
    let objects = || s3.list("fleet/recordings/");
    // Stored as one object (in parts), nothing of it on the local disk.
    let r = upload(&s, &marker);
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.bytes));
    let row = r.json()["recording"].clone();
    let key = format!("fleet/{}", row["path"].as_str().unwrap());
    assert_eq!(objects(), vec![(key.clone(), marker.len() as u64)]);
    assert!(
        s3.requests("?uploads", 200) >= 1,
        "no multipart upload: {}",
        s3.log.lock().unwrap()
    );
    assert!(!data.join("recordings").exists());
    // The same bytes again: the stored one, no second object.
    let r = upload(&s, &marker);
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.bytes));
    assert_eq!(r.json()["recording"]["id"], row["id"]);
    // (Its multipart upload, begun while it streamed in, is aborted.)
    let aborted = |n: usize| {
        let t0 = Instant::now();
        while s3.requests("uploadId=", 204) < n && t0.elapsed() < Duration::from_secs(10) {
            std::thread::sleep(Duration::from_millis(100));
        }
        s3.requests("uploadId=", 204) >= n
    };
    assert!(aborted(1), "{}", s3.log.lock().unwrap());
    // Cut after its first part: refused, and its multipart upload aborted too.
    let r = upload(&s, &marker[..9 << 20]);
    assert_eq!(r.status, 422, "{}", String::from_utf8_lossy(&r.bytes));
    assert!(
        aborted(2),
        "the refused upload's parts were not aborted: {}",
        s3.log.lock().unwrap()
    );
    let r = upload(&s, &odometry);
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.bytes));
    let odometry_robot = r.json()["recording"]["robot"].as_str().unwrap().to_string();
    let keys: Vec<String> = objects().into_iter().map(|(k, _)| k).collect();
    assert_eq!(keys.len(), 2, "{keys:?}");
    assert_eq!(
        std::fs::read_dir(data.join("incoming")).unwrap().count(),
        0,
        "a spool was left"
    );
    // The analysis reads the object by ranges.
    let ranged_before = s3.requests(&key, 206);
    let r = post_job(&s, r#"{"robot": "capra-1"}"#);
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.bytes));
    let job = wait_job(&s, r.json()["job"]["id"].as_str().unwrap(), 600);
    assert_eq!(job["status"], "done", "{job}");
    // The kind comes from the summary alone; the marker domain then reads the images twice
    // by design (an index, then detection streamed in batches, so memory stays bounded).
    let reads = &job["result"]["object_store_reads"];
    let read = reads["bytes"].as_u64().unwrap();
    assert!(
        read > 3 * marker.len() as u64 / 2 && read < 2 * marker.len() as u64 + (1 << 20),
        "{reads}: not the recording read twice and the summary once"
    );
    let ranged = s3.requests(&key, 206) - ranged_before;
    assert!(
        ranged >= 4,
        "{ranged} ranged reads of {key}: {}",
        s3.log.lock().unwrap()
    );
    let served = |s: &Server, robot: &str| {
        let mut names: Vec<String> = s.get(&format!("/v1/robots/{robot}/calibration")).json()
            ["constants"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| c["name"].as_str().unwrap().to_string())
            .collect();
        names.sort();
        names
    };
    let marker_constants = served(&s, "capra-1");
    assert!(!marker_constants.is_empty());
    let rows = s.get("/v1/recordings").json()["recordings"].clone();
    // Killed and started again: every committed recording and constant is still there, and
    // the next job reads from the store as before.
    s.kill();
    // The analyses' tables are in the object store too: with this machine's copies gone, the
    // API still serves them (as an API process on another machine would).
    std::fs::remove_dir_all(data.join("analyses")).unwrap();
    let s = Server::start_env(&data, None, &env);
    assert_eq!(s.get("/v1/recordings").json()["recordings"], rows);
    assert_eq!(served(&s, "capra-1"), marker_constants);
    let listed = s.get("/v1/tables").json()["tables"].clone();
    let table = listed
        .as_array()
        .unwrap()
        .iter()
        .find(|t| t["robot"] == "capra-1")
        .unwrap_or_else(|| panic!("no table of capra-1: {listed}"));
    let name = table["name"].as_str().unwrap();
    for format in ["parquet", "csv"] {
        let r = s.get(&format!("/v1/tables/{name}?robot=capra-1&format={format}"));
        assert_eq!(
            r.status,
            200,
            "{format}: {}",
            String::from_utf8_lossy(&r.bytes)
        );
        assert!(r.bytes.len() > 8, "{format}");
    }
    assert!(
        !data.join("analyses").exists(),
        "served from the cache, not the worker's folder"
    );
    assert!(data.join("cache/analyses").exists());
    assert_eq!(objects().len(), 2);
    let r = post_job(&s, &format!(r#"{{"robot": "{odometry_robot}"}}"#));
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.bytes));
    let job = wait_job(&s, r.json()["job"]["id"].as_str().unwrap(), 600);
    assert_eq!(job["status"], "done", "{job}");
    // One pass of the odometry domain: its chunks once (the message indexes between them are
    // not read), plus the summary.
    let read = job["result"]["object_store_reads"]["bytes"]
        .as_u64()
        .unwrap();
    let size = odometry.len() as u64;
    assert!(
        read > size / 2 && read < size + (256 << 10),
        "{read} bytes read of {size}"
    );
}

/// An S3 server SIGKILLed and started again loses nothing fieldcal committed (s3rver, which
/// keeps its objects on disk; moto keeps them in memory): the recordings uploaded before the
/// kill, one of them in parts, are listed with their sizes after it, a job of everything
/// reads them by ranged requests from the restarted server and serves both robots'
/// constants, and an upload after the restart is stored and deduplicated as before.
#[test]
fn an_s3_server_killed_and_started_again_loses_nothing_committed() {
    let dir = tempdir();
    let mut s3 = DiskS3Server::start("fieldcal-disk", &dir.path().join("s3"));
    let env = s3.env("night");
    let data = dir.path().join("data");
    let marker = multipart_marker_trial(dir.path());
    let laser = dir.path().join("laser.mcap");
    simulate(
        "laser_box",
        31,
        &["incidence_bias:bias_at_60deg_m=0.012"],
        &laser,
    );
    let laser = std::fs::read(&laser).unwrap();
    let odometry = dir.path().join("odometry.mcap");
    simulate(
        "odometry_runs",
        32,
        &["distance_scale:scale_pct=2.5"],
        &odometry,
    );
    let odometry = std::fs::read(&odometry).unwrap();
    let s = Server::start_env(&data, None, &env);
    let mut keys = Vec::new();
    for bytes in [&marker, &laser] {
        let r = upload(&s, bytes);
        assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.bytes));
        keys.push(format!(
            "night/{}",
            r.json()["recording"]["path"].as_str().unwrap()
        ));
    }
    assert!(
        s3.requests("uploadId=", 200) >= 2,
        "the marker trial was not uploaded in parts: {}",
        s3.log.lock().unwrap()
    );
    let before = s3.list("night/recordings/");
    let mut expect = vec![
        (keys[0].clone(), marker.len() as u64),
        (keys[1].clone(), laser.len() as u64),
    ];
    expect.sort();
    assert_eq!(before, expect);

    s3.kill_and_restart();
    assert_eq!(
        s3.list("night/recordings/"),
        before,
        "the restarted server lost objects"
    );
    let ranged_before = s3.requests(&keys[0], 206);
    let r = post_job(&s, r#"{"all": true}"#);
    assert_eq!(r.status, 202, "{}", String::from_utf8_lossy(&r.bytes));
    let job = wait_job(&s, r.json()["job"]["id"].as_str().unwrap(), 600);
    assert_eq!(job["status"], "done", "{job}\n{}", s.log.lock().unwrap());
    let analysed: Vec<&str> = job["result"]["groups"]
        .as_array()
        .unwrap()
        .iter()
        .filter(|g| g["status"] == "analysed")
        .map(|g| g["kind"].as_str().unwrap())
        .collect();
    assert_eq!(analysed, ["laser_box", "marker_sphere"], "{job}");
    assert!(
        s3.requests(&keys[0], 206) - ranged_before >= 4,
        "the marker trial was not read by ranges after the restart: {}",
        s3.log.lock().unwrap()
    );
    for robot in ["capra-1", "sim-field-1"] {
        let cal = s.get(&format!("/v1/robots/{robot}/calibration")).json();
        assert!(
            !cal["constants"].as_array().unwrap().is_empty(),
            "{robot}: {cal}"
        );
    }
    // After the restart: a new recording is stored, the same bytes again are the stored one.
    let r = upload(&s, &odometry);
    assert_eq!(r.status, 201, "{}", String::from_utf8_lossy(&r.bytes));
    let r = upload(&s, &laser);
    assert_eq!(r.status, 200, "{}", String::from_utf8_lossy(&r.bytes));
    assert_eq!(s3.list("night/recordings/").len(), 3);
    assert!(!data.join("recordings").exists(), "a local copy was kept");
}
