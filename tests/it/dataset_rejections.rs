//! Every contract violation is refused with the right status and a message naming the record
//! and field, and leaves no database row and no file behind.

use std::collections::BTreeMap;
use std::io::Cursor;

use crate::common::*;
use prost::Message as _;
use warden::dataset::write::{Compression, Layout};
use warden::dataset::{Declared, Space};
use warden::pb;

/// Uploads `bytes` and checks status, error code, message fragments, and that nothing remains.
async fn assert_rejected(server: &TestServer, bytes: Vec<u8>, status: u16, code: &str, fragments: &[&str]) {
    let (got, v) = server.upload("bad", bytes, Some(&server.admin)).await;
    assert_eq!(got, status, "{v}");
    assert_eq!(v["error"]["code"], code, "{v}");
    let msg = v["error"]["message"].as_str().unwrap_or_default();
    for f in fragments {
        assert!(msg.contains(f), "message {msg:?} should mention {f:?}");
    }
    let (_, list) = server.get_json("/v1/datasets").await;
    assert_eq!(list["datasets"].as_array().map(Vec::len), Some(0), "no row may remain");
    assert_eq!(server.stored_entries(), (0, 0), "no file may remain");
}

fn default_declared() -> Declared {
    declared(box_space(3), box_space(2))
}

fn with_transition_edit(edit: impl Fn(usize, &mut pb::Transition)) -> Vec<u8> {
    let mut ts = transitions(3, 10, 3, 2);
    for (i, t) in ts.iter_mut().enumerate() {
        edit(i, t);
    }
    mcap_bytes(&ts, &default_declared(), Layout::default())
}

/// A file built by hand with the raw writer: custom schema/channel/metadata.
fn raw_file(
    schema: Option<(&str, &str, &[u8])>,
    msg_encoding: &str,
    metadata: Option<BTreeMap<String, String>>,
    messages: &[Vec<u8>],
) -> Vec<u8> {
    let mut w = mcap::WriteOptions::new()
        .compression(None)
        .create(Cursor::new(Vec::new()))
        .unwrap();
    let sid = match schema {
        Some((name, enc, data)) => w.add_schema(name, enc, data).unwrap(),
        None => 0,
    };
    let ch = w
        .add_channel(sid, "/warden/transitions", msg_encoding, &BTreeMap::new())
        .unwrap();
    if let Some(m) = metadata {
        w.write_metadata(&mcap::records::Metadata {
            name: "warden.dataset".into(),
            metadata: m,
        })
        .unwrap();
    }
    for (i, m) in messages.iter().enumerate() {
        let h = mcap::records::MessageHeader {
            channel_id: ch,
            sequence: i as u32,
            log_time: i as u64,
            publish_time: i as u64,
        };
        w.write_to_known_channel(&h, m).unwrap();
    }
    w.finish().unwrap();
    w.into_inner().into_inner()
}

fn good_metadata() -> BTreeMap<String, String> {
    warden::dataset::write::metadata_values(&default_declared())
}

fn proto_schema() -> Option<(&'static str, &'static str, &'static [u8])> {
    Some(("warden.v1.Transition", "protobuf", pb::TRANSITION_DESCRIPTOR_SET))
}

#[tokio::test]
async fn not_mcap_is_415() {
    let server = TestServer::start().await;
    assert_rejected(
        &server,
        b"PK\x03\x04 this is a zip file, not mcap".to_vec(),
        415,
        "unsupported_media_type",
        &["not an MCAP file"],
    )
    .await;
    assert_rejected(
        &server,
        Vec::new(),
        415,
        "unsupported_media_type",
        &["not an MCAP file"],
    )
    .await;
}

#[tokio::test]
async fn truncated_and_crc_corrupt_files() {
    let server = TestServer::start().await;
    let full = mcap_bytes(
        &transitions(3, 10, 3, 2),
        &default_declared(),
        Layout {
            compression: Compression::None,
            ..Layout::default()
        },
    );
    let truncated = full[..full.len() * 2 / 3].to_vec();
    assert_rejected(&server, truncated, 400, "invalid_argument", &["truncated"]).await;

    // Flip one byte of a float inside the (uncompressed) chunk: the chunk CRC catches it.
    let ts = transitions(3, 10, 3, 2);
    let needle = ts[17].reward.to_le_bytes();
    let pos = full.windows(4).position(|w| w == needle).expect("reward bytes present");
    let mut corrupt = full.clone();
    corrupt[pos] ^= 0x40;
    assert_rejected(&server, corrupt, 400, "invalid_argument", &["CRC"]).await;
}

#[tokio::test]
async fn missing_metadata_or_channel() {
    let server = TestServer::start().await;
    let msg = transitions(1, 1, 3, 2)[0].encode_to_vec();
    assert_rejected(
        &server,
        raw_file(proto_schema(), "protobuf", None, &[msg]),
        400,
        "invalid_argument",
        &["warden.dataset", "observation_space"],
    )
    .await;

    let mut m = good_metadata();
    m.remove("action_space");
    let msg = transitions(1, 1, 3, 2)[0].encode_to_vec();
    assert_rejected(
        &server,
        raw_file(proto_schema(), "protobuf", Some(m), &[msg]),
        400,
        "invalid_argument",
        &["action_space"],
    )
    .await;

    // Transitions written to another topic only.
    let mut w = mcap::WriteOptions::new().create(Cursor::new(Vec::new())).unwrap();
    let sid = w
        .add_schema("warden.v1.Transition", "protobuf", pb::TRANSITION_DESCRIPTOR_SET)
        .unwrap();
    let ch = w.add_channel(sid, "/robot/log", "protobuf", &BTreeMap::new()).unwrap();
    w.write_metadata(&mcap::records::Metadata {
        name: "warden.dataset".into(),
        metadata: good_metadata(),
    })
    .unwrap();
    let h = mcap::records::MessageHeader {
        channel_id: ch,
        sequence: 0,
        log_time: 0,
        publish_time: 0,
    };
    w.write_to_known_channel(&h, &transitions(1, 1, 3, 2)[0].encode_to_vec())
        .unwrap();
    w.finish().unwrap();
    let bytes = w.into_inner().into_inner();
    assert_rejected(
        &server,
        bytes,
        400,
        "invalid_argument",
        &["/warden/transitions", "/robot/log"],
    )
    .await;

    let mut m = good_metadata();
    m.insert(
        "observation_space".into(),
        r#"{"type":"box","low":[0,0],"high":[1]}"#.into(),
    );
    assert_rejected(
        &server,
        raw_file(proto_schema(), "protobuf", Some(m), &[]),
        400,
        "invalid_argument",
        &["observation_space", "`high` has 1"],
    )
    .await;
}

#[tokio::test]
async fn unknown_schema_encoding_and_undecodable_messages() {
    let server = TestServer::start().await;
    let ros = raw_file(
        Some(("warden/Transition", "ros2msg", b"float32 reward")),
        "cdr",
        Some(good_metadata()),
        &[vec![0u8; 8]],
    );
    assert_rejected(&server, ros, 400, "invalid_argument", &["cdr", "ros2msg", "protobuf"]).await;

    let garbage = raw_file(
        proto_schema(),
        "protobuf",
        Some(good_metadata()),
        &[vec![0xff, 0xff, 0xff, 0xff, 0x0f]],
    );
    assert_rejected(&server, garbage, 400, "invalid_argument", &["message 0", "protobuf"]).await;

    let bad_json = raw_file(
        Some(("warden.v1.Transition", "jsonschema", b"{}")),
        "json",
        Some(good_metadata()),
        &[b"{\"episode_id\": 1, \"rewrd\": 2}".to_vec()],
    );
    assert_rejected(&server, bad_json, 400, "invalid_argument", &["message 0", "rewrd"]).await;

    // A schema whose field numbers disagree with the contract.
    let mut fds = prost_types::FileDescriptorSet::decode(pb::TRANSITION_DESCRIPTOR_SET).unwrap();
    for f in &mut fds.file[0].message_type[0].field {
        if f.name() == "cost" {
            f.number = Some(5);
        } else if f.name() == "reward" {
            f.number = Some(6);
        }
    }
    let swapped = fds.encode_to_vec();
    let file = raw_file(
        Some(("warden.v1.Transition", "protobuf", &swapped)),
        "protobuf",
        Some(good_metadata()),
        &[],
    );
    assert_rejected(&server, file, 400, "invalid_argument", &["`reward`", "contract"]).await;
}

#[tokio::test]
async fn field_violations_name_message_episode_step_and_field() {
    let server = TestServer::start().await;
    let dim = with_transition_edit(|i, t| {
        if i == 13 {
            t.observation.pop();
        }
    });
    assert_rejected(
        &server,
        dim,
        400,
        "invalid_argument",
        &[
            "message 13",
            "episode 1",
            "step 3",
            "`observation`",
            "expected 3 values",
        ],
    )
    .await;

    let nan = with_transition_edit(|i, t| {
        if i == 4 {
            t.reward = f32::NAN;
        }
    });
    assert_rejected(
        &server,
        nan,
        400,
        "invalid_argument",
        &["message 4", "`reward`", "not finite"],
    )
    .await;

    let inf = with_transition_edit(|i, t| {
        if i == 20 {
            t.next_observation[1] = f32::INFINITY;
        }
    });
    assert_rejected(
        &server,
        inf,
        400,
        "invalid_argument",
        &["message 20", "`next_observation`", "not finite"],
    )
    .await;

    let neg = with_transition_edit(|i, t| {
        if i == 7 {
            t.cost = -0.5;
        }
    });
    assert_rejected(&server, neg, 400, "invalid_argument", &["message 7", "`cost`", ">= 0"]).await;

    let order = with_transition_edit(|i, t| {
        if i == 15 {
            t.step = 2;
        }
    });
    assert_rejected(
        &server,
        order,
        400,
        "invalid_argument",
        &["message 15", "`step`", "increase"],
    )
    .await;

    let act_dim = with_transition_edit(|i, t| {
        if i == 0 {
            t.action.push(0.0);
        }
    });
    assert_rejected(
        &server,
        act_dim,
        400,
        "invalid_argument",
        &["message 0", "`action`", "action_space"],
    )
    .await;
}

#[tokio::test]
async fn discrete_out_of_range_with_metadata_first_and_last() {
    let server = TestServer::start().await;
    let d = declared(Space::Discrete { n: 25 }, Space::Discrete { n: 4 });
    let mut ts = transitions(2, 5, 1, 1);
    for t in &mut ts {
        t.observation = vec![1.0];
        t.next_observation = vec![2.0];
        t.action = vec![3.0];
    }
    ts[6].action = vec![4.0];
    for metadata_last in [false, true] {
        let bytes = mcap_bytes(
            &ts,
            &d,
            Layout {
                metadata_last,
                ..Layout::default()
            },
        );
        assert_rejected(
            &server,
            bytes,
            400,
            "invalid_argument",
            &["message 6", "episode 1", "`action`", "[0, 4)"],
        )
        .await;
    }
}

#[tokio::test]
async fn empty_dataset() {
    let server = TestServer::start().await;
    let empty = raw_file(proto_schema(), "protobuf", Some(good_metadata()), &[]);
    assert_rejected(
        &server,
        empty,
        400,
        "invalid_argument",
        &["empty dataset", "/warden/transitions"],
    )
    .await;
}

#[tokio::test]
async fn oversize_upload_is_413_while_streaming() {
    let server = TestServer::start_with(|c| c.datasets.max_upload_bytes = 4096).await;
    let big = mcap_bytes(
        &transitions(20, 50, 3, 2),
        &default_declared(),
        Layout {
            compression: Compression::None,
            ..Layout::default()
        },
    );
    assert!(big.len() > 4096);
    assert_rejected(&server, big.clone(), 413, "payload_too_large", &["4096"]).await;

    // Streamed without a Content-Length: refused by the running count.
    let chunks: Vec<Result<Vec<u8>, std::io::Error>> = big.chunks(1024).map(|c| Ok(c.to_vec())).collect();
    let resp = server
        .http
        .post(server.url("/v1/datasets?name=big"))
        .bearer_auth(&server.admin)
        .body(reqwest::Body::wrap_stream(futures_util::stream::iter(chunks)))
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status().as_u16(), 413);
    assert_eq!(server.stored_entries(), (0, 0));
}

#[tokio::test]
async fn name_is_required() {
    let server = TestServer::start().await;
    let resp = server
        .http
        .post(server.url("/v1/datasets"))
        .bearer_auth(&server.admin)
        .body(vec![1u8])
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status().as_u16(), 400);
    let v: serde_json::Value = resp.json().await.unwrap();
    assert!(v["error"]["message"].as_str().unwrap().contains("`name`"));
}
