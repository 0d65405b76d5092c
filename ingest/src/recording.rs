//! A recording as the analyses read it: a file, and for a plain rosbag2 file (`ros2 bag record
//! -s mcap`) that lacks fieldcal's trial metadata, the metadata and environment given with it
//! (on the command line, or in the upload request). Every reader path goes through
//! [`Recording::read`], so what was given is used exactly where the file's own records would be.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use std::sync::Arc;

use crate::read::{
    read_file, read_file_summary, read_ranged, AttachmentData, Contents, RangeSource, RawMessage,
};
use crate::trial::{Environment, TrialKind, TrialMetadata, ENVIRONMENT_ATTACHMENT, METADATA_NAME};
use crate::{IngestError, Result};

/// Trial metadata (and optionally the environment) given for a file that has none.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Given {
    /// The `fieldcal.trial` map, as the format writes it.
    pub metadata: BTreeMap<String, String>,
    pub environment: Option<Environment>,
}

impl Given {
    /// From the command-line or request fields; `started_at` defaults to the Unix epoch when the
    /// caller does not know it (the analyses do not use it).
    pub fn new(
        kind: &str,
        robot: &str,
        trial_id: &str,
        environment: Option<Environment>,
    ) -> Result<Self> {
        let kind = TrialKind::new(kind)?;
        if !crate::trial::is_safe_name(robot) {
            return Err(IngestError::Metadata { field: "robot".into(), reason: format!("`{robot}` must be 1 to 200 ASCII letters, digits, `.`, `_` or `-`, not starting with `.`") });
        }
        if trial_id.trim().is_empty()
            || trial_id.len() > 200
            || trial_id.chars().any(char::is_control)
        {
            return Err(IngestError::Metadata {
                field: "trial_id".into(),
                reason: format!("`{trial_id}` must be 1 to 200 printable characters"),
            });
        }
        let mut md = TrialMetadata::new(kind, robot, trial_id, std::time::UNIX_EPOCH);
        md.notes = Some("trial metadata given with a plain rosbag2 recording".into());
        Ok(Given {
            metadata: md.to_map(),
            environment,
        })
    }

    /// Read an `environment.json` file for [`Given::new`].
    pub fn environment_file(path: &Path) -> Result<Environment> {
        let bytes = std::fs::read(path).map_err(|e| IngestError::io(path, e))?;
        Environment::from_json(&bytes)
    }
}

/// A recording file, with what was given for it.
#[derive(Clone)]
pub struct Recording {
    /// The file; for a recording read by ranges ([`Recording::source`]), where it is
    /// (`s3://bucket/key`), for messages only.
    pub path: PathBuf,
    pub given: Option<Given>,
    /// Read by ranges through this (an object store) instead of from `path`.
    pub source: Option<Arc<dyn RangeSource>>,
}

impl std::fmt::Debug for Recording {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Recording")
            .field("path", &self.path)
            .field("given", &self.given)
            .field("ranged", &self.source.is_some())
            .finish()
    }
}

impl PartialEq for Recording {
    fn eq(&self, other: &Self) -> bool {
        self.path == other.path
            && self.given == other.given
            && self.source.is_some() == other.source.is_some()
    }
}

impl Recording {
    pub fn file(path: impl Into<PathBuf>) -> Self {
        Recording {
            path: path.into(),
            given: None,
            source: None,
        }
    }

    /// A recording read by ranges through `source` (named by its [`RangeSource::name`]).
    pub fn ranged(source: Arc<dyn RangeSource>, given: Option<Given>) -> Self {
        Recording {
            path: PathBuf::from(source.name()),
            given,
            source: Some(source),
        }
    }

    /// Read the file (as [`read_file`], or [`read_ranged`] for a recording read by ranges) and
    /// complete it with what was given: the trial metadata and the environment attachment. A
    /// file that has its own trial metadata and is also given some is an error naming the
    /// file: which one is right is not ours to guess.
    pub fn read(&self, visit: impl FnMut(RawMessage<'_>)) -> Result<Contents> {
        let contents = match &self.source {
            Some(src) => read_ranged(src.as_ref(), true, visit)?,
            None => read_file(&self.path, visit)?,
        };
        self.complete(contents)
    }

    /// [`Recording::read`] without the messages: what the summary points at (metadata,
    /// attachments, channels), so no chunk is read when the recording has a usable summary.
    pub fn read_summary(&self) -> Result<Contents> {
        let contents = match &self.source {
            Some(src) => read_ranged(src.as_ref(), false, |_| {})?,
            None => read_file_summary(&self.path)?,
        };
        self.complete(contents)
    }

    fn complete(&self, mut contents: Contents) -> Result<Contents> {
        if let Some(g) = &self.given {
            if let Some(own) = contents.metadata_named(METADATA_NAME) {
                return Err(IngestError::Metadata {
                    field: "kind".into(),
                    reason: format!("{} has its own fieldcal.trial metadata (kind {}); give no --kind/--robot/--trial-id for it", self.path.display(), own.get("kind").map_or("?", |k| k.as_str())),
                });
            }
            contents
                .metadata
                .push((METADATA_NAME.into(), g.metadata.clone()));
            if let (Some(env), None) = (
                &g.environment,
                contents.attachment_named(ENVIRONMENT_ATTACHMENT),
            ) {
                contents.attachments.push(AttachmentData {
                    name: ENVIRONMENT_ATTACHMENT.into(),
                    media_type: "application/json".into(),
                    log_time_ns: 0,
                    data: env.to_json(),
                });
            }
        }
        Ok(contents)
    }

    /// Does the file itself carry fieldcal's trial metadata? (Reads no messages.)
    pub fn has_own_metadata(path: &Path) -> Result<bool> {
        Ok(read_file_summary(path)?
            .metadata_named(METADATA_NAME)
            .is_some())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::msgs::{Odometry, StringMsg};
    use crate::write::{TrialWriter, WriterOptions};

    #[test]
    fn given_metadata_completes_a_plain_bag_and_never_overrides_a_trial() {
        let dir = tempfile::tempdir().unwrap();
        let plain = dir.path().join("plain.mcap");
        let mut w = TrialWriter::create(&plain, &WriterOptions::default()).unwrap();
        w.write("/odom", 1, &Odometry::default()).unwrap();
        w.write("/trial/events", 2, &StringMsg { data: "{}".into() })
            .unwrap();
        w.finish().unwrap();
        let given = Given::new(
            "odometry_runs",
            "r1",
            "t1",
            Some(Environment::square_box(1.8)),
        )
        .unwrap();
        let mut n = 0;
        let c = Recording {
            path: plain.clone(),
            given: Some(given.clone()),
            source: None,
        }
        .read(|_| n += 1)
        .unwrap();
        assert_eq!(n, 2);
        let md = TrialMetadata::from_map(c.metadata_named(METADATA_NAME).expect("given metadata"))
            .unwrap();
        assert_eq!(
            (md.kind.as_str(), md.robot.as_str(), md.trial_id.as_str()),
            ("odometry_runs", "r1", "t1")
        );
        assert!(c.attachment_named(ENVIRONMENT_ATTACHMENT).is_some());
        assert!(!Recording::has_own_metadata(&plain).unwrap());
        // A real trial with given metadata too: refused, naming the file.
        let trial = dir.path().join("trial.mcap");
        let mut w = TrialWriter::create(&trial, &WriterOptions::default()).unwrap();
        w.write_trial_metadata(&TrialMetadata::new(
            TrialKind::new("laser_box").unwrap(),
            "r",
            "t",
            std::time::UNIX_EPOCH,
        ))
        .unwrap();
        w.finish().unwrap();
        let err = Recording {
            path: trial.clone(),
            given: Some(given),
            source: None,
        }
        .read(|_| {})
        .unwrap_err()
        .to_string();
        assert!(
            err.contains("trial.mcap") && err.contains("its own"),
            "{err}"
        );
        assert!(Given::new("Bad Kind", "r", "t", None).is_err());
        assert!(Given::new("odometry_runs", " ", "t", None).is_err());
        for robot in ["../../etc", "/abs", "a/b", ".hidden", ""] {
            assert!(
                Given::new("odometry_runs", robot, "t", None).is_err(),
                "{robot:?}"
            );
        }
    }
}
