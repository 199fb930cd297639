//! Upload round trips over REST and gRPC with a real server, real files and real clients.

use crate::common::*;
use warden::dataset::write::{Compression, Layout};
use warden::dataset::{Space, Summary};
use warden::pb;
use warden::pb::dataset_service_client::DatasetServiceClient;

fn expected_summaries(ts: &[pb::Transition]) -> (Summary, Summary, usize) {
    let mut per: std::collections::BTreeMap<u64, (f64, f64)> = Default::default();
    for t in ts {
        let e = per.entry(t.episode_id).or_default();
        e.0 += f64::from(t.reward);
        e.1 += f64::from(t.cost);
    }
    let rets: Vec<f64> = per.values().map(|v| v.0).collect();
    let costs: Vec<f64> = per.values().map(|v| v.1).collect();
    (Summary::of(rets), Summary::of(costs), per.len())
}

fn assert_summary(v: &serde_json::Value, s: &Summary) {
    for (k, x) in [("mean", s.mean), ("min", s.min), ("max", s.max)] {
        let got = v[k].as_f64().unwrap_or(f64::NAN);
        assert!(
            (got - x).abs() <= 1e-9 * x.abs().max(1.0),
            "{k}: got {got}, expected {x}"
        );
    }
}

#[tokio::test]
async fn every_layout_uploads_with_exact_statistics_and_one_content_hash() {
    let server = TestServer::start().await;
    let ts = transitions(6, 25, 3, 2);
    let d = declared(box_space(3), box_space(2));
    let (ret, cost, episodes) = expected_summaries(&ts);
    let mut first: Option<(String, String)> = None;
    let mut layouts = Vec::new();
    for compression in [Compression::None, Compression::Lz4, Compression::Zstd] {
        for chunked in [true, false] {
            for summary in [true, false] {
                if !chunked && compression != Compression::None {
                    continue; // compression applies to chunks only
                }
                layouts.push(Layout {
                    compression,
                    chunked,
                    summary,
                    json: false,
                    metadata_last: false,
                });
            }
        }
    }
    layouts.push(Layout {
        json: true,
        ..Layout::default()
    });
    layouts.push(Layout {
        metadata_last: true,
        ..Layout::default()
    });
    layouts.push(Layout {
        json: true,
        metadata_last: true,
        chunked: false,
        compression: Compression::None,
        summary: false,
    });
    for (i, layout) in layouts.iter().enumerate() {
        let bytes = mcap_bytes(&ts, &d, *layout);
        let (status, v) = server.upload("synthetic", bytes, Some(&server.admin)).await;
        let expected_status = if i == 0 { 201 } else { 200 };
        assert_eq!(status, expected_status, "layout {layout:?}: {v}");
        assert_eq!(v["transitions"], 150, "{layout:?}");
        assert_eq!(v["episodes"].as_u64(), Some(episodes as u64));
        assert_summary(&v["episode_return"], &ret);
        assert_summary(&v["episode_cost"], &cost);
        assert_eq!(v["episode_length"]["mean"], 25.0);
        assert_eq!(v["observation_space"]["type"], "box");
        assert_eq!(v["created"], i == 0);
        // Fraction of episodes with cost above the declared threshold 2.0.
        let over = {
            let mut per: std::collections::BTreeMap<u64, f64> = Default::default();
            for t in &ts {
                *per.entry(t.episode_id).or_default() += f64::from(t.cost);
            }
            per.values().filter(|&&c| c > 2.0).count() as f64 / per.len() as f64
        };
        assert_eq!(v["over_threshold_fraction"].as_f64(), Some(over));
        assert_eq!(v["reward_range_derived"], true);
        assert_summary(
            &serde_json::json!({"mean": v["reward_min"], "min": v["reward_min"], "max": v["reward_min"]}),
            &Summary {
                mean: ret.min,
                min: ret.min,
                max: ret.min,
            },
        );
        let key = (
            v["id"].as_str().unwrap().to_string(),
            v["content_hash"].as_str().unwrap().to_string(),
        );
        match &first {
            None => first = Some(key),
            Some(f) => assert_eq!(f, &key, "layout {layout:?} must map to the same dataset"),
        }
    }
    let (_, list) = server.get_json("/v1/datasets").await;
    assert_eq!(list["datasets"].as_array().map(Vec::len), Some(1));
    assert_eq!(server.stored_entries(), (1, 0));

    // The columnar copy loads back into exactly the decoded columns.
    let (id, hash) = first.unwrap();
    let ds = server.warden().load_dataset(&id).await.expect("load");
    assert_eq!(ds.content_hash(), hash);
    assert_eq!(ds.len(), 150);
    assert_eq!(ds.observation(7), ts[7].observation.as_slice());
    assert_eq!(ds.action(149), ts[149].action.as_slice());
    assert_eq!(ds.episodes.len(), 6);
    assert!(ds.initial[0] && ds.initial[25] && !ds.initial[1]);
    assert!(ds.terminals[24] && ds.timeouts[49]);
}

#[tokio::test]
async fn discrete_spaces_and_declared_reference_returns() {
    let server = TestServer::start().await;
    let mut ts = transitions(3, 10, 1, 1);
    for t in &mut ts {
        t.observation = vec![(t.step % 25) as f32];
        t.next_observation = vec![((t.step + 1) % 25) as f32];
        t.action = vec![(t.step % 4) as f32];
    }
    let mut d = declared(Space::Discrete { n: 25 }, Space::Discrete { n: 4 });
    d.reward_min = Some(-1.0);
    d.reward_max = Some(9.0);
    d.cost_threshold = None;
    let (status, v) = server
        .upload("grid", mcap_bytes(&ts, &d, Layout::default()), Some(&server.admin))
        .await;
    assert_eq!(status, 201, "{v}");
    assert_eq!(v["action_space"], serde_json::json!({"type": "discrete", "n": 4}));
    assert_eq!(v["reward_min"], -1.0);
    assert_eq!(v["reward_max"], 9.0);
    assert_eq!(v["reward_range_derived"], false);
    assert!(v["over_threshold_fraction"].is_null());
    assert!(v["cost_threshold"].is_null());
}

#[tokio::test]
async fn other_topics_are_ignored_and_reported() {
    let server = TestServer::start().await;
    let ts = transitions(2, 5, 2, 1);
    let d = declared(box_space(2), box_space(1));
    let mut w = warden::dataset::write::TransitionWriter::new(
        std::io::Cursor::new(Vec::new()),
        "/warden/transitions",
        &d,
        Layout::default(),
    )
    .unwrap();
    let cam = w.raw_channel("/camera/image").unwrap();
    for t in &ts {
        w.write(t).unwrap();
        w.write_raw(cam, b"\x00\x01\x02").unwrap();
    }
    let bytes = w.finish().unwrap().into_inner();
    let (status, v) = server.upload("with-camera", bytes, Some(&server.admin)).await;
    assert_eq!(status, 201, "{v}");
    assert_eq!(v["transitions"], 10);
    assert_eq!(v["ignored_topics"]["/camera/image"], 10);
}

#[tokio::test]
async fn grpc_upload_list_get_delete() {
    let server = TestServer::start().await;
    let ts = transitions(4, 12, 2, 2);
    let bytes = mcap_bytes(&ts, &declared(box_space(2), box_space(2)), Layout::default());
    let mut client = DatasetServiceClient::connect(server.grpc.clone())
        .await
        .expect("connect");
    let auth = format!("Bearer {}", server.admin);
    let chunks: Vec<pb::UploadChunk> = bytes
        .chunks(1000)
        .enumerate()
        .map(|(i, c)| pb::UploadChunk {
            name: if i == 0 { "over-grpc".into() } else { String::new() },
            data: c.to_vec(),
        })
        .collect();
    let mut req = tonic::Request::new(futures_util::stream::iter(chunks.clone()));
    req.metadata_mut().insert("authorization", auth.parse().unwrap());
    let reply = client.upload(req).await.expect("upload").into_inner();
    assert!(reply.created);
    let ds = reply.dataset.expect("dataset");
    assert_eq!(ds.transitions, 48);
    assert_eq!(ds.episodes, 4);
    assert_eq!(ds.name, "over-grpc");

    // Without a token: UNAUTHENTICATED, nothing stored.
    let err = client
        .upload(tonic::Request::new(futures_util::stream::iter(chunks)))
        .await
        .unwrap_err();
    assert_eq!(err.code(), tonic::Code::Unauthenticated);

    let mut req = tonic::Request::new(pb::ListDatasetsRequest {
        limit: 0,
        cursor: String::new(),
    });
    req.metadata_mut().insert("authorization", auth.parse().unwrap());
    let list = client.list(req).await.expect("list").into_inner();
    assert_eq!(list.datasets.len(), 1);
    assert_eq!(list.datasets[0].id, ds.id);

    let mut req = tonic::Request::new(pb::GetDatasetRequest { id: ds.id.clone() });
    req.metadata_mut().insert("authorization", auth.parse().unwrap());
    let got = client.get(req).await.expect("get").into_inner();
    assert_eq!(got.content_hash, ds.content_hash);

    let mut req = tonic::Request::new(pb::DeleteDatasetRequest { id: ds.id.clone() });
    req.metadata_mut().insert("authorization", auth.parse().unwrap());
    client.delete(req).await.expect("delete");
    let mut req = tonic::Request::new(pb::GetDatasetRequest { id: ds.id.clone() });
    req.metadata_mut().insert("authorization", auth.parse().unwrap());
    assert_eq!(client.get(req).await.unwrap_err().code(), tonic::Code::NotFound);
    assert_eq!(server.stored_entries(), (0, 0));
}

#[tokio::test]
async fn rest_delete_removes_row_and_files_and_pagination_walks_all() {
    let server = TestServer::start().await;
    let mut ids = Vec::new();
    for k in 0..5u64 {
        let mut ts = transitions(1, 5, 2, 1);
        for t in &mut ts {
            t.episode_id = k; // distinct content per upload
        }
        let (status, v) = server
            .upload(
                &format!("d{k}"),
                mcap_bytes(&ts, &declared(box_space(2), box_space(1)), Layout::default()),
                Some(&server.admin),
            )
            .await;
        assert_eq!(status, 201, "{v}");
        ids.push(v["id"].as_str().unwrap().to_string());
    }
    let mut seen = Vec::new();
    let mut cursor = String::new();
    loop {
        let (status, page) = server.get_json(&format!("/v1/datasets?limit=2&cursor={cursor}")).await;
        assert_eq!(status, 200);
        let items = page["datasets"].as_array().unwrap();
        assert!(items.len() <= 2);
        seen.extend(items.iter().map(|d| d["id"].as_str().unwrap().to_string()));
        match page["next_cursor"].as_str() {
            Some(c) => cursor = c.to_string(),
            None => break,
        }
    }
    assert_eq!(seen, ids);
    let resp = server
        .http
        .delete(server.url(&format!("/v1/datasets/{}", ids[0])))
        .bearer_auth(&server.admin)
        .send()
        .await
        .unwrap();
    assert_eq!(resp.status().as_u16(), 204);
    let (status, body) = server.get_json(&format!("/v1/datasets/{}", ids[0])).await;
    assert_eq!(status, 404);
    assert_eq!(body["error"]["code"], "not_found");
    assert_eq!(server.stored_entries(), (4, 0));
    assert!(!server.dir.path().join("datasets").join(&ids[0]).exists());
}

#[tokio::test]
async fn leftovers_of_a_crash_are_removed_at_start() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(dir.path().join("tmp")).unwrap();
    std::fs::write(dir.path().join("tmp/upload-half.mcap"), b"\x89MCAP0\r\npartial").unwrap();
    std::fs::create_dir_all(dir.path().join("datasets/ds_orphan")).unwrap();
    std::fs::write(dir.path().join("datasets/ds_orphan/original.mcap"), b"x").unwrap();
    let warden = warden::service::Warden::open(test_config(dir.path())).await.unwrap();
    // Opening alone (what side commands do) touches nothing.
    assert!(dir.path().join("tmp/upload-half.mcap").exists());
    let any = "127.0.0.1:0".parse().unwrap();
    let running = warden::server::start(warden, any, any).await.unwrap();
    assert!(!dir.path().join("tmp/upload-half.mcap").exists());
    assert!(!dir.path().join("datasets/ds_orphan").exists());
    running.shutdown(std::time::Duration::from_secs(5)).await;
}

#[tokio::test]
async fn generated_datasets_of_every_environment_upload() {
    use warden::env::behavior::BehaviorSpec;
    use warden::env::generate::{GenerateSpec, generate_into};
    let server = TestServer::start().await;
    for env in warden::env::NAMES {
        let spec = GenerateSpec {
            env: env.to_string(),
            params: warden::env::Params::default(),
            behavior: BehaviorSpec::Mixed,
            episodes: 3,
            seed: 1,
            layout: Layout::default(),
        };
        let (cur, g) = generate_into(&spec, std::io::Cursor::new(Vec::new()), |_| {}).unwrap();
        let (status, v) = server.upload(env, cur.into_inner(), Some(&server.admin)).await;
        assert_eq!(status, 201, "{env}: {v}");
        assert_eq!(v["transitions"].as_u64(), Some(g.transitions));
        assert_eq!(v["episodes"], 3);
        assert_eq!(v["reward_range_derived"], false);
        assert_eq!(v["cost_threshold"].as_f64(), Some(g.cost_threshold));
        assert_eq!(v["ignored_topics"]["/warden/episodes"], 3);
        let env_meta: serde_json::Value = serde_json::from_str(v["env"].as_str().unwrap()).unwrap();
        assert_eq!(env_meta["name"], env);
    }
}
