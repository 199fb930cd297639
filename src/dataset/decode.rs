//! Reads an MCAP file (any conforming writer: chunked or not, zstd / lz4 / uncompressed, with
//! or without a summary) into validated columns. Errors name the record and the field.

use std::collections::{BTreeMap, HashMap};
use std::io::Read;

use mcap::records::Record;
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use prost::Message as _;
use serde::Deserialize;

use super::DecodeError;
use super::model::{Columns, Dataset, Declared};
use super::space::Space;
use crate::pb;

/// Name of the metadata record that declares the spaces.
pub const METADATA_NAME: &str = "warden.dataset";
/// The MCAP magic bytes that open (and close) every file.
pub const MAGIC: &[u8] = mcap::MAGIC;

/// A decoded file: the dataset and what was seen besides it.
#[derive(Debug, Clone)]
pub struct Decoded {
    pub dataset: Dataset,
    /// Other topics and how many messages each carried (ignored).
    pub ignored_topics: BTreeMap<String, u64>,
}

#[derive(Clone, Copy, PartialEq, Debug)]
enum Encoding {
    Protobuf,
    Json,
}

struct ChannelInfo {
    topic: String,
    encoding: Option<Encoding>,
}

/// Largest single record accepted (after decompression): one transition at the largest
/// dimensions allowed is well under a megabyte (chunks are streamed record by record, so their
/// size does not count), and this bounds what a hostile length field can make the reader
/// buffer.
pub const RECORD_LIMIT: usize = 32 << 20;
/// Bytes read from the source per read request: a length field claiming more than the file
/// holds grows the buffer only as far as real bytes arrive.
const READ_STEP: usize = 1 << 20;

/// What a file may make the decoder hold. Counted while decoding, so that a small compressed
/// file that would decode to more is refused at the first record that crosses a limit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Limits {
    /// The stored columns' size (bytes), as the dataset would be kept.
    pub max_decoded_bytes: u64,
    pub max_observation_dim: usize,
    pub max_action_dim: usize,
    /// Largest `n` of a discrete space.
    pub max_discrete_n: u64,
}

impl Limits {
    /// No limit but the record size (for files the caller wrote itself).
    pub const UNLIMITED: Limits = Limits {
        max_decoded_bytes: u64::MAX,
        max_observation_dim: usize::MAX,
        max_action_dim: usize::MAX,
        max_discrete_n: u64::MAX,
    };

    /// Refuses the declared spaces above the dimension limits.
    fn check_spaces(&self, d: &Declared) -> Result<(), DecodeError> {
        self.check_space(
            "observation_space",
            &d.observation_space,
            self.max_observation_dim,
            "datasets.max_observation_dim",
        )?;
        self.check_space(
            "action_space",
            &d.action_space,
            self.max_action_dim,
            "datasets.max_action_dim",
        )
    }

    fn check_space(&self, key: &str, space: &Space, max_dim: usize, dim_key: &str) -> Result<(), DecodeError> {
        if space.dim() > max_dim {
            return Err(DecodeError::Limit(format!(
                "`{key}` has {} dimensions; the limit is {max_dim} ({dim_key})",
                space.dim()
            )));
        }
        if let Space::Discrete { n } = space
            && *n > self.max_discrete_n
        {
            return Err(DecodeError::Limit(format!(
                "`{key}` is discrete with n = {n}; the limit is {} (datasets.max_discrete_n)",
                self.max_discrete_n
            )));
        }
        Ok(())
    }
}

/// Bytes one transition occupies in the stored columns (see `columnar`).
fn transition_bytes(obs_dim: usize, act_dim: usize) -> u64 {
    let floats = 2 * obs_dim as u64 + act_dim as u64;
    // episode id (8), step (4), reward and cost (4 each), terminal and timeout (1 each).
    8 + 4 + 4 * floats + 4 + 4 + 1 + 1
}

/// Decodes and validates a whole MCAP stream read from `source`, within `limits` (files from
/// outside: uploads, `warden dataset inspect`, `warden train --dataset`).
pub fn decode_within(source: impl Read, topic: &str, limits: &Limits) -> Result<Decoded, DecodeError> {
    // The `mcap` reader (0.26) can panic on a malformed chunk (an inner record longer than the
    // chunk: an unchecked subtraction). That is a refusal of the file, not a crash; the decoder
    // is dropped with the panic, so nothing half-built survives it.
    std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        Decoder::new(topic, *limits).run(source)
    }))
    .unwrap_or_else(|_| Err(DecodeError::Corrupt(READER_PANIC.to_string())))
}

/// The refusal when the MCAP reader panicked on the file.
pub const READER_PANIC: &str =
    "the MCAP reader failed on a malformed record (a length inside a chunk runs past the chunk)";

/// Decodes a stream the caller wrote itself (generated data), bounded only by the record size.
pub fn decode(source: impl Read, topic: &str) -> Result<Decoded, DecodeError> {
    decode_within(source, topic, &Limits::UNLIMITED)
}

struct Decoder<'t> {
    topic: &'t str,
    schemas: HashMap<u16, (String, String, Vec<u8>)>,
    channels: HashMap<u16, ChannelInfo>,
    declared: Option<Declared>,
    ignored: BTreeMap<String, u64>,
    saw_topic: bool,
    cols: Columns,
    /// Per episode: (last step seen, ended by terminal/timeout).
    episodes: HashMap<u64, (u32, bool)>,
    /// Dimensions fixed by the first message when the metadata had not been read yet.
    dims: Option<(usize, usize)>,
    limits: Limits,
    /// The stored columns' size so far.
    decoded_bytes: u64,
}

impl<'t> Decoder<'t> {
    fn new(topic: &'t str, limits: Limits) -> Self {
        Self {
            topic,
            schemas: HashMap::new(),
            channels: HashMap::new(),
            declared: None,
            ignored: BTreeMap::new(),
            saw_topic: false,
            cols: Columns::default(),
            episodes: HashMap::new(),
            dims: None,
            limits,
            decoded_bytes: 0,
        }
    }

    fn run(mut self, mut source: impl Read) -> Result<Decoded, DecodeError> {
        let mut head = [0u8; 8];
        let got = read_full(&mut source, &mut head)?;
        if got < MAGIC.len() || head != MAGIC {
            return Err(DecodeError::NotMcap);
        }
        let options = LinearReaderOptions::default()
            .with_validate_chunk_crcs(true)
            .with_validate_data_section_crc(true)
            .with_validate_summary_section_crc(true)
            .with_record_length_limit(RECORD_LIMIT);
        let mut reader = LinearReader::new_with_options(options);
        // The magic is part of the data-section CRC: hand the peeked bytes to the reader.
        reader.insert(head.len()).copy_from_slice(&head);
        reader.notify_read(head.len());
        while let Some(event) = reader.next_event() {
            match event.map_err(corrupt)? {
                LinearReadEvent::ReadRequest(need) => {
                    let n = source.read(reader.insert(need.min(READ_STEP)))?;
                    reader.notify_read(n);
                }
                LinearReadEvent::Record { opcode, data } => {
                    if !super::record_check::wanted(opcode) {
                        continue;
                    }
                    if !super::record_check::prefixes_fit(opcode, data) {
                        return Err(DecodeError::Corrupt(format!(
                            "a record (opcode {opcode:#04x}, {} bytes) has a length field past its end",
                            data.len()
                        )));
                    }
                    let record = mcap::parse_record(opcode, data).map_err(corrupt)?;
                    self.record(record)?;
                }
            }
        }
        self.finish()
    }

    fn record(&mut self, record: Record<'_>) -> Result<(), DecodeError> {
        match record {
            Record::Schema { header, data } => {
                self.schemas
                    .insert(header.id, (header.name, header.encoding, data.into_owned()));
            }
            Record::Channel(ch) => {
                let encoding = if ch.topic == self.topic {
                    self.saw_topic = true;
                    Some(self.channel_encoding(&ch)?)
                } else {
                    None
                };
                self.channels.insert(
                    ch.id,
                    ChannelInfo {
                        topic: ch.topic,
                        encoding,
                    },
                );
            }
            Record::Metadata(m) if m.name == METADATA_NAME => {
                if self.declared.is_some() {
                    return Err(DecodeError::Metadata(format!(
                        "the file has more than one `{METADATA_NAME}` metadata record"
                    )));
                }
                let declared = parse_metadata(m.metadata)?;
                self.limits.check_spaces(&declared)?;
                self.declared = Some(declared);
            }
            Record::Message { header, data } => {
                let Some(ch) = self.channels.get(&header.channel_id) else {
                    return Err(DecodeError::Corrupt(format!(
                        "a message refers to channel {} which was never defined",
                        header.channel_id
                    )));
                };
                match ch.encoding {
                    Some(enc) => self.transition(enc, &data)?,
                    None => *self.ignored.entry(ch.topic.clone()).or_default() += 1,
                }
            }
            _ => {}
        }
        Ok(())
    }

    fn channel_encoding(&self, ch: &mcap::records::Channel) -> Result<Encoding, DecodeError> {
        let at = format!("channel `{}`", ch.topic);
        let schema = if ch.schema_id == 0 {
            None
        } else {
            self.schemas.get(&ch.schema_id)
        };
        if ch.schema_id != 0 && schema.is_none() {
            return Err(DecodeError::Schema(format!(
                "{at} refers to schema {} which was never defined",
                ch.schema_id
            )));
        }
        match ch.message_encoding.as_str() {
            "protobuf" => {
                let Some((name, enc, data)) = schema else {
                    return Err(DecodeError::Schema(format!(
                        "{at}: protobuf messages need a schema record"
                    )));
                };
                if enc != "protobuf" {
                    return Err(DecodeError::Schema(format!(
                        "{at}: schema encoding `{enc}` does not match message encoding `protobuf`"
                    )));
                }
                if name != pb::TRANSITION_SCHEMA_NAME {
                    return Err(DecodeError::Schema(format!(
                        "{at}: schema name is `{name}`, expected `{}`",
                        pb::TRANSITION_SCHEMA_NAME
                    )));
                }
                check_protobuf_schema(data).map_err(|e| DecodeError::Schema(format!("{at}: {e}")))?;
                Ok(Encoding::Protobuf)
            }
            "json" => {
                if let Some((_, enc, _)) = schema
                    && enc != "jsonschema"
                {
                    return Err(DecodeError::Schema(format!(
                        "{at}: schema encoding `{enc}` does not match message encoding `json` (expected `jsonschema`)"
                    )));
                }
                Ok(Encoding::Json)
            }
            other => {
                let schema_enc = schema.map(|s| s.1.as_str()).unwrap_or("none");
                Err(DecodeError::Schema(format!(
                    "{at}: message encoding `{other}` (schema encoding `{schema_enc}`) is not supported; expected `protobuf` (schema `protobuf`) or `json` (schema `jsonschema`)"
                )))
            }
        }
    }

    fn transition(&mut self, enc: Encoding, data: &[u8]) -> Result<(), DecodeError> {
        let index = self.cols.rewards.len() as u64;
        let t = match enc {
            Encoding::Protobuf => pb::Transition::decode(data).map_err(|e| DecodeError::Message {
                index,
                problem: format!("not a valid protobuf `warden.v1.Transition`: {e}"),
            })?,
            Encoding::Json => serde_json::from_slice::<JsonTransition>(data)
                .map_err(|e| DecodeError::Message {
                    index,
                    problem: format!("not a valid JSON transition: {e}"),
                })?
                .into(),
        };
        let bad = |field: &'static str, problem: String| DecodeError::Field {
            index,
            episode: t.episode_id,
            step: t.step,
            field,
            problem,
        };
        // Dimensions come from the declared spaces when the metadata came first, else from
        // the first message (re-checked against the spaces at the end).
        if let Some(d) = &self.declared {
            d.observation_space
                .check_value(&t.observation)
                .map_err(|p| bad("observation", format!("{p} (observation_space)")))?;
            d.observation_space
                .check_value(&t.next_observation)
                .map_err(|p| bad("next_observation", format!("{p} (observation_space)")))?;
            d.action_space
                .check_value(&t.action)
                .map_err(|p| bad("action", format!("{p} (action_space)")))?;
        } else {
            let (od, ad) = match self.dims {
                Some(d) => d,
                None => self.first_dims(&t)?,
            };
            for (field, vals, dim) in [
                ("observation", &t.observation, od),
                ("next_observation", &t.next_observation, od),
                ("action", &t.action, ad),
            ] {
                if vals.len() != dim {
                    return Err(bad(
                        field,
                        format!("expected {dim} values like message 0, got {}", vals.len()),
                    ));
                }
                if let Some(i) = vals.iter().position(|v| !v.is_finite()) {
                    return Err(bad(field, format!("value {i} is {} (not finite)", vals[i])));
                }
            }
        }
        if !t.reward.is_finite() {
            return Err(bad("reward", format!("{} is not finite", t.reward)));
        }
        if !t.cost.is_finite() || t.cost < 0.0 {
            return Err(bad("cost", format!("{} is not a finite number >= 0", t.cost)));
        }
        match self.episodes.get_mut(&t.episode_id) {
            Some((last, ended)) => {
                if *ended {
                    return Err(bad(
                        "step",
                        format!("the episode already ended (terminal or timeout) at step {last}"),
                    ));
                }
                if t.step <= *last {
                    return Err(bad(
                        "step",
                        format!("steps must increase within an episode; the previous step was {last}"),
                    ));
                }
                *last = t.step;
                *ended = t.terminal || t.timeout;
            }
            None => {
                self.episodes.insert(t.episode_id, (t.step, t.terminal || t.timeout));
            }
        }
        let size = transition_bytes(t.observation.len(), t.action.len());
        self.decoded_bytes = self.decoded_bytes.saturating_add(size);
        if self.decoded_bytes > self.limits.max_decoded_bytes {
            return Err(DecodeError::TooLarge(format!(
                "message {index} (episode {}, step {}) takes the decoded columns past {} bytes (datasets.max_decoded_bytes)",
                t.episode_id, t.step, self.limits.max_decoded_bytes
            )));
        }
        let c = &mut self.cols;
        c.episode_ids.push(t.episode_id);
        c.steps.push(t.step);
        c.observations.extend_from_slice(&t.observation);
        c.actions.extend_from_slice(&t.action);
        c.rewards.push(t.reward);
        c.costs.push(t.cost);
        c.next_observations.extend_from_slice(&t.next_observation);
        c.terminals.push(t.terminal);
        c.timeouts.push(t.timeout);
        Ok(())
    }

    /// Fixes the dimensions from message 0 when it came before the metadata, within the limits.
    fn first_dims(&mut self, t: &pb::Transition) -> Result<(usize, usize), DecodeError> {
        let (od, ad) = (t.observation.len(), t.action.len());
        for (field, dim, max, key) in [
            (
                "observation",
                od,
                self.limits.max_observation_dim,
                "datasets.max_observation_dim",
            ),
            ("action", ad, self.limits.max_action_dim, "datasets.max_action_dim"),
        ] {
            if dim > max {
                return Err(DecodeError::Limit(format!(
                    "message 0 (episode {}, step {}): field `{field}` has {dim} values; the limit is {max} ({key})",
                    t.episode_id, t.step
                )));
            }
        }
        self.dims = Some((od, ad));
        Ok((od, ad))
    }

    fn finish(self) -> Result<Decoded, DecodeError> {
        let Some(declared) = self.declared else {
            return Err(DecodeError::Metadata(format!(
                "no `{METADATA_NAME}` metadata record; it must declare `observation_space` and `action_space`"
            )));
        };
        if !self.saw_topic {
            let others: Vec<&str> = self.ignored.keys().map(String::as_str).collect();
            return Err(DecodeError::MissingChannel {
                topic: self.topic.to_string(),
                others: others.join(", "),
            });
        }
        if self.cols.rewards.is_empty() {
            return Err(DecodeError::Empty(self.topic.to_string()));
        }
        // Messages read before the metadata were checked against message 0 only.
        if let Some((od, ad)) = self.dims {
            let first = DecodeError::Field {
                index: 0,
                episode: self.cols.episode_ids[0],
                step: self.cols.steps[0],
                field: "observation",
                problem: String::new(),
            };
            let with = |field, problem| match first.clone() {
                DecodeError::Field {
                    index, episode, step, ..
                } => DecodeError::Field {
                    index,
                    episode,
                    step,
                    field,
                    problem,
                },
                e => e,
            };
            if od != declared.observation_space.dim() {
                return Err(with(
                    "observation",
                    format!(
                        "expected {} values (observation_space), got {od}",
                        declared.observation_space.dim()
                    ),
                ));
            }
            if ad != declared.action_space.dim() {
                return Err(with(
                    "action",
                    format!(
                        "expected {} values (action_space), got {ad}",
                        declared.action_space.dim()
                    ),
                ));
            }
            check_discrete(&declared, &self.cols)?;
        }
        Ok(Decoded {
            dataset: Dataset::from_columns(declared, self.cols),
            ignored_topics: self.ignored,
        })
    }
}

/// Discrete ranges of messages that arrived before the metadata record.
fn check_discrete(d: &Declared, c: &Columns) -> Result<(), DecodeError> {
    let n = c.rewards.len();
    for (field, space, col) in [
        ("observation", &d.observation_space, &c.observations),
        ("next_observation", &d.observation_space, &c.next_observations),
        ("action", &d.action_space, &c.actions),
    ] {
        if let Space::Discrete { .. } = space {
            for i in 0..n {
                if let Err(p) = space.check_value(&col[i..i + 1]) {
                    return Err(DecodeError::Field {
                        index: i as u64,
                        episode: c.episode_ids[i],
                        step: c.steps[i],
                        field,
                        problem: p,
                    });
                }
            }
        }
    }
    Ok(())
}

fn parse_metadata(values: BTreeMap<String, String>) -> Result<Declared, DecodeError> {
    let meta = |e: String| DecodeError::Metadata(format!("`{METADATA_NAME}`: {e}"));
    let space = |key: &str| -> Result<Space, DecodeError> {
        let text = values
            .get(key)
            .ok_or_else(|| meta(format!("required key `{key}` is missing")))?;
        Space::parse(key, text).map_err(meta)
    };
    let number = |key: &str| -> Result<Option<f64>, DecodeError> {
        match values.get(key) {
            None => Ok(None),
            Some(s) => match s.trim().parse::<f64>() {
                Ok(v) if v.is_finite() => Ok(Some(v)),
                _ => Err(meta(format!("`{key}` = {s:?} is not a finite number"))),
            },
        }
    };
    let observation_space = space("observation_space")?;
    let action_space = space("action_space")?;
    let cost_threshold = number("cost_threshold")?;
    if let Some(k) = cost_threshold
        && k < 0.0
    {
        return Err(meta(format!("`cost_threshold` = {k} must be >= 0")));
    }
    let reward_min = number("reward_min")?;
    let reward_max = number("reward_max")?;
    if let (Some(lo), Some(hi)) = (reward_min, reward_max)
        && lo >= hi
    {
        return Err(meta(format!("`reward_min` ({lo}) must be below `reward_max` ({hi})")));
    }
    const KNOWN: [&str; 6] = [
        "observation_space",
        "action_space",
        "env",
        "cost_threshold",
        "reward_min",
        "reward_max",
    ];
    let extra = values
        .iter()
        .filter(|(k, _)| !KNOWN.contains(&k.as_str()))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    Ok(Declared {
        observation_space,
        action_space,
        env: values.get("env").cloned(),
        cost_threshold,
        reward_min,
        reward_max,
        extra,
    })
}

/// Checks that a protobuf schema's `warden.v1.Transition` agrees with the contract: every
/// contract field it defines has the contract's number and type, and no other field reuses a
/// contract number.
fn check_protobuf_schema(data: &[u8]) -> Result<(), String> {
    use prost_types::field_descriptor_proto::{Label, Type};
    let fds = prost_types::FileDescriptorSet::decode(data)
        .map_err(|e| format!("schema data is not a FileDescriptorSet: {e}"))?;
    let msg = fds
        .file
        .iter()
        .filter(|f| f.package() == "warden.v1")
        .flat_map(|f| f.message_type.iter())
        .find(|m| m.name() == "Transition")
        .ok_or("the schema's FileDescriptorSet does not define `warden.v1.Transition`")?;
    const CONTRACT: [(&str, i32, Type, bool); 9] = [
        ("episode_id", 1, Type::Uint64, false),
        ("step", 2, Type::Uint32, false),
        ("observation", 3, Type::Float, true),
        ("action", 4, Type::Float, true),
        ("reward", 5, Type::Float, false),
        ("cost", 6, Type::Float, false),
        ("next_observation", 7, Type::Float, true),
        ("terminal", 8, Type::Bool, false),
        ("timeout", 9, Type::Bool, false),
    ];
    for f in &msg.field {
        let by_name = CONTRACT.iter().find(|c| c.0 == f.name());
        let by_number = CONTRACT.iter().find(|c| c.1 == f.number());
        match (by_name, by_number) {
            (Some(c), _) => {
                let repeated = f.label() == Label::Repeated;
                if c.1 != f.number() || c.2 != f.r#type() || c.3 != repeated {
                    return Err(format!(
                        "schema field `{}` is {}{:?} = {}, the contract says {}{:?} = {}",
                        f.name(),
                        if repeated { "repeated " } else { "" },
                        f.r#type(),
                        f.number(),
                        if c.3 { "repeated " } else { "" },
                        c.2,
                        c.1
                    ));
                }
            }
            (None, Some(c)) => {
                return Err(format!(
                    "schema field `{}` uses number {}, which the contract gives to `{}`",
                    f.name(),
                    c.1,
                    c.0
                ));
            }
            (None, None) => {}
        }
    }
    Ok(())
}

/// JSON encoding of a transition (field names as in the proto). 64-bit ids may be numbers or
/// strings (proto3 JSON writes uint64 as a string).
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct JsonTransition {
    #[serde(default, deserialize_with = "u64_or_string")]
    episode_id: u64,
    #[serde(default)]
    step: u32,
    #[serde(default)]
    observation: Vec<f32>,
    #[serde(default)]
    action: Vec<f32>,
    #[serde(default)]
    reward: f32,
    #[serde(default)]
    cost: f32,
    #[serde(default)]
    next_observation: Vec<f32>,
    #[serde(default)]
    terminal: bool,
    #[serde(default)]
    timeout: bool,
}

fn u64_or_string<'de, D: serde::Deserializer<'de>>(d: D) -> Result<u64, D::Error> {
    #[derive(Deserialize)]
    #[serde(untagged)]
    enum U {
        N(u64),
        S(String),
    }
    match U::deserialize(d)? {
        U::N(n) => Ok(n),
        U::S(s) => s
            .parse()
            .map_err(|_| serde::de::Error::custom(format!("`{s}` is not an unsigned integer"))),
    }
}

impl From<JsonTransition> for pb::Transition {
    fn from(t: JsonTransition) -> Self {
        pb::Transition {
            episode_id: t.episode_id,
            step: t.step,
            observation: t.observation,
            action: t.action,
            reward: t.reward,
            cost: t.cost,
            next_observation: t.next_observation,
            terminal: t.terminal,
            timeout: t.timeout,
        }
    }
}

fn read_full(r: &mut impl Read, buf: &mut [u8]) -> std::io::Result<usize> {
    let mut got = 0;
    while got < buf.len() {
        match r.read(&mut buf[got..])? {
            0 => break,
            n => got += n,
        }
    }
    Ok(got)
}

fn corrupt(e: mcap::McapError) -> DecodeError {
    match e {
        mcap::McapError::UnexpectedEof => {
            DecodeError::Corrupt("the file is truncated: it ends in the middle of a record".into())
        }
        mcap::McapError::Io(io) if io.kind() == std::io::ErrorKind::UnexpectedEof => {
            DecodeError::Corrupt("the file is truncated: it ends in the middle of a record".into())
        }
        other => DecodeError::Corrupt(other.to_string()),
    }
}
