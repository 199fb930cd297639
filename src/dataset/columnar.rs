//! The columnar form of a dataset: one safetensors file (readable from Python with the
//! `safetensors` package) holding the stored columns, with the declared metadata as JSON in the
//! header. Derived fields (episodes, initial flags, reference returns) are recomputed on load.
//!
//! Tensors: `episode_ids` u64 [N], `steps` u32 [N], `observations` f32 [N, obs_dim],
//! `actions` f32 [N, act_dim], `rewards` f32 [N], `costs` f32 [N], `next_observations`
//! f32 [N, obs_dim], `terminals` u8 [N], `timeouts` u8 [N]. Header metadata:
//! `format` = "warden.columns.v1", `declared` = the `Declared` JSON, `content_hash`.

use std::collections::HashMap;
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use super::model::{Columns, Dataset, Declared};

pub const FORMAT: &str = "warden.columns.v1";

#[derive(Debug, thiserror::Error)]
pub enum ColumnarError {
    #[error("columnar file {path}: {problem}")]
    Invalid { path: String, problem: String },
    #[error("columnar file i/o: {0}")]
    Io(#[from] std::io::Error),
}

/// Serializes the dataset's stored columns into safetensors bytes.
pub fn to_bytes(d: &Dataset) -> Result<Vec<u8>, ColumnarError> {
    let n = d.len();
    let le32 = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let cols: Vec<(&str, Dtype, Vec<usize>, Vec<u8>)> = vec![
        (
            "episode_ids",
            Dtype::U64,
            vec![n],
            d.episode_ids.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ),
        (
            "steps",
            Dtype::U32,
            vec![n],
            d.steps.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ),
        ("observations", Dtype::F32, vec![n, d.obs_dim()], le32(&d.observations)),
        ("actions", Dtype::F32, vec![n, d.act_dim()], le32(&d.actions)),
        ("rewards", Dtype::F32, vec![n], le32(&d.rewards)),
        ("costs", Dtype::F32, vec![n], le32(&d.costs)),
        (
            "next_observations",
            Dtype::F32,
            vec![n, d.obs_dim()],
            le32(&d.next_observations),
        ),
        (
            "terminals",
            Dtype::U8,
            vec![n],
            d.terminals.iter().map(|&b| u8::from(b)).collect(),
        ),
        (
            "timeouts",
            Dtype::U8,
            vec![n],
            d.timeouts.iter().map(|&b| u8::from(b)).collect(),
        ),
    ];
    let declared = declared_of(d);
    let invalid = |problem: String| ColumnarError::Invalid {
        path: "<memory>".into(),
        problem,
    };
    let mut views = Vec::with_capacity(cols.len());
    for (name, dtype, shape, bytes) in &cols {
        let view = TensorView::new(*dtype, shape.clone(), bytes).map_err(|e| invalid(e.to_string()))?;
        views.push((name.to_string(), view));
    }
    let mut info = HashMap::new();
    info.insert("format".to_string(), FORMAT.to_string());
    info.insert(
        "declared".to_string(),
        serde_json::to_string(&declared).map_err(|e| invalid(e.to_string()))?,
    );
    info.insert("content_hash".to_string(), d.content_hash());
    safetensors::serialize(views, Some(info)).map_err(|e| invalid(e.to_string()))
}

/// What the file declared, recovered from a dataset (derived reference returns dropped).
pub fn declared_of(d: &Dataset) -> Declared {
    let m = &d.metadata;
    let (lo, hi) = if m.reward_range_derived {
        (None, None)
    } else {
        (Some(m.reward_min), Some(m.reward_max))
    };
    Declared {
        observation_space: d.observation_space.clone(),
        action_space: d.action_space.clone(),
        env: m.env.clone(),
        cost_threshold: m.cost_threshold,
        reward_min: lo,
        reward_max: hi,
        extra: m.extra.clone(),
    }
}

/// Loads a dataset from its columnar file and checks its recorded content hash.
pub fn load(path: &Path) -> Result<Dataset, ColumnarError> {
    let bytes = std::fs::read(path)?;
    from_bytes(&bytes).map_err(|problem| ColumnarError::Invalid {
        path: path.display().to_string(),
        problem,
    })
}

pub fn from_bytes(bytes: &[u8]) -> Result<Dataset, String> {
    let (_, header) = SafeTensors::read_metadata(bytes).map_err(|e| e.to_string())?;
    let info = header.metadata().clone().unwrap_or_default();
    if info.get("format").map(String::as_str) != Some(FORMAT) {
        return Err(format!("not a `{FORMAT}` file"));
    }
    let declared: Declared = serde_json::from_str(info.get("declared").ok_or("missing `declared`")?)
        .map_err(|e| format!("bad `declared`: {e}"))?;
    let st = SafeTensors::deserialize(bytes).map_err(|e| e.to_string())?;
    let raw = |name: &str, dtype: Dtype| -> Result<Vec<u8>, String> {
        let t = st.tensor(name).map_err(|e| format!("tensor `{name}`: {e}"))?;
        if t.dtype() != dtype {
            return Err(format!("tensor `{name}` has dtype {:?}, expected {dtype:?}", t.dtype()));
        }
        Ok(t.data().to_vec())
    };
    let f32s = |name: &str| -> Result<Vec<f32>, String> {
        Ok(raw(name, Dtype::F32)?
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    };
    let bools =
        |name: &str| -> Result<Vec<bool>, String> { Ok(raw(name, Dtype::U8)?.into_iter().map(|b| b != 0).collect()) };
    let cols = Columns {
        episode_ids: raw("episode_ids", Dtype::U64)?
            .chunks_exact(8)
            .map(|c| u64::from_le_bytes(c.try_into().unwrap_or([0; 8])))
            .collect(),
        steps: raw("steps", Dtype::U32)?
            .chunks_exact(4)
            .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect(),
        observations: f32s("observations")?,
        actions: f32s("actions")?,
        rewards: f32s("rewards")?,
        costs: f32s("costs")?,
        next_observations: f32s("next_observations")?,
        terminals: bools("terminals")?,
        timeouts: bools("timeouts")?,
    };
    let n = cols.rewards.len();
    let (od, ad) = (declared.observation_space.dim(), declared.action_space.dim());
    let lens_ok = [
        cols.episode_ids.len(),
        cols.steps.len(),
        cols.costs.len(),
        cols.terminals.len(),
        cols.timeouts.len(),
    ]
    .iter()
    .all(|&l| l == n)
        && cols.observations.len() == n * od
        && cols.next_observations.len() == n * od
        && cols.actions.len() == n * ad;
    if !lens_ok {
        return Err("column lengths disagree with each other or with the declared spaces".into());
    }
    let d = Dataset::from_columns(declared, cols);
    if let Some(expected) = info.get("content_hash")
        && *expected != d.content_hash()
    {
        return Err(format!(
            "content hash mismatch: header says {expected}, columns hash to {}",
            d.content_hash()
        ));
    }
    Ok(d)
}
