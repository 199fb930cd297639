//! Job configs: a preset's defaults overlaid with the user's overrides, parsed into the
//! algorithm's typed config. Unknown keys and bad values are rejected with the key named; the
//! filled-in config is echoed back on the job.

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};
use serde_json::Value;

/// Size presets every learning algorithm accepts (`"preset"` in the job config).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "kebab-case")]
pub enum Preset {
    /// Seconds: for tests and CI.
    Tiny,
    /// Minutes on 2 CPU cores.
    #[default]
    CpuSmall,
    /// The papers' sizes.
    Paper,
}

impl Preset {
    /// The presets' names in job configs (`"preset"`), smallest first.
    pub const NAMES: [&str; 3] = ["tiny", "cpu-small", "paper"];
}

/// Resolves `overrides` (a JSON object, possibly with `"preset"`) against `defaults(preset)`.
pub fn resolve<T: DeserializeOwned + Serialize>(
    overrides: &Value,
    defaults: impl Fn(Preset) -> Value,
) -> Result<(T, Value), ConfigError> {
    let obj = match overrides {
        Value::Null => serde_json::Map::new(),
        Value::Object(m) => m.clone(),
        _ => return Err(ConfigError::NotAnObject),
    };
    let preset: Preset = match obj.get("preset") {
        None => Preset::default(),
        Some(p) => serde_json::from_value(p.clone()).map_err(|_| ConfigError::UnknownPreset(p.clone()))?,
    };
    let mut merged = match defaults(preset) {
        Value::Object(m) => m,
        _ => serde_json::Map::new(),
    };
    merged.insert("preset".into(), serde_json::to_value(preset).unwrap_or(Value::Null));
    for (k, v) in obj {
        deep_merge(merged.entry(k).or_insert(Value::Null), v);
    }
    let merged = Value::Object(merged);
    let typed: T = serde_path_to_error::deserialize(&merged).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner().to_string();
        if path == "." {
            inner
        } else {
            format!("`{path}`: {inner}")
        }
    })?;
    let echoed = serde_json::to_value(&typed).map_err(|e| ConfigError::Invalid(e.to_string()))?;
    Ok((typed, echoed))
}

/// Overlays `over` onto `base`: objects merge key by key (so `{"phase2": {"steps": 5}}` keeps
/// the preset's other phase-2 keys); anything else replaces.
pub fn deep_merge(base: &mut Value, over: Value) {
    match (base, over) {
        (Value::Object(b), Value::Object(o)) => {
            for (k, v) in o {
                deep_merge(b.entry(k).or_insert(Value::Null), v);
            }
        }
        (b, o) => *b = o,
    }
}

/// Range check helper: `Err("`key`: v is outside [lo, hi]")`.
pub fn check_range<T: PartialOrd + std::fmt::Display>(key: &str, v: T, lo: T, hi: T) -> Result<(), ConfigError> {
    if v < lo || v > hi {
        return Err(ConfigError::OutOfRange {
            key: key.to_string(),
            value: v.to_string(),
            lo: lo.to_string(),
            hi: hi.to_string(),
        });
    }
    Ok(())
}

#[cfg(test)]
mod preset_tests {
    use super::Preset;

    #[test]
    fn preset_names_are_the_config_names() {
        let parsed: Vec<Preset> = Preset::NAMES
            .iter()
            .map(|n| serde_json::from_value(serde_json::json!(n)).expect("a preset name"))
            .collect();
        assert_eq!(parsed, vec![Preset::Tiny, Preset::CpuSmall, Preset::Paper]);
    }
}

/// A job config an algorithm refuses: the message names the key and what was expected.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ConfigError {
    #[error("`config` must be a JSON object")]
    NotAnObject,
    #[error("`preset`: {0} is not one of \"tiny\", \"cpu-small\", \"paper\"")]
    UnknownPreset(Value),
    #[error("`{key}`: {value} is outside [{lo}, {hi}]")]
    OutOfRange {
        key: String,
        value: String,
        lo: String,
        hi: String,
    },
    #[error("unknown algorithm `{name}`; available: {available}")]
    UnknownAlgorithm { name: String, available: String },
    /// Any other refusal (a key's type, a combination of keys), as the check words it.
    #[error("{0}")]
    Invalid(String),
}

impl From<String> for ConfigError {
    fn from(m: String) -> Self {
        Self::Invalid(m)
    }
}

impl From<&str> for ConfigError {
    fn from(m: &str) -> Self {
        Self::Invalid(m.to_string())
    }
}

impl From<ConfigError> for super::TrainError {
    fn from(e: ConfigError) -> Self {
        Self::Config(e.to_string())
    }
}
