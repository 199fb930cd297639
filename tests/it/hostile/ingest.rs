//! Declared spaces above the dimension limits are refused before any transition is held.

use warden::dataset::Space;
use warden::dataset::write::Layout;
use warden::pb;

use crate::common::*;

fn zero_transitions(n: u32, obs_dim: usize, act_dim: usize) -> Vec<pb::Transition> {
    (0..n)
        .map(|s| pb::Transition {
            episode_id: 0,
            step: s,
            observation: vec![0.0; obs_dim],
            action: vec![0.0; act_dim],
            next_observation: vec![0.0; obs_dim],
            timeout: s + 1 == n,
            ..Default::default()
        })
        .collect()
}

async fn refused(server: &TestServer, bytes: Vec<u8>, key: &str) {
    let (status, v) = server.upload("hostile", bytes, Some(&server.admin)).await;
    assert_eq!(status, 400, "{v}");
    assert_eq!(v["error"]["code"], "invalid_argument", "{v}");
    let msg = v["error"]["message"].as_str().unwrap_or_default();
    assert!(msg.contains(key), "the refusal names {key}: {msg}");
    assert_eq!(server.stored_entries(), (0, 0), "nothing stored");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn spaces_above_the_dimension_limits_are_refused() {
    let server = TestServer::start().await;
    // The bomb: a 100,000-dimensional observation space.
    let wide = declared(box_space(100_000), box_space(1));
    refused(
        &server,
        mcap_bytes(&zero_transitions(3, 100_000, 1), &wide, Layout::default()),
        "datasets.max_observation_dim",
    )
    .await;
    let wide_action = declared(box_space(2), box_space(5_000));
    refused(
        &server,
        mcap_bytes(&zero_transitions(3, 2, 5_000), &wide_action, Layout::default()),
        "datasets.max_action_dim",
    )
    .await;
    // Messages before the metadata: the first message's dimensions are checked.
    let last = Layout {
        metadata_last: true,
        ..Layout::default()
    };
    refused(
        &server,
        mcap_bytes(&zero_transitions(3, 100_000, 1), &wide, last),
        "datasets.max_observation_dim",
    )
    .await;
    let huge_n = declared(Space::Discrete { n: 2_000_000 }, box_space(1));
    let ts: Vec<pb::Transition> = zero_transitions(3, 1, 1);
    refused(
        &server,
        mcap_bytes(&ts, &huge_n, Layout::default()),
        "datasets.max_discrete_n",
    )
    .await;
    // The server still takes a well-formed file.
    let ok = mcap_bytes(
        &transitions(2, 5, 3, 2),
        &declared(box_space(3), box_space(2)),
        Layout::default(),
    );
    let (status, v) = server.upload("fine", ok, Some(&server.admin)).await;
    assert_eq!(status, 201, "{v}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_same_transitions_with_other_metadata_do_not_return_the_other_record() {
    let server = TestServer::start().await;
    let ts = transitions(3, 6, 3, 2);
    let mut d = declared(box_space(3), box_space(2));
    let (status, first) = server
        .upload("mine", mcap_bytes(&ts, &d, Layout::default()), Some(&server.admin))
        .await;
    assert_eq!(status, 201, "{first}");
    // Same content and metadata: the existing record, as before.
    let (status, again) = server
        .upload("again", mcap_bytes(&ts, &d, Layout::default()), Some(&server.admin))
        .await;
    assert_eq!((status, &again["id"]), (200, &first["id"]), "{again}");
    // Another uploader's κ: refused, naming the key; the first record keeps its threshold.
    d.cost_threshold = Some(5.0);
    let (status, v) = server
        .upload("theirs", mcap_bytes(&ts, &d, Layout::default()), Some(&server.admin))
        .await;
    assert_eq!(status, 409, "{v}");
    let msg = v["error"]["message"].as_str().unwrap_or_default();
    assert!(
        msg.contains("cost_threshold") && msg.contains(first["id"].as_str().unwrap()),
        "{msg}"
    );
    let (_, stored) = server
        .get_json(&format!("/v1/datasets/{}", first["id"].as_str().unwrap()))
        .await;
    assert_eq!(stored["cost_threshold"], 2.0, "{stored}");
    assert_eq!(server.stored_entries().0, 1, "one dataset stored");
}
