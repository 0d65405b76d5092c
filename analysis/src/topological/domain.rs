//! The `topological` domain in the registry: `topological` recordings (panoramas per node,
//! runs among them), the floor-plan simulator, and the localization statistics.

use fieldcal_ingest::inspect::{KindRules, Severity};
use fieldcal_ingest::record::Item;
use fieldcal_ingest::trial::{topics, ENVIRONMENT_ATTACHMENT};

use crate::domain::{Domain, DomainResult, Input, Simulation};
use crate::sim::effects::{self, EffectSpec};
use crate::sim::topological::{self as sim_topo, TopologicalConfig};
use crate::{AnalysisError, Result};

pub use super::extract::KIND as TRIAL_KIND;

/// The domain's name: the first part of its constant names (its trial kind's).
pub const NAME: &str = crate::sim::effects::TOPOLOGICAL;

/// The odometry catalogue's effects a topological run's odometry carries.
pub const ODOMETRY_EFFECTS: &[&str] =
    &["distance_scale", "gyro_scale", "gyro_bias", "heading_drift"];

pub struct TopologicalDomain;

/// The `[topological]` section of a scenario (defaults when absent).
pub fn config_of(
    sections: &std::collections::BTreeMap<String, toml::Value>,
) -> Result<TopologicalConfig> {
    match sections.get(NAME) {
        Some(v) => parse_section(v),
        None => Ok(TopologicalConfig::default()),
    }
}

fn parse_section(v: &toml::Value) -> Result<TopologicalConfig> {
    let bad = |reason: String| AnalysisError::Scenario {
        origin: format!("[{NAME}]"),
        reason,
    };
    let cfg: TopologicalConfig = v
        .clone()
        .try_into()
        .map_err(|e: toml::de::Error| bad(e.to_string()))?;
    cfg.check().map_err(bad)?;
    Ok(cfg)
}

#[cfg(not(feature = "vision"))]
fn analyze_trials(_input: &Input<'_>) -> Result<DomainResult> {
    Err(AnalysisError::Data {
        origin: TRIAL_KIND.into(),
        reason: "this fieldcal was built without the `vision` feature (OpenCV): camera recordings cannot be analysed".into(),
    })
}

#[cfg(feature = "vision")]
fn analyze_trials(input: &Input<'_>) -> Result<DomainResult> {
    let (a, data) = super::analyze(input.recordings(TRIAL_KIND)?, &Default::default())?;
    let mut r = DomainResult::new(a.header.clone(), &a)?;
    r.summary = format!(
        "{} panoramas, {} images, {} update triggers",
        a.panoramas, a.images, a.triggers
    );
    r.text = super::report::render(&a);
    r.section = super::report::section(&a, &data);
    r.tables = super::report::named_tables(&data)?;
    Ok(r)
}

impl Domain for TopologicalDomain {
    fn name(&self) -> &'static str {
        NAME
    }
    fn about(&self) -> &'static str {
        "appearance-based topological localization (seed 003): panoramas, IMA with digital zoom, visual compass, Markov update; error counts per configuration"
    }
    fn recording_kinds(&self) -> Vec<KindRules> {
        vec![KindRules {
            kind: TRIAL_KIND.into(),
            topics: vec![
                (topics::IMAGE, Severity::Error),
                (topics::CAMERA_INFO, Severity::Error),
                (topics::ODOM, Severity::Error),
                (topics::IMU, Severity::Warning),
                (topics::GROUND_TRUTH, Severity::Error),
                (topics::EVENTS, Severity::Error),
            ],
            attachments: vec![(ENVIRONMENT_ATTACHMENT, "the map's nodes")],
            ground_truth_per_segment: None,
            segment_fields: vec!["path"],
            warn_segments_without_scans: false,
        }]
    }
    fn effects(&self) -> Vec<&'static EffectSpec> {
        // The domain's own terms, the light (camera catalogue) and the odometry's.
        effects::of_domain(NAME)
            .into_iter()
            .chain(
                ["lighting_gain"]
                    .iter()
                    .chain(ODOMETRY_EFFECTS.iter())
                    .filter_map(|n| effects::spec(n)),
            )
            .collect()
    }
    fn scenario_section(&self) -> Option<&'static str> {
        Some(NAME)
    }
    fn check_section(&self, section: &toml::Value) -> Result<()> {
        parse_section(section).map(|_| ())
    }
    fn simulate(&self, sim: &mut Simulation<'_>) -> Result<()> {
        let cfg = config_of(&sim.scenario.sections)?;
        let fx = sim.effects.topological;
        let doors = crate::sim::floorplan::bellotto_lab(cfg.plan_seed)
            .doors
            .len();
        if fx.door_changed && fx.door >= doors {
            return Err(AnalysisError::Effect {
                effect: "door_state_change".into(),
                reason: format!(
                    "door {} does not exist (the plan has {doors} doors: 0 lab–entry, 1 entry–corridor, …)",
                    fx.door
                ),
            });
        }
        sim.out.attach(Item::Attachment {
            name: ENVIRONMENT_ATTACHMENT.into(),
            media_type: "application/json".into(),
            data: serde_json::to_vec_pretty(&sim_topo::environment_json(&cfg)).map_err(|e| {
                AnalysisError::Scenario {
                    origin: "environment".into(),
                    reason: e.to_string(),
                }
            })?,
        });
        let out = &mut sim.out;
        sim_topo::simulate(&cfg, sim.effects, &mut sim.rng, sim.t0_ns, &mut |i| {
            out.emit(i)
        });
        Ok(())
    }
    fn analyze(&self, kind: &str, _robot: &str, input: &Input<'_>) -> Result<DomainResult> {
        if kind != TRIAL_KIND {
            return Err(AnalysisError::Data {
                origin: kind.into(),
                reason: format!("the {NAME} domain analyses {TRIAL_KIND} recordings only"),
            });
        }
        analyze_trials(input)
    }
}
