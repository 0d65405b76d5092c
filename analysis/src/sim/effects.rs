//! The catalogue of candidate effects: named, parametrised terms, off by default. The
//! simulator injects them; the analysis issues fit exactly these names and keys. Equations are
//! in `docs/effects.md`; keep names, signs and units in step with it.

use std::collections::BTreeMap;
use std::fmt;
use std::str::FromStr;

use crate::{AnalysisError, Result};

/// The domain names of the built-in catalogue (`Domain::name` of the laser and odometry
/// domains).
pub const LASER: &str = "laser";
pub const ODOMETRY: &str = "odometry";

/// One catalogue entry.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EffectSpec {
    pub name: &'static str,
    /// The name of the domain whose model has this term.
    pub domain: &'static str,
    pub params: &'static [&'static str],
    /// What the sensor reports, in words (the equation is in `docs/effects.md`).
    pub summary: &'static str,
}

/// The catalogue, in the order of `docs/effects.md`.
pub const CATALOGUE: &[EffectSpec] = &[
    EffectSpec {
        name: "range_offset",
        domain: LASER,
        params: &["offset_m"],
        summary: "r = r_true + offset_m",
    },
    EffectSpec {
        name: "range_scale",
        domain: LASER,
        params: &["scale_pct"],
        summary: "r = r_true * (1 + scale_pct/100)",
    },
    EffectSpec {
        name: "mount_yaw",
        domain: LASER,
        params: &["yaw_deg"],
        summary: "beam reported at theta travels at theta + yaw_deg",
    },
    EffectSpec {
        name: "angular_scale",
        domain: LASER,
        params: &["scale_pct"],
        summary: "beam reported at theta travels at theta * (1 + scale_pct/100)",
    },
    EffectSpec {
        name: "incidence_bias",
        domain: LASER,
        params: &["bias_at_60deg_m"],
        summary: "r = r_true + bias_at_60deg_m * (1/cos(alpha) - 1)",
    },
    EffectSpec {
        name: "side_asymmetry",
        domain: LASER,
        params: &["left_minus_right_m"],
        summary: "r = r_true +/- left_minus_right_m/2 for theta >/< 0",
    },
    EffectSpec {
        name: "warmup_drift",
        domain: LASER,
        params: &["amplitude_m", "time_constant_s"],
        summary: "r = r_true + amplitude_m * exp(-t/time_constant_s)",
    },
    EffectSpec {
        name: "reference_pose_offset",
        domain: LASER,
        params: &["dx_m", "dy_m"],
        summary: "true position = recorded reference position + (dx_m, dy_m)",
    },
    EffectSpec {
        name: "distance_scale",
        domain: ODOMETRY,
        params: &["scale_pct"],
        summary: "odometric distance = d * (1 + scale_pct/100)",
    },
    EffectSpec {
        name: "direction_asymmetry",
        domain: ODOMETRY,
        params: &["forward_scale_pct", "backward_scale_pct"],
        summary: "distance_scale with one value per direction",
    },
    EffectSpec {
        name: "start_stop_offset",
        domain: ODOMETRY,
        params: &["offset_m"],
        summary: "odometric distance = d + offset_m, once per run",
    },
    EffectSpec {
        name: "heading_drift",
        domain: ODOMETRY,
        params: &["curvature_deg_per_m"],
        summary: "true heading turns left by curvature_deg_per_m per metre relative to odometry",
    },
    EffectSpec {
        name: "gyro_bias",
        domain: ODOMETRY,
        params: &["bias_deg_per_s"],
        summary: "gyro rate = true rate + bias_deg_per_s",
    },
    EffectSpec {
        name: "gyro_scale",
        domain: ODOMETRY,
        params: &["scale_pct"],
        summary: "gyro rate = true rate * (1 + scale_pct/100)",
    },
];

/// Look an effect up by name in the built-in catalogue.
pub fn spec(name: &str) -> Option<&'static EffectSpec> {
    CATALOGUE.iter().find(|s| s.name == name)
}

/// The built-in catalogue entries of one domain.
pub fn of_domain(domain: &str) -> Vec<&'static EffectSpec> {
    CATALOGUE.iter().filter(|s| s.domain == domain).collect()
}

/// One effect with all its parameters. Invariant: `name` is in the catalogue and `params` has
/// exactly its keys, all finite.
#[derive(Debug, Clone, PartialEq)]
pub struct Effect {
    spec: &'static EffectSpec,
    params: BTreeMap<&'static str, f64>,
}

impl Effect {
    /// Build from a name and key/value pairs (built-in catalogue); errors list the valid
    /// names or keys.
    pub fn new(name: &str, values: &[(&str, f64)]) -> Result<Self> {
        let builtin: Vec<&'static EffectSpec> = CATALOGUE.iter().collect();
        Effect::new_in(name, values, &builtin)
    }

    /// Build from a name and key/value pairs, looked up in `catalogue`.
    pub fn new_in(
        name: &str,
        values: &[(&str, f64)],
        catalogue: &[&'static EffectSpec],
    ) -> Result<Self> {
        let spec = catalogue
            .iter()
            .copied()
            .find(|s| s.name == name)
            .ok_or_else(|| AnalysisError::Effect {
                effect: name.to_string(),
                reason: format!(
                    "unknown effect; known: {}",
                    catalogue
                        .iter()
                        .map(|s| s.name)
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            })?;
        let mut params = BTreeMap::new();
        for (k, v) in values {
            let key =
                spec.params
                    .iter()
                    .find(|p| *p == k)
                    .ok_or_else(|| AnalysisError::Effect {
                        effect: name.to_string(),
                        reason: format!(
                            "unknown parameter `{k}`; {name} takes {}",
                            spec.params.join(", ")
                        ),
                    })?;
            if !v.is_finite() {
                return Err(AnalysisError::Effect {
                    effect: name.to_string(),
                    reason: format!("parameter `{k}` must be finite, is {v}"),
                });
            }
            params.insert(*key, *v);
        }
        if let Some(missing) = spec.params.iter().find(|p| !params.contains_key(*p)) {
            return Err(AnalysisError::Effect {
                effect: name.to_string(),
                reason: format!(
                    "missing parameter `{missing}`; {name} takes {}",
                    spec.params.join(", ")
                ),
            });
        }
        if name == "warmup_drift" && params["time_constant_s"] <= 0.0 {
            return Err(AnalysisError::Effect {
                effect: name.to_string(),
                reason: "time_constant_s must be positive".into(),
            });
        }
        Ok(Effect { spec, params })
    }

    pub fn name(&self) -> &'static str {
        self.spec.name
    }
    pub fn domain(&self) -> &'static str {
        self.spec.domain
    }
    pub fn get(&self, key: &str) -> f64 {
        self.params[key]
    }
    pub fn params(&self) -> &BTreeMap<&'static str, f64> {
        &self.params
    }
}

impl fmt::Display for Effect {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let kv: Vec<String> = self
            .params
            .iter()
            .map(|(k, v)| format!("{k}={v}"))
            .collect();
        write!(f, "{}:{}", self.spec.name, kv.join(","))
    }
}

/// `name:key=value,key=value` as on the command line (`--effect mount_yaw:yaw_deg=0.4`).
impl FromStr for Effect {
    type Err = AnalysisError;
    fn from_str(s: &str) -> Result<Self> {
        let builtin: Vec<&'static EffectSpec> = CATALOGUE.iter().collect();
        Effect::parse_in(s, &builtin)
    }
}

impl Effect {
    /// `name:key=value,...` looked up in `catalogue`.
    pub fn parse_in(s: &str, catalogue: &[&'static EffectSpec]) -> Result<Self> {
        let (name, rest) = s.split_once(':').unwrap_or((s, ""));
        let mut values = Vec::new();
        for kv in rest.split(',').filter(|kv| !kv.trim().is_empty()) {
            let (k, v) = kv.split_once('=').ok_or_else(|| AnalysisError::Effect {
                effect: name.to_string(),
                reason: format!("`{kv}` is not key=value"),
            })?;
            let v: f64 = v.trim().parse().map_err(|_| AnalysisError::Effect {
                effect: name.to_string(),
                reason: format!("`{v}` for `{k}` is not a number"),
            })?;
            values.push((k.trim(), v));
        }
        Effect::new_in(name.trim(), &values, catalogue)
    }
}

/// Laser effects in effect (zero = off). Angles in radians inside.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct LaserEffects {
    pub range_offset_m: f64,
    pub range_scale_pct: f64,
    pub mount_yaw_rad: f64,
    pub angular_scale_pct: f64,
    pub incidence_bias_at_60deg_m: f64,
    pub side_left_minus_right_m: f64,
    pub warmup_amplitude_m: f64,
    pub warmup_time_constant_s: f64,
    pub reference_dx_m: f64,
    pub reference_dy_m: f64,
}

impl LaserEffects {
    /// Measured range for a beam reported at `theta_reported_rad`, true range `r_true_m`,
    /// incidence `alpha_rad` on the wall, `t_powered_s` after power-on.
    pub fn range_m(
        &self,
        r_true_m: f64,
        theta_reported_rad: f64,
        alpha_rad: f64,
        t_powered_s: f64,
    ) -> f64 {
        let mut r = r_true_m * (1.0 + self.range_scale_pct / 100.0) + self.range_offset_m;
        r += self.incidence_bias_at_60deg_m * (1.0 / alpha_rad.cos() - 1.0);
        if theta_reported_rad > 0.0 {
            r += self.side_left_minus_right_m / 2.0;
        } else if theta_reported_rad < 0.0 {
            r -= self.side_left_minus_right_m / 2.0;
        }
        if self.warmup_amplitude_m != 0.0 {
            r += self.warmup_amplitude_m * (-t_powered_s / self.warmup_time_constant_s).exp();
        }
        r
    }

    /// Direction the beam reported at `theta_reported_rad` really travels, in the laser frame.
    pub fn true_beam_angle_rad(&self, theta_reported_rad: f64) -> f64 {
        theta_reported_rad * (1.0 + self.angular_scale_pct / 100.0) + self.mount_yaw_rad
    }
}

/// Odometry effects in effect (zero = off).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct OdometryEffects {
    pub distance_scale_pct: f64,
    pub forward_scale_pct: f64,
    pub backward_scale_pct: f64,
    pub start_stop_offset_m: f64,
    pub heading_drift_rad_per_m: f64,
    pub gyro_bias_rad_per_s: f64,
    pub gyro_scale_pct: f64,
}

impl OdometryEffects {
    /// Total fractional scale of odometric over true distance for a run in this direction.
    pub fn scale(&self, forward: bool) -> f64 {
        let dir = if forward {
            self.forward_scale_pct
        } else {
            self.backward_scale_pct
        };
        (1.0 + self.distance_scale_pct / 100.0) * (1.0 + dir / 100.0)
    }
}

/// All effects of a scenario, split by domain. Each name may appear once.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct EffectSet {
    pub effects: Vec<Effect>,
    pub laser: LaserEffects,
    pub odometry: OdometryEffects,
}

impl EffectSet {
    pub fn new(effects: Vec<Effect>) -> Result<Self> {
        let mut laser = LaserEffects {
            warmup_time_constant_s: 1.0,
            ..Default::default()
        };
        let mut odo = OdometryEffects::default();
        for (i, e) in effects.iter().enumerate() {
            if effects[..i].iter().any(|o| o.name() == e.name()) {
                return Err(AnalysisError::Effect {
                    effect: e.name().into(),
                    reason: "given twice".into(),
                });
            }
            let p = |k: &str| e.get(k);
            match e.name() {
                "range_offset" => laser.range_offset_m = p("offset_m"),
                "range_scale" => laser.range_scale_pct = p("scale_pct"),
                "mount_yaw" => laser.mount_yaw_rad = p("yaw_deg").to_radians(),
                "angular_scale" => laser.angular_scale_pct = p("scale_pct"),
                "incidence_bias" => laser.incidence_bias_at_60deg_m = p("bias_at_60deg_m"),
                "side_asymmetry" => laser.side_left_minus_right_m = p("left_minus_right_m"),
                "warmup_drift" => {
                    laser.warmup_amplitude_m = p("amplitude_m");
                    laser.warmup_time_constant_s = p("time_constant_s");
                }
                "reference_pose_offset" => {
                    laser.reference_dx_m = p("dx_m");
                    laser.reference_dy_m = p("dy_m");
                }
                "distance_scale" => odo.distance_scale_pct = p("scale_pct"),
                "direction_asymmetry" => {
                    odo.forward_scale_pct = p("forward_scale_pct");
                    odo.backward_scale_pct = p("backward_scale_pct");
                }
                "start_stop_offset" => odo.start_stop_offset_m = p("offset_m"),
                "heading_drift" => {
                    odo.heading_drift_rad_per_m = p("curvature_deg_per_m").to_radians()
                }
                "gyro_bias" => odo.gyro_bias_rad_per_s = p("bias_deg_per_s").to_radians(),
                "gyro_scale" => odo.gyro_scale_pct = p("scale_pct"),
                // Another domain's effect: its simulator reads it from `effects`.
                _ => {}
            }
        }
        Ok(EffectSet {
            effects,
            laser,
            odometry: odo,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_command_line_form_and_names_mistakes() {
        let e: Effect = "warmup_drift:amplitude_m=0.01,time_constant_s=900"
            .parse()
            .unwrap();
        assert_eq!(
            (e.name(), e.get("amplitude_m"), e.get("time_constant_s")),
            ("warmup_drift", 0.01, 900.0)
        );
        assert_eq!(e.to_string().parse::<Effect>().unwrap(), e);
        let err = |s: &str| s.parse::<Effect>().unwrap_err().to_string();
        assert!(err("mount_pitch:deg=1").contains("unknown effect"));
        assert!(err("mount_yaw:yaw_rad=1").contains("yaw_deg"));
        assert!(err("mount_yaw").contains("missing parameter `yaw_deg`"));
        assert!(err("mount_yaw:yaw_deg=abc").contains("not a number"));
        assert!(err("warmup_drift:amplitude_m=0.01,time_constant_s=0").contains("positive"));
        let twice = EffectSet::new(vec![
            "mount_yaw:yaw_deg=1".parse().unwrap(),
            "mount_yaw:yaw_deg=2".parse().unwrap(),
        ]);
        assert!(twice.is_err());
    }

    #[test]
    fn every_catalogue_entry_has_a_simulator_term() {
        for s in CATALOGUE {
            let values: Vec<(&str, f64)> = s.params.iter().map(|p| (*p, 1.0)).collect();
            let set = EffectSet::new(vec![Effect::new(s.name, &values).unwrap()]).unwrap();
            assert!(
                set.laser
                    != LaserEffects {
                        warmup_time_constant_s: 1.0,
                        ..Default::default()
                    }
                    || set.odometry != OdometryEffects::default(),
                "{}",
                s.name
            );
        }
    }
}
