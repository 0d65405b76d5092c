//! Shared helpers for the workspace integration tests: where things are, the `fieldcal`
//! binary, the Python decoder, and typed decoding to JSON for comparisons.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use fieldcal_ingest::msgs::*;

/// The workspace root (this crate lives in `tests/`).
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ has a parent")
        .to_path_buf()
}

/// `../shared` beside the checkout, as the brief and CI lay it out.
pub fn shared_dir() -> PathBuf {
    let p = workspace_root().join("..").join("shared");
    assert!(
        p.join("interop").is_dir(),
        "{} is missing: the tests need ../shared beside the checkout",
        p.display()
    );
    p
}

/// Path to a built `fieldcal` binary (built once per test run if needed).
pub fn fieldcal_bin() -> &'static Path {
    static BIN: OnceLock<PathBuf> = OnceLock::new();
    BIN.get_or_init(|| {
        if let Ok(p) = std::env::var("FIELDCAL_BIN") {
            return PathBuf::from(p);
        }
        // Integration tests of another package cannot depend on a binary, so build it here
        // with the same profile as this test binary.
        let exe = std::env::current_exe().expect("test binary path");
        let profile_dir = exe
            .parent()
            .and_then(|d| d.parent())
            .expect("target/<profile>/deps");
        let release = profile_dir.file_name().is_some_and(|n| n == "release");
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let mut cmd = Command::new(cargo);
        cmd.args(["build", "--quiet", "-p", "fieldcal", "--bin", "fieldcal"])
            .current_dir(workspace_root());
        if release {
            cmd.arg("--release");
        }
        let status = cmd
            .status()
            .expect("running cargo build for the fieldcal binary");
        assert!(status.success(), "building the fieldcal binary failed");
        profile_dir.join("fieldcal")
    })
}

/// The Python with `mcap-ros2-support` that `make test` installs into `.venv`.
pub fn python() -> PathBuf {
    let p = std::env::var("FIELDCAL_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|_| workspace_root().join(".venv/bin/python"));
    assert!(
        p.exists(),
        "{} not found: the interop tests need Python with mcap-ros2-support; `make test` installs it (or set FIELDCAL_PYTHON)",
        p.display()
    );
    p
}

/// Run the independent decoder on `file`; `counts_only` skips the message values.
pub fn python_decode(file: &Path, counts_only: bool) -> serde_json::Value {
    let mut cmd = Command::new(python());
    cmd.arg(workspace_root().join("tests/interop/decode.py"))
        .arg(file);
    if counts_only {
        cmd.arg("--counts");
    }
    let out = cmd.output().expect("running the Python decoder");
    assert!(
        out.status.success(),
        "Python decoder failed on {}: {}",
        file.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).expect("decoder prints JSON")
}

/// Decode CDR bytes of a known type with fieldcal's codec, as a JSON value (serde field
/// names are the ROS field names, so this compares directly with the Python decoder).
pub fn decode_to_json(type_name: &str, data: &[u8]) -> serde_json::Value {
    fn j<M: RosMessage + serde::Serialize>(d: &[u8]) -> serde_json::Value {
        serde_json::to_value(M::from_cdr(d, "/test").expect("decodes")).expect("to json")
    }
    match type_name {
        "sensor_msgs/msg/LaserScan" => j::<LaserScan>(data),
        "sensor_msgs/msg/Imu" => j::<Imu>(data),
        "sensor_msgs/msg/CompressedImage" => j::<CompressedImage>(data),
        "sensor_msgs/msg/CameraInfo" => j::<CameraInfo>(data),
        "nav_msgs/msg/Odometry" => j::<Odometry>(data),
        "geometry_msgs/msg/PoseStamped" => j::<PoseStamped>(data),
        "tf2_msgs/msg/TFMessage" => j::<TfMessage>(data),
        "std_msgs/msg/String" => j::<StringMsg>(data),
        other => panic!("no decoder for {other}"),
    }
}

/// A fresh temporary directory.
pub fn tempdir() -> tempfile::TempDir {
    tempfile::Builder::new()
        .prefix("fieldcal-test-")
        .tempdir()
        .expect("temp dir")
}

/// Run `fieldcal ARGS...`, returning (exit code, stdout, stderr).
pub fn run_fieldcal(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(fieldcal_bin())
        .args(args)
        .output()
        .expect("running fieldcal");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

/// A running `fieldcal serve` on a free loopback port, killed when dropped.
pub struct Server {
    pub child: std::process::Child,
    pub base: String,
    pub log: std::sync::Arc<std::sync::Mutex<String>>,
}

pub const TEST_TOKEN: &str = "test-token-0123456789";

impl Server {
    /// Start the service on `data` (and `database_url`, else SQLite in `data`).
    pub fn start(data: &Path, database_url: Option<&str>) -> Server {
        Self::start_with(data, database_url, &[])
    }

    /// [`Server::start`] with extra `serve` flags.
    pub fn start_with(data: &Path, database_url: Option<&str>, extra: &[&str]) -> Server {
        Self::spawn(data, database_url, extra, None, &[])
    }

    /// [`Server::start`] with extra environment variables (e.g. [`S3Server::env`]).
    pub fn start_env(data: &Path, database_url: Option<&str>, env: &[(String, String)]) -> Server {
        Self::spawn(data, database_url, &[], None, env)
    }

    /// [`Server::start`] under a file-size limit (`ulimit -f`, KiB): no file it writes may grow
    /// beyond it, as on a full disk.
    pub fn start_with_file_size_limit(data: &Path, limit_kib: u64) -> Server {
        Self::spawn(data, None, &[], Some(limit_kib), &[])
    }

    fn spawn(
        data: &Path,
        database_url: Option<&str>,
        extra: &[&str],
        file_size_limit_kib: Option<u64>,
        env: &[(String, String)],
    ) -> Server {
        use std::io::BufRead;
        let mut cmd = match file_size_limit_kib {
            Some(kib) => {
                let mut c = Command::new("bash");
                c.arg("-c")
                    .arg(format!("ulimit -f {kib} && exec \"$0\" \"$@\""))
                    .arg(fieldcal_bin());
                c
            }
            None => Command::new(fieldcal_bin()),
        };
        cmd.args([
            "serve",
            "--listen",
            "127.0.0.1:0",
            "--schedule",
            "off",
            "--data",
        ])
        .arg(data)
        .args(extra);
        cmd.env("FIELDCAL_TOKEN", TEST_TOKEN)
            .env_remove("DATABASE_URL");
        if let Some(u) = database_url {
            cmd.env("DATABASE_URL", u);
        }
        cmd.env_remove("FIELDCAL_STORAGE");
        cmd.envs(env.iter().map(|(k, v)| (k, v)));
        cmd.stderr(std::process::Stdio::piped())
            .stdout(std::process::Stdio::null());
        let mut child = cmd.spawn().expect("starting fieldcal serve");
        let stderr = child.stderr.take().expect("piped");
        let log = std::sync::Arc::new(std::sync::Mutex::new(String::new()));
        let (tx, rx) = std::sync::mpsc::channel();
        let l = log.clone();
        std::thread::spawn(move || {
            // The service counts as started once its whole banner is in the log (it ends with
            // the write-token line): a test may read any banner line right after the start.
            let mut base = None;
            for line in std::io::BufReader::new(stderr)
                .lines()
                .map_while(Result::ok)
            {
                {
                    let mut log = l.lock().unwrap_or_else(|e| e.into_inner());
                    log.push_str(&line);
                    log.push('\n');
                }
                if let Some(rest) = line.strip_prefix("fieldcal service on ") {
                    base = Some(rest.split_whitespace().next().unwrap_or("").to_string());
                }
                if line.starts_with("  write token:") {
                    if let Some(b) = base.take() {
                        let _ = tx.send(b);
                    }
                }
            }
        });
        let base = rx
            .recv_timeout(std::time::Duration::from_secs(60))
            .unwrap_or_else(|_| panic!("the service did not start: {}", log.lock().unwrap()));
        Server { child, base, log }
    }

    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// (status, headers lookup, body) of a request; never panics on 4xx/5xx.
    pub fn request(
        &self,
        method: &str,
        path: &str,
        token: Option<&str>,
        body: Option<&[u8]>,
        headers: &[(&str, &str)],
    ) -> Reply {
        self.try_request(method, path, token, body, headers)
            .unwrap_or_else(|e| panic!("{e}\nservice log:\n{}", self.log.lock().unwrap()))
    }

    /// [`Server::request`], with a transport failure (the service died) as an error.
    pub fn try_request(
        &self,
        method: &str,
        path: &str,
        token: Option<&str>,
        body: Option<&[u8]>,
        headers: &[(&str, &str)],
    ) -> Result<Reply, String> {
        let mut req = ureq::request(method, &self.url(path));
        if let Some(t) = token {
            req = req.set("Authorization", &format!("Bearer {t}"));
        }
        for (k, v) in headers {
            req = req.set(k, v);
        }
        let res = match body {
            Some(b) => req.send_bytes(b),
            None => req.call(),
        };
        let resp = match res {
            Ok(r) => r,
            Err(ureq::Error::Status(_, r)) => r,
            Err(e) => return Err(format!("{method} {path}: {e}")),
        };
        let status = resp.status();
        let etag = resp.header("ETag").map(str::to_string);
        let content_type = resp.header("Content-Type").map(str::to_string);
        let mut bytes = Vec::new();
        std::io::Read::read_to_end(&mut resp.into_reader(), &mut bytes)
            .map_err(|e| format!("{method} {path}: reading the body: {e}"))?;
        Ok(Reply {
            status,
            etag,
            content_type,
            bytes,
        })
    }

    pub fn get(&self, path: &str) -> Reply {
        self.request("GET", path, None, None, &[])
    }

    pub fn kill(mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub struct Reply {
    pub status: u16,
    pub etag: Option<String>,
    pub content_type: Option<String>,
    pub bytes: Vec<u8>,
}

impl Reply {
    pub fn json(&self) -> serde_json::Value {
        serde_json::from_slice(&self.bytes)
            .unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(&self.bytes)))
    }
}

/// Record the demo scenario `datasets/scenarios/demo_NAME.toml` with `fieldcal record` into
/// `out`, as `make demo` does.
pub fn record_demo(name: &str, out: &Path) {
    let scenario = workspace_root().join(format!("datasets/scenarios/demo_{name}.toml"));
    let (code, _, err) = run_fieldcal(&[
        "record",
        "--source",
        &format!("sim:{}", scenario.display()),
        "--speed",
        "0",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, 0, "{err}");
}

/// Simulate a trial with `fieldcal simulate` into `out`.
pub fn simulate(kind: &str, seed: u64, effects: &[&str], out: &Path) {
    let mut args = vec!["simulate", kind, "--seed"];
    let seed = seed.to_string();
    args.push(&seed);
    for e in effects {
        args.push("--effect");
        args.push(e);
    }
    args.push("--out");
    let o = out.to_str().unwrap().to_string();
    args.push(&o);
    let (code, _, err) = run_fieldcal(&args);
    assert_eq!(code, 0, "{err}");
}

/// A real S3-compatible server on a free loopback port: moto's server mode (`moto[server]`,
/// which `make test` installs into `.venv`), with one empty bucket. Stopped when dropped.
/// Its request log (one line a request, with the status: 206 for a ranged read) is kept.
pub struct S3Server {
    child: std::process::Child,
    pub endpoint: String,
    pub bucket: String,
    pub log: std::sync::Arc<std::sync::Mutex<String>>,
}

impl S3Server {
    pub fn start(bucket: &str) -> S3Server {
        use std::io::BufRead;
        let bin = python().with_file_name("moto_server");
        assert!(
            bin.exists(),
            "{} not found: the object-storage tests need moto[server]; `make test` installs it",
            bin.display()
        );
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free port")
            .port();
        let mut child = Command::new(&bin)
            .args(["-H", "127.0.0.1", "-p", &port.to_string()])
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::piped())
            .spawn()
            .expect("starting moto_server");
        let stderr = child.stderr.take().expect("piped");
        let log = std::sync::Arc::new(std::sync::Mutex::new(String::new()));
        let l = log.clone();
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(stderr)
                .lines()
                .map_while(Result::ok)
            {
                let mut log = l.lock().unwrap();
                log.push_str(&line);
                log.push('\n');
            }
        });
        let endpoint = format!("http://127.0.0.1:{port}");
        let t0 = std::time::Instant::now();
        while ureq::get(&endpoint)
            .call()
            .is_err_and(|e| matches!(e, ureq::Error::Transport(_)))
        {
            assert!(
                t0.elapsed() < std::time::Duration::from_secs(60),
                "moto_server did not start: {}",
                log.lock().unwrap()
            );
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
        let s = S3Server {
            child,
            endpoint,
            bucket: bucket.to_string(),
            log,
        };
        ureq::put(&format!("{}/{bucket}", s.endpoint))
            .call()
            .unwrap_or_else(|e| panic!("creating bucket {bucket}: {e}"));
        s
    }

    /// The environment that points `fieldcal` at this server, recordings under `prefix`.
    pub fn env(&self, prefix: &str) -> Vec<(String, String)> {
        s3_env(
            &self.bucket,
            prefix,
            &self.endpoint,
            ("fieldcal-test", "fieldcal-test-secret"),
        )
    }

    /// The keys of the objects under `prefix`, with their sizes, as the server lists them.
    pub fn list(&self, prefix: &str) -> Vec<(String, u64)> {
        list_bucket(&self.endpoint, &self.bucket, prefix)
    }

    /// Requests the server answered with `status` whose line holds `what`.
    pub fn requests(&self, what: &str, status: u16) -> usize {
        count_lines(&self.log, what, &format!("\" {status} "))
    }
}

/// An S3-compatible server that keeps its objects on disk (s3rver, from the npm registry;
/// `make test` installs it under `.node/`, `FIELDCAL_S3RVER` names another), on a free
/// loopback port, with one bucket: for what moto (in memory) cannot show, a server killed and
/// started again.
pub struct DiskS3Server {
    child: std::process::Child,
    dir: std::path::PathBuf,
    port: u16,
    pub endpoint: String,
    pub bucket: String,
    /// Its request log (one line per request: path, status, time).
    pub log: std::sync::Arc<std::sync::Mutex<String>>,
}

impl DiskS3Server {
    fn bin() -> std::path::PathBuf {
        let bin = std::env::var_os("FIELDCAL_S3RVER")
            .map(std::path::PathBuf::from)
            .unwrap_or_else(|| {
                Path::new(env!("CARGO_MANIFEST_DIR")).join("../.node/node_modules/.bin/s3rver")
            });
        assert!(
            bin.exists(),
            "{} not found: the S3 restart test needs s3rver (npm); `make test` installs it",
            bin.display()
        );
        bin
    }

    fn spawn(
        dir: &Path,
        port: u16,
        bucket: &str,
        log: &std::sync::Arc<std::sync::Mutex<String>>,
    ) -> std::process::Child {
        use std::io::BufRead;
        std::fs::create_dir_all(dir).expect("the server's folder");
        let mut child = Command::new(Self::bin())
            .args([
                "-a",
                "127.0.0.1",
                "-p",
                &port.to_string(),
                "--configure-bucket",
                bucket,
                "-d",
            ])
            .arg(dir)
            .env("NO_COLOR", "1")
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("starting s3rver");
        let stdout = child.stdout.take().expect("piped");
        let l = log.clone();
        std::thread::spawn(move || {
            for line in std::io::BufReader::new(stdout)
                .lines()
                .map_while(Result::ok)
            {
                let mut log = l.lock().unwrap();
                log.push_str(&line);
                log.push('\n');
            }
        });
        let t0 = std::time::Instant::now();
        while std::net::TcpStream::connect(("127.0.0.1", port)).is_err() {
            assert!(
                t0.elapsed() < std::time::Duration::from_secs(60),
                "s3rver did not start: {}",
                log.lock().unwrap()
            );
            std::thread::sleep(std::time::Duration::from_millis(100));
        }
        child
    }

    pub fn start(bucket: &str, dir: &Path) -> DiskS3Server {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("a free port")
            .port();
        let log = std::sync::Arc::new(std::sync::Mutex::new(String::new()));
        let child = Self::spawn(dir, port, bucket, &log);
        DiskS3Server {
            child,
            dir: dir.to_path_buf(),
            port,
            endpoint: format!("http://127.0.0.1:{port}"),
            bucket: bucket.to_string(),
            log,
        }
    }

    /// SIGKILL the server, then start it again on the same folder and port.
    pub fn kill_and_restart(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        self.child = Self::spawn(&self.dir, self.port, &self.bucket, &self.log);
    }

    /// The environment that points `fieldcal` at this server (its credentials), recordings
    /// under `prefix`.
    pub fn env(&self, prefix: &str) -> Vec<(String, String)> {
        s3_env(&self.bucket, prefix, &self.endpoint, ("S3RVER", "S3RVER"))
    }

    /// The keys of the objects under `prefix`, with their sizes, as the server lists them.
    pub fn list(&self, prefix: &str) -> Vec<(String, u64)> {
        list_bucket(&self.endpoint, &self.bucket, prefix)
    }

    /// Requests for a path holding `what` that the server answered with `status`.
    pub fn requests(&self, what: &str, status: u16) -> usize {
        count_lines(&self.log, what, &format!(" {status} "))
    }
}

impl Drop for DiskS3Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The environment that points `fieldcal` at an S3 server: its endpoint (plain HTTP), the
/// bucket and prefix, and the credentials `(key id, secret)`.
fn s3_env(
    bucket: &str,
    prefix: &str,
    endpoint: &str,
    (key, secret): (&str, &str),
) -> Vec<(String, String)> {
    [
        ("FIELDCAL_STORAGE", format!("s3://{bucket}/{prefix}")),
        ("AWS_ENDPOINT_URL", endpoint.to_string()),
        ("AWS_ALLOW_HTTP", "true".into()),
        ("AWS_DEFAULT_REGION", "us-east-1".into()),
        ("AWS_ACCESS_KEY_ID", key.into()),
        ("AWS_SECRET_ACCESS_KEY", secret.into()),
    ]
    .into_iter()
    .map(|(k, v)| (k.to_string(), v))
    .collect()
}

/// The lines of a server's log that hold both `what` and `needle`.
fn count_lines(log: &std::sync::Mutex<String>, what: &str, needle: &str) -> usize {
    log.lock()
        .unwrap()
        .lines()
        .filter(|l| l.contains(what) && l.contains(needle))
        .count()
}

/// A bucket's listing (`ListObjectsV2`, unsigned): keys under `prefix` with their sizes.
fn list_bucket(endpoint: &str, bucket: &str, prefix: &str) -> Vec<(String, u64)> {
    let xml = ureq::get(&format!("{endpoint}/{bucket}"))
        .query("list-type", "2")
        .query("prefix", prefix)
        .call()
        .expect("listing the bucket")
        .into_string()
        .expect("XML");
    let field = |item: &str, tag: &str| {
        let open = format!("<{tag}>");
        let from = item.find(&open)? + open.len();
        Some(item[from..from + item[from..].find('<')?].to_string())
    };
    let mut out: Vec<(String, u64)> = xml
        .split("<Contents>")
        .skip(1)
        .map(|item| {
            let key = field(item, "Key").expect("Key");
            let size = field(item, "Size")
                .and_then(|s| s.parse().ok())
                .expect("Size");
            (key, size)
        })
        .collect();
    out.sort();
    out
}

impl Drop for S3Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}
