//! Detection limits and false-claim rates of the engine on a domain's standard design,
//! measured through the simulator (`fieldcal bench power`): for each effect of the catalogue,
//! the smallest magnitude found in ≥ 90 % of the seeds, and the share of clean trials on which
//! anything is claimed.

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::domain::{Input, Registry};
use crate::sim::effects::{EffectSpec, Fit};
use crate::sim::Scenario;
use crate::{AnalysisError, Result};

/// How a study runs.
#[derive(Debug, Clone)]
pub struct PowerOptions {
    /// Seeds per magnitude (the share found must reach `power`).
    pub seeds: u64,
    /// Clean seeds for the false-claim rate.
    pub null_seeds: u64,
    pub power: f64,
    /// First seed (each trial's seed is `first_seed + k`).
    pub first_seed: u64,
}

impl Default for PowerOptions {
    fn default() -> Self {
        PowerOptions {
            seeds: 50,
            null_seeds: 100,
            power: 0.9,
            first_seed: 1_000_000,
        }
    }
}

/// One magnitude tried.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Rung {
    pub magnitude: f64,
    pub found: u64,
    pub seeds: u64,
}

/// One effect's detection limit on the design.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct EffectPower {
    pub effect: String,
    pub key: String,
    pub unit: String,
    /// The smallest magnitude tried that was found in ≥ `power` of the seeds.
    pub detectable_at: Option<f64>,
    /// What the recording's own linearised limit predicted (from the first clean seed).
    pub predicted: Option<f64>,
    pub physical_max: f64,
    pub rungs: Vec<Rung>,
}

/// A domain's power table.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PowerTable {
    pub domain: String,
    pub design: String,
    pub engine_version: String,
    pub seeds: u64,
    pub null_seeds: u64,
    pub null_claims: u64,
    /// Effects claimed on clean trials (name, count).
    pub null_claimed: Vec<(String, u64)>,
    pub power: f64,
    pub effects: Vec<EffectPower>,
}

/// The effect string that hides `spec` with its first parameter at `magnitude`, the others
/// at their null (a time constant at a third of ten minutes).
pub fn effect_string(spec: &EffectSpec, magnitude: f64) -> String {
    let vals: Vec<String> = spec
        .params
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let v = if i == 0 {
                magnitude
            } else {
                match p.fit {
                    Fit::Bounded { initial, .. } => initial,
                    Fit::TrialTime { initial, .. } => 600.0 * initial.0 / initial.1,
                }
            };
            format!("{}={v}", p.key)
        })
        .collect();
    format!("{}:{}", spec.name, vals.join(","))
}

fn physical_max(spec: &EffectSpec) -> f64 {
    match spec.params.first().map(|p| p.fit) {
        Some(Fit::Bounded { lo, hi, .. }) => lo.abs().max(hi.abs()),
        _ => 1.0,
    }
}

/// Simulate `sc` with `effects` at `seed` and run the domain's search; the effects found.
fn trial(
    reg: &Registry,
    sc: &Scenario,
    effects: &[String],
    seed: u64,
) -> Result<crate::discovery::Discovery> {
    let mut sc = sc.clone();
    sc.seed = seed;
    sc.effects = effects.to_vec();
    let (_, domain) = reg.domain_of(sc.kind.as_str())?;
    let rec = crate::sim::simulate_to_temp(reg, &sc)?;
    let d = domain.discover(
        sc.kind.as_str(),
        &Input::Recordings(std::slice::from_ref(&rec.0)),
    );
    d?.ok_or_else(|| AnalysisError::Data {
        origin: domain.name().into(),
        reason: "this domain offers no power study (Domain::discover)".into(),
    })
}

/// Measure the power table of the domain that owns `design`'s kind. `progress` hears one line
/// per magnitude.
pub fn measure(
    reg: &Registry,
    design: &Scenario,
    design_name: &str,
    opts: &PowerOptions,
    progress: &(dyn Fn(&str) + Sync),
) -> Result<PowerTable> {
    let (_, domain) = reg.domain_of(design.kind.as_str())?;
    // Clean trials: the false-claim rate, and the first one's own detection limits.
    let nulls: Vec<crate::discovery::Discovery> = (0..opts.null_seeds)
        .into_par_iter()
        .map(|k| trial(reg, design, &[], opts.first_seed + k))
        .collect::<Result<_>>()?;
    let mut claimed: std::collections::BTreeMap<String, u64> = Default::default();
    let mut null_claims = 0;
    for d in &nulls {
        null_claims += u64::from(!d.findings.is_empty());
        for f in &d.findings {
            *claimed.entry(f.effect.clone()).or_default() += 1;
        }
    }
    progress(&format!(
        "{}: {null_claims} of {} clean trials claimed an effect",
        domain.name(),
        opts.null_seeds
    ));
    let mut effects = Vec::new();
    // `seeds == 0`: the false-claim rate only.
    let specs = if opts.seeds == 0 {
        Vec::new()
    } else {
        domain.effects()
    };
    for spec in specs {
        let Some(first) = spec.params.first() else {
            continue;
        };
        let max = physical_max(spec);
        let predicted = nulls.first().and_then(|d| {
            d.limits
                .iter()
                .find(|l| l.effect == spec.name)
                .and_then(|l| l.detectable_above)
        });
        // Magnitudes in steps of √2 around the predicted limit (or from 1/64 of the range).
        let start = predicted.map_or(max / 64.0, |p| p / 2.0).min(max);
        let ladder: Vec<f64> = (0..14)
            .map(|i| start * 2f64.powf(i as f64 / 2.0))
            .take_while(|m| *m <= max * 1.0001)
            .collect();
        let allowed_misses = ((1.0 - opts.power) * opts.seeds as f64).floor() as u64;
        let mut rungs = Vec::new();
        let mut detectable_at = None;
        for (i, &m) in ladder.iter().enumerate() {
            let fx = vec![effect_string(spec, m)];
            let (mut found, mut done) = (0u64, 0u64);
            // Batches of one per thread; stop as soon as too many misses.
            while done < opts.seeds && done - found <= allowed_misses {
                let batch = (opts.seeds - done).min(rayon::current_num_threads() as u64 * 2);
                let hits: Vec<bool> = (0..batch)
                    .into_par_iter()
                    .map(|k| {
                        let seed = opts.first_seed + 10_000 * (i as u64 + 1) + done + k;
                        trial(reg, design, &fx, seed)
                            .map(|d| d.findings.iter().any(|f| f.effect == spec.name))
                    })
                    .collect::<Result<_>>()?;
                found += hits.iter().filter(|h| **h).count() as u64;
                done += batch;
            }
            progress(&format!(
                "{} {} = {} {}: found in {found} of {done}",
                spec.name,
                first.key,
                crate::report::sig3(m),
                first.unit
            ));
            rungs.push(Rung {
                magnitude: m,
                found,
                seeds: done,
            });
            if done >= opts.seeds && found as f64 >= opts.power * opts.seeds as f64 {
                detectable_at = Some(m);
                break;
            }
        }
        effects.push(EffectPower {
            effect: spec.name.into(),
            key: first.key.into(),
            unit: first.unit.into(),
            detectable_at,
            predicted,
            physical_max: max,
            rungs,
        });
    }
    Ok(PowerTable {
        domain: domain.name().into(),
        design: design_name.into(),
        engine_version: env!("CARGO_PKG_VERSION").into(),
        seeds: opts.seeds,
        null_seeds: opts.null_seeds,
        null_claims,
        null_claimed: claimed.into_iter().collect(),
        power: opts.power,
        effects,
    })
}

impl PowerTable {
    /// Read a table written by `fieldcal bench power --write`.
    pub fn parse(json: &str) -> Result<Self> {
        serde_json::from_str(json).map_err(|e| AnalysisError::Data {
            origin: "power table".into(),
            reason: e.to_string(),
        })
    }
}

/// The table in one sentence, for the report.
pub fn sentence(t: &PowerTable) -> String {
    let parts: Vec<String> = t
        .effects
        .iter()
        .map(|e| match e.detectable_at {
            Some(m) => format!("{} from {} {}", e.effect, crate::report::sig3(m), e.unit),
            None => format!(
                "{} not within ±{} {}",
                e.effect,
                crate::report::sig3(e.physical_max),
                e.unit
            ),
        })
        .collect();
    if t.effects.is_empty() {
        return format!(
            "Measured on the standard design ({}, engine {}, `fieldcal bench power`): false claims on {} of {} clean trials; detection limits not measured yet.",
            t.design, t.engine_version, t.null_claims, t.null_seeds
        );
    }
    format!(
        "Measured power of the standard design ({}, engine {}, `fieldcal bench power`): found in ≥ {:.0} % of {} simulated trials at {}; false claims on {} of {} clean trials.",
        t.design,
        t.engine_version,
        t.power * 100.0,
        t.seeds,
        parts.join(", "),
        t.null_claims,
        t.null_seeds
    )
}

/// The table as markdown (docs/effects.md, the report).
pub fn markdown(t: &PowerTable) -> String {
    use std::fmt::Write;
    let mut s = String::new();
    let _ = writeln!(
        s,
        "Design `{}`, engine {}: {} seeds per magnitude (magnitudes in steps of √2), found = the effect among the findings. False claims on {} clean trials: **{}** ({:.0} %{}).\n",
        t.design,
        t.engine_version,
        t.seeds,
        t.null_seeds,
        t.null_claims,
        100.0 * t.null_claims as f64 / t.null_seeds.max(1) as f64,
        if t.null_claimed.is_empty() {
            String::new()
        } else {
            format!(
                ": {}",
                t.null_claimed
                    .iter()
                    .map(|(e, n)| format!("{e} {n}"))
                    .collect::<Vec<_>>()
                    .join(", ")
            )
        }
    );
    if t.effects.is_empty() {
        let _ = writeln!(
            s,
            "Detection limits not measured in this run (`--seeds 0`: the false-claim rate only)."
        );
        return s;
    }
    let _ = writeln!(
        s,
        "| effect | parameter | found in ≥ {:.0} % of seeds at | recording's own estimate | tried (found/seeds) |",
        t.power * 100.0
    );
    let _ = writeln!(s, "|---|---|---|---|---|");
    for e in &t.effects {
        let at = e.detectable_at.map_or_else(
            || {
                format!(
                    "not within ±{} {}",
                    crate::report::sig3(e.physical_max),
                    e.unit
                )
            },
            |m| format!("{} {}", crate::report::sig3(m), e.unit),
        );
        let pred = e.predicted.map_or("—".to_string(), |m| {
            format!("{} {}", crate::report::sig3(m), e.unit)
        });
        let tried: Vec<String> = e
            .rungs
            .iter()
            .map(|r| {
                format!(
                    "{}: {}/{}",
                    crate::report::sig3(r.magnitude),
                    r.found,
                    r.seeds
                )
            })
            .collect();
        let _ = writeln!(
            s,
            "| {} | `{}` | {at} | {pred} | {} |",
            e.effect,
            e.key,
            tried.join(", ")
        );
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hidden_effects_are_valid_simulator_inputs_and_tables_read_back() {
        // Every effect of the catalogue, hidden at a magnitude, parses as the simulator reads
        // it (a positive time constant for the warm-up, the others at their null).
        for spec in crate::sim::effects::of_domain(crate::sim::effects::LASER)
            .into_iter()
            .chain(crate::sim::effects::of_domain(
                crate::sim::effects::ODOMETRY,
            ))
        {
            let s = effect_string(spec, 0.01);
            let e = crate::sim::effects::Effect::parse_in(&s, &[spec])
                .unwrap_or_else(|e| panic!("{s}: {e}"));
            assert_eq!(e.get(spec.params[0].key), 0.01, "{s}");
        }
        let t = PowerTable {
            domain: "odometry".into(),
            design: "d.toml".into(),
            engine_version: "0".into(),
            seeds: 50,
            null_seeds: 100,
            null_claims: 1,
            null_claimed: vec![("heading_drift".into(), 1)],
            power: 0.9,
            effects: vec![EffectPower {
                effect: "gyro_scale".into(),
                key: "scale_pct".into(),
                unit: "%".into(),
                detectable_at: Some(0.1),
                predicted: None,
                physical_max: 20.0,
                rungs: vec![Rung {
                    magnitude: 0.1,
                    found: 46,
                    seeds: 50,
                }],
            }],
        };
        let back = PowerTable::parse(&serde_json::to_string(&t).unwrap()).unwrap();
        assert!(
            sentence(&back).contains("gyro_scale from 0.100 %"),
            "{}",
            sentence(&back)
        );
        assert!(markdown(&back).contains("| gyro_scale | `scale_pct` | 0.100 % |"));
    }
}
