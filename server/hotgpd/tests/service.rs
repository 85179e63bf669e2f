//! The handlers end to end without Zenoh: every error class, create/push/fit/rollout for
//! every rule, fit coalescing, and restart (clean and crash-like) from the data dir.

mod common;
use common::raw;
use std::sync::Arc;

use hotgpd::array::{encode, f64s_to_le_bytes};
use hotgpd::config::Limits;
use hotgpd::pb::{self, rule::Rule as R, DType, ErrorCode};
use hotgpd::service::Service;
use hotgpd::wire::{parse_key, Op};
use prost::Message;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const D: usize = 3;
const M: usize = 2;
/// Small enough that a fit takes well under a second in release.
const SMALL: &str = r#"{"mlp": {"hidden": 16, "layers": 2, "max_epochs": 15},
    "gp": {"num_inducing": 16, "max_epochs": 20, "min_epochs": 2}, "gp_subsample": 100}"#;

struct Data {
    s: Vec<f64>,
    a: Vec<f64>,
    s2: Vec<f64>,
    r: Vec<f64>,
}

fn data(n: usize, seed: u64) -> Data {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let s: Vec<f64> = (0..n * D).map(|_| rng.random_range(-1.0..1.0)).collect();
    let a: Vec<f64> = (0..n * M).map(|_| rng.random_range(-1.0..1.0)).collect();
    let mut s2 = vec![0.0; n * D];
    let mut r = vec![0.0; n];
    for i in 0..n {
        for j in 0..D {
            s2[i * D + j] = s[i * D + j] + 0.1 * a[i * M + j % M] + 0.01 * rng.random_range(-1.0..1.0);
        }
        r[i] = -s[i * D..(i + 1) * D].iter().map(|x| x * x).sum::<f64>() + 0.01 * rng.random_range(-1.0..1.0);
    }
    Data { s, a, s2, r }
}

fn push_req(d: &Data) -> pb::TransitionsRequest {
    let n = d.r.len();
    pb::TransitionsRequest {
        states: Some(encode(&d.s, &[n, D])),
        actions: Some(encode(&d.a, &[n, M])),
        next_states: Some(encode(&d.s2, &[n, D])),
        rewards: Some(encode(&d.r, &[n])),
    }
}

fn rollout_req(d: &Data, rule: Option<R>, seed: u64) -> pb::RolloutRequest {
    let n = d.r.len();
    pb::RolloutRequest {
        states: Some(encode(&d.s, &[n, D])),
        actions: Some(encode(&d.a, &[n, M])),
        rule: rule.map(|r| pb::Rule { rule: Some(r) }),
        seed,
        return_prediction: false,
        eta: None,
    }
}

fn open(dir: &std::path::Path, max_batch: usize) -> Arc<Service> {
    open_with(
        dir,
        Limits {
            max_batch,
            ..Limits::default()
        },
    )
}

fn open_with(dir: &std::path::Path, limits: Limits) -> Arc<Service> {
    Arc::new(Service::open(dir, limits).unwrap())
}

fn create(svc: &Service, name: &str) -> pb::CreateResponse {
    let req = pb::CreateRequest {
        state_dim: D as u32,
        action_dim: M as u32,
        config_json: SMALL.into(),
        default_rule: None,
    };
    raw::create(svc, name, &req.encode_to_vec())
}

fn push_err(svc: &Service, name: &str, req: &pb::TransitionsRequest) -> Option<ErrorCode> {
    match raw::transitions(svc, name, &req.encode_to_vec()).result {
        Some(pb::transitions_response::Result::Error(e)) => Some(ErrorCode::try_from(e.code).unwrap()),
        Some(pb::transitions_response::Result::Ok(_)) => None,
        None => panic!("no result"),
    }
}

fn push_ok(svc: &Service, name: &str, req: &pb::TransitionsRequest) -> pb::TransitionsResult {
    match raw::transitions(svc, name, &req.encode_to_vec()).result {
        Some(pb::transitions_response::Result::Ok(r)) => r,
        other => panic!("push failed: {other:?}"),
    }
}

fn rollout(svc: &Service, name: &str, req: &pb::RolloutRequest) -> (u64, Result<pb::RolloutResult, ErrorCode>) {
    let resp = raw::rollout(svc, name, &req.encode_to_vec());
    let r = match resp.result {
        Some(pb::rollout_response::Result::Ok(r)) => Ok(r),
        Some(pb::rollout_response::Result::Error(e)) => Err(ErrorCode::try_from(e.code).unwrap()),
        None => panic!("no result"),
    };
    (resp.version, r)
}

fn fit(svc: &Arc<Service>, name: &str, from_scratch: bool) -> pb::FitResponse {
    let req = pb::FitRequest { from_scratch }.encode_to_vec();
    match raw::fit(svc, name, &req) {
        Ok(rx) => rx.blocking_recv().unwrap(),
        Err(resp) => *resp,
    }
}

fn fit_err(resp: &pb::FitResponse) -> Option<ErrorCode> {
    match &resp.result {
        Some(pb::fit_response::Result::Error(e)) => Some(ErrorCode::try_from(e.code).unwrap()),
        _ => None,
    }
}

fn status(svc: &Service, name: &str) -> Result<pb::ModelStatus, ErrorCode> {
    match raw::status(svc, name, &[]).result {
        Some(pb::status_response::Result::Ok(s)) => Ok(s),
        Some(pb::status_response::Result::Error(e)) => Err(ErrorCode::try_from(e.code).unwrap()),
        None => panic!("no result"),
    }
}

fn bits(a: &pb::Array) -> &[u8] {
    &a.data
}

#[test]
fn keys_are_parsed_strictly() {
    assert_eq!(
        parse_key("hotgp", "hotgp/m-1.x_y/rollout").unwrap(),
        ("m-1.x_y", Op::Rollout)
    );
    assert_eq!(parse_key("a/b", "a/b/m/status").unwrap(), ("m", Op::Status));
    for bad in [
        "hotgp/m/nope",
        "hotgp/m",
        "hotgp//fit",
        "other/m/fit",
        "hotgp/*/fit",
        "hotgp/a b/fit",
        "hotgp/m/x/fit",
        "hotgpx/m/fit",
    ] {
        assert_eq!(parse_key("hotgp", bad).unwrap_err().code, ErrorCode::BadKey, "{bad}");
    }
    let long = format!("hotgp/{}/fit", "a".repeat(65));
    assert_eq!(parse_key("hotgp", &long).unwrap_err().code, ErrorCode::BadKey);
}

#[test]
fn every_bad_input_gets_its_code_and_the_next_good_one_succeeds() {
    let dir = tempfile::tempdir().unwrap();
    let svc = open(dir.path(), 50);
    let good = push_req(&data(20, 1));

    // DECODE: garbage bytes, for every operation.
    let garbage = [0xff, 0xff, 0xff, 0xff, 0x0f];
    let code_of = |bytes: Vec<u8>| {
        let r = pb::StatusResponse::decode(&bytes[..]).unwrap();
        match r.result {
            Some(pb::status_response::Result::Error(e)) => ErrorCode::try_from(e.code).unwrap(),
            _ => panic!("expected an error"),
        }
    };
    for op in [Op::Create, Op::Transitions, Op::Rollout, Op::Status] {
        assert_eq!(
            code_of(raw::handle_sync(&svc, op, "m", &garbage)),
            ErrorCode::Decode,
            "{op:?}"
        );
    }
    assert_eq!(fit_err(&fit_raw(&svc, "m", &garbage)), Some(ErrorCode::Decode));
    // DECODE: an unknown enum number.
    let mut unknown_dtype = good.clone();
    unknown_dtype.states.as_mut().unwrap().dtype = 99;
    assert_eq!(push_err(&svc, "m", &unknown_dtype), Some(ErrorCode::Decode));

    // DIMENSION: dtype, byte length, rank, missing array, row disagreement.
    let mut f32s = good.clone();
    f32s.actions.as_mut().unwrap().dtype = DType::Float32 as i32;
    assert_eq!(push_err(&svc, "m", &f32s), Some(ErrorCode::Dimension));
    let mut short = good.clone();
    short.next_states.as_mut().unwrap().data.truncate(8);
    assert_eq!(push_err(&svc, "m", &short), Some(ErrorCode::Dimension));
    let mut rank = good.clone();
    rank.states.as_mut().unwrap().shape = vec![20 * D as u64];
    assert_eq!(push_err(&svc, "m", &rank), Some(ErrorCode::Dimension));
    let mut missing = good.clone();
    missing.rewards = None;
    assert_eq!(push_err(&svc, "m", &missing), Some(ErrorCode::Dimension));
    let mut rows = good.clone();
    rows.rewards = Some(encode(&[0.0; 19], &[19]));
    assert_eq!(push_err(&svc, "m", &rows), Some(ErrorCode::Dimension));

    // NON_FINITE, EMPTY_BATCH, BATCH_TOO_LARGE.
    for bad in [f64::NAN, f64::INFINITY] {
        let mut d = data(20, 1);
        d.s2[7] = bad;
        assert_eq!(push_err(&svc, "m", &push_req(&d)), Some(ErrorCode::NonFinite));
    }
    assert_eq!(push_err(&svc, "m", &push_req(&data(0, 1))), Some(ErrorCode::EmptyBatch));
    assert_eq!(
        push_err(&svc, "m", &push_req(&data(51, 1))),
        Some(ErrorCode::BatchTooLarge)
    );
    // None of those created the model.
    assert_eq!(status(&svc, "m").unwrap_err(), ErrorCode::UnknownModel);

    // UNKNOWN_MODEL for fit, rollout, status.
    assert_eq!(fit_err(&fit(&svc, "m", false)), Some(ErrorCode::UnknownModel));
    assert_eq!(
        rollout(&svc, "m", &rollout_req(&data(5, 2), None, 0)).1.unwrap_err(),
        ErrorCode::UnknownModel
    );

    // The first good batch creates the model with defaults and dims from the shapes.
    let r = push_ok(&svc, "m", &good);
    assert!(r.created);
    assert_eq!((r.accepted, r.num_transitions), (20, 20));
    let st = status(&svc, "m").unwrap();
    assert_eq!(
        (st.state_dim, st.action_dim, st.version, st.num_transitions),
        (3, 2, 0, 20)
    );

    // DIMENSION: the batch disagrees with the model's dims.
    let other = pb::TransitionsRequest {
        states: Some(encode(&[0.0; 8], &[2, 4])),
        actions: Some(encode(&[0.0; 4], &[2, 2])),
        next_states: Some(encode(&[0.0; 8], &[2, 4])),
        rewards: Some(encode(&[0.0; 2], &[2, 1])),
    };
    assert_eq!(push_err(&svc, "m", &other), Some(ErrorCode::Dimension));

    // NOT_FITTED before the first fit; DIMENSION for rollout inputs of the wrong width.
    assert_eq!(
        rollout(&svc, "m", &rollout_req(&data(5, 2), None, 0)).1.unwrap_err(),
        ErrorCode::NotFitted
    );
    let mut wide = rollout_req(&data(5, 2), None, 0);
    wide.actions = Some(encode(&[0.0; 15], &[5, 3]));
    assert_eq!(rollout(&svc, "m", &wide).1.unwrap_err(), ErrorCode::Dimension);

    // NOT_ENOUGH_DATA: a fresh model with fewer than 10 transitions.
    push_ok(&svc, "few", &push_req(&data(3, 3)));
    assert_eq!(fit_err(&fit(&svc, "few", false)), Some(ErrorCode::NotEnoughData));

    // INVALID_ARGUMENT: unknown config key, bad default rule, state_dim 0.
    let bad_config = pb::CreateRequest {
        state_dim: 3,
        action_dim: 2,
        config_json: r#"{"mlp": {"hiden": 3}}"#.into(),
        default_rule: None,
    };
    assert_eq!(create_err(&svc, "c", &bad_config), Some(ErrorCode::InvalidArgument));
    for bad in [r#"{"epochs": 3}"#, r#"{"gp": {"num_inducin": 3}}"#, "not json", "[1]"] {
        let req = pb::CreateRequest {
            config_json: bad.into(),
            ..bad_config.clone()
        };
        assert_eq!(create_err(&svc, "c", &req), Some(ErrorCode::InvalidArgument), "{bad}");
    }
    let bad_rule = pb::CreateRequest {
        state_dim: 3,
        action_dim: 2,
        config_json: String::new(),
        default_rule: Some(pb::Rule {
            rule: Some(R::HotGp(pb::HotGpRule {
                q_lo: 0.9,
                q_hi: 0.1,
                sample_state: false,
                reward_scale: 0,
            })),
        }),
    };
    assert_eq!(create_err(&svc, "c", &bad_rule), Some(ErrorCode::InvalidArgument));
    let zero = pb::CreateRequest {
        state_dim: 0,
        ..bad_config.clone()
    };
    assert_eq!(create_err(&svc, "c", &zero), Some(ErrorCode::InvalidArgument));
    // DECODE: an unknown reward_scale number in a rule.
    let unknown_scale = pb::CreateRequest {
        default_rule: Some(pb::Rule {
            rule: Some(R::OptimisticIndependent(pb::OptimisticIndependentRule {
                q_lo: 0.5,
                q_hi: 1.0,
                reward_scale: 5,
            })),
        }),
        ..bad_rule.clone()
    };
    assert_eq!(create_err(&svc, "c", &unknown_scale), Some(ErrorCode::Decode));

    // ALREADY_EXISTS: "m" has the default config; a create with another config differs.
    assert_eq!(
        create_err(&svc, "m", &create_req_small()),
        Some(ErrorCode::AlreadyExists)
    );
    // ...while a create matching it is idempotent.
    let same = pb::CreateRequest {
        state_dim: 3,
        action_dim: 2,
        config_json: String::new(),
        default_rule: None,
    };
    match raw::create(&svc, "m", &same.encode_to_vec()).result {
        Some(pb::create_response::Result::Ok(r)) => assert!(!r.created),
        other => panic!("{other:?}"),
    }

    // BAD_KEY reaches the service too.
    assert_eq!(push_err(&svc, "bad name", &good), Some(ErrorCode::BadKey));

    // And after all that, a good query succeeds.
    let r = push_ok(&svc, "m", &good);
    assert_eq!(r.num_transitions, 40);
}

fn fit_raw(svc: &Arc<Service>, name: &str, payload: &[u8]) -> pb::FitResponse {
    match raw::fit(svc, name, payload) {
        Ok(rx) => rx.blocking_recv().unwrap(),
        Err(resp) => *resp,
    }
}

fn create_req_small() -> pb::CreateRequest {
    pb::CreateRequest {
        state_dim: D as u32,
        action_dim: M as u32,
        config_json: SMALL.into(),
        default_rule: None,
    }
}

fn create_err(svc: &Service, name: &str, req: &pb::CreateRequest) -> Option<ErrorCode> {
    match raw::create(svc, name, &req.encode_to_vec()).result {
        Some(pb::create_response::Result::Error(e)) => Some(ErrorCode::try_from(e.code).unwrap()),
        _ => None,
    }
}

#[test]
fn storage_failure_acks_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let svc = open(dir.path(), 1000);
    assert!(matches!(
        create(&svc, "m").result,
        Some(pb::create_response::Result::Ok(_))
    ));
    // Drop the batches table behind the server's back: the insert fails.
    let conn = rusqlite::Connection::open(svc.store().path()).unwrap();
    conn.execute("DROP TABLE batches", []).unwrap();
    assert_eq!(push_err(&svc, "m", &push_req(&data(20, 1))), Some(ErrorCode::Storage));
    assert_eq!(status(&svc, "m").unwrap().num_transitions, 0);
}

#[test]
fn push_fit_rollout_every_rule_and_restart_bit_identical() {
    let dir = tempfile::tempdir().unwrap();
    let train = data(300, 7);
    let probe = data(16, 8);
    let n = probe.r.len();
    let rules: Vec<R> = vec![
        R::Mean(pb::MeanRule {}),
        R::Sample(pb::SampleRule {}),
        R::HotGp(pb::HotGpRule {
            q_lo: 0.5,
            q_hi: 1.0,
            sample_state: true,
            reward_scale: 0,
        }),
        R::OptimisticIndependent(pb::OptimisticIndependentRule {
            q_lo: 0.2,
            q_hi: 0.9,
            reward_scale: 1,
        }),
        R::Hucrl(pb::HucrlRule { beta: 1.0 }),
        R::HucrlSearch(pb::HucrlSearchRule {
            beta: 0.01,
            num_samples: 4,
            clip: 0.05,
        }),
    ];
    let eta: Vec<f64> = (0..n * D)
        .map(|i| ((i % 7) as f64 / 3.0 - 1.0).clamp(-1.0, 1.0))
        .collect();
    let request = |rule: Option<R>| {
        let mut req = rollout_req(&probe, rule, 42);
        req.return_prediction = true;
        req.eta = Some(encode(&eta, &[n, D]));
        req
    };
    let before: Vec<pb::RolloutResult>;
    {
        let svc = open(dir.path(), 1000);
        let c = create(&svc, "m");
        assert!(matches!(c.result, Some(pb::create_response::Result::Ok(ref r)) if r.created));
        // Idempotent create.
        assert!(matches!(create(&svc, "m").result, Some(pb::create_response::Result::Ok(ref r)) if !r.created));
        for chunk in 0..3 {
            let part = Data {
                s: train.s[chunk * 100 * D..(chunk + 1) * 100 * D].to_vec(),
                a: train.a[chunk * 100 * M..(chunk + 1) * 100 * M].to_vec(),
                s2: train.s2[chunk * 100 * D..(chunk + 1) * 100 * D].to_vec(),
                r: train.r[chunk * 100..(chunk + 1) * 100].to_vec(),
            };
            push_ok(&svc, "m", &push_req(&part));
        }
        let f = fit(&svc, "m", false);
        let rep = match f.result {
            Some(pb::fit_response::Result::Ok(r)) => r,
            other => panic!("fit failed: {other:?}"),
        };
        assert_eq!((f.version, rep.version, rep.num_transitions), (1, 1, 300));
        assert_eq!(rep.noise_std.len(), D + 1);
        assert!(!rep.mean_train_loss.is_empty() && !rep.gp_elbo.is_empty());
        assert!(rep.report_json.contains("\"version\":1"));

        // Hucrl without eta is INVALID_ARGUMENT-free only with eta: without it, DIMENSION.
        let mut no_eta = request(Some(R::Hucrl(pb::HucrlRule { beta: 1.0 })));
        no_eta.eta = None;
        assert_eq!(rollout(&svc, "m", &no_eta).1.unwrap_err(), ErrorCode::Dimension);
        let mut out_of_range = request(Some(R::Hucrl(pb::HucrlRule { beta: 1.0 })));
        out_of_range.eta = Some(encode(&vec![2.0; n * D], &[n, D]));
        assert_eq!(
            rollout(&svc, "m", &out_of_range).1.unwrap_err(),
            ErrorCode::InvalidArgument
        );
        let bad_rule = request(Some(R::HotGp(pb::HotGpRule {
            q_lo: 1.0,
            q_hi: 1.0,
            sample_state: false,
            reward_scale: 0,
        })));
        assert_eq!(rollout(&svc, "m", &bad_rule).1.unwrap_err(), ErrorCode::InvalidArgument);
        let mut nan_state = request(None);
        let mut s = probe.s.clone();
        s[3] = f64::NAN;
        nan_state.states = Some(encode(&s, &[n, D]));
        assert_eq!(rollout(&svc, "m", &nan_state).1.unwrap_err(), ErrorCode::NonFinite);
        let mut nan_eta = request(Some(R::Hucrl(pb::HucrlRule { beta: 1.0 })));
        nan_eta.eta = Some(encode(&vec![f64::INFINITY; n * D], &[n, D]));
        assert_eq!(rollout(&svc, "m", &nan_eta).1.unwrap_err(), ErrorCode::NonFinite);
        assert_eq!(
            rollout(&svc, "m", &rollout_req(&data(0, 1), None, 0)).1.unwrap_err(),
            ErrorCode::EmptyBatch
        );
        assert_eq!(
            rollout(&svc, "m", &rollout_req(&data(1001, 1), None, 0)).1.unwrap_err(),
            ErrorCode::BatchTooLarge
        );

        let mut outs = Vec::new();
        for rule in rules.iter().cloned().map(Some).chain([None]) {
            let (version, r) = rollout(&svc, "m", &request(rule));
            let r = r.unwrap_or_else(|e| panic!("{rule:?}: {e:?}"));
            assert_eq!(version, 1);
            assert_eq!(r.next_states.as_ref().unwrap().shape, vec![n as u64, D as u64]);
            assert_eq!(r.rewards.as_ref().unwrap().shape, vec![n as u64]);
            assert_eq!(r.mean.as_ref().unwrap().shape, vec![n as u64, D as u64 + 1]);
            assert_eq!(
                r.cov.as_ref().unwrap().shape,
                vec![n as u64, D as u64 + 1, D as u64 + 1]
            );
            // Same seed, same version: same bytes.
            let (_, again) = rollout(&svc, "m", &request(rule));
            assert_eq!(again.unwrap(), r);
            outs.push(r);
        }
        // No explicit rule = the default HOT-GP rule (q 0.5..1, conditional mean).
        let default_explicit = request(Some(R::HotGp(pb::HotGpRule {
            q_lo: 0.5,
            q_hi: 1.0,
            sample_state: false,
            reward_scale: 0,
        })));
        assert_eq!(rollout(&svc, "m", &default_explicit).1.unwrap(), outs[rules.len()]);
        let st = status(&svc, "m").unwrap();
        assert_eq!((st.version, st.num_transitions, st.fitting), (1, 300, false));
        assert_eq!(st.last_fit.as_ref().unwrap().version, 1);
        assert!(st.config_json.contains("\"hidden\":16"));
        before = outs;
    }
    // Restart on the same data dir: same data, same version, bit-identical rollouts.
    let svc = open(dir.path(), 1000);
    let st = status(&svc, "m").unwrap();
    assert_eq!((st.version, st.num_transitions), (1, 300));
    for (rule, old) in rules.iter().cloned().map(Some).chain([None]).zip(&before) {
        let (version, r) = rollout(&svc, "m", &request(rule));
        let r = r.unwrap();
        assert_eq!(version, 1);
        assert_eq!(
            bits(r.next_states.as_ref().unwrap()),
            bits(old.next_states.as_ref().unwrap())
        );
        assert_eq!(&r, old);
    }
    // A refit after restart warm-starts and bumps the version; from scratch keeps counting.
    assert_eq!(fit(&svc, "m", false).version, 2);
    assert_eq!(fit(&svc, "m", true).version, 3);
}

#[test]
fn crash_without_close_keeps_acked_batches_and_snapshot() {
    let dir = tempfile::tempdir().unwrap();
    let probe = rollout_req(&data(8, 5), None, 3);
    let expected;
    {
        let svc = open(dir.path(), 1000);
        create(&svc, "m");
        push_ok(&svc, "m", &push_req(&data(120, 4)));
        assert_eq!(fit(&svc, "m", false).version, 1);
        push_ok(&svc, "m", &push_req(&data(30, 6)));
        expected = rollout(&svc, "m", &probe).1.unwrap();
        // No destructor runs: the connection is never closed, as after kill -9.
        std::mem::forget(svc);
    }
    let svc = open(dir.path(), 1000);
    let st = status(&svc, "m").unwrap();
    assert_eq!((st.version, st.num_transitions), (1, 150));
    assert_eq!(rollout(&svc, "m", &probe).1.unwrap(), expected);
}

#[test]
fn waiting_fit_requests_are_coalesced() {
    let dir = tempfile::tempdir().unwrap();
    let svc = open(dir.path(), 100_000);
    create(&svc, "m");
    push_ok(&svc, "m", &push_req(&data(400, 9)));
    let req = pb::FitRequest { from_scratch: false }.encode_to_vec();
    // Four requests at once: the first starts a fit, the others wait for the next one.
    let rxs: Vec<_> = (0..4).map(|_| raw::fit(&svc, "m", &req).unwrap()).collect();
    assert!(status(&svc, "m").unwrap().fitting);
    let versions: Vec<u64> = rxs.into_iter().map(|rx| rx.blocking_recv().unwrap().version).collect();
    assert!(versions.windows(2).all(|w| w[0] <= w[1]), "{versions:?}");
    assert!(versions.iter().all(|&v| v == 1 || v == 2), "{versions:?}");
    assert!(
        status(&svc, "m").unwrap().version <= 2,
        "four requests, at most two fits"
    );
    assert!(!status(&svc, "m").unwrap().fitting);
    // Right after a fit's reply, status no longer says fitting (no race with the worker).
    for _ in 0..5 {
        fit(&svc, "m", false);
        assert!(!status(&svc, "m").unwrap().fitting);
    }
    // A rollout while a fit runs is served at once by a complete version.
    let prev = status(&svc, "m").unwrap().version;
    let rx = raw::fit(&svc, "m", &req).unwrap();
    let (v, r) = rollout(&svc, "m", &rollout_req(&data(4, 1), None, 0));
    assert!(r.is_ok());
    assert!(v == prev || v == prev + 1, "{v} vs {prev}");
    assert_eq!(rx.blocking_recv().unwrap().version, prev + 1);
}

#[test]
fn le_bytes_helper_matches_numpy_layout() {
    // '<f8' of [1.0, -2.0]
    assert_eq!(
        f64s_to_le_bytes(&[1.0, -2.0]),
        vec![0, 0, 0, 0, 0, 0, 0xf0, 0x3f, 0, 0, 0, 0, 0, 0, 0, 0xc0]
    );
}

#[test]
fn parallel_clients_each_get_their_own_answers() {
    let dir = tempfile::tempdir().unwrap();
    let svc = open(dir.path(), 100_000);
    let threads: Vec<_> = (0..8)
        .map(|i| {
            let svc = Arc::clone(&svc);
            std::thread::spawn(move || {
                let name = format!("w{i}");
                let rows = 20 + i;
                for b in 0..3 {
                    let r = push_ok(&svc, &name, &push_req(&data(rows, (i * 10 + b) as u64)));
                    assert_eq!(r.num_transitions, ((b + 1) * rows) as u64);
                }
                assert_eq!(fit(&svc, &name, false).version, 1);
                let probe = data(i + 1, 99);
                for seed in 0..5 {
                    let (v, r) = rollout(&svc, &name, &rollout_req(&probe, None, seed));
                    assert_eq!(v, 1);
                    assert_eq!(r.unwrap().rewards.unwrap().shape, vec![(i + 1) as u64]);
                }
                assert_eq!(status(&svc, &name).unwrap().num_transitions, (3 * rows) as u64);
            })
        })
        .collect();
    for t in threads {
        t.join().unwrap();
    }
    // And the same after a restart.
    drop(svc);
    let svc = open(dir.path(), 100_000);
    for i in 0..8 {
        let st = status(&svc, &format!("w{i}")).unwrap();
        assert_eq!((st.num_transitions, st.version), ((3 * (20 + i)) as u64, 1));
    }
}
