//! The seam every analysis domain plugs into: the [`Domain`] trait and the [`Registry`] that
//! the CLI (`analyze`, `simulate`, `inspect`, help text), the service's jobs and its report
//! iterate. A domain declares its trial kinds and what `inspect` requires of them, the
//! published tables it reads, its effect catalogue, its simulator, and its analysis; the
//! registry turns that into the one way a group of inputs is analysed ([`run_group`]), with
//! the one constant-naming rule ([`constants_of`]).
//!
//! Architecture invariant: no trial-kind string appears in the code outside the domain module
//! that declares it (a tidy test greps the tree for each registered kind).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant, SystemTime};

use fieldcal_ingest::inspect::KindRules;
use fieldcal_ingest::record::Item;
use fieldcal_ingest::recording::{Given, Recording};
use fieldcal_ingest::trial::{TrialMetadata, METADATA_NAME};
use polars::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::measured::Table;
use crate::report::AnalysisHeader;
use crate::sim::effects::{Effect, EffectSet, EffectSpec};
use crate::sim::Scenario;
use crate::{AnalysisError, Result};

/// The table type domains hand over (re-exported so a domain needs no polars import).
pub use polars::prelude::{Column, DataFrame};

/// A published table a domain reads, recognised by its columns.
#[derive(Clone, Copy)]
pub struct TableSpec {
    /// The analysis kind its group gets (the `kind` of the `analyze` document).
    pub kind: &'static str,
    /// Does this CSV table have this spec's columns?
    pub recognise: fn(&Table) -> bool,
    /// What the table is, in words (for the error that lists known tables).
    pub about: &'static str,
    /// Analysed one table at a time (the service uses a robot's newest upload of the kind).
    pub single: bool,
    /// The robot (rig) the published table describes: its analyses' and constants' robot
    /// unless an upload names another.
    pub robot: &'static str,
}

/// What one analysis reads: recordings of one kind and robot, or published tables of one kind.
pub enum Input<'a> {
    /// Recording files, each with the trial metadata given for it when it has none.
    Recordings(&'a [Recording]),
    Tables(&'a [(PathBuf, Table)]),
}

impl Input<'_> {
    pub fn len(&self) -> usize {
        match self {
            Input::Recordings(p) => p.len(),
            Input::Tables(t) => t.len(),
        }
    }
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The recordings; an error naming `kind` when the input is tables.
    pub fn recordings(&self, kind: &str) -> Result<&[Recording]> {
        match self {
            Input::Recordings(p) => Ok(p),
            Input::Tables(_) => Err(AnalysisError::Data {
                origin: kind.into(),
                reason: "this analysis reads recordings, not tables".into(),
            }),
        }
    }
    /// The tables; an error naming `kind` when the input is recordings.
    pub fn tables(&self, kind: &str) -> Result<&[(PathBuf, Table)]> {
        match self {
            Input::Tables(t) => Ok(t),
            Input::Recordings(_) => Err(AnalysisError::Data {
                origin: kind.into(),
                reason: "this analysis reads published tables, not recordings".into(),
            }),
        }
    }
}

/// A tidy table an analysis produces: written as Parquet and CSV, served by name.
pub struct NamedTable {
    pub name: String,
    pub df: DataFrame,
}

/// The error of a tidy table polars could not build (`name` is the table's).
pub fn table_error(name: &str, e: PolarsError) -> AnalysisError {
    AnalysisError::Table {
        path: name.into(),
        reason: e.to_string(),
    }
}

/// One series of a report plot. Colours are CSS colours.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(tag = "type", rename_all = "snake_case")]
pub enum Series {
    Line {
        name: String,
        color: String,
        pts: Vec<(f64, f64)>,
    },
    Band {
        name: String,
        color: String,
        pts: Vec<(f64, f64, f64)>,
    },
    Points {
        name: String,
        color: String,
        pts: Vec<(f64, f64)>,
    },
}

/// A plot of a report section, as data (the service draws it).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Plot {
    /// Stable id prefix; the renderer appends the robot.
    pub id: String,
    pub title: String,
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
}

/// A domain's section of the report: a title, plain sentences and plots, all computed by the
/// domain from its own model (the service re-derives nothing).
#[derive(Debug, Clone, Default, Serialize, Deserialize, PartialEq)]
pub struct ReportSection {
    pub title: String,
    pub paragraphs: Vec<String>,
    pub plots: Vec<Plot>,
}

/// What a domain's analysis returns: the typed head (findings, constants), the full JSON
/// document of `analyze --json`, the text report, tidy tables and the report section.
pub struct DomainResult {
    pub header: AnalysisHeader,
    /// The whole analysis as `analyze --json` prints it (the head flattened in).
    pub document: serde_json::Value,
    pub text: String,
    pub tables: Vec<NamedTable>,
    pub section: ReportSection,
    /// What was analysed, for the progress line (e.g. "1200 scans, 500000 beams").
    pub summary: String,
}

impl DomainResult {
    /// Build from a serialisable analysis whose head is `header`.
    pub fn new(header: AnalysisHeader, analysis: &impl Serialize) -> Result<Self> {
        let document = serde_json::to_value(analysis).map_err(|e| AnalysisError::Data {
            origin: header.kind.clone(),
            reason: format!("serialising the analysis: {e}"),
        })?;
        Ok(DomainResult {
            header,
            document,
            text: String::new(),
            tables: Vec::new(),
            section: ReportSection::default(),
            summary: String::new(),
        })
    }
}

/// A sensor domain: one module plus its simulator. Everything the CLI and the service do
/// with a kind of data goes through these methods.
pub trait Domain: Send + Sync {
    /// The domain's name: the first part of its constant names and its effects' domain.
    fn name(&self) -> &'static str;
    /// One line for the help text.
    fn about(&self) -> &'static str;
    /// The trial kinds of recordings it analyses, each with what `inspect` requires.
    fn recording_kinds(&self) -> Vec<KindRules> {
        Vec::new()
    }
    /// The published tables it reads.
    fn tables(&self) -> Vec<TableSpec> {
        Vec::new()
    }
    /// The scenario section (`[NAME]` of a scenario TOML) its simulator reads, if any; the
    /// simulator finds it in `Scenario::sections` (the built-in laser and odometry sections are
    /// typed fields of `Scenario`).
    fn scenario_section(&self) -> Option<&'static str> {
        None
    }
    /// Check its scenario section when a scenario is read (unknown keys, numbers a
    /// simulation cannot run with), so a bad section is refused before anything is written.
    fn check_section(&self, _section: &toml::Value) -> Result<()> {
        Ok(())
    }
    /// Its effect catalogue.
    fn effects(&self) -> Vec<&'static EffectSpec> {
        Vec::new()
    }
    /// Simulate a scenario of one of its recording kinds: set the metadata it owns and attach
    /// its attachments (`sim.out.metadata`, `sim.out.attach`), then emit the messages in stamp
    /// order (`sim.out.emit`); they stream to the writer as they are made.
    fn simulate(&self, _sim: &mut Simulation<'_>) -> Result<()> {
        Err(AnalysisError::Scenario {
            origin: "kind".into(),
            reason: format!("the {} domain has no simulator", self.name()),
        })
    }
    /// Check one published table of one of its table kinds before it is stored (every cell it
    /// needs reads; errors name the column and the row). `name` is the table's file name.
    fn check_table(&self, _kind: &str, _name: &Path, _table: &Table) -> Result<()> {
        Ok(())
    }
    /// Analyse one group: inputs of one kind (and robot).
    fn analyze(&self, kind: &str, robot: &str, input: &Input<'_>) -> Result<DomainResult>;
    /// The power table of the domain's standard design (`datasets/power/DOMAIN.json`,
    /// written by `fieldcal bench power --write`, embedded at build time).
    fn power_table(&self) -> Option<&'static str> {
        None
    }
    /// The engine's search alone (no compensations, tables or report), for power studies
    /// (`fieldcal bench power`); `None` when the domain does not offer it.
    fn discover(
        &self,
        _kind: &str,
        _input: &Input<'_>,
    ) -> Result<Option<crate::discovery::Discovery>> {
        Ok(None)
    }
}

/// What a domain's simulator works with and writes into.
pub struct Simulation<'a> {
    pub scenario: &'a Scenario,
    pub effects: &'a EffectSet,
    pub rng: ChaCha8Rng,
    /// Trial start, nanoseconds since the Unix epoch.
    pub t0_ns: u64,
    pub started: SystemTime,
    pub out: Emitter<'a>,
}

/// Where a simulator's items go, streamed (nothing is collected): the trial metadata and the
/// attachments go out just before the first message, so a simulator sets `metadata` and calls
/// [`Emitter::attach`] first. Invariant: messages leave in stamp order (checked: a message
/// older than the one before is an error).
pub struct Emitter<'a> {
    pub metadata: TrialMetadata,
    attachments: Vec<Item>,
    sink: &'a mut dyn FnMut(Item) -> Result<()>,
    head_written: bool,
    last_stamp_ns: u64,
    messages: u64,
    error: Option<AnalysisError>,
}

impl<'a> Emitter<'a> {
    fn new(metadata: TrialMetadata, sink: &'a mut dyn FnMut(Item) -> Result<()>) -> Self {
        Emitter {
            metadata,
            attachments: Vec::new(),
            sink,
            head_written: false,
            last_stamp_ns: 0,
            messages: 0,
            error: None,
        }
    }

    fn send(&mut self, item: Item) {
        if self.error.is_none() {
            if let Err(e) = (self.sink)(item) {
                self.error = Some(e);
            }
        }
    }

    fn head(&mut self) {
        if !self.head_written {
            self.head_written = true;
            self.send(Item::Metadata {
                name: METADATA_NAME.into(),
                map: self.metadata.to_map(),
            });
            for a in std::mem::take(&mut self.attachments) {
                self.send(a);
            }
        }
    }

    /// An attachment (written with the metadata, or at once after the first message).
    pub fn attach(&mut self, item: Item) {
        if self.head_written {
            self.send(item);
        } else {
            self.attachments.push(item);
        }
    }

    /// One item, in stamp order.
    pub fn emit(&mut self, item: Item) {
        self.head();
        if let Item::Message(e) = &item {
            if e.stamp_ns < self.last_stamp_ns {
                let reason = format!("a message on {} stamped {} ns follows one stamped {} ns: simulators emit in stamp order", e.topic, e.stamp_ns, self.last_stamp_ns);
                self.error.get_or_insert(AnalysisError::Scenario {
                    origin: "simulator".into(),
                    reason,
                });
                return;
            }
            self.last_stamp_ns = e.stamp_ns;
            self.messages += 1;
        }
        self.send(item);
    }

    /// Has the sink refused an item (or the order been broken)? Simulators may stop early.
    pub fn failed(&self) -> bool {
        self.error.is_some()
    }

    /// Write the head if no message came, and report the first error; the message count.
    fn finish(mut self) -> Result<u64> {
        self.head();
        match self.error {
            Some(e) => Err(e),
            None => Ok(self.messages),
        }
    }
}

/// A simulation running on its own thread into a bounded channel: an iterator over the items
/// in recorder order, holding at most `capacity` of them. When the consumer drops the stream
/// the simulation stops; an error during the simulation ends the stream and is kept in
/// [`SimStream::outcome`].
pub struct SimStream {
    rx: std::sync::mpsc::Receiver<Item>,
    outcome: std::sync::Arc<std::sync::Mutex<Option<String>>>,
}

impl SimStream {
    /// The simulation's error, once the stream has ended (shared, so it can be read after the
    /// stream was handed to a consumer).
    pub fn outcome(&self) -> std::sync::Arc<std::sync::Mutex<Option<String>>> {
        self.outcome.clone()
    }
}

impl Iterator for SimStream {
    type Item = Item;
    fn next(&mut self) -> Option<Item> {
        self.rx.recv().ok()
    }
}

/// A domain's constants, one per finding parameter and per scalar constant it declares.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct Constant {
    /// `DOMAIN.EFFECT.KEY`.
    pub name: String,
    pub value: f64,
    pub ci95: [f64; 2],
    /// From the key's unit suffix (`_m`, `_pct`, `_deg`, …).
    pub unit: String,
    /// The design the estimate holds for.
    pub valid_for: serde_json::Value,
    /// `finding` (the engine found the effect) or `hypothesis` (the domain serves it with
    /// evidence that falls short of a finding; `evidence` says which).
    pub status: String,
    pub evidence: String,
}

/// The two statuses a constant can have.
pub const FINDING: &str = "finding";
pub const HYPOTHESIS: &str = "hypothesis";

/// The unit a key names by its suffix (units are in names: `offset_m`, `scale_pct`).
pub fn unit_of(key: &str) -> &'static str {
    const SUFFIXES: &[(&str, &str)] = &[
        ("_deg_per_s", "deg/s"),
        ("_deg_per_m", "deg/m"),
        ("_rad_per_s", "rad/s"),
        ("_mps", "m/s"),
        ("_pct", "%"),
        ("_deg", "deg"),
        ("_rad", "rad"),
        ("_mm", "mm"),
        ("_cm", "cm"),
        ("_m", "m"),
        ("_s", "s"),
        ("_px", "px"),
    ];
    SUFFIXES
        .iter()
        .find(|(s, _)| key.ends_with(s))
        .map_or("", |(_, u)| u)
}

/// The one constant rule: every finding parameter is `DOMAIN.EFFECT.KEY` (an effect of the
/// shared camera catalogue is `camera.*` whichever domain saw it; valid for what the
/// head's constant of that name says, else for the kind and number of inputs), status
/// `finding`; every other scalar constant the head declares (`{"value", "ci95", "valid_for",
/// "status", "evidence"}`) is served as it is, status `hypothesis` unless it says `finding`.
pub fn constants_of(domain: &str, header: &AnalysisHeader, inputs: usize) -> Vec<Constant> {
    let mut out: Vec<Constant> = Vec::new();
    for f in &header.findings {
        let spec = crate::sim::effects::spec(&f.effect);
        for (key, value) in &f.parameters {
            // What changed in the world (which door, how many people) is the report's, not a
            // constant.
            if spec.is_some_and(|s| s.params.iter().any(|p| p.key == key && !p.served)) {
                continue;
            }
            // An effect of a shared catalogue (the camera's, the odometry's) is that sensor's,
            // whichever domain saw it: a gyro scale found from the visual compass is the
            // odometry's constant.
            let owner = match spec {
                Some(s)
                    if s.domain == crate::sim::effects::CAMERA
                        || s.domain == crate::sim::effects::ODOMETRY =>
                {
                    s.domain
                }
                _ => domain,
            };
            let name = format!("{owner}.{}.{key}", f.effect);
            let ci95 = f.ci95.get(key).copied().unwrap_or([f64::NAN, f64::NAN]);
            let declared = header
                .constants
                .get(&name)
                .map(|c| c["valid_for"].clone())
                .filter(|v| !v.is_null());
            let valid_for = declared.unwrap_or_else(
                || serde_json::json!({ "kind": header.kind, "recordings": inputs }),
            );
            out.push(Constant {
                unit: unit_of(key).into(),
                name,
                value: *value,
                ci95,
                valid_for,
                status: FINDING.into(),
                evidence: f.evidence.clone(),
            });
        }
    }
    for (name, c) in &header.constants {
        let (Some(value), Some(ci)) = (c["value"].as_f64(), c["ci95"].as_array()) else {
            continue;
        };
        if out.iter().any(|o| &o.name == name) || ci.len() != 2 {
            continue;
        }
        let key = name.rsplit('.').next().unwrap_or("");
        let ci95 = [
            ci[0].as_f64().unwrap_or(f64::NAN),
            ci[1].as_f64().unwrap_or(f64::NAN),
        ];
        // A constant the engine did not find is a hypothesis unless its domain says it is a
        // finding's (and then it must say which): nothing bypasses the verdict silently.
        let status = match c["status"].as_str() {
            Some(FINDING) => FINDING,
            _ => HYPOTHESIS,
        };
        let evidence = c["evidence"].as_str().map_or_else(
            || "served by the domain without an engine finding".to_string(),
            str::to_string,
        );
        out.push(Constant {
            name: name.clone(),
            value,
            ci95,
            unit: unit_of(key).into(),
            valid_for: c["valid_for"].clone(),
            status: status.into(),
            evidence,
        });
    }
    // A value or interval that is not finite is no constant a robot can use.
    out.retain(|c| c.value.is_finite() && c.ci95.iter().all(|x| x.is_finite()));
    out
}

/// The domains this build knows, in report order.
pub struct Registry {
    domains: Vec<Box<dyn Domain>>,
}

impl Default for Registry {
    fn default() -> Self {
        Registry::builtin()
    }
}

impl Registry {
    /// No domains (tests build their own).
    pub fn empty() -> Self {
        Registry {
            domains: Vec::new(),
        }
    }

    /// Every domain of this build.
    pub fn builtin() -> Self {
        Registry::empty()
            .with(Box::new(crate::laser::LaserDomain))
            .with(Box::new(crate::odometry::OdometryDomain))
            .with(Box::new(crate::initial_pose::InitialPoseDomain))
            .with(Box::new(crate::marker::MarkerDomain))
            .with(Box::new(crate::vision_pose::VisionPoseDomain))
            .with(Box::new(crate::topological::TopologicalDomain))
    }

    /// Add a domain (one call: everything else follows from the trait).
    pub fn with(mut self, d: Box<dyn Domain>) -> Self {
        self.register(d);
        self
    }

    pub fn register(&mut self, d: Box<dyn Domain>) {
        self.domains.push(d);
    }

    pub fn domains(&self) -> impl Iterator<Item = &dyn Domain> {
        self.domains.iter().map(|d| d.as_ref())
    }

    /// Every recording kind with its inspect rules.
    pub fn inspect_rules(&self) -> Vec<KindRules> {
        self.domains().flat_map(|d| d.recording_kinds()).collect()
    }

    /// Recording kinds, in registry order.
    pub fn recording_kinds(&self) -> Vec<String> {
        self.inspect_rules().into_iter().map(|r| r.kind).collect()
    }

    /// Every kind an analysis can have: recording kinds and table kinds.
    pub fn kinds(&self) -> Vec<String> {
        let mut k = self.recording_kinds();
        for t in self.domains().flat_map(|d| d.tables()) {
            if !k.iter().any(|x| x == t.kind) {
                k.push(t.kind.to_string());
            }
        }
        k
    }

    /// The domain of a kind (recording or table kind), and its position in the registry.
    pub fn domain_of(&self, kind: &str) -> Result<(usize, &dyn Domain)> {
        self.domains()
            .enumerate()
            .find(|(_, d)| {
                d.recording_kinds().iter().any(|r| r.kind == kind)
                    || d.tables().iter().any(|t| t.kind == kind)
            })
            .ok_or_else(|| AnalysisError::UnknownKind {
                kind: kind.into(),
                known: self.kinds().join(", "),
            })
    }

    /// The robot of a table kind's published tables ([`TableSpec::robot`]); [`TABLE_ROBOT`]
    /// for a kind no spec declares.
    pub fn table_robot(&self, kind: &str) -> &'static str {
        self.domains()
            .flat_map(|d| d.tables())
            .find(|s| s.kind == kind)
            .map_or(TABLE_ROBOT, |s| s.robot)
    }

    /// Which table spec a CSV table matches (the first, in registry order).
    pub fn table_spec(&self, t: &Table) -> Option<TableSpec> {
        self.domains()
            .flat_map(|d| d.tables())
            .find(|s| (s.recognise)(t))
    }

    /// Every effect of every domain, once (domains that see through a camera share the
    /// camera catalogue).
    pub fn effects(&self) -> Vec<&'static EffectSpec> {
        let mut out: Vec<&'static EffectSpec> = Vec::new();
        for e in self.domains().flat_map(|d| d.effects()) {
            if !out.iter().any(|o| o.name == e.name) {
                out.push(e);
            }
        }
        out
    }

    /// Parse `name:key=value,...` against the registry's catalogue.
    pub fn parse_effect(&self, s: &str) -> Result<Effect> {
        Effect::parse_in(s, &self.effects())
    }

    /// The effects of a scenario, checked against the domain of its kind.
    pub fn effect_set(&self, sc: &Scenario) -> Result<EffectSet> {
        let (_, domain) = self.domain_of(sc.kind.as_str())?;
        let effects = sc
            .effects
            .iter()
            .map(|e| self.parse_effect(e))
            .collect::<Result<Vec<Effect>>>()?;
        let set = EffectSet::new(effects)?;
        let listed = domain.effects();
        if let Some(e) = set
            .effects
            .iter()
            .find(|e| !listed.iter().any(|s| s.name == e.name()))
        {
            return Err(AnalysisError::Effect {
                effect: e.name().into(),
                reason: format!("does not apply to {} trials", sc.kind),
            });
        }
        Ok(set)
    }

    /// Simulate a scenario: trial metadata, attachments, then messages in stamp order.
    pub fn simulate(&self, sc: &Scenario) -> Result<Vec<Item>> {
        let mut items = Vec::new();
        self.simulate_into(sc, &mut |i| {
            items.push(i);
            Ok(())
        })?;
        Ok(items)
    }

    /// Every key of a scenario outside its own fields must be the section of a registered
    /// domain; an unknown one is an error naming it and the known sections.
    pub fn check_sections(&self, sc: &Scenario) -> Result<()> {
        sc.check_protocols()
            .map_err(|reason| AnalysisError::Scenario {
                origin: "scenario".into(),
                reason,
            })?;
        let known: Vec<&str> = self
            .domains()
            .filter_map(|d| d.scenario_section())
            .collect();
        if let Some(k) = sc.sections.keys().find(|k| !known.contains(&k.as_str())) {
            return Err(AnalysisError::Scenario {
                origin: "scenario".into(),
                reason: format!("unknown key `{k}` (scenario keys: kind, seed, robot, trial_id, started_at, effects, and the sections {})", ["laser", "odometry"].iter().copied().chain(known.iter().copied()).collect::<Vec<_>>().join(", ")),
            });
        }
        for d in self.domains() {
            if let Some(v) = d.scenario_section().and_then(|n| sc.sections.get(n)) {
                d.check_section(v)?;
            }
        }
        Ok(())
    }

    /// Simulate a scenario into `sink`, in the order a recorder writes: metadata, attachments,
    /// messages by stamp; nothing is collected. Returns the number of messages.
    pub fn simulate_into(
        &self,
        sc: &Scenario,
        sink: &mut dyn FnMut(Item) -> Result<()>,
    ) -> Result<u64> {
        self.check_sections(sc)?;
        let fx = self.effect_set(sc)?;
        let (_, domain) = self.domain_of(sc.kind.as_str())?;
        let started = sc.started_at()?;
        let t0_ns = started
            .duration_since(SystemTime::UNIX_EPOCH)
            .unwrap_or(Duration::ZERO)
            .as_nanos() as u64;
        let mut md = TrialMetadata::new(sc.kind.clone(), &sc.robot, &sc.trial_id(), started);
        md.site = Some("fieldcal simulator".into());
        md.notes = Some(if fx.effects.is_empty() {
            "simulated, no effects".to_string()
        } else {
            // The truth is written down, so a test can always tell what was hidden.
            format!(
                "simulated, effects: {}",
                fx.effects
                    .iter()
                    .map(|e| e.to_string())
                    .collect::<Vec<_>>()
                    .join("; ")
            )
        });
        let mut sim = Simulation {
            scenario: sc,
            effects: &fx,
            rng: ChaCha8Rng::seed_from_u64(sc.seed),
            t0_ns,
            started,
            out: Emitter::new(md, sink),
        };
        domain.simulate(&mut sim)?;
        sim.out.finish()
    }

    /// Simulate on a producer thread (see [`SimStream`]); the scenario is checked first, so a
    /// bad effect or kind is an error here, not a short stream.
    pub fn simulate_stream(
        self: std::sync::Arc<Self>,
        sc: Scenario,
        capacity: usize,
    ) -> Result<SimStream> {
        self.check_sections(&sc)?;
        self.effect_set(&sc)?;
        sc.started_at()?;
        let (tx, rx) = std::sync::mpsc::sync_channel(capacity.max(1));
        // Until the simulation finishes, the outcome says it did not: a panic on the thread
        // leaves this, so a truncated stream is never taken for a whole one.
        let outcome = std::sync::Arc::new(std::sync::Mutex::new(Some(
            "the simulator stopped before the end of the trial".to_string(),
        )));
        let slot = outcome.clone();
        std::thread::Builder::new()
            .name("simulator".into())
            .spawn(move || {
                let mut consumer_gone = false;
                let r = self.simulate_into(&sc, &mut |i| {
                    tx.send(i).map_err(|_| {
                        consumer_gone = true;
                        AnalysisError::Scenario {
                            origin: "simulator".into(),
                            reason: "the consumer stopped".into(),
                        }
                    })
                });
                let mut outcome = slot.lock().unwrap_or_else(|p| p.into_inner());
                *outcome = match (r, consumer_gone) {
                    (Err(e), false) => Some(e.to_string()),
                    _ => None,
                };
            })
            .map_err(|e| AnalysisError::Scenario {
                origin: "simulator".into(),
                reason: format!("cannot start the simulator thread: {e}"),
            })?;
        Ok(SimStream { rx, outcome })
    }

    /// A few lines for `--help`: each domain, its kinds and tables.
    pub fn help(&self) -> String {
        let mut s = String::new();
        for d in self.domains() {
            let kinds: Vec<String> = d.recording_kinds().into_iter().map(|r| r.kind).collect();
            let tables: Vec<&str> = d.tables().iter().map(|t| t.kind).collect();
            s.push_str(&format!("  {:<13} {}", d.name(), d.about()));
            if !kinds.is_empty() {
                s.push_str(&format!("; recordings: {}", kinds.join(", ")));
            }
            if !tables.is_empty() {
                s.push_str(&format!("; tables: {}", tables.join(", ")));
            }
            s.push('\n');
        }
        s
    }
}

/// Kind and robot of a recording, from its metadata or what was given for it (messages are not
/// decoded). A file with neither is an error saying what to give.
pub fn recording_kind(rec: &Recording) -> Result<(String, String)> {
    let contents = rec.read_summary()?;
    let origin = rec.path.display().to_string();
    let md = contents.metadata_named(METADATA_NAME).ok_or_else(|| AnalysisError::Data {
        origin: origin.clone(),
        reason: "no fieldcal.trial metadata (a plain rosbag2 recording?): give its --kind, --robot and --trial-id (and --environment for kinds that need walls), or record it with `fieldcal record`".into(),
    })?;
    let md = TrialMetadata::from_map(md).map_err(|e| AnalysisError::Data {
        origin,
        reason: e.to_string(),
    })?;
    Ok((md.kind.as_str().to_string(), md.robot))
}

/// The robot of the DTU field robot's published tables (which name none).
pub const TABLE_ROBOT: &str = "dtu_field_robot";

/// One analysed group, as the CLI prints it and the service stores it.
pub struct GroupAnalysis {
    pub domain: &'static str,
    pub kind: String,
    pub robot: String,
    /// The `analyze --json` document, with `tables` naming the written files and
    /// `report_section` the domain's section.
    pub document: serde_json::Value,
    /// The typed head: findings, engine version, criteria.
    pub header: AnalysisHeader,
    pub text: String,
    pub constants: Vec<Constant>,
    pub section: ReportSection,
    /// Table name → Parquet path (`NAME_csv` → CSV path, `report` → report.txt).
    pub table_paths: BTreeMap<String, String>,
    /// Bytes of the group's files: tables, report.txt, findings.json.
    pub bytes_written: u64,
}

/// `1234567` → `1.2 MB` (decimal units, as `ls -lh --si` prints them).
pub fn human_bytes(b: u64) -> String {
    let b = b as f64;
    if b >= 1e9 {
        format!("{:.2} GB", b / 1e9)
    } else if b >= 1e6 {
        format!("{:.1} MB", b / 1e6)
    } else if b >= 1e3 {
        format!("{:.1} kB", b / 1e3)
    } else {
        format!("{b} B")
    }
}

/// Tables with more rows than this are written as Parquet only, unless CSV is asked for
/// ([`CsvTables::All`], `fieldcal analyze --csv`): a laser trial's per-beam table is 82 MB of
/// CSV beside 3.5 MB of Parquet.
pub const CSV_MAX_ROWS: usize = 10_000;

/// Which tables get a CSV copy beside their Parquet file.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub enum CsvTables {
    /// Tables of at most [`CSV_MAX_ROWS`] rows (the default).
    #[default]
    Small,
    /// Every table.
    All,
}

/// What [`write_tables`] wrote: `name → parquet path`, `name_csv → csv path` (for the tables
/// with a CSV copy), and the bytes written.
pub struct WrittenTables {
    pub paths: BTreeMap<String, String>,
    pub bytes: u64,
}

/// Write named tables into `dir`: each as Parquet, and as CSV as `csv` says.
pub fn write_tables(
    tables: &mut [NamedTable],
    dir: &Path,
    csv: CsvTables,
) -> Result<WrittenTables> {
    let err = |p: &Path, e: &dyn std::fmt::Display| AnalysisError::Table {
        path: p.display().to_string(),
        reason: e.to_string(),
    };
    std::fs::create_dir_all(dir).map_err(|e| err(dir, &e))?;
    let size = |p: &Path| {
        std::fs::metadata(p)
            .map(|m| m.len())
            .map_err(|e| err(p, &e))
    };
    let mut out = WrittenTables {
        paths: BTreeMap::new(),
        bytes: 0,
    };
    for t in tables {
        let pq = dir.join(format!("{}.parquet", t.name));
        ParquetWriter::new(std::fs::File::create(&pq).map_err(|e| err(&pq, &e))?)
            .finish(&mut t.df)
            .map_err(|e| err(&pq, &e))?;
        out.bytes += size(&pq)?;
        out.paths.insert(t.name.clone(), pq.display().to_string());
        let csv_path = dir.join(format!("{}.csv", t.name));
        if csv == CsvTables::All || t.df.height() <= CSV_MAX_ROWS {
            CsvWriter::new(std::fs::File::create(&csv_path).map_err(|e| err(&csv_path, &e))?)
                .finish(&mut t.df)
                .map_err(|e| err(&csv_path, &e))?;
            out.bytes += size(&csv_path)?;
            out.paths
                .insert(format!("{}_csv", t.name), csv_path.display().to_string());
        } else if csv_path.exists() {
            // A CSV of an earlier `--csv` run would be stale beside the new Parquet file.
            std::fs::remove_file(&csv_path).map_err(|e| err(&csv_path, &e))?;
        }
    }
    Ok(out)
}

/// Analyse one group of inputs of `kind` (recordings of one robot, or published tables):
/// tables, findings.json and report.txt into `out/ROBOT-KIND/`. The one place a group is
/// analysed, for the CLI and the service's jobs alike.
pub fn run_group(
    reg: &Registry,
    kind: &str,
    robot: &str,
    input: Input<'_>,
    out: &Path,
    csv: CsvTables,
) -> Result<GroupAnalysis> {
    let started = Instant::now();
    let (_, domain) = reg.domain_of(kind)?;
    eprintln!(
        "analysing {} {kind} input(s) of {robot} ({} domain)…",
        input.len(),
        domain.name()
    );
    let mut r = domain.analyze(kind, robot, &input)?;
    // Every section says what the rule is, what this design could have found, and what the
    // domain's standard design was measured to find (`fieldcal bench power`).
    let limits: Vec<String> = r
        .header
        .limits
        .iter()
        .map(crate::report::limit_sentence)
        .collect();
    if !limits.is_empty() {
        r.section.paragraphs.push(format!(
            "Decision rule: {}. What this recording's design could have found of the effects not found: {}.",
            crate::report::rule_sentence(&r.header.criteria),
            limits.join("; ")
        ));
    }
    if !r.header.design_advice.is_empty() {
        let a: Vec<String> = r
            .header
            .design_advice
            .iter()
            .map(crate::report::advice_sentence)
            .collect();
        r.section.paragraphs.push(format!(
            "To see more (simulated with the fitted model, limits from the engine's own test): {}.",
            a.join("; ")
        ));
    }
    if let Some(t) = domain
        .power_table()
        .and_then(|j| crate::power::PowerTable::parse(j).ok())
    {
        r.section.paragraphs.push(crate::power::sentence(&t));
    }
    // A robot name comes from a recording; it never leaves `out` (admission refuses unsafe
    // names, and this keeps a stray one inside).
    let name: String = format!("{robot}-{kind}")
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || "._-".contains(c) {
                c
            } else {
                '_'
            }
        })
        .collect();
    let dir = out.join(name.trim_start_matches('.'));
    let written = write_tables(&mut r.tables, &dir, csv)?;
    let mut table_paths = written.paths;
    table_paths.insert(
        "report".into(),
        dir.join("report.txt").display().to_string(),
    );
    let io = |p: &Path, e: std::io::Error| AnalysisError::Table {
        path: p.display().to_string(),
        reason: e.to_string(),
    };
    let report = dir.join("report.txt");
    std::fs::write(&report, &r.text).map_err(|e| io(&report, e))?;
    let findings = dir.join("findings.json");
    let mut document = r.document;
    if let Some(obj) = document.as_object_mut() {
        obj.insert(
            "tables".into(),
            serde_json::to_value(&table_paths).unwrap_or_default(),
        );
        obj.insert(
            "report_section".into(),
            serde_json::to_value(&r.section).unwrap_or_default(),
        );
    }
    let json = serde_json::to_vec_pretty(&document).unwrap_or_default();
    std::fs::write(&findings, &json).map_err(|e| io(&findings, e))?;
    // This group's files: tables, report.txt and findings.json. The `--json` document and
    // the service's copy carry the number; findings.json, written before it is known, not.
    let bytes_written = written.bytes + r.text.len() as u64 + json.len() as u64;
    if let Some(obj) = document.as_object_mut() {
        obj.insert("bytes_written".into(), bytes_written.into());
    }
    eprintln!(
        "  done in {:.1} s{}; {} written to {}",
        started.elapsed().as_secs_f64(),
        if r.summary.is_empty() {
            String::new()
        } else {
            format!(" ({})", r.summary)
        },
        human_bytes(bytes_written),
        dir.display()
    );
    let constants = constants_of(domain.name(), &r.header, input.len());
    Ok(GroupAnalysis {
        domain: domain.name(),
        kind: kind.to_string(),
        robot: robot.to_string(),
        document,
        header: r.header,
        text: r.text,
        constants,
        section: r.section,
        table_paths,
        bytes_written,
    })
}

/// Groups of inputs as [`run_group`] takes them: tables first, then recordings, each in
/// registry order, then by robot.
pub struct Groups {
    pub tables: Vec<(String, Vec<(PathBuf, Table)>)>,
    pub recordings: Vec<((String, String), Vec<Recording>)>,
}

/// Sort files into groups: CSV files by the table spec their columns match, recordings by
/// their metadata's kind and robot. `given` is the trial metadata for recordings that carry
/// none (plain rosbag2 files); files with their own keep theirs. An unknown table or kind is an
/// error naming the file and what is known.
pub fn group_inputs(reg: &Registry, files: &[PathBuf], given: Option<&Given>) -> Result<Groups> {
    let mut tables: BTreeMap<(usize, String), Vec<(PathBuf, Table)>> = BTreeMap::new();
    let mut recs: BTreeMap<(usize, String, String), Vec<Recording>> = BTreeMap::new();
    for f in files {
        if f.extension().is_some_and(|e| e.eq_ignore_ascii_case("csv")) {
            let t = Table::read(f)?;
            let Some(spec) = reg.table_spec(&t) else {
                let known: Vec<&str> = reg
                    .domains()
                    .flat_map(|d| d.tables())
                    .map(|s| s.about)
                    .collect();
                return Err(AnalysisError::Data {
                    origin: f.display().to_string(),
                    reason: format!(
                        "not a table fieldcal analyses (known: {}; columns are {:?})",
                        known.join("; "),
                        t.df.get_column_names()
                    ),
                });
            };
            let (i, _) = reg.domain_of(spec.kind)?;
            tables
                .entry((i, spec.kind.to_string()))
                .or_default()
                .push((f.clone(), t));
            continue;
        }
        let rec = match given {
            Some(g) if !Recording::has_own_metadata(f)? => Recording {
                path: f.clone(),
                given: Some(g.clone()),
                source: None,
            },
            _ => Recording::file(f),
        };
        let (kind, robot) = recording_kind(&rec)?;
        let (i, _) = reg.domain_of(&kind).map_err(|e| AnalysisError::Data {
            origin: f.display().to_string(),
            reason: e.to_string(),
        })?;
        recs.entry((i, kind, robot)).or_default().push(rec);
    }
    Ok(Groups {
        tables: tables.into_iter().map(|((_, k), v)| (k, v)).collect(),
        recordings: recs.into_iter().map(|((_, k, r), v)| ((k, r), v)).collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn large_tables_are_parquet_only_unless_csv_is_asked_for() {
        let dir = tempfile::tempdir().unwrap();
        let table = |name: &str, rows: usize| NamedTable {
            name: name.into(),
            df: df!(
                "beam" => (0..rows as u32).collect::<Vec<u32>>(),
                "range_m" => (0..rows).map(|i| i as f64 * 0.25).collect::<Vec<f64>>(),
            )
            .unwrap(),
        };
        let mut tables = vec![table("small", 3), table("large", CSV_MAX_ROWS + 1)];
        let files = |d: &Path| {
            let mut v: Vec<String> = std::fs::read_dir(d)
                .unwrap()
                .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .collect();
            v.sort();
            v
        };
        let on_disk = |d: &Path| -> u64 {
            std::fs::read_dir(d)
                .unwrap()
                .map(|e| e.unwrap().metadata().unwrap().len())
                .sum()
        };
        let all = write_tables(&mut tables, dir.path(), CsvTables::All).unwrap();
        assert_eq!(
            files(dir.path()),
            ["large.csv", "large.parquet", "small.csv", "small.parquet"]
        );
        assert_eq!(all.bytes, on_disk(dir.path()));
        let small = write_tables(&mut tables, dir.path(), CsvTables::Small).unwrap();
        // The large table's CSV of the earlier run is gone, not left stale.
        assert_eq!(
            files(dir.path()),
            ["large.parquet", "small.csv", "small.parquet"]
        );
        assert!(!small.paths.contains_key("large_csv") && small.paths.contains_key("small_csv"));
        assert_eq!(small.bytes, on_disk(dir.path()));
        assert!(
            small.bytes * 3 < all.bytes,
            "{} vs {}",
            small.bytes,
            all.bytes
        );
        // Served from Parquet: the same rows, and the same CSV as the file it replaces.
        let mut back = Table::read_written(&dir.path().join("large.parquet")).unwrap();
        assert_eq!(back.df.height(), CSV_MAX_ROWS + 1);
        let rows = back.to_json_rows();
        assert_eq!(rows[4]["range_m"].as_f64(), Some(1.0));
        let mut csv = Vec::new();
        CsvWriter::new(&mut csv).finish(&mut tables[1].df).unwrap();
        assert_eq!(back.to_csv_bytes().unwrap(), csv);
    }

    fn workspace() -> PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .parent()
            .expect("workspace root")
            .to_path_buf()
    }

    /// Production source of the three crates: every `.rs` file under `*/src`, without unit-test
    /// files (`tests.rs`) and without what follows a `#[cfg(test)]` line.
    fn production_sources() -> Vec<(PathBuf, String)> {
        let mut out = Vec::new();
        let mut stack: Vec<PathBuf> = ["ingest/src", "analysis/src", "api/src"]
            .iter()
            .map(|d| workspace().join(d))
            .collect();
        while let Some(dir) = stack.pop() {
            for e in std::fs::read_dir(&dir).expect("source dir") {
                let p = e.expect("entry").path();
                if p.is_dir() {
                    stack.push(p);
                } else if p.extension().is_some_and(|x| x == "rs")
                    && p.file_name()
                        .is_some_and(|n| !n.to_string_lossy().ends_with("tests.rs"))
                {
                    let text = std::fs::read_to_string(&p).expect("readable");
                    let code = match text.find("#[cfg(test)]\nmod ") {
                        Some(i) => text[..i].to_string(),
                        None => text,
                    };
                    out.push((p, code));
                }
            }
        }
        out
    }

    /// Architecture invariant: each kind string appears once in the code, in the `KIND`
    /// constant of the domain that declares it. Everything else asks the registry.
    #[test]
    fn tidy_no_kind_string_outside_its_domain() {
        let reg = Registry::builtin();
        let kinds = reg.kinds();
        assert!(kinds.len() >= 4, "the registry lists {kinds:?}");
        let sources = production_sources();
        assert!(
            sources.len() > 30,
            "found only {} source files",
            sources.len()
        );
        for k in &kinds {
            let lit = format!("\"{k}\"");
            let places: Vec<String> = sources
                .iter()
                .flat_map(|(p, text)| {
                    text.lines()
                        .enumerate()
                        .filter(|(_, l)| l.contains(&lit))
                        .map(move |(i, l)| format!("{}:{}: {}", p.display(), i + 1, l.trim()))
                })
                .collect();
            assert_eq!(
                places.len(),
                1,
                "kind {lit} must appear once, in its domain's KIND constant; found:\n{}",
                places.join("\n")
            );
            assert!(
                places[0].contains("pub const KIND: &str"),
                "{lit} is declared outside a KIND constant: {}",
                places[0]
            );
        }
    }

    /// `docs/effects.md` documents exactly the registry's effects and keys.
    #[test]
    fn tidy_effects_doc_matches_the_catalogue() {
        let doc =
            std::fs::read_to_string(workspace().join("docs/effects.md")).expect("docs/effects.md");
        let mut documented: BTreeMap<String, Vec<String>> = BTreeMap::new();
        for line in doc.lines().filter(|l| l.starts_with("| `")) {
            let cells: Vec<&str> = line.split('|').map(str::trim).collect();
            let name = cells[1].trim_matches('`').to_string();
            let keys = cells[2]
                .split(',')
                .map(|k| k.trim().trim_matches('`').to_string())
                .filter(|k| !k.is_empty())
                .collect();
            documented.insert(name, keys);
        }
        let reg = Registry::builtin();
        let effects = reg.effects();
        assert!(
            effects.len() >= 14,
            "{} effects in the registry",
            effects.len()
        );
        let catalogue: BTreeMap<String, Vec<String>> = effects
            .iter()
            .map(|e| {
                (
                    e.name.to_string(),
                    e.params.iter().map(|k| k.key.to_string()).collect(),
                )
            })
            .collect();
        assert_eq!(
            documented, catalogue,
            "docs/effects.md and the catalogue differ"
        );
    }

    #[test]
    fn registry_names_unknown_kinds_and_every_domain_declares_its_parts() {
        let reg = Registry::builtin();
        let err = reg
            .domain_of("juggling")
            .err()
            .expect("unknown")
            .to_string();
        for k in reg.kinds() {
            assert!(err.contains(&k), "{err} does not list {k}");
        }
        let names: Vec<&str> = reg.domains().map(|d| d.name()).collect();
        assert_eq!(names.len(), 6, "{names:?}");
        for d in reg.domains() {
            assert!(
                !d.recording_kinds().is_empty() || !d.tables().is_empty(),
                "{} reads nothing",
                d.name()
            );
            for e in d.effects() {
                // Its own effects, or a shared catalogue's: the camera's (every domain that
                // sees through a camera) or the odometry's (trials that drive with it).
                assert!(
                    e.domain == d.name()
                        || e.domain == crate::sim::effects::CAMERA
                        || e.domain == crate::sim::effects::ODOMETRY,
                    "{} is listed by {}",
                    e.name,
                    d.name()
                );
            }
        }
        let help = reg.help();
        assert_eq!(help.lines().count(), 6, "{help}");
    }

    #[test]
    fn constants_follow_the_one_naming_rule() {
        use crate::report::{Baseline, FindingOut};
        let finding = |effect: &str, key: &str, v: f64| FindingOut {
            effect: effect.into(),
            parameters: [(key.to_string(), v)].into_iter().collect(),
            ci95: [(key.to_string(), [v - 1.0, v + 1.0])]
                .into_iter()
                .collect(),
            gain_pct: 10.0,
            evidence: String::new(),
            cause: String::new(),
        };
        let mut header = AnalysisHeader {
            kind: "k".into(),
            robot: "r".into(),
            recordings: vec![],
            engine_version: "0".into(),
            baseline: Baseline {
                model: "m".into(),
                heldout_rms: 1.0,
                unit: "m".into(),
                heldout_rms_m: 1.0,
                n: 1,
                groups: 1,
            },
            findings: vec![
                finding("mount_yaw", "yaw_deg", 0.4),
                finding("gyro_bias", "bias_deg_per_s", 0.01),
                finding("focal_error", "scale_pct", -1.0),
                // Which door changed is the report's, not a constant.
                finding("door_state_change", "door", 1.0),
            ],
            confounded: vec![],
            constants: BTreeMap::new(),
            search: vec![],
            limits: vec![],
            design_advice: vec![],
            criteria: Default::default(),
            tables: BTreeMap::new(),
        };
        // An odometry effect is the odometry's constant whichever domain found it; the
        // domain declares its valid_for under that name.
        header.constants.insert(
            "odometry.gyro_bias.bias_deg_per_s".into(),
            serde_json::json!({ "value": 0.01, "ci95": [0.0, 0.02], "valid_for": { "runs": 3 } }),
        );
        header.constants.insert(
            "d.extra.heading_bias_deg".into(),
            serde_json::json!({ "value": 1.5, "ci95": [1.0, 2.0], "valid_for": { "drives": 8 } }),
        );
        header
            .constants
            .insert("d.model".into(), serde_json::json!({ "mount_yaw": {} }));
        let c = constants_of("d", &header, 2);
        let names: Vec<&str> = c.iter().map(|c| c.name.as_str()).collect();
        assert_eq!(
            names,
            [
                "d.mount_yaw.yaw_deg",
                "odometry.gyro_bias.bias_deg_per_s",
                "camera.focal_error.scale_pct",
                "d.extra.heading_bias_deg"
            ]
        );
        assert_eq!(
            (c[0].unit.as_str(), c[1].unit.as_str(), c[3].unit.as_str()),
            ("deg", "deg/s", "deg")
        );
        assert_eq!(
            c[0].valid_for,
            serde_json::json!({ "kind": "k", "recordings": 2 })
        );
        assert_eq!(c[1].valid_for, serde_json::json!({ "runs": 3 }));
        assert_eq!(c[3].ci95, [1.0, 2.0]);
    }
}
