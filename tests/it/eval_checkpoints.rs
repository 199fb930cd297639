//! `eval` jobs whose `target_policy` is a checkpoint id: the checkpoint becomes a policy through
//! the trainer's own ending code (resumed there with its budget cut), so evaluating a job's
//! final checkpoint gives exactly the result of evaluating its policy; an intermediate
//! checkpoint evaluates too (FISOR, BPLC); checkpoints without a complete policy are refused at submission.

use crate::common::*;
use serde_json::json;

async fn train(server: &TestServer, algorithm: &str, ds: &str, config: serde_json::Value) -> serde_json::Value {
    let (status, j) = server
        .submit(json!({"algorithm": algorithm, "dataset": ds, "seed": 3, "config": config}))
        .await;
    assert_eq!(status, 201, "{j}");
    let (_, job) = server.follow(j["id"].as_str().unwrap()).await;
    assert_eq!(job["state"], "succeeded", "{job}");
    job
}

async fn eval(server: &TestServer, target: &str) -> serde_json::Value {
    let spec = json!({"target_policy": target, "env": "hazard-nav", "episodes": 2, "seeds": [0, 1]});
    let (status, job) = server.submit(json!({"algorithm": "eval", "config": spec})).await;
    assert_eq!(status, 201, "{job}");
    assert_eq!(job["config"]["target_policy"], target);
    let (_, done) = server.follow(job["id"].as_str().unwrap()).await;
    assert_eq!(done["state"], "succeeded", "{done}");
    done["result"].clone()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn checkpoints_evaluate_like_the_policies_they_would_have_been() {
    let server = TestServer::start().await;
    let ds = upload_generated(&server, "hazard-nav", 3, 2).await;
    let job = train(
        &server,
        "fisor",
        &ds,
        json!({"preset": "tiny", "steps": 40, "checkpoint_every": 20}),
    )
    .await;
    let job_id = job["id"].as_str().unwrap();
    let rows = server.warden().db.checkpoints(job_id).await.unwrap();
    let last = rows.iter().find(|c| c.is_final).expect("a final checkpoint");
    let middle = rows.iter().find(|c| c.step == 20).expect("the step-20 checkpoint");

    let from_policy = eval(&server, job["policy"].as_str().unwrap()).await;
    let from_checkpoint = eval(&server, &last.id).await;
    for k in [
        "mean_return",
        "mean_cost",
        "normalized_reward",
        "normalized_cost",
        "safe_fraction",
    ] {
        assert_eq!(
            from_checkpoint[k], from_policy[k],
            "{k}: the final checkpoint is the policy"
        );
    }
    let early = eval(&server, &middle.id).await;
    assert_eq!(early["episodes"].as_u64(), Some(4), "{early}");
    assert!(early["mean_return"].is_number());

    // BPLC (fitted, on hazard-nav's box actions): one checkpoint per round of the game; the
    // final one is the policy, an earlier one the mixture of the rounds so far.
    let bplc = train(
        &server,
        "bplc",
        &ds,
        json!({"preset": "tiny", "budget": 0.05, "iterations": 3, "epsilon": 1e-12,
               "neural": {"fqi_rounds": 2, "fqe_rounds": 2, "steps_per_round": 10, "behavior_steps": 50}}),
    )
    .await;
    let rows = server
        .warden()
        .db
        .checkpoints(bplc["id"].as_str().unwrap())
        .await
        .unwrap();
    let last = rows.iter().find(|c| c.is_final).expect("a final checkpoint");
    assert_eq!(last.step, 3);
    let from_policy = eval(&server, bplc["policy"].as_str().unwrap()).await;
    let from_checkpoint = eval(&server, &last.id).await;
    for k in ["mean_return", "mean_cost"] {
        assert_eq!(
            from_checkpoint[k], from_policy[k],
            "BPLC {k}: the final checkpoint is the policy"
        );
    }
    let first = rows.iter().find(|c| c.step == 1).expect("the round-1 checkpoint");
    assert!(eval(&server, &first.id).await["mean_return"].is_number());

    // SDQC: only phase-3 checkpoints hold the policies.
    let sdqc = train(
        &server,
        "sdqc",
        &ds,
        json!({"preset": "tiny", "phase1": {"steps": 10}, "phase2": {"steps": 10}, "phase3": {"steps": 10}}),
    )
    .await;
    let rows = server
        .warden()
        .db
        .checkpoints(sdqc["id"].as_str().unwrap())
        .await
        .unwrap();
    let critics = rows
        .iter()
        .find(|c| c.phase == "critics")
        .expect("a critics checkpoint");
    let spec = json!({"target_policy": critics.id, "env": "hazard-nav"});
    let (status, refused) = server.submit(json!({"algorithm": "eval", "config": spec})).await;
    assert_eq!(status, 400, "{refused}");
    assert!(refused.to_string().contains("policies"), "{refused}");
    let final_sdqc = rows.iter().find(|c| c.is_final).unwrap();
    let r = eval(&server, &final_sdqc.id).await;
    assert!(
        r["branch_counts"].is_object(),
        "SDQC checkpoints evaluate with the gate: {r}"
    );

    let spec = json!({"target_policy": "ckpt_nope", "env": "hazard-nav"});
    let (status, missing) = server.submit(json!({"algorithm": "eval", "config": spec})).await;
    assert_eq!(status, 404, "{missing}");
}
