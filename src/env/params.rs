//! Environment parameters: `--env-arg k=v` on the CLI, `env_args` objects in job configs.

use std::collections::{BTreeMap, BTreeSet};

#[derive(Debug, Clone, thiserror::Error)]
pub enum EnvError {
    #[error("unknown environment `{0}`; built-in: gridworld, hazard-nav, circle, velocity-runner")]
    UnknownEnv(String),
    #[error("environment parameter `{key}`: {problem}")]
    BadParam { key: String, problem: String },
    #[error("unknown parameter(s) {unknown} for `{env}`; it takes: {known}")]
    UnknownParams {
        env: String,
        unknown: String,
        known: String,
    },
}

/// Raw parameters by name.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Params(pub BTreeMap<String, String>);

impl Params {
    /// Parses `k=v` pairs.
    pub fn parse_args(args: &[String]) -> Result<Self, EnvError> {
        let mut m = BTreeMap::new();
        for a in args {
            let (k, v) = a.split_once('=').ok_or_else(|| EnvError::BadParam {
                key: a.clone(),
                problem: "expected KEY=VALUE".into(),
            })?;
            m.insert(k.trim().to_string(), v.trim().to_string());
        }
        Ok(Params(m))
    }

    /// From a JSON object (numbers, strings and booleans as values).
    pub fn from_json(v: &serde_json::Value) -> Result<Self, EnvError> {
        let obj = v.as_object().ok_or_else(|| EnvError::BadParam {
            key: "env_args".into(),
            problem: "must be a JSON object".into(),
        })?;
        let m = obj
            .iter()
            .map(|(k, v)| {
                (
                    k.clone(),
                    v.as_str().map(str::to_string).unwrap_or_else(|| v.to_string()),
                )
            })
            .collect();
        Ok(Params(m))
    }

    pub fn reader(&self) -> ParamReader<'_> {
        ParamReader {
            params: self,
            used: BTreeSet::new(),
            known: Vec::new(),
        }
    }
}

/// Reads typed parameters with defaults and remembers which names exist.
pub struct ParamReader<'a> {
    params: &'a Params,
    used: BTreeSet<String>,
    known: Vec<&'static str>,
}

impl ParamReader<'_> {
    pub fn get<T: std::str::FromStr>(&mut self, key: &'static str, default: T) -> Result<T, EnvError> {
        self.known.push(key);
        match self.params.0.get(key) {
            None => Ok(default),
            Some(v) => {
                self.used.insert(key.to_string());
                v.parse().map_err(|_| EnvError::BadParam {
                    key: key.into(),
                    problem: format!("`{v}` is not a valid {}", std::any::type_name::<T>()),
                })
            }
        }
    }

    /// A number that must lie in `[lo, hi]`.
    pub fn range(&mut self, key: &'static str, default: f64, lo: f64, hi: f64) -> Result<f64, EnvError> {
        let v: f64 = self.get(key, default)?;
        if !(lo..=hi).contains(&v) {
            return Err(EnvError::BadParam {
                key: key.into(),
                problem: format!("{v} is outside [{lo}, {hi}]"),
            });
        }
        Ok(v)
    }

    /// An integer that must lie in `[lo, hi]`.
    pub fn int(&mut self, key: &'static str, default: u32, lo: u32, hi: u32) -> Result<u32, EnvError> {
        let v: u32 = self.get(key, default)?;
        if !(lo..=hi).contains(&v) {
            return Err(EnvError::BadParam {
                key: key.into(),
                problem: format!("{v} is outside [{lo}, {hi}]"),
            });
        }
        Ok(v)
    }

    pub fn finish(self, env: &str) -> Result<(), EnvError> {
        let unknown: Vec<&String> = self.params.0.keys().filter(|k| !self.used.contains(*k)).collect();
        if unknown.is_empty() {
            return Ok(());
        }
        Err(EnvError::UnknownParams {
            env: env.to_string(),
            unknown: unknown.iter().map(|k| format!("`{k}`")).collect::<Vec<_>>().join(", "),
            known: self.known.join(", "),
        })
    }
}
