//! The service's records as protobuf messages: jobs with typed fields beside their JSON
//! strings, JSON objects as `google.protobuf.Struct`, and the closed sets as enums.

use serde::Deserialize;
use serde_json::Value;

use crate::algo::sdqc::gate::Branch;
use crate::pb;
use crate::service::jobs::{JobRecord, ProgressReport, STATES};

pub(super) fn job_pb(j: &JobRecord, created: bool) -> pb::Job {
    pb::Job {
        id: j.id.clone(),
        algorithm: j.algorithm.clone(),
        dataset: j.dataset.clone(),
        state: j.state.clone(),
        attempts: j.attempts,
        max_attempts: j.max_attempts,
        error: j.error.clone(),
        policy: j.policy.clone(),
        progress_json: serde_json::to_string(&j.progress).unwrap_or_default(),
        result_json: serde_json::to_string(&j.result).unwrap_or_default(),
        config_json: j.config.to_string(),
        created,
        json: serde_json::to_string(j).unwrap_or_default(),
        job_state: job_state(&j.state).into(),
        progress: j.progress.as_ref().and_then(progress_pb),
        result: j.result.as_ref().and_then(json_struct),
        config: json_struct(&j.config),
        seed: j.seed,
        priority: j.priority,
        idempotency_key: j.idempotency_key.clone(),
        cancel_requested: j.cancel_requested,
        worker: j.worker.clone(),
        created_at: j.created_at.clone(),
        started_at: j.started_at.clone(),
        finished_at: j.finished_at.clone(),
    }
}

/// The enum of a stored state (`service::jobs::STATES`); unknown ones are unspecified.
pub(super) fn job_state(state: &str) -> pb::JobState {
    pb::JobState::from_str_name(&format!("JOB_STATE_{}", state.to_ascii_uppercase()))
        .unwrap_or(pb::JobState::Unspecified)
}

/// The state filter a `ListJobsRequest.job_state` asks for (None: any state).
pub(super) fn state_filter(code: i32) -> Option<&'static str> {
    let code = pb::JobState::try_from(code).ok()?;
    STATES.iter().copied().find(|s| job_state(s) == code)
}

/// The stored progress as a typed message; None when it does not have the report's shape.
fn progress_pb(v: &Value) -> Option<pb::JobProgress> {
    let p = ProgressReport::deserialize(v).ok()?;
    Some(pb::JobProgress {
        phase: p.phase,
        step: p.step,
        total: p.total,
        scalars: p.scalars.into_iter().map(|(k, v)| (k, v.unwrap_or(f64::NAN))).collect(),
        steps_per_sec: p.steps_per_sec,
        eta_secs: p.eta_secs,
    })
}

pub(super) fn branch_pb(branch: Option<Branch>) -> pb::Branch {
    match branch {
        None => pb::Branch::None,
        Some(Branch::Reward) => pb::Branch::Reward,
        Some(Branch::Tradeoff) => pb::Branch::Tradeoff,
        Some(Branch::Cost) => pb::Branch::Cost,
    }
}

/// A JSON object as a `Struct` (None for anything else).
pub(super) fn json_struct(v: &Value) -> Option<prost_types::Struct> {
    match json_value(v).kind {
        Some(prost_types::value::Kind::StructValue(s)) => Some(s),
        _ => None,
    }
}

/// Any JSON value as a `google.protobuf.Value` (numbers become doubles).
pub(super) fn json_value(v: &Value) -> prost_types::Value {
    use prost_types::value::Kind;
    let kind = match v {
        Value::Null => Kind::NullValue(prost_types::NullValue::NullValue.into()),
        Value::Bool(b) => Kind::BoolValue(*b),
        Value::Number(n) => Kind::NumberValue(n.as_f64().unwrap_or(f64::NAN)),
        Value::String(s) => Kind::StringValue(s.clone()),
        Value::Array(a) => Kind::ListValue(prost_types::ListValue {
            values: a.iter().map(json_value).collect(),
        }),
        Value::Object(o) => Kind::StructValue(prost_types::Struct {
            fields: o.iter().map(|(k, v)| (k.clone(), json_value(v))).collect(),
        }),
    };
    prost_types::Value { kind: Some(kind) }
}

#[cfg(test)]
mod tests {
    use super::*;
    use prost_types::value::Kind;
    use serde_json::json;

    #[test]
    fn json_objects_become_structs_with_every_kind() {
        let s = json_struct(&json!({"a": 1.5, "b": [true, null, "x"], "c": {"d": 2}})).unwrap();
        assert_eq!(s.fields["a"].kind, Some(Kind::NumberValue(1.5)));
        let Some(Kind::ListValue(l)) = &s.fields["b"].kind else {
            panic!("b is a list")
        };
        assert_eq!(l.values[0].kind, Some(Kind::BoolValue(true)));
        assert_eq!(l.values[1].kind, Some(Kind::NullValue(0)));
        assert_eq!(l.values[2].kind, Some(Kind::StringValue("x".into())));
        let Some(Kind::StructValue(c)) = &s.fields["c"].kind else {
            panic!("c is an object")
        };
        assert_eq!(c.fields["d"].kind, Some(Kind::NumberValue(2.0)));
        assert_eq!(json_struct(&json!([1])), None);
    }

    #[test]
    fn states_round_trip_and_unknown_ones_are_unspecified() {
        let expected = [
            ("queued", pb::JobState::Queued),
            ("running", pb::JobState::Running),
            ("succeeded", pb::JobState::Succeeded),
            ("failed", pb::JobState::Failed),
            ("cancelled", pb::JobState::Cancelled),
        ];
        assert_eq!(expected.map(|(s, _)| s), STATES);
        for (s, e) in expected {
            assert_eq!(job_state(s), e);
            assert_eq!(state_filter(e.into()), Some(s));
        }
        assert_eq!(job_state("paused"), pb::JobState::Unspecified);
        assert_eq!(state_filter(0), None);
        assert_eq!(state_filter(99), None);
    }

    #[test]
    fn progress_keeps_non_finite_scalars_as_nan() {
        let p = progress_pb(&json!({"phase": "critics", "step": 3, "total": 10,
            "scalars": {"loss": 0.5, "bad": null}, "steps_per_sec": 2.0, "eta_secs": null}))
        .unwrap();
        assert_eq!((p.phase.as_str(), p.step, p.total), ("critics", 3, 10));
        assert_eq!(p.scalars["loss"], 0.5);
        assert!(p.scalars["bad"].is_nan());
        assert_eq!(p.eta_secs, None);
        assert_eq!(progress_pb(&json!({"phase": 1})), None);
    }
}
