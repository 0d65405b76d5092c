//! What every analysis reports, whatever its domain: the common head of the
//! `fieldcal analyze` JSON (`kind`, `robot`, `recordings`, `baseline`, `findings`,
//! `confounded`, `constants`, `search`, `criteria`, `tables`) and the finding shape.

use std::collections::BTreeMap;

use serde::Serialize;

use crate::discovery::{self, Criteria, Discovery};

/// A recording that went into the analysis.
#[derive(Debug, Clone, Serialize)]
pub struct RecordingUsed {
    pub path: String,
    pub trial_id: String,
    pub segments: usize,
    /// Messages read, per topic (whatever the domain).
    pub messages: BTreeMap<String, u64>,
    /// The `/scan` count (kept for scripts that read it; `messages` has every topic).
    pub scans: usize,
    pub skipped: Vec<String>,
}

/// The trial metadata of a read recording, checked to be of `kind` (the one check every
/// extractor makes; errors name the file).
pub fn trial_metadata_of_kind(
    contents: &fieldcal_ingest::read::Contents,
    path: &std::path::Path,
    kind: &str,
) -> crate::Result<fieldcal_ingest::trial::TrialMetadata> {
    let bad = |reason: String| crate::AnalysisError::Data {
        origin: path.display().to_string(),
        reason,
    };
    let md = contents
        .metadata_named(fieldcal_ingest::trial::METADATA_NAME)
        .ok_or_else(|| bad("no fieldcal.trial metadata".into()))?;
    let md = fieldcal_ingest::trial::TrialMetadata::from_map(md)?;
    if md.kind.as_str() != kind {
        return Err(bad(format!("is a {} trial, not {kind}", md.kind)));
    }
    Ok(md)
}

/// A recording's `environment.json`, required and checked; `holds` says what the kind needs
/// from it (for the error that names the file).
pub fn environment_of(
    contents: &fieldcal_ingest::read::Contents,
    path: &std::path::Path,
    holds: &str,
) -> crate::Result<fieldcal_ingest::trial::Environment> {
    let env = contents
        .attachment_named(fieldcal_ingest::trial::ENVIRONMENT_ATTACHMENT)
        .ok_or_else(|| crate::AnalysisError::Data {
            origin: path.display().to_string(),
            reason: format!("no environment.json attachment ({holds})"),
        })?;
    Ok(fieldcal_ingest::trial::Environment::from_json(&env.data)?)
}

/// Count one message of `topic` (no allocation once the topic is known).
pub fn count_message(messages: &mut BTreeMap<String, u64>, topic: &str) {
    match messages.get_mut(topic) {
        Some(n) => *n += 1,
        None => {
            messages.insert(topic.to_string(), 1);
        }
    }
}

/// One kept effect, in the JSON shape of `fieldcal analyze`.
#[derive(Debug, Clone, Serialize)]
pub struct FindingOut {
    pub effect: String,
    pub parameters: BTreeMap<String, f64>,
    pub ci95: BTreeMap<String, [f64; 2]>,
    pub gain_pct: f64,
    pub evidence: String,
    pub cause: String,
}

impl FindingOut {
    /// From an engine finding; `cause` writes the sentence, `groups` names what a group is.
    /// `replicates`: of the engine's test, for the resolution of the p-value printed.
    pub fn from_finding(
        f: &discovery::Finding,
        cause: impl Fn(&str, &[(String, f64)]) -> String,
        groups: &str,
        replicates: usize,
    ) -> Self {
        FindingOut {
            effect: f.effect.clone(),
            parameters: f.parameters.iter().cloned().collect(),
            ci95: f.ci95.iter().map(|(k, lo, hi)| (k.clone(), [*lo, *hi])).collect(),
            gain_pct: f.gain_pct,
            evidence: format!("p {} (the engine's test of adding it to the others); held-out RMS −{:.1} %; paired z {:.1} over {groups}; ΔBIC {:.0}", discovery::fmt_p(f.p_value, replicates), f.gain_pct, f.z, f.delta_bic),
            cause: cause(&f.effect, &f.parameters),
        }
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct Baseline {
    pub model: String,
    /// Held-out RMS of the baseline model, in `unit`.
    pub heldout_rms: f64,
    /// The unit of the domain's residuals (e.g. `m`, or `m (end position; heading × 1 m)`).
    pub unit: String,
    /// The same number (kept for scripts that read it; see `heldout_rms` and `unit`).
    pub heldout_rms_m: f64,
    pub n: usize,
    pub groups: usize,
}

/// The fields every analysis shares; flattened into each domain's result.
#[derive(Debug, Clone, Serialize)]
pub struct AnalysisHeader {
    pub kind: String,
    pub robot: String,
    pub recordings: Vec<RecordingUsed>,
    pub engine_version: String,
    pub baseline: Baseline,
    pub findings: Vec<FindingOut>,
    pub confounded: Vec<discovery::Confounded>,
    pub constants: BTreeMap<String, serde_json::Value>,
    pub search: Vec<discovery::Step>,
    /// What this recording's design could have found of each effect not found.
    pub limits: Vec<discovery::Limit>,
    /// Extra runs or poses that would make an effect not found observable, or find it
    /// smaller (computed: simulated with the fitted model, limits from the engine's test).
    pub design_advice: Vec<Advice>,
    pub criteria: Criteria,
    pub tables: BTreeMap<String, String>,
}

impl AnalysisHeader {
    /// The head of an analysis from the engine's result; `cause` and `groups` as in
    /// [`FindingOut::from_finding`]. Constants and tables start empty.
    pub fn new(
        kind: &str,
        robot: String,
        recordings: Vec<RecordingUsed>,
        baseline_model: &str,
        d: &Discovery,
        cause: impl Fn(&str, &[(String, f64)]) -> String,
        groups: &str,
    ) -> Self {
        AnalysisHeader {
            kind: kind.into(),
            robot,
            recordings,
            engine_version: env!("CARGO_PKG_VERSION").into(),
            baseline: Baseline {
                model: baseline_model.into(),
                heldout_rms: d.baseline_heldout_rms,
                unit: "m".into(),
                heldout_rms_m: d.baseline_heldout_rms,
                n: d.n,
                groups: d.groups,
            },
            findings: d
                .findings
                .iter()
                .map(|f| FindingOut::from_finding(f, &cause, groups, d.criteria.replicates))
                .collect(),
            confounded: d.confounded.clone(),
            constants: BTreeMap::new(),
            search: d.steps.clone(),
            limits: d.limits.clone(),
            design_advice: Vec::new(),
            criteria: d.criteria.clone(),
            tables: BTreeMap::new(),
        }
    }
}

/// The decision rule in one sentence (the report and the text reports state it).
pub fn rule_sentence(c: &Criteria) -> String {
    format!(
        "an effect is found when the engine's max-T test over the candidates rejects \"no further effect\" at p ≤ {} ({} noise replicates from the current model; pairs at p ≤ {}) and it lowers the held-out RMS; at most {} % false claims per analysis of data with no effect",
        c.alpha_singles(),
        c.replicates,
        c.alpha_pairs,
        c.alpha * 100.0
    )
}

/// One detection limit in words: "not found; would have been found above X".
pub fn limit_sentence(l: &discovery::Limit) -> String {
    let unit = crate::domain::unit_of(&l.key);
    if let Some(g) = &l.contained_in {
        return format!("{}: a special case of the found {g}", l.effect);
    }
    if !l.observable {
        return format!("{}: not observable with this design", l.effect);
    }
    match l.detectable_above {
        Some(x) => format!(
            "{}: not found; this design finds {} ≥ {} {unit} in {:.0} % of trials",
            l.effect,
            l.key,
            sig3(x),
            l.power * 100.0
        ),
        None => format!(
            "{}: not found; this design cannot find it {:.0} % of the time anywhere within its physical range (|{}| ≤ {} {unit})",
            l.effect,
            l.power * 100.0,
            l.key,
            sig3(l.physical_max)
        ),
    }
}

/// One proposal of extra measurements for one effect, with the detection limit it would give.
#[derive(Debug, Clone, Serialize)]
pub struct Advice {
    pub effect: String,
    pub key: String,
    /// What to add, in words (e.g. "2 UMBmark squares each way, 4 m sides").
    pub add: String,
    /// The limit now (`None`: not found anywhere within the physical range, or not
    /// observable) and with the proposal.
    pub detectable_now: Option<f64>,
    pub detectable_with: f64,
    pub power: f64,
}

/// A proposal in words.
pub fn advice_sentence(a: &Advice) -> String {
    let unit = crate::domain::unit_of(&a.key);
    format!(
        "{}: add {} and this design finds {} ≥ {} {unit} in {:.0} % of trials (now: {})",
        a.effect,
        a.add,
        a.key,
        sig3(a.detectable_with),
        a.power * 100.0,
        a.detectable_now
            .map_or("not within its physical range".to_string(), |x| format!(
                "≥ {} {unit}",
                sig3(x)
            ))
    )
}

/// Whether a design needs advice: an effect not found (and not contained in a finding) that
/// it cannot find within its physical range, or only above a tenth of it.
pub fn wants_advice(limits: &[discovery::Limit]) -> bool {
    limits.iter().any(|l| {
        l.contained_in.is_none() && l.detectable_above.is_none_or(|x| x > 0.1 * l.physical_max)
    })
}

/// From the limits of a design (`now`) and of the design with a proposal added (`with`), the
/// effects the proposal makes observable or finds at under half of today's limit (more of
/// the same data would also lower a limit, by √2 for twice the data: that is no advice).
pub fn advice_from(now: &[discovery::Limit], with: &[discovery::Limit], add: &str) -> Vec<Advice> {
    with.iter()
        .filter_map(|w| {
            let n = now.iter().find(|n| n.effect == w.effect)?;
            let x = w.detectable_above?;
            if n.contained_in.is_some() || n.detectable_above.is_some_and(|y| x >= 0.5 * y) {
                return None;
            }
            Some(Advice {
                effect: w.effect.clone(),
                key: w.key.clone(),
                add: add.into(),
                detectable_now: n.detectable_above,
                detectable_with: x,
                power: w.power,
            })
        })
        .collect()
}

/// Keep, per effect, the proposal with the smallest limit.
pub fn merge_advice(into: &mut Vec<Advice>, new: Vec<Advice>) {
    for a in new {
        match into.iter_mut().find(|b| b.effect == a.effect) {
            Some(b) if b.detectable_with <= a.detectable_with => {}
            Some(b) => *b = a,
            None => into.push(a),
        }
    }
}

/// Three significant digits, without exponent for everyday magnitudes.
pub fn sig3(x: f64) -> String {
    if x == 0.0 || !x.is_finite() {
        return format!("{x}");
    }
    let digits = (2 - x.abs().log10().floor() as i32).max(0) as usize;
    format!("{x:.digits$}")
}

/// Findings and confounded effects in words, as every domain's text report prints them.
pub fn render_findings(h: &AnalysisHeader) -> String {
    use std::fmt::Write;
    let (findings, confounded, c) = (&h.findings, &h.confounded, &h.criteria);
    let mut s = String::new();
    if findings.is_empty() {
        let _ = writeln!(s, "  findings: none — {}", rule_sentence(c));
    }
    for f in findings {
        let params: Vec<String> = f
            .parameters
            .iter()
            .map(|(k, v)| format!("{k} = {v:.5} [{:.5}, {:.5}]", f.ci95[k][0], f.ci95[k][1]))
            .collect();
        let _ = writeln!(s, "  FOUND {}: {}", f.effect, params.join(", "));
        let _ = writeln!(s, "        {}", f.cause);
        let _ = writeln!(s, "        evidence: {}", f.evidence);
    }
    for k in confounded {
        let _ = writeln!(
            s,
            "  CANNOT SEPARATE {}: {}; to tell them apart: {}",
            k.effects.join(" / "),
            k.reason,
            k.separate_by
        );
    }
    for l in &h.limits {
        let _ = writeln!(s, "  {}", limit_sentence(l));
    }
    for a in &h.design_advice {
        let _ = writeln!(s, "  DESIGN {}", advice_sentence(a));
    }
    s
}
