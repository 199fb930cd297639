//! The columnar form of a dataset: one safetensors file (readable from Python with the
//! `safetensors` package) holding the stored columns, with the declared metadata as JSON in the
//! header. Derived fields (episodes, initial flags, reference returns) are recomputed on load.
//!
//! Tensors: `episode_ids` u64 [N], `steps` u32 [N], `observations` f32 [N, obs_dim],
//! `actions` f32 [N, act_dim], `rewards` f32 [N], `costs` f32 [N], `next_observations`
//! f32 [N, obs_dim], `terminals` u8 [N], `timeouts` u8 [N]. Header metadata:
//! `format` = "warden.columns.v1", `declared` = the `Declared` JSON, `content_hash`.

use std::borrow::Cow;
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

/// A column's bytes as stored (little-endian): borrowed from the dataset where the machine's
/// layout already is the file's, so writing a dataset does not hold a second copy of it.
fn le_bytes<T: bytemuck::Pod>(v: &[T], to_le: impl Fn(&T) -> Vec<u8>) -> Cow<'_, [u8]> {
    if cfg!(target_endian = "little") {
        Cow::Borrowed(bytemuck::cast_slice(v))
    } else {
        Cow::Owned(v.iter().flat_map(to_le).collect())
    }
}

/// A tensor to write: name, dtype, shape, bytes.
type Column<'a> = (&'static str, Dtype, Vec<usize>, Cow<'a, [u8]>);

/// Writes the dataset's stored columns to `path` as safetensors, column by column, and syncs it.
pub fn write_file(d: &Dataset, path: &Path) -> Result<(), ColumnarError> {
    let n = d.len();
    let invalid = |problem: String| ColumnarError::Invalid {
        path: path.display().to_string(),
        problem,
    };
    fn f32s(v: &[f32]) -> Cow<'_, [u8]> {
        le_bytes(v, |x| x.to_le_bytes().to_vec())
    }
    fn flags(v: &[bool]) -> Cow<'_, [u8]> {
        Cow::Owned(v.iter().map(|&b| u8::from(b)).collect())
    }
    let cols: Vec<Column<'_>> = vec![
        (
            "episode_ids",
            Dtype::U64,
            vec![n],
            le_bytes(&d.episode_ids, |x| x.to_le_bytes().to_vec()),
        ),
        (
            "steps",
            Dtype::U32,
            vec![n],
            le_bytes(&d.steps, |x| x.to_le_bytes().to_vec()),
        ),
        ("observations", Dtype::F32, vec![n, d.obs_dim()], f32s(&d.observations)),
        ("actions", Dtype::F32, vec![n, d.act_dim()], f32s(&d.actions)),
        ("rewards", Dtype::F32, vec![n], f32s(&d.rewards)),
        ("costs", Dtype::F32, vec![n], f32s(&d.costs)),
        (
            "next_observations",
            Dtype::F32,
            vec![n, d.obs_dim()],
            f32s(&d.next_observations),
        ),
        ("terminals", Dtype::U8, vec![n], flags(&d.terminals)),
        ("timeouts", Dtype::U8, vec![n], flags(&d.timeouts)),
    ];
    let mut views = Vec::with_capacity(cols.len());
    for (name, dtype, shape, bytes) in &cols {
        let view = TensorView::new(*dtype, shape.clone(), bytes).map_err(|e| invalid(e.to_string()))?;
        views.push((name.to_string(), view));
    }
    let mut info = HashMap::new();
    info.insert("format".to_string(), FORMAT.to_string());
    info.insert(
        "declared".to_string(),
        serde_json::to_string(&declared_of(d)).map_err(|e| invalid(e.to_string()))?,
    );
    info.insert("content_hash".to_string(), d.content_hash());
    safetensors::serialize_to_file(views, Some(info), path).map_err(|e| invalid(e.to_string()))?;
    std::fs::File::open(path)?.sync_all()?;
    Ok(())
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::Space;

    #[test]
    fn a_written_file_loads_back_to_the_same_columns() {
        let n = 6;
        let cols = Columns {
            episode_ids: vec![0, 0, 0, 1, 1, 1],
            steps: vec![0, 1, 2, 0, 1, 2],
            observations: (0..2 * n).map(|i| i as f32 * 0.5).collect(),
            actions: (0..n).map(|i| -(i as f32)).collect(),
            rewards: vec![1.0, 0.5, 0.25, 2.0, 1.0, 0.0],
            costs: vec![0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            next_observations: (0..2 * n).map(|i| i as f32 * 0.5 + 1.0).collect(),
            terminals: vec![false, false, true, false, false, false],
            timeouts: vec![false, false, false, false, false, true],
        };
        let declared = Declared {
            observation_space: Space::Box {
                low: vec![-10.0; 2],
                high: vec![10.0; 2],
            },
            action_space: Space::Box {
                low: vec![-10.0],
                high: vec![10.0],
            },
            env: Some("synthetic".into()),
            cost_threshold: Some(1.0),
            reward_min: None,
            reward_max: None,
            extra: Default::default(),
        };
        let d = Dataset::from_columns(declared, cols);
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("columns.safetensors");
        write_file(&d, &path).expect("write");
        let back = load(&path).expect("load");
        assert_eq!(back.content_hash(), d.content_hash());
        assert_eq!(back.observations, d.observations);
        assert_eq!(back.next_observations, d.next_observations);
        assert_eq!(back.episode_ids, d.episode_ids);
        assert_eq!(
            (back.terminals, back.timeouts),
            (d.terminals.clone(), d.timeouts.clone())
        );
        assert_eq!(back.metadata.cost_threshold, Some(1.0));
    }
}
