//! Writes transitions as an MCAP file that follows the dataset contract (used by
//! `warden dataset generate`, the demo and the tests).

use std::collections::BTreeMap;
use std::io::{Seek, Write};

use prost::Message as _;

use super::decode::METADATA_NAME;
use super::model::Declared;
use crate::pb;

/// How to lay out the file; every variant is a valid dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Layout {
    pub compression: Compression,
    pub chunked: bool,
    pub summary: bool,
    pub json: bool,
    /// Write the metadata record after the messages instead of before them.
    pub metadata_last: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Compression {
    None,
    Lz4,
    Zstd,
}

impl Default for Layout {
    fn default() -> Self {
        Self {
            compression: Compression::Zstd,
            chunked: true,
            summary: true,
            json: false,
            metadata_last: false,
        }
    }
}

/// Metadata values as the contract spells them (strings, spaces as JSON).
pub fn metadata_values(d: &Declared) -> BTreeMap<String, String> {
    let mut m = d.extra.clone();
    m.insert("observation_space".into(), d.observation_space.canonical_json());
    m.insert("action_space".into(), d.action_space.canonical_json());
    if let Some(env) = &d.env {
        m.insert("env".into(), env.clone());
    }
    for (k, v) in [
        ("cost_threshold", d.cost_threshold),
        ("reward_min", d.reward_min),
        ("reward_max", d.reward_max),
    ] {
        if let Some(v) = v {
            m.insert(k.into(), v.to_string());
        }
    }
    m
}

/// Streams transitions into an MCAP file.
pub struct TransitionWriter<W: Write + Seek> {
    inner: mcap::Writer<W>,
    channel: u16,
    json: bool,
    sequence: u32,
    metadata: Option<mcap::records::Metadata>,
}

impl<W: Write + Seek> TransitionWriter<W> {
    pub fn new(w: W, topic: &str, declared: &Declared, layout: Layout) -> mcap::McapResult<Self> {
        let compression = match layout.compression {
            Compression::None => None,
            Compression::Lz4 => Some(mcap::Compression::Lz4),
            Compression::Zstd => Some(mcap::Compression::Zstd),
        };
        let mut inner = mcap::WriteOptions::new()
            .profile("")
            .library(concat!("warden ", env!("CARGO_PKG_VERSION")))
            .compression(compression)
            .use_chunks(layout.chunked)
            .chunk_size(Some(256 * 1024))
            .emit_summary_records(layout.summary)
            .emit_summary_offsets(layout.summary)
            .emit_statistics(layout.summary)
            .emit_chunk_indexes(layout.summary)
            .emit_message_indexes(layout.summary)
            .emit_metadata_indexes(layout.summary)
            .create(w)?;
        let channel = if layout.json {
            let schema = inner.add_schema(
                pb::TRANSITION_SCHEMA_NAME,
                "jsonschema",
                TRANSITION_JSON_SCHEMA.as_bytes(),
            )?;
            inner.add_channel(schema, topic, "json", &BTreeMap::new())?
        } else {
            let schema = inner.add_schema(pb::TRANSITION_SCHEMA_NAME, "protobuf", pb::TRANSITION_DESCRIPTOR_SET)?;
            inner.add_channel(schema, topic, "protobuf", &BTreeMap::new())?
        };
        let metadata = mcap::records::Metadata {
            name: METADATA_NAME.into(),
            metadata: metadata_values(declared),
        };
        let mut me = Self {
            inner,
            channel,
            json: layout.json,
            sequence: 0,
            metadata: Some(metadata),
        };
        if !layout.metadata_last
            && let Some(m) = me.metadata.take()
        {
            me.inner.write_metadata(&m)?;
        }
        Ok(me)
    }

    /// Writes another channel's message (tests use it to check other topics are ignored).
    pub fn raw_channel(&mut self, topic: &str) -> mcap::McapResult<u16> {
        self.side_channel(topic, "application/octet-stream")
    }

    /// Adds a schemaless side channel with the given message encoding (e.g. `json`).
    pub fn side_channel(&mut self, topic: &str, encoding: &str) -> mcap::McapResult<u16> {
        self.inner.add_channel(0, topic, encoding, &BTreeMap::new())
    }

    pub fn write_raw(&mut self, channel: u16, data: &[u8]) -> mcap::McapResult<()> {
        self.sequence += 1;
        let header = mcap::records::MessageHeader {
            channel_id: channel,
            sequence: self.sequence,
            log_time: u64::from(self.sequence),
            publish_time: u64::from(self.sequence),
        };
        self.inner.write_to_known_channel(&header, data)
    }

    pub fn write(&mut self, t: &pb::Transition) -> mcap::McapResult<()> {
        let bytes = if self.json {
            transition_json(t).into_bytes()
        } else {
            t.encode_to_vec()
        };
        self.write_raw(self.channel, &bytes)
    }

    pub fn finish(mut self) -> mcap::McapResult<W> {
        if let Some(m) = self.metadata.take() {
            self.inner.write_metadata(&m)?;
        }
        self.inner.finish()?;
        Ok(self.inner.into_inner())
    }
}

/// The JSON encoding of a transition (field names as in the proto).
pub fn transition_json(t: &pb::Transition) -> String {
    serde_json::json!({
        "episode_id": t.episode_id,
        "step": t.step,
        "observation": t.observation,
        "action": t.action,
        "reward": t.reward,
        "cost": t.cost,
        "next_observation": t.next_observation,
        "terminal": t.terminal,
        "timeout": t.timeout,
    })
    .to_string()
}

/// JSON Schema of the JSON encoding, written as the channel's schema data.
pub const TRANSITION_JSON_SCHEMA: &str = r#"{"$schema":"https://json-schema.org/draft/2020-12/schema","title":"warden.v1.Transition","type":"object","properties":{"episode_id":{"type":["integer","string"]},"step":{"type":"integer","minimum":0},"observation":{"type":"array","items":{"type":"number"}},"action":{"type":"array","items":{"type":"number"}},"reward":{"type":"number"},"cost":{"type":"number","minimum":0},"next_observation":{"type":"array","items":{"type":"number"}},"terminal":{"type":"boolean"},"timeout":{"type":"boolean"}},"additionalProperties":false}"#;
