//! Reading a trained policy back: its weight files by name and its typed `serving` block, with
//! errors that say which file or key of the artifact is wrong.

use burn::module::Module;
use burn::store::ModuleRecord;
use serde::de::DeserializeOwned;
use serde_json::Value;

/// Why an artifact cannot be loaded.
#[derive(Debug, thiserror::Error)]
pub enum ArtifactError {
    #[error("missing weight file `{0}`")]
    MissingFile(String),
    #[error("weight file `{file}`: {problem}")]
    Record { file: String, problem: String },
    #[error("serving: {0}")]
    Serving(String),
}

/// The named weight file's record.
pub fn record(files: &[(String, Vec<u8>)], name: &str) -> Result<ModuleRecord, ArtifactError> {
    let bytes = files
        .iter()
        .find(|(n, _)| n == name)
        .map(|f| f.1.clone())
        .ok_or_else(|| ArtifactError::MissingFile(name.to_string()))?;
    ModuleRecord::from_bytes(burn::tensor::Bytes::from_bytes_vec(bytes)).map_err(|e| ArtifactError::Record {
        file: name.to_string(),
        problem: e.to_string(),
    })
}

/// `template` with the weights of the named file.
pub fn load<M: Module>(files: &[(String, Vec<u8>)], name: &str, template: M) -> Result<M, ArtifactError> {
    Ok(template.load_record(record(files, name)?))
}

/// Serde default of a serving block's `reward_scale` (informational; absent means unscaled).
pub fn unscaled() -> f32 {
    1.0
}

/// The `serving` block as the algorithm's typed spec; the error names the key (serde's path).
pub fn serving<T: DeserializeOwned>(serving: &Value) -> Result<T, ArtifactError> {
    serde_path_to_error::deserialize(serving).map_err(|e| {
        let path = e.path().to_string();
        ArtifactError::Serving(format!("`{path}`: {}", e.into_inner()))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Debug, serde::Deserialize)]
    struct Spec {
        #[allow(dead_code)]
        obs_dim: usize,
    }

    #[test]
    fn errors_name_the_file_and_the_key() {
        let e = record(&[], "pi_r.bpk").err().map(|e| e.to_string());
        assert_eq!(e.as_deref(), Some("missing weight file `pi_r.bpk`"));
        let files = vec![("pi_r.bpk".to_string(), b"not a record".to_vec())];
        let e = record(&files, "pi_r.bpk")
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.starts_with("weight file `pi_r.bpk`: "), "{e}");
        let e = serving::<Spec>(&serde_json::json!({"obs_dim": "four"}))
            .err()
            .map(|e| e.to_string())
            .unwrap_or_default();
        assert!(e.starts_with("serving: `obs_dim`: invalid type"), "{e}");
        assert!(serving::<Spec>(&serde_json::json!({"obs_dim": 4, "later": true})).is_ok());
    }
}
