//! Shared helpers for the workspace integration tests: where things are, the `fieldcal`
//! binary, the Python decoder, and typed decoding to JSON for comparisons.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::OnceLock;

use fieldcal_ingest::msgs::*;

/// The workspace root (this crate lives in `tests/`).
pub fn workspace_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ has a parent").to_path_buf()
}

/// `../shared` beside the checkout, as the brief and CI lay it out.
pub fn shared_dir() -> PathBuf {
    let p = workspace_root().join("..").join("shared");
    assert!(p.join("interop").is_dir(), "{} is missing: the tests need ../shared beside the checkout", p.display());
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
        let profile_dir = exe.parent().and_then(|d| d.parent()).expect("target/<profile>/deps");
        let release = profile_dir.file_name().is_some_and(|n| n == "release");
        let cargo = std::env::var("CARGO").unwrap_or_else(|_| "cargo".into());
        let mut cmd = Command::new(cargo);
        cmd.args(["build", "--quiet", "-p", "fieldcal", "--bin", "fieldcal"]).current_dir(workspace_root());
        if release {
            cmd.arg("--release");
        }
        let status = cmd.status().expect("running cargo build for the fieldcal binary");
        assert!(status.success(), "building the fieldcal binary failed");
        profile_dir.join("fieldcal")
    })
}

/// The Python with `mcap-ros2-support` that `make test` installs into `.venv`.
pub fn python() -> PathBuf {
    let p = std::env::var("FIELDCAL_PYTHON").map(PathBuf::from).unwrap_or_else(|_| workspace_root().join(".venv/bin/python"));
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
    cmd.arg(workspace_root().join("tests/interop/decode.py")).arg(file);
    if counts_only {
        cmd.arg("--counts");
    }
    let out = cmd.output().expect("running the Python decoder");
    assert!(out.status.success(), "Python decoder failed on {}: {}", file.display(), String::from_utf8_lossy(&out.stderr));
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
    tempfile::Builder::new().prefix("fieldcal-test-").tempdir().expect("temp dir")
}

/// Run `fieldcal ARGS...`, returning (exit code, stdout, stderr).
pub fn run_fieldcal(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(fieldcal_bin()).args(args).output().expect("running fieldcal");
    (out.status.code().unwrap_or(-1), String::from_utf8_lossy(&out.stdout).into_owned(), String::from_utf8_lossy(&out.stderr).into_owned())
}
