//! Offline datasets: the MCAP contract, decoding and validation, the in-memory `Dataset`, and
//! its columnar on-disk form. No HTTP, SQL or server state here.

pub mod columnar;
pub mod decode;
pub mod model;
mod record_check;
pub mod space;
pub mod write;

pub use decode::{Decoded, Limits, decode, decode_within};
pub use model::{Columns, Dataset, Declared, Episode, Metadata, Stats, Summary};
pub use space::Space;

/// Why a file is not an acceptable dataset. Every message names the record and the field.
#[derive(Debug, Clone, thiserror::Error)]
pub enum DecodeError {
    #[error("not an MCAP file (the MCAP magic bytes are missing)")]
    NotMcap,
    #[error("corrupt MCAP file: {0}")]
    Corrupt(String),
    #[error("metadata: {0}")]
    Metadata(String),
    #[error("schema: {0}")]
    Schema(String),
    #[error("no channel with topic `{topic}` (other topics in the file: [{others}])")]
    MissingChannel { topic: String, others: String },
    #[error("empty dataset: the channel `{0}` has no messages")]
    Empty(String),
    #[error("message {index} on the transitions channel: {problem}")]
    Message { index: u64, problem: String },
    #[error("message {index} (episode {episode}, step {step}): field `{field}`: {problem}")]
    Field {
        index: u64,
        episode: u64,
        step: u32,
        field: &'static str,
        problem: String,
    },
    /// A declared dimension or discrete size above a configured limit.
    #[error("limit: {0}")]
    Limit(String),
    /// The decoded columns would exceed `datasets.max_decoded_bytes`.
    #[error("too large: {0}")]
    TooLarge(String),
    #[error("reading the file: {0}")]
    Io(String),
}

impl From<std::io::Error> for DecodeError {
    fn from(e: std::io::Error) -> Self {
        DecodeError::Io(e.to_string())
    }
}
