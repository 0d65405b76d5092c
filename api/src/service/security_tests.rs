//! The security review (docs/service.md, "Security"): one test per point, against the real
//! router and accept loop on a loopback port, spoken to with a raw HTTP/1.1 client (so a
//! half-sent request is possible).

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use fieldcal_analysis::domain::Registry;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

use super::http::{self, AppState, MAX_JSON_BODY};
use super::store::{RecordingRow, Store};
use super::Config;

const TOKEN: &str = "security-review-token-0123456789";

struct Running {
    addr: SocketAddr,
    state: Arc<AppState>,
    data: PathBuf,
    _dir: tempfile::TempDir,
    _stop: tokio::sync::oneshot::Sender<()>,
}

async fn start(header_read_timeout: Duration, body_timeout: Duration) -> Running {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let store = Store::open(None, &data).await.unwrap();
    let state = Arc::new(AppState {
        store,
        registry: Arc::new(Registry::builtin()),
        storage: super::storage::Storage::local(&data),
        token: TOKEN.into(),
        max_upload_bytes: 1 << 20,
        body_timeout,
        wake: Arc::new(tokio::sync::Notify::new()),
    });
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    let (stop, stopped) = tokio::sync::oneshot::channel::<()>();
    tokio::spawn(http::serve(
        listener,
        http::router(state.clone()),
        header_read_timeout,
        async {
            let _ = stopped.await;
        },
    ));
    Running {
        addr,
        state,
        data,
        _dir: dir,
        _stop: stop,
    }
}

/// Generous timeouts, for the tests that are not about them.
async fn start_default() -> Running {
    start(Duration::from_secs(10), Duration::from_secs(10)).await
}

#[derive(Debug)]
struct Reply {
    status: u16,
    headers: Vec<(String, String)>,
    body: Vec<u8>,
}

impl Reply {
    fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k.eq_ignore_ascii_case(name))
            .map(|(_, v)| v.as_str())
    }
    fn json(&self) -> serde_json::Value {
        serde_json::from_slice(&self.body).unwrap_or_else(|e| {
            panic!(
                "not JSON ({e}): {} {}",
                self.status,
                String::from_utf8_lossy(&self.body)
            )
        })
    }
    fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }
}

/// A request's bytes; `Connection: close`, and `Content-Length` when there is a body.
fn request(method: &str, target: &str, headers: &[(&str, &str)], body: &[u8]) -> Vec<u8> {
    let mut r =
        format!("{method} {target} HTTP/1.1\r\nHost: fieldcal.test\r\nConnection: close\r\n");
    for (k, v) in headers {
        r += &format!("{k}: {v}\r\n");
    }
    if !body.is_empty()
        && !headers
            .iter()
            .any(|(k, _)| k.eq_ignore_ascii_case("content-length"))
    {
        r += &format!("Content-Length: {}\r\n", body.len());
    }
    r += "\r\n";
    let mut bytes = r.into_bytes();
    bytes.extend_from_slice(body);
    bytes
}

fn find(hay: &[u8], needle: &[u8]) -> Option<usize> {
    hay.windows(needle.len()).position(|w| w == needle)
}

/// Read more of a reply into `buf`; the number of bytes read (0 at the end).
async fn more(c: &mut TcpStream, buf: &mut Vec<u8>) -> usize {
    let mut tmp = [0u8; 16384];
    let n = tokio::time::timeout(Duration::from_secs(10), c.read(&mut tmp))
        .await
        .expect("a reply within 10 s")
        .expect("reading the reply");
    buf.extend_from_slice(&tmp[..n]);
    n
}

/// Read one final response (1xx skipped); panics when the connection closes first.
async fn read_reply(c: &mut TcpStream) -> Reply {
    let mut buf = Vec::new();
    loop {
        let Some(end) = find(&buf, b"\r\n\r\n") else {
            assert!(
                more(c, &mut buf).await > 0,
                "closed before a reply: {:?}",
                String::from_utf8_lossy(&buf)
            );
            continue;
        };
        let head = String::from_utf8_lossy(&buf[..end]).into_owned();
        let mut lines = head.split("\r\n");
        let status: u16 = lines
            .next()
            .unwrap()
            .split(' ')
            .nth(1)
            .unwrap()
            .parse()
            .unwrap();
        let headers: Vec<(String, String)> = lines
            .filter_map(|l| l.split_once(':'))
            .map(|(k, v)| (k.trim().to_string(), v.trim().to_string()))
            .collect();
        buf.drain(..end + 4);
        if status < 200 {
            continue;
        }
        let mut reply = Reply {
            status,
            headers,
            body: Vec::new(),
        };
        if let Some(len) = reply
            .header("content-length")
            .map(|v| v.parse::<usize>().unwrap())
        {
            while buf.len() < len {
                assert!(more(c, &mut buf).await > 0, "closed within the body");
            }
            buf.truncate(len);
        } else if reply
            .header("transfer-encoding")
            .is_some_and(|v| v.contains("chunked"))
        {
            while find(&buf, b"0\r\n\r\n").is_none() {
                assert!(more(c, &mut buf).await > 0, "closed within the body");
            }
            let mut body = Vec::new();
            let mut rest = &buf[..];
            loop {
                let eol = find(rest, b"\r\n").unwrap();
                let n =
                    usize::from_str_radix(std::str::from_utf8(&rest[..eol]).unwrap().trim(), 16)
                        .unwrap();
                if n == 0 {
                    break;
                }
                body.extend_from_slice(&rest[eol + 2..eol + 2 + n]);
                rest = &rest[eol + 2 + n + 2..];
            }
            buf = body;
        } else {
            while more(c, &mut buf).await > 0 {}
        }
        reply.body = buf;
        return reply;
    }
}

async fn exchange(addr: SocketAddr, raw: &[u8]) -> Reply {
    let mut c = TcpStream::connect(addr).await.unwrap();
    c.write_all(raw).await.unwrap();
    read_reply(&mut c).await
}

async fn get(addr: SocketAddr, target: &str) -> Reply {
    exchange(addr, &request("GET", target, &[], b"")).await
}

async fn post_job(addr: SocketAddr, token: Option<&str>, body: &[u8]) -> Reply {
    let auth = token.map(|t| format!("Bearer {t}"));
    let mut headers = vec![("Content-Type", "application/json")];
    if let Some(a) = &auth {
        headers.push(("Authorization", a.as_str()));
    }
    exchange(addr, &request("POST", "/v1/jobs", &headers, body)).await
}

/// Wait for the server to close the connection (EOF or reset); how long it took.
async fn until_closed(c: &mut TcpStream, started: Instant) -> Duration {
    let mut tmp = [0u8; 4096];
    loop {
        match tokio::time::timeout(Duration::from_secs(5), c.read(&mut tmp)).await {
            Err(_) => panic!("the server kept the connection open for 5 s"),
            Ok(Ok(0)) | Ok(Err(_)) => return started.elapsed(),
            Ok(Ok(_)) => {} // a 408 or similar before the close is fine
        }
    }
}

fn files_under(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut todo = vec![dir.to_path_buf()];
    while let Some(d) = todo.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            if e.path().is_dir() {
                todo.push(e.path());
            } else {
                out.push(e.path());
            }
        }
    }
    out.sort();
    out
}

// 1. The token compare.

#[tokio::test]
async fn the_token_compare_accepts_the_token_only() {
    use http::token_matches;
    assert!(token_matches(TOKEN, TOKEN));
    let mut other = TOKEN.to_string().into_bytes();
    other[5] ^= 1;
    assert!(
        !token_matches(std::str::from_utf8(&other).unwrap(), TOKEN),
        "same length, one bit off"
    );
    assert!(!token_matches(&TOKEN[..TOKEN.len() - 1], TOKEN), "a prefix");
    assert!(!token_matches(&format!("{TOKEN}x"), TOKEN), "longer");
    assert!(!token_matches("", TOKEN), "empty");
    assert!(!token_matches("", ""), "an empty token never matches");
    // Through the router: 401 (without echoing what was sent) for all but the token.
    let s = start_default().await;
    for wrong in [
        &TOKEN[..TOKEN.len() - 1],
        &format!("{TOKEN}x"),
        "guess-guess-guess-guess",
    ] {
        let r = post_job(s.addr, Some(wrong), br#"{"all": true}"#).await;
        assert_eq!(
            (r.status, r.json()["field"].as_str()),
            (401, Some("Authorization"))
        );
        assert!(!r.text().contains(wrong), "{}", r.text());
    }
    let r = post_job(s.addr, Some(TOKEN), br#"{"all": true}"#).await;
    assert_eq!(r.status, 202, "{}", r.text());
}

// 2. Tokens never logged.

#[test]
fn no_token_is_printed_or_formatted() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = Config {
        data_dir: dir.path().join("data"),
        ..Config::default()
    };
    // First start: a token is generated; the notice names its file, not the token.
    let (token, notice) = cfg.token_and_notice().unwrap();
    let notice = notice.expect("a notice at the first start");
    let path = dir.path().join("data/token");
    assert!(token.len() >= 32);
    assert!(
        !notice.contains(&token),
        "the notice prints the token: {notice}"
    );
    assert!(notice.contains(&path.display().to_string()), "{notice}");
    assert_eq!(std::fs::read_to_string(&path).unwrap().trim(), token);
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        let mode = std::fs::metadata(&path).unwrap().permissions().mode() & 0o777;
        assert_eq!(
            mode, 0o600,
            "the token file is readable by others: {mode:o}"
        );
    }
    assert_eq!(
        cfg.token_and_notice().unwrap(),
        (token.clone(), None),
        "read back, silently"
    );
    // The startup lines say where the token comes from, never what it is.
    let addr: SocketAddr = "127.0.0.1:8080".parse().unwrap();
    let banner = super::startup_message(
        &cfg,
        addr,
        "sqlite",
        &super::storage::Storage::local(&cfg.data_dir),
    );
    assert!(
        !banner.contains(&token) && banner.contains(&path.display().to_string()),
        "{banner}"
    );
    assert!(
        banner.starts_with("fieldcal service on http://127.0.0.1:8080 "),
        "{banner}"
    );
    let configured = Config {
        token: Some(TOKEN.into()),
        database_url: Some("postgres://calib:db-secret-pw@db.example/fieldcal".into()),
        ..cfg.clone()
    };
    let banner = super::startup_message(
        &configured,
        addr,
        "postgres",
        &super::storage::Storage::local(&configured.data_dir),
    );
    assert!(
        !banner.contains(TOKEN) && banner.contains("configured"),
        "{banner}"
    );
    // Nor does a config file's parse error quote the line it is on.
    let bad = dir.path().join("bad.toml");
    std::fs::write(
        &bad,
        format!("listen = \"127.0.0.1:8080\"\ntoken = {TOKEN}\n"),
    )
    .unwrap();
    let e = format!("{:#}", Config::load(Some(&bad)).unwrap_err());
    assert!(!e.contains(TOKEN) && e.contains("line 2"), "{e}");
    // Nor does a debug print of the configuration.
    let debug = format!("{configured:?}");
    assert!(
        !debug.contains(TOKEN) && !debug.contains("db-secret-pw"),
        "{debug}"
    );
    assert_eq!(
        configured.token_and_notice().unwrap(),
        (TOKEN.to_string(), None)
    );
}

// 3. Slow clients.

#[tokio::test]
async fn a_client_that_does_not_finish_its_headers_is_disconnected() {
    let timeout = Duration::from_millis(300);
    let s = start(timeout, Duration::from_secs(10)).await;
    // Half a request head, then nothing.
    let mut half = TcpStream::connect(s.addr).await.unwrap();
    let started = Instant::now();
    half.write_all(b"GET /v1/openapi.json HTTP/1.1\r\nHost: fieldcal.test\r\nX-Slow: ")
        .await
        .unwrap();
    // Meanwhile a complete request is served as usual.
    assert_eq!(get(s.addr, "/v1/openapi.json").await.status, 200);
    let took = until_closed(&mut half, started).await;
    assert!(
        took >= Duration::from_millis(250) && took < Duration::from_secs(3),
        "closed after {took:?} (header-read timeout {timeout:?})"
    );
    // A connection that sends nothing at all is closed the same way.
    let mut idle = TcpStream::connect(s.addr).await.unwrap();
    let took = until_closed(&mut idle, Instant::now()).await;
    assert!(
        took < Duration::from_secs(3),
        "idle connection closed after {took:?}"
    );
}

#[tokio::test]
async fn a_json_body_that_does_not_arrive_in_time_is_a_408() {
    let timeout = Duration::from_millis(300);
    let s = start(Duration::from_secs(10), timeout).await;
    let mut c = TcpStream::connect(s.addr).await.unwrap();
    let auth = format!("Bearer {TOKEN}");
    let raw = request(
        "POST",
        "/v1/jobs",
        &[("Authorization", &auth), ("Content-Length", "100")],
        br#"{"all": true"#,
    );
    let started = Instant::now();
    c.write_all(&raw).await.unwrap();
    let r = read_reply(&mut c).await;
    let took = started.elapsed();
    assert_eq!(
        (r.status, r.json()["field"].as_str()),
        (408, Some("body")),
        "{}",
        r.text()
    );
    assert!(
        took >= Duration::from_millis(250) && took < Duration::from_secs(3),
        "408 after {took:?} (body timeout {timeout:?})"
    );
    assert!(
        s.state.store.jobs().await.unwrap().is_empty(),
        "a job was queued"
    );
}

#[tokio::test]
async fn an_upload_that_stalls_is_a_408_and_leaves_nothing() {
    let s = start(Duration::from_secs(10), Duration::from_millis(300)).await;
    let mut c = TcpStream::connect(s.addr).await.unwrap();
    let auth = format!("Bearer {TOKEN}");
    let raw = request(
        "POST",
        "/v1/recordings",
        &[("Authorization", &auth), ("Content-Length", "100000")],
        &[0x89u8; 1000],
    );
    c.write_all(&raw).await.unwrap();
    let r = read_reply(&mut c).await;
    assert_eq!(
        (r.status, r.json()["field"].as_str()),
        (408, Some("body")),
        "{}",
        r.text()
    );
    assert!(s.state.store.recordings(None).await.unwrap().is_empty());
    let left: Vec<_> = files_under(&s.data)
        .into_iter()
        .filter(|p| p.extension().is_some_and(|x| x == "part"))
        .collect();
    assert!(left.is_empty(), "the stalled upload left {left:?}");
}

#[tokio::test]
async fn an_upload_refused_mid_body_is_answered_within_one_body_timeout_however_the_client_trickles(
) {
    // A chunked upload (no Content-Length) passes the 1 MiB limit, then the client keeps
    // sending a byte every 100 ms, each well inside the 400 ms body timeout: the drain of
    // the refused rest stops after one body timeout in all, and the 413 comes then.
    let s = start(Duration::from_secs(10), Duration::from_millis(400)).await;
    let c = TcpStream::connect(s.addr).await.unwrap();
    let std = c.into_std().unwrap();
    let mut w = TcpStream::from_std(std.try_clone().unwrap()).unwrap();
    let mut c = TcpStream::from_std(std).unwrap();
    let auth = format!("Bearer {TOKEN}");
    let mut raw = request(
        "POST",
        "/v1/recordings",
        &[("Authorization", &auth), ("Transfer-Encoding", "chunked")],
        &[],
    );
    for _ in 0..18 {
        raw.extend_from_slice(format!("{:x}\r\n", 64 << 10).as_bytes());
        raw.extend_from_slice(&[0x89u8; 64 << 10]);
        raw.extend_from_slice(b"\r\n");
    }
    w.write_all(&raw).await.unwrap();
    let trickling = Instant::now();
    let trickle = tokio::spawn(async move {
        // Up to 10 s of trickling; ends early once the server stops reading.
        for _ in 0..100 {
            tokio::time::sleep(Duration::from_millis(100)).await;
            if w.write_all(b"1\r\nx\r\n").await.is_err() {
                break;
            }
        }
    });
    let r = read_reply(&mut c).await;
    let waited = trickling.elapsed();
    assert_eq!(
        (r.status, r.json()["field"].as_str()),
        (413, Some("body")),
        "{}",
        r.text()
    );
    assert!(
        waited < Duration::from_secs(3),
        "the 413 came {waited:?} after the client began trickling"
    );
    trickle.abort();
    assert!(s.state.store.recordings(None).await.unwrap().is_empty());
}

// 4. Body limits.

#[tokio::test]
async fn a_json_body_over_the_limit_is_a_413_in_json() {
    let s = start_default().await;
    // Announced: refused before the body is sent (the client waits for 100-continue).
    let auth = format!("Bearer {TOKEN}");
    let len = (MAX_JSON_BODY + 1).to_string();
    let raw = request(
        "POST",
        "/v1/jobs",
        &[
            ("Authorization", &auth),
            ("Content-Length", &len),
            ("Expect", "100-continue"),
        ],
        b"",
    );
    let r = exchange(s.addr, &raw).await;
    assert_eq!(
        (r.status, r.json()["field"].as_str()),
        (413, Some("body")),
        "{}",
        r.text()
    );
    // Not announced (chunked): counted while read.
    let chunks = |n: usize| {
        let piece = vec![b' '; 64 * 1024];
        let mut left = n;
        let mut out = Vec::new();
        while left > 0 {
            let k = left.min(piece.len());
            out.push(Ok::<_, std::io::Error>(piece[..k].to_vec()));
            left -= k;
        }
        axum::body::Body::from_stream(futures_util::stream::iter(out))
    };
    let headers = axum::http::HeaderMap::new();
    let e = http::read_json_body(&s.state, &headers, chunks(MAX_JSON_BODY + 1))
        .await
        .expect_err("over the limit");
    assert_eq!(e.status(), axum::http::StatusCode::PAYLOAD_TOO_LARGE);
    let body = http::read_json_body(&s.state, &headers, chunks(MAX_JSON_BODY))
        .await
        .expect("at the limit");
    assert_eq!(body.len(), MAX_JSON_BODY);
    assert!(s.state.store.jobs().await.unwrap().is_empty());
}

// 5. Names that try path traversal or SQL injection.

#[tokio::test]
async fn names_that_try_traversal_or_sql_injection_are_a_400_and_touch_nothing() {
    let s = start_default().await;
    let row = RecordingRow {
        id: "ab".repeat(32),
        robot: "r1".into(),
        kind: "odometry_runs".into(),
        trial_id: "t1".into(),
        start_ns: None,
        end_ns: None,
        size_bytes: 1,
        status: "valid".into(),
        path: "recordings/x.mcap".into(),
        uploaded_at: super::store::now(),
    };
    assert!(s
        .state
        .store
        .insert_recording(&row, &serde_json::json!({}))
        .await
        .unwrap());
    let before = files_under(&s.data);
    // URL-encoded as a client would send them (the router decodes path and query).
    let evil = [
        "..",
        "%2e%2e",
        "%2E%2E%2F%2E%2E%2Fetc%2Fpasswd",
        "..%2F..%2Fdata",
        "%2Fetc%2Fpasswd",
        "a%00b",
        "..%5C..%5Cwindows",
        "a%5Cb",
        "%27%3B%20DROP%20TABLE%20recordings%3B%20--",
        "r1%27%20OR%20%271%27%3D%271",
    ];
    for v in evil {
        for (target, field) in [
            (format!("/v1/robots/{v}/calibration"), "robot"),
            (format!("/v1/robots/r1/calibration/{v}"), "name"),
            (
                format!("/v1/robots/{v}/calibration/odometry.x/history"),
                "robot",
            ),
            (format!("/v1/robots/r1/calibration/{v}/history"), "name"),
            (format!("/v1/tables/{v}"), "name"),
            (format!("/v1/tables/odometry_runs?robot={v}"), "robot"),
            (format!("/v1/recordings/{v}"), "id"),
            (format!("/v1/recordings?robot={v}"), "robot"),
            (format!("/v1/jobs/{v}"), "id"),
            (format!("/v1/findings?robot={v}"), "robot"),
        ] {
            let r = get(s.addr, &target).await;
            assert_eq!(
                (r.status, r.json()["field"].as_str()),
                (400, Some(field)),
                "GET {target}: {}",
                r.text()
            );
        }
    }
    // A literal `..` segment reaches the router as it is.
    let r = get(s.addr, "/v1/robots/../calibration").await;
    assert_eq!(r.status, 400, "{}", r.text());
    // In a job's body.
    for (body, field) in [
        (r#"{"robot": "'; DROP TABLE recordings; --"}"#, "robot"),
        (r#"{"robot": "../../etc"}"#, "robot"),
        (r#"{"recordings": ["../recordings/x"]}"#, "recordings[0]"),
        (r#"{"recordings": ["' OR '1'='1"]}"#, "recordings[0]"),
    ] {
        let r = post_job(s.addr, Some(TOKEN), body.as_bytes()).await;
        assert_eq!(
            (r.status, r.json()["field"].as_str()),
            (400, Some(field)),
            "{body}: {}",
            r.text()
        );
    }
    // Below the HTTP checks the store binds every value: an injection is just a name.
    let store = &s.state.store;
    for name in [
        "'; DROP TABLE recordings; --",
        "r1' OR '1'='1",
        "r1\"; DELETE FROM recordings; --",
    ] {
        assert!(store.constants_in_force(name).await.unwrap().is_empty());
        assert!(store.recordings(Some(name)).await.unwrap().is_empty());
        assert!(store.constant_history(name, name).await.unwrap().is_empty());
    }
    // Nothing was touched: the row, no job, no file.
    assert_eq!(store.recordings(None).await.unwrap().len(), 1);
    assert!(store.jobs().await.unwrap().is_empty());
    assert_eq!(files_under(&s.data), before);
}

/// SQL text is never built from values: every `format!` that makes a query interpolates only
/// the column lists and the shared prefix (values go through `.bind`).
#[test]
fn the_store_builds_sql_only_from_constants() {
    let allowed = [
        "RECORDING_COLS",
        "JOB_COLS",
        "CONSTANT_COLS",
        "CLAIMABLE",
        "UNFINISHED",
        "sql",
    ];
    let mut seen = 0;
    for (file, src) in [
        ("store.rs", include_str!("store.rs")),
        ("jobs.rs", include_str!("jobs.rs")),
        ("http.rs", include_str!("http.rs")),
        ("mod.rs", include_str!("mod.rs")),
    ] {
        for part in src.split("query(&format!(").skip(1) {
            seen += 1;
            let start = part.find('"').expect("a literal") + 1;
            let len = part[start..].find('"').expect("its end");
            let text = &part[start..start + len];
            for piece in text.split('{').skip(1) {
                let name = &piece[..piece.find('}').expect("a closed placeholder")];
                assert!(
                    allowed.contains(&name),
                    "{file}: `{{{name}}}` in a query: {text}"
                );
            }
        }
        assert!(
            !src.contains("query(format!("),
            "{file}: a query built with format!"
        );
    }
    assert!(
        seen >= 8,
        "found only {seen} formatted queries; did the pattern change?"
    );
}

// 6. CORS closed.

#[tokio::test]
async fn cross_origin_requests_get_no_cors_headers() {
    let s = start_default().await;
    let origin = ("Origin", "https://attacker.example");
    let cors = |r: &Reply| -> Vec<String> {
        r.headers
            .iter()
            .filter(|(k, _)| k.to_ascii_lowercase().starts_with("access-control-"))
            .map(|(k, v)| format!("{k}: {v}"))
            .collect()
    };
    let r = exchange(s.addr, &request("GET", "/v1/openapi.json", &[origin], b"")).await;
    assert_eq!(r.status, 200);
    assert!(cors(&r).is_empty(), "{:?}", cors(&r));
    for target in ["/v1/jobs", "/v1/recordings", "/v1/robots/r1/calibration"] {
        let preflight = request(
            "OPTIONS",
            target,
            &[
                origin,
                ("Access-Control-Request-Method", "POST"),
                (
                    "Access-Control-Request-Headers",
                    "authorization, content-type",
                ),
            ],
            b"",
        );
        let r = exchange(s.addr, &preflight).await;
        assert!(
            !(200..300).contains(&r.status),
            "preflight {target}: {}",
            r.status
        );
        assert!(cors(&r).is_empty(), "preflight {target}: {:?}", cors(&r));
    }
}

// 7. No network address without a configured token.

#[test]
fn serve_refuses_a_non_loopback_address_without_a_configured_token() {
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .unwrap();
    let check = |listen: &str, token: Option<&str>| {
        let cfg = Config {
            listen: listen.into(),
            token: token.map(str::to_string),
            ..Config::default()
        };
        rt.block_on(cfg.check_serve()).map_err(|e| format!("{e:#}"))
    };
    for listen in ["127.0.0.1:0", "[::1]:0", "localhost:0", "127.0.0.2:0"] {
        assert_eq!(check(listen, None), Ok(()), "{listen}");
    }
    for listen in ["0.0.0.0:8080", "[::]:8080", "192.0.2.7:8080"] {
        let e = check(listen, None).expect_err(listen);
        assert!(
            e.contains(listen) && e.contains("FIELDCAL_TOKEN") && e.contains("token = "),
            "{e}"
        );
        assert_eq!(check(listen, Some(TOKEN)), Ok(()), "{listen} with a token");
    }
    // A configured token must be one: not blank, not short (also on loopback).
    for weak in ["", "   ", "short-token"] {
        let e = check("0.0.0.0:8080", Some(weak)).expect_err(weak);
        assert!(e.contains("shorter than"), "{e}");
        assert!(
            check("127.0.0.1:0", Some(weak)).is_err(),
            "{weak:?} on loopback"
        );
    }
    drop(rt);
    // `serve` itself stops before it creates anything.
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let cfg = Config {
        listen: "0.0.0.0:0".into(),
        data_dir: data.clone(),
        schedule: String::new(),
        ..Config::default()
    };
    let e = super::serve(cfg, Arc::new(Registry::builtin())).expect_err("refused");
    assert!(format!("{e:#}").contains("0.0.0.0:0"), "{e:#}");
    assert!(
        !data.exists(),
        "serve created the data directory before refusing"
    );
}

// The timeouts are configuration, with defaults.

#[test]
fn the_timeouts_are_read_from_the_config_file() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("c.toml");
    std::fs::write(
        &p,
        "header_read_timeout = \"300ms\"\nbody_timeout = \"2m\"\n",
    )
    .unwrap();
    let c = Config::load(Some(&p)).unwrap();
    assert_eq!(
        (c.header_read_timeout, c.body_timeout),
        (Duration::from_millis(300), Duration::from_secs(120))
    );
    let d = Config::default();
    assert_eq!(
        (d.header_read_timeout, d.body_timeout),
        (Duration::from_secs(30), Duration::from_secs(60))
    );
    std::fs::write(&p, "body_timeout = \"soon\"\n").unwrap();
    let e = format!("{:#}", Config::load(Some(&p)).unwrap_err());
    assert!(e.contains("soon") && e.contains("duration"), "{e}");
}
