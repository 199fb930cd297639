//! A checkpoint is one file: magic `WDNCKPT1`, a little-endian u32 header length, a JSON header
//! (trainer state plus the names and lengths of the blobs), then the blobs (model and optimizer
//! burnpack records) back to back.

use serde::{Serialize, de::DeserializeOwned};

use super::{NamedBlobs, TrainError};

const MAGIC: &[u8; 8] = b"WDNCKPT1";

/// A module's record as bytes (a checkpoint blob or an artifact file).
pub fn module_bytes<M: burn::module::Module>(m: &M) -> Result<Vec<u8>, TrainError> {
    Ok(m.clone()
        .into_record()
        .into_bytes()
        .map_err(|e| TrainError::Compute(e.to_string()))?
        .to_vec())
}

/// `m` with the record in `blob` loaded.
pub fn load_module<M: burn::module::Module>(m: M, blob: &[u8]) -> Result<M, TrainError> {
    let rec = burn::store::ModuleRecord::from_bytes(burn::tensor::Bytes::from_bytes_vec(blob.to_vec()))
        .map_err(|e| TrainError::Compute(e.to_string()))?;
    Ok(m.load_record(rec))
}

/// f32 values as a little-endian blob.
pub fn f32_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// The values of a blob written by [`f32_bytes`]; `name` names it in the error.
pub fn f32s(blob: &[u8], name: &str) -> Result<Vec<f32>, TrainError> {
    if !blob.len().is_multiple_of(4) {
        return Err(TrainError::Checkpoint(format!(
            "blob `{name}`: {} bytes are not a whole number of f32",
            blob.len()
        )));
    }
    Ok(blob
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect())
}

#[derive(serde::Serialize, serde::Deserialize)]
struct Header<S> {
    state: S,
    blobs: Vec<(String, u64)>,
}

/// `#[serde(with = "checkpoint::nan_as_null")]` for an `f64` that is NaN until first measured
/// (a loss before its first report): JSON has no NaN, so it is written as `null` and read back
/// as NaN — without this a checkpoint taken before the first report cannot be resumed.
pub mod nan_as_null {
    use serde::{Deserialize, Deserializer, Serializer};

    pub fn serialize<S: Serializer>(v: &f64, s: S) -> Result<S::Ok, S::Error> {
        if v.is_finite() {
            s.serialize_f64(*v)
        } else {
            s.serialize_none()
        }
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
    }
}

pub fn encode<S: Serialize>(state: &S, blobs: &[(&str, &[u8])]) -> Result<Vec<u8>, TrainError> {
    let header = Header {
        state,
        blobs: blobs.iter().map(|(n, b)| (n.to_string(), b.len() as u64)).collect(),
    };
    let h = serde_json::to_vec(&header).map_err(|e| TrainError::Checkpoint(e.to_string()))?;
    let mut out = Vec::with_capacity(12 + h.len() + blobs.iter().map(|b| b.1.len()).sum::<usize>());
    out.extend_from_slice(MAGIC);
    out.extend_from_slice(&(h.len() as u32).to_le_bytes());
    out.extend_from_slice(&h);
    for (_, b) in blobs {
        out.extend_from_slice(b);
    }
    Ok(out)
}

/// Decodes a checkpoint into its state and named blobs.
pub fn decode<S: DeserializeOwned>(bytes: &[u8]) -> Result<(S, NamedBlobs), TrainError> {
    let bad = |m: &str| TrainError::Checkpoint(m.to_string());
    if bytes.len() < 12 || &bytes[..8] != MAGIC {
        return Err(bad("not a Warden checkpoint"));
    }
    let hl = u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize;
    let h = bytes.get(12..12 + hl).ok_or_else(|| bad("truncated header"))?;
    let header: Header<S> = serde_json::from_slice(h).map_err(|e| TrainError::Checkpoint(e.to_string()))?;
    let mut at = 12 + hl;
    let mut blobs = Vec::new();
    for (name, len) in header.blobs {
        let end = at + len as usize;
        let b = bytes.get(at..end).ok_or_else(|| bad("truncated blob"))?;
        blobs.push((name, b.to_vec()));
        at = end;
    }
    Ok((header.state, blobs))
}

pub fn blob<'a>(blobs: &'a [(String, Vec<u8>)], name: &str) -> Result<&'a [u8], TrainError> {
    blobs
        .iter()
        .find(|(n, _)| n == name)
        .map(|(_, b)| b.as_slice())
        .ok_or_else(|| TrainError::Checkpoint(format!("missing blob `{name}`")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_loss_not_measured_yet_survives_a_checkpoint() {
        #[derive(Serialize, serde::Deserialize)]
        struct S {
            #[serde(with = "nan_as_null")]
            loss: f64,
        }
        for v in [f64::NAN, 0.25] {
            let bytes = encode(&S { loss: v }, &[]).unwrap();
            let (back, _): (S, _) = decode(&bytes).unwrap();
            assert!(
                back.loss == v || (v.is_nan() && back.loss.is_nan()),
                "{v} → {}",
                back.loss
            );
        }
    }

    #[test]
    fn round_trips_and_rejects_garbage() {
        let bytes = encode(&serde_json::json!({"step": 7}), &[("a", b"xyz"), ("b", b"")]).unwrap();
        let (s, blobs): (serde_json::Value, _) = decode(&bytes).unwrap();
        assert_eq!(s["step"], 7);
        assert_eq!(blob(&blobs, "a").unwrap(), b"xyz");
        assert!(decode::<serde_json::Value>(&bytes[..bytes.len() - 2]).is_err());
        assert!(decode::<serde_json::Value>(b"nonsense").is_err());
    }
}
