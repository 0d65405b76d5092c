//! The simulator: sensor models of the rigs in the source documents, with the effect
//! catalogue injected. Every run takes a seed and is deterministic (ChaCha8).
//!
//! A scenario (TOML, or built from the command line) names the trial kind, the seed, the
//! effects and protocol overrides; [`simulate`] turns it into recorder [`Item`]s in stamp
//! order, which `fieldcal simulate` writes to MCAP and `fieldcal record --source sim:` paces
//! in real time.

pub mod effects;
pub mod laser;
pub mod odometry;
pub mod world;

#[cfg(test)]
mod tests;

use std::path::Path;
use std::time::{Duration, SystemTime};

use fieldcal_ingest::msgs::{RosMessage, StringMsg};
use fieldcal_ingest::record::{Envelope, Item};
use fieldcal_ingest::trial::{topics, TrialEvent, TrialKind, TrialMetadata, ENVIRONMENT_ATTACHMENT, METADATA_NAME};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;

use crate::{AnalysisError, Result};
pub use effects::{Effect, EffectSet};

/// Nanoseconds per second.
pub const NS: u64 = 1_000_000_000;

/// Default trial start of simulations, so that the same seed gives the same bytes.
pub const DEFAULT_STARTED_AT: &str = "2026-01-05T08:00:00Z";

/// Everything a simulation needs. Unknown keys are an error.
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub kind: TrialKind,
    #[serde(default)]
    pub seed: u64,
    #[serde(default = "default_robot")]
    pub robot: String,
    #[serde(default)]
    pub trial_id: Option<String>,
    /// RFC 3339, or `now`; default [`DEFAULT_STARTED_AT`].
    #[serde(default)]
    pub started_at: Option<String>,
    /// `name:key=value,...` as on the command line.
    #[serde(default)]
    pub effects: Vec<String>,
    #[serde(default)]
    pub laser: laser::LaserConfig,
    #[serde(default)]
    pub odometry: odometry::OdometryConfig,
}

fn default_robot() -> String {
    "sim-field-1".into()
}

impl Scenario {
    pub fn new(kind: TrialKind, seed: u64) -> Self {
        Scenario {
            kind,
            seed,
            robot: default_robot(),
            trial_id: None,
            started_at: None,
            effects: Vec::new(),
            laser: Default::default(),
            odometry: Default::default(),
        }
    }

    /// Parse a scenario TOML; `origin` names it in errors.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self> {
        let sc: Scenario = toml::from_str(text).map_err(|e| AnalysisError::Scenario { origin: origin.into(), reason: e.to_string() })?;
        sc.effect_set()?;
        sc.started_at()?;
        Ok(sc)
    }

    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| AnalysisError::Scenario { origin: path.display().to_string(), reason: e.to_string() })?;
        Scenario::from_toml(&text, &path.display().to_string())
    }

    pub fn effect_set(&self) -> Result<EffectSet> {
        let effects = self.effects.iter().map(|e| e.parse()).collect::<Result<Vec<Effect>>>()?;
        let set = EffectSet::new(effects)?;
        let wrong = set.effects.iter().find(|e| match self.kind {
            TrialKind::LaserBox => e.domain() != effects::Domain::Laser,
            TrialKind::OdometryRuns => e.domain() != effects::Domain::Odometry,
            _ => false,
        });
        if let Some(e) = wrong {
            return Err(AnalysisError::Effect { effect: e.name().into(), reason: format!("does not apply to {} trials", self.kind) });
        }
        Ok(set)
    }

    pub fn started_at(&self) -> Result<SystemTime> {
        match self.started_at.as_deref() {
            Some("now") => Ok(SystemTime::now()),
            other => humantime::parse_rfc3339_weak(other.unwrap_or(DEFAULT_STARTED_AT))
                .map_err(|e| AnalysisError::Scenario { origin: "started_at".into(), reason: e.to_string() }),
        }
    }

    pub fn trial_id(&self) -> String {
        self.trial_id.clone().unwrap_or_else(|| format!("sim-{}-seed{}", self.kind, self.seed))
    }
}

/// Encode a typed message as a recorder item.
pub(crate) fn message<M: RosMessage>(topic: &str, stamp_ns: u64, m: &M) -> Item {
    Item::Message(Envelope { topic: topic.into(), type_name: M::TYPE_NAME.into(), stamp_ns, data: m.to_cdr() })
}

pub(crate) fn event(stamp_ns: u64, e: &TrialEvent) -> Item {
    message(topics::EVENTS, stamp_ns, &StringMsg { data: e.to_json() })
}

/// Simulate a scenario: trial metadata, attachments, then messages in stamp order.
pub fn simulate(sc: &Scenario) -> Result<Vec<Item>> {
    let fx = sc.effect_set()?;
    let started = sc.started_at()?;
    let t0_ns = started.duration_since(SystemTime::UNIX_EPOCH).unwrap_or(Duration::ZERO).as_nanos() as u64;
    let mut rng = ChaCha8Rng::seed_from_u64(sc.seed);
    let mut md = TrialMetadata::new(sc.kind, &sc.robot, &sc.trial_id(), started);
    md.site = Some("fieldcal simulator".into());
    md.notes = Some(if fx.effects.is_empty() {
        "simulated, no effects".to_string()
    } else {
        // The truth is written down, so a test can always tell what was hidden.
        format!("simulated, effects: {}", fx.effects.iter().map(|e| e.to_string()).collect::<Vec<_>>().join("; "))
    });
    let mut items = Vec::new();
    let mut messages = match sc.kind {
        TrialKind::LaserBox => {
            md.laser_powered_at = Some(started);
            items.push(Item::Attachment { name: ENVIRONMENT_ATTACHMENT.into(), media_type: "application/json".into(), data: sc.laser.environment().to_json() });
            laser::simulate(&sc.laser, &fx.laser, &mut rng, t0_ns)
        }
        TrialKind::OdometryRuns => odometry::simulate(&sc.odometry, &fx.odometry, &mut rng, t0_ns),
        other => return Err(AnalysisError::Scenario { origin: "kind".into(), reason: format!("the simulator has no `{other}` model yet (laser_box, odometry_runs)") }),
    };
    items.insert(0, Item::Metadata { name: METADATA_NAME.into(), map: md.to_map() });
    messages.sort_by_key(|i| match i {
        Item::Message(e) => e.stamp_ns,
        _ => 0,
    });
    items.extend(messages);
    Ok(items)
}
