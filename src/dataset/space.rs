//! Observation and action spaces as the dataset contract declares them.

use serde::{Deserialize, Serialize};

/// `{"type":"box","low":[…],"high":[…]}` or `{"type":"discrete","n":N}`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, utoipa::ToSchema)]
#[serde(tag = "type", rename_all = "lowercase", deny_unknown_fields)]
pub enum Space {
    Box { low: Vec<f64>, high: Vec<f64> },
    Discrete { n: u64 },
}

impl Space {
    /// Parses and checks a space; `key` names the metadata key for messages.
    pub fn parse(key: &str, text: &str) -> Result<Self, String> {
        let space: Space = serde_json::from_str(text).map_err(|e| {
            format!(
                "`{key}` is not a valid space ({e}); expected {{\"type\":\"box\",\"low\":[…],\"high\":[…]}} or {{\"type\":\"discrete\",\"n\":N}}"
            )
        })?;
        space.check(key)?;
        Ok(space)
    }

    fn check(&self, key: &str) -> Result<(), String> {
        match self {
            Space::Box { low, high } => {
                if low.is_empty() {
                    return Err(format!("`{key}`: a box needs at least one dimension"));
                }
                if low.len() != high.len() {
                    return Err(format!(
                        "`{key}`: `low` has {} values but `high` has {}",
                        low.len(),
                        high.len()
                    ));
                }
                if let Some(i) = (0..low.len()).find(|&i| low[i].is_nan() || high[i].is_nan() || low[i] > high[i]) {
                    return Err(format!("`{key}`: dimension {i} has low {} > high {}", low[i], high[i]));
                }
                Ok(())
            }
            Space::Discrete { n } => {
                if *n == 0 {
                    return Err(format!("`{key}`: a discrete space needs n >= 1"));
                }
                // A discrete value travels as an f32; beyond 2^24 indices are not exact.
                if *n > (1 << 24) {
                    return Err(format!(
                        "`{key}`: n = {n} exceeds 2^24, the largest exact f32 index range"
                    ));
                }
                Ok(())
            }
        }
    }

    /// Number of floats one value of this space occupies in a transition.
    pub fn dim(&self) -> usize {
        match self {
            Space::Box { low, .. } => low.len(),
            Space::Discrete { .. } => 1,
        }
    }

    /// Checks one value; returns a description of the first problem.
    pub fn check_value(&self, values: &[f32]) -> Result<(), String> {
        if values.len() != self.dim() {
            return Err(format!("expected {} values, got {}", self.dim(), values.len()));
        }
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(format!("value {i} is {} (not finite)", values[i]));
        }
        if let Space::Discrete { n } = self {
            let v = values[0];
            if v < 0.0 || v.fract() != 0.0 || (v as f64) >= *n as f64 {
                return Err(format!("discrete index {v} is not an integer in [0, {n})"));
            }
        }
        Ok(())
    }

    /// Canonical JSON (fixed key order) used in the content hash.
    pub fn canonical_json(&self) -> String {
        // serde_json without `preserve_order` sorts keys of a Value; go through one.
        serde_json::to_value(self).map(|v| v.to_string()).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_box_and_discrete() {
        let b = Space::parse("s", r#"{"type":"box","low":[-1,-2],"high":[1,2]}"#).unwrap();
        assert_eq!(b.dim(), 2);
        let d = Space::parse("a", r#"{"type":"discrete","n":4}"#).unwrap();
        assert_eq!(d.dim(), 1);
        assert!(d.check_value(&[3.0]).is_ok());
        assert!(d.check_value(&[4.0]).unwrap_err().contains("[0, 4)"));
        assert!(d.check_value(&[1.5]).is_err());
        assert!(b.check_value(&[0.0, f32::NAN]).unwrap_err().contains("not finite"));
    }

    #[test]
    fn rejects_bad_spaces() {
        assert!(
            Space::parse("s", r#"{"type":"box","low":[0],"high":[1,2]}"#)
                .unwrap_err()
                .contains("`high` has 2")
        );
        assert!(Space::parse("s", r#"{"type":"discrete","n":0}"#).is_err());
        assert!(Space::parse("s", r#"{"type":"ring"}"#).is_err());
        assert!(Space::parse("s", r#"{"type":"box","low":[2],"high":[1]}"#).is_err());
    }

    #[test]
    fn canonical_json_is_key_sorted() {
        let b = Space::Box {
            low: vec![0.0],
            high: vec![1.0],
        };
        assert_eq!(b.canonical_json(), r#"{"high":[1.0],"low":[0.0],"type":"box"}"#);
    }
}
