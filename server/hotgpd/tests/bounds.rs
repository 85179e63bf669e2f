//! Every bound of the service answers with its typed error and the next good request
//! succeeds; fits and rollouts past their slots and queues are BUSY; a create does not
//! hold the registry across its commit; the FIFO capacity, delete, listing and idle
//! unloading. Requests go through `Service` directly (no Zenoh). Writes are paused with
//! the store's test hook, so nothing here depends on timing.

mod common;
use common::raw;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::Arc;
use std::time::Duration;

use hotgpd::array::encode;
use hotgpd::config::Limits;
use hotgpd::pb::{self, rule::Rule as R, ErrorCode};
use hotgpd::service::Service;
use hotgpd::storage::HookPoint;
use hotgpd::wire::Op;
use prost::Message;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const D: usize = 3;
const M: usize = 2;
const SMALL: &str = r#"{"mlp": {"hidden": 16, "layers": 2, "max_epochs": 15},
    "gp": {"num_inducing": 16, "max_epochs": 20, "min_epochs": 2}, "gp_subsample": 100}"#;
/// Long enough for any liveness wait here; a healthy run never comes near it.
const WAIT: Duration = Duration::from_secs(60);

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
    let s2: Vec<f64> = (0..n * D).map(|i| s[i] + 0.1 * a[(i / D) * M + i % M]).collect();
    let r: Vec<f64> = (0..n).map(|i| -s[i * D] * s[i * D]).collect();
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

fn rollout_req(n: usize, rule: Option<R>, prediction: bool) -> pb::RolloutRequest {
    let d = data(n, 77);
    pb::RolloutRequest {
        states: Some(encode(&d.s, &[n, D])),
        actions: Some(encode(&d.a, &[n, M])),
        rule: rule.map(|r| pb::Rule { rule: Some(r) }),
        seed: 1,
        return_prediction: prediction,
        eta: None,
    }
}

fn open(dir: &std::path::Path, limits: Limits) -> Arc<Service> {
    Arc::new(Service::open(dir, limits).unwrap())
}

fn create_req(config: &str) -> pb::CreateRequest {
    pb::CreateRequest {
        state_dim: D as u32,
        action_dim: M as u32,
        config_json: config.into(),
        default_rule: None,
    }
}

fn create(svc: &Service, name: &str, config: &str) -> Result<pb::CreateResult, (ErrorCode, String)> {
    match raw::create(svc, name, &create_req(config).encode_to_vec()).result {
        Some(pb::create_response::Result::Ok(r)) => Ok(r),
        Some(pb::create_response::Result::Error(e)) => Err((ErrorCode::try_from(e.code).unwrap(), e.message)),
        None => panic!("no result"),
    }
}

fn push(svc: &Service, name: &str, d: &Data) -> Result<pb::TransitionsResult, ErrorCode> {
    match raw::transitions(svc, name, &push_req(d).encode_to_vec()).result {
        Some(pb::transitions_response::Result::Ok(r)) => Ok(r),
        Some(pb::transitions_response::Result::Error(e)) => Err(ErrorCode::try_from(e.code).unwrap()),
        None => panic!("no result"),
    }
}

fn rollout(svc: &Service, name: &str, req: &pb::RolloutRequest) -> Result<pb::RolloutResult, ErrorCode> {
    match raw::rollout(svc, name, &req.encode_to_vec()).result {
        Some(pb::rollout_response::Result::Ok(r)) => Ok(r),
        Some(pb::rollout_response::Result::Error(e)) => Err(ErrorCode::try_from(e.code).unwrap()),
        None => panic!("no result"),
    }
}

fn status(svc: &Service, name: &str) -> Result<pb::ModelStatus, ErrorCode> {
    match raw::status(svc, name, &[]).result {
        Some(pb::status_response::Result::Ok(s)) => Ok(s),
        Some(pb::status_response::Result::Error(e)) => Err(ErrorCode::try_from(e.code).unwrap()),
        None => panic!("no result"),
    }
}

fn fit_rx(svc: &Arc<Service>, name: &str) -> raw::PendingFit {
    let req = pb::FitRequest { from_scratch: false }.encode_to_vec();
    raw::fit(svc, name, &req).unwrap()
}

fn fit_code(resp: &pb::FitResponse) -> Option<ErrorCode> {
    match &resp.result {
        Some(pb::fit_response::Result::Error(e)) => Some(ErrorCode::try_from(e.code).unwrap()),
        _ => None,
    }
}

fn fit(svc: &Arc<Service>, name: &str) -> pb::FitResponse {
    fit_rx(svc, name).blocking_recv().unwrap()
}

fn list(svc: &Service) -> Vec<pb::ModelInfo> {
    match raw::list(svc, &[]).result {
        Some(pb::list_response::Result::Ok(l)) => l.models,
        other => panic!("{other:?}"),
    }
}

fn fitted(svc: &Arc<Service>, name: &str) {
    create(svc, name, SMALL).unwrap();
    push(svc, name, &data(120, 3)).unwrap();
    assert_eq!(fit_code(&fit(svc, name)), None);
}

/// A hook that pauses the first write at `at` until `release` is sent, after telling
/// `entered`.
fn pause_once(svc: &Service, at: fn(&HookPoint<'_>) -> bool) -> (mpsc::Receiver<()>, mpsc::SyncSender<()>) {
    let (entered_tx, entered_rx) = mpsc::sync_channel::<()>(1);
    let (release_tx, release_rx) = mpsc::sync_channel::<()>(1);
    let release_rx = std::sync::Mutex::new(release_rx);
    let done = AtomicBool::new(false);
    svc.store().set_test_hook(Some(Arc::new(move |p: HookPoint<'_>| {
        if at(&p) && !done.swap(true, Ordering::SeqCst) {
            let _ = entered_tx.send(());
            let _ = release_rx.lock().unwrap().recv_timeout(WAIT);
        }
    })));
    (entered_rx, release_tx)
}

#[test]
fn a_create_does_not_hold_the_registry_across_its_commit() {
    let dir = tempfile::tempdir().unwrap();
    let svc = open(dir.path(), Limits::default());
    fitted(&svc, "a");
    fitted(&svc, "idle");
    // A fit's worker thread lets go of its model just after the fit's reply.
    let deadline = std::time::Instant::now() + WAIT;
    let mut unloaded = 0;
    while unloaded < 2 && std::time::Instant::now() < deadline {
        unloaded += svc.unload_idle(0.0);
        std::thread::sleep(Duration::from_millis(1));
    }
    assert_eq!(unloaded, 2);
    let req = rollout_req(8, None, false);
    let (entered, release) = pause_once(&svc, |p| matches!(p, HookPoint::CreateModel("b")));
    let creator = {
        let svc = Arc::clone(&svc);
        std::thread::spawn(move || create(&svc, "b", SMALL))
    };
    entered.recv_timeout(WAIT).expect("the create of b reached its commit");
    // b's create is paused inside its SQLite transaction (holding the write
    // connection). Status, rollouts and loading other models, and the listing, are
    // answered meanwhile. (Writes to other models wait for the connection: SQLite has
    // one writer.)
    let (tx, rx) = mpsc::channel();
    let other = {
        let svc = Arc::clone(&svc);
        std::thread::spawn(move || {
            let st = status(&svc, "a");
            let rolled = rollout(&svc, "a", &req).map(|r| r.rewards.unwrap().shape);
            let loaded = status(&svc, "idle").map(|s| s.version);
            let names: Vec<String> = list(&svc).into_iter().map(|m| m.model).collect();
            let _ = tx.send((st, rolled, loaded, names));
        })
    };
    let answered = rx.recv_timeout(WAIT);
    let _ = release.send(());
    let (st, rolled, loaded, names) = answered.expect("requests for a were blocked by the create of b");
    assert_eq!(st.unwrap().num_transitions, 120);
    assert_eq!(rolled.unwrap(), vec![8]);
    assert_eq!(loaded.unwrap(), 1, "an unloaded model loads meanwhile");
    assert_eq!(
        names,
        vec!["a".to_string(), "idle".to_string()],
        "b is not listed before its commit"
    );
    other.join().unwrap();
    assert!(creator.join().unwrap().unwrap().created);
    assert_eq!(list(&svc).len(), 3);
    assert_eq!(status(&svc, "b").unwrap().num_transitions, 0);
}

#[test]
fn fits_past_the_slots_and_the_queue_are_busy() {
    let dir = tempfile::tempdir().unwrap();
    let limits = Limits {
        max_concurrent_fits: 1,
        max_queued_fits: 1,
        ..Limits::default()
    };
    let svc = open(dir.path(), limits);
    for name in ["a", "b", "c"] {
        create(&svc, name, SMALL).unwrap();
        push(&svc, name, &data(60, 4)).unwrap();
    }
    let (entered, release) = pause_once(&svc, |p| matches!(p, HookPoint::Snapshot("a")));
    let rx_a = fit_rx(&svc, "a");
    entered.recv_timeout(WAIT).expect("a's fit reached its snapshot");
    // a holds the only slot; b waits in the line of one; c finds no room.
    let rx_b = fit_rx(&svc, "b");
    assert_eq!(svc.fit_load(), (1, 1));
    let c = fit_rx(&svc, "c").blocking_recv().unwrap();
    assert_eq!(fit_code(&c), Some(ErrorCode::Busy));
    // Another request for a is coalesced with a's next fit: not BUSY.
    let rx_a2 = fit_rx(&svc, "a");
    assert!(status(&svc, "c").is_ok(), "the server keeps serving");
    release.send(()).unwrap();
    let a1 = rx_a.blocking_recv().unwrap();
    let a2 = rx_a2.blocking_recv().unwrap();
    let b = rx_b.blocking_recv().unwrap();
    assert_eq!((fit_code(&a1), fit_code(&a2), fit_code(&b)), (None, None, None));
    assert_eq!((a1.version, a2.version, b.version), (1, 2, 1));
    // With the slot free again, c fits.
    assert_eq!(fit(&svc, "c").version, 1);
}

#[test]
fn rollouts_past_the_slots_and_the_queue_are_busy() {
    let dir = tempfile::tempdir().unwrap();
    let limits = Limits {
        max_concurrent_rollouts: 1,
        max_queued_rollouts: 0,
        ..Limits::default()
    };
    let svc = open(dir.path(), limits);
    fitted(&svc, "m");
    let req = rollout_req(8, None, false);
    let held = svc.rollout_gate().enter().unwrap();
    assert_eq!(rollout(&svc, "m", &req).unwrap_err(), ErrorCode::Busy);
    drop(held);
    assert!(rollout(&svc, "m", &req).is_ok());
}

#[test]
fn every_size_bound_is_a_typed_error_and_the_next_request_succeeds() {
    let dir = tempfile::tempdir().unwrap();
    let limits = Limits {
        max_request_bytes: 25_000,
        max_reply_bytes: 18_000,
        max_models: 3,
        max_rollout_bytes: 250_000,
        ..Limits::default()
    };
    let svc = open(dir.path(), limits);
    fitted(&svc, "m");

    // Request bytes, on the raw payload: 400 rows are 28 800 bytes of arrays.
    assert_eq!(push(&svc, "m", &data(400, 5)).unwrap_err(), ErrorCode::RequestTooLarge);
    let garbage = vec![0xff; 25_001];
    for op in [Op::Create, Op::Transitions, Op::Rollout, Op::Status, Op::Delete] {
        let r = pb::StatusResponse::decode(&raw::handle_sync(&svc, op, "m", &garbage)[..]).unwrap();
        match r.result {
            Some(pb::status_response::Result::Error(e)) => {
                assert_eq!(e.code, ErrorCode::RequestTooLarge as i32, "{op:?}")
            }
            other => panic!("{op:?}: {other:?}"),
        }
    }
    assert_eq!(push(&svc, "m", &data(50, 5)).unwrap().num_transitions, 170);

    // Config sizes: refused at create, before anything is allocated.
    for (config, field) in [
        (r#"{"mlp": {"hidden": 1000000000}}"#, "mlp.hidden = 1000000000"),
        (r#"{"gp": {"num_inducing": 100000000}}"#, "gp.num_inducing = 100000000"),
        (r#"{"ensemble": {"members": 100000}}"#, "ensemble.members = 100000"),
        (r#"{"gp_subsample": 100000000}"#, "gp_subsample = 100000000"),
        (r#"{"mlp": {"max_epochs": 100000000}}"#, "mlp.max_epochs = 100000000"),
        (r#"{"max_transitions": 100000000}"#, "max_transitions = 100000000"),
    ] {
        let (code, message) = create(&svc, "big", config).unwrap_err();
        assert_eq!(code, ErrorCode::LimitExceeded, "{config}");
        assert!(message.starts_with(field) && message.contains("limit of"), "{message}");
    }
    let huge_dims = pb::CreateRequest {
        state_dim: 1_000_000,
        ..create_req("")
    };
    let resp = raw::create(&svc, "big", &huge_dims.encode_to_vec());
    assert!(matches!(resp.result, Some(pb::create_response::Result::Error(ref e))
        if e.code == ErrorCode::LimitExceeded as i32 && e.message.starts_with("state_dim")));
    assert!(status(&svc, "m").is_ok());

    // Rule parameters: hucrl_search's num_samples, in a rollout and as a default rule.
    let search = |num_samples| {
        Some(R::HucrlSearch(pb::HucrlSearchRule {
            beta: 0.1,
            num_samples,
            clip: f64::INFINITY,
        }))
    };
    assert_eq!(
        rollout(&svc, "m", &rollout_req(4, search(100_000), false)).unwrap_err(),
        ErrorCode::LimitExceeded
    );
    let with_rule = pb::CreateRequest {
        default_rule: search(100_000).map(|r| pb::Rule { rule: Some(r) }),
        ..create_req(SMALL)
    };
    let resp = raw::create(&svc, "r", &with_rule.encode_to_vec());
    assert!(matches!(resp.result, Some(pb::create_response::Result::Error(ref e))
        if e.code == ErrorCode::LimitExceeded as i32));
    // clip = inf is accepted: no clipping.
    assert!(rollout(&svc, "m", &rollout_req(4, search(5), false)).is_ok());

    // Reply bytes: 100 rows with the prediction (T = 4) are 19 200 bytes of arrays; 500
    // rows without it 16 000.
    let sample = Some(R::Sample(pb::SampleRule {}));
    assert_eq!(
        rollout(&svc, "m", &rollout_req(100, None, true)).unwrap_err(),
        ErrorCode::ReplyTooLarge
    );
    assert!(rollout(&svc, "m", &rollout_req(100, None, false)).is_ok());
    // The exact encoded size of any reply, checked before it is encoded: a status with
    // its fit report is over a 100-byte limit.
    // (Fitted under the default limits: its create's reply, with the config, is over 100.)
    let tiny_dir = tempfile::tempdir().unwrap();
    fitted(&open(tiny_dir.path(), Limits::default()), "t");
    let tiny = open(
        tiny_dir.path(),
        Limits {
            max_reply_bytes: 100,
            ..Limits::default()
        },
    );
    let r = pb::StatusResponse::decode(&raw::handle_sync(&tiny, Op::Status, "t", &[])[..]).unwrap();
    assert!(matches!(r.result, Some(pb::status_response::Result::Error(ref e))
        if e.code == ErrorCode::ReplyTooLarge as i32));

    // Rollout working memory: 500 rows under `sample` need the full 500 x 4 x 4
    // covariance (over the 250 000-byte limit); under `mean` they do not.
    assert_eq!(
        rollout(&svc, "m", &rollout_req(500, sample, false)).unwrap_err(),
        ErrorCode::BatchTooLarge
    );
    let r = rollout(&svc, "m", &rollout_req(500, Some(R::Mean(pb::MeanRule {})), false)).unwrap();
    assert_eq!(r.rewards.unwrap().shape, vec![500]);

    // Number of models: "m" plus two more, then TOO_MANY_MODELS, also for a first push.
    create(&svc, "x", SMALL).unwrap();
    push(&svc, "y", &data(10, 1)).unwrap();
    assert_eq!(create(&svc, "z", SMALL).unwrap_err().0, ErrorCode::TooManyModels);
    assert_eq!(push(&svc, "z", &data(10, 1)).unwrap_err(), ErrorCode::TooManyModels);
    assert_eq!(list(&svc).len(), 3);
    let gone = raw::delete(&svc, "x", &[]);
    assert!(matches!(gone.result, Some(pb::delete_response::Result::Ok(_))));
    assert!(create(&svc, "z", SMALL).unwrap().created);
}

#[test]
fn the_fifo_capacity_evicts_the_oldest_rows_durably_and_counts_them() {
    let dir = tempfile::tempdir().unwrap();
    let config = r#"{"max_transitions": 50, "mlp": {"hidden": 16, "layers": 2, "max_epochs": 5},
        "gp": {"num_inducing": 8, "max_epochs": 5, "min_epochs": 1}, "gp_subsample": 50}"#;
    let (first, second) = (data(30, 1), data(30, 2));
    {
        let svc = open(dir.path(), Limits::default());
        create(&svc, "m", config).unwrap();
        let r = push(&svc, "m", &first).unwrap();
        assert_eq!((r.num_transitions, r.num_evicted, r.num_received), (30, 0, 30));
        let r = push(&svc, "m", &second).unwrap();
        assert_eq!((r.num_transitions, r.num_evicted, r.num_received), (50, 10, 60));
        let st = status(&svc, "m").unwrap();
        assert_eq!((st.num_transitions, st.num_evicted, st.num_received), (50, 10, 60));
        assert!(st.config_json.contains("\"max_transitions\":50"));
        // A batch larger than the capacity keeps its newest rows.
        let r = push(&svc, "m", &data(70, 3)).unwrap();
        assert_eq!((r.num_transitions, r.num_evicted, r.num_received), (50, 80, 130));
        assert_eq!(fit(&svc, "m").version, 1);
        assert_eq!(status(&svc, "m").unwrap().last_fit.unwrap().num_transitions, 50);
    }
    // After a restart: the same counts and exactly the newest 50 rows.
    let svc = open(dir.path(), Limits::default());
    let st = status(&svc, "m").unwrap();
    assert_eq!((st.num_transitions, st.num_evicted, st.num_received), (50, 80, 130));
    let model = svc.model("m").unwrap();
    let third = data(70, 3);
    let (s, _) = model.sample_inputs(&[0, 49]);
    assert_eq!(&s[..D], &third.s[20 * D..21 * D]);
    assert_eq!(&s[D..], &third.s[69 * D..70 * D]);
}

#[test]
fn delete_is_durable_and_the_name_can_be_reused() {
    let dir = tempfile::tempdir().unwrap();
    {
        let svc = open(dir.path(), Limits::default());
        fitted(&svc, "m");
        fitted(&svc, "keep");
        let r = raw::delete(&svc, "m", &[]);
        match r.result {
            Some(pb::delete_response::Result::Ok(d)) => assert_eq!(d.num_transitions, 120),
            other => panic!("{other:?}"),
        }
        assert_eq!(status(&svc, "m").unwrap_err(), ErrorCode::UnknownModel);
        let again = raw::delete(&svc, "m", &[]);
        assert!(matches!(again.result, Some(pb::delete_response::Result::Error(ref e))
            if e.code == ErrorCode::UnknownModel as i32));
        let names: Vec<String> = list(&svc).into_iter().map(|m| m.model).collect();
        assert_eq!(names, vec!["keep".to_string()]);
    }
    let svc = open(dir.path(), Limits::default());
    assert_eq!(status(&svc, "m").unwrap_err(), ErrorCode::UnknownModel);
    assert_eq!(list(&svc).len(), 1);
    let conn = rusqlite::Connection::open(svc.store().path()).unwrap();
    let left: i64 = conn
        .query_row(
            "SELECT (SELECT COUNT(*) FROM batches WHERE model = 'm') + \
             (SELECT COUNT(*) FROM snapshots WHERE model = 'm') + (SELECT COUNT(*) FROM models WHERE name = 'm')",
            [],
            |r| r.get(0),
        )
        .unwrap();
    assert_eq!(left, 0, "rows and snapshot gone");
    // The name starts over: a new model.
    let r = push(&svc, "m", &data(10, 1)).unwrap();
    assert!(r.created);
    assert_eq!((r.num_transitions, status(&svc, "m").unwrap().version), (10, 0));
}

#[test]
fn a_delete_racing_a_fit_leaves_no_snapshot_behind() {
    let dir = tempfile::tempdir().unwrap();
    let svc = open(dir.path(), Limits::default());
    create(&svc, "m", SMALL).unwrap();
    push(&svc, "m", &data(60, 1)).unwrap();
    let (entered, release) = pause_once(&svc, |p| matches!(p, HookPoint::Snapshot("m")));
    let rx = fit_rx(&svc, "m");
    entered.recv_timeout(WAIT).unwrap();
    // The fit holds the store's connection inside its snapshot transaction; delete waits
    // for it on another thread.
    let deleter = {
        let svc = Arc::clone(&svc);
        std::thread::spawn(move || raw::delete(&svc, "m", &[]))
    };
    release.send(()).unwrap();
    assert!(matches!(
        deleter.join().unwrap().result,
        Some(pb::delete_response::Result::Ok(_))
    ));
    let _ = rx.blocking_recv().unwrap();
    // Recreated under the same name: nothing of the old model leaks into it.
    push(&svc, "m", &data(12, 2)).unwrap();
    let st = status(&svc, "m").unwrap();
    assert_eq!((st.version, st.num_transitions), (0, 12));
    drop(svc);
    let svc = open(dir.path(), Limits::default());
    assert_eq!(status(&svc, "m").unwrap().version, 0);
}

#[test]
fn models_load_on_first_use_and_unload_when_idle() {
    let dir = tempfile::tempdir().unwrap();
    let req = rollout_req(16, None, true);
    let before = {
        let svc = open(dir.path(), Limits::default());
        fitted(&svc, "m");
        fitted(&svc, "n");
        rollout(&svc, "m", &req).unwrap()
    };
    // Start reads the index only: both listed with their counts, neither loaded.
    let svc = open(dir.path(), Limits::default());
    let l = list(&svc);
    assert_eq!(l.len(), 2);
    for m in &l {
        assert_eq!((m.num_transitions, m.version, m.loaded), (120, 1, false), "{m:?}");
        assert!(m.bytes > 120 * 8 * (2 * D as u64 + M as u64 + 1), "{m:?}");
        assert!(m.last_used_unix >= m.created_unix);
    }
    // The first request loads it, transparently.
    assert_eq!(rollout(&svc, "m", &req).unwrap(), before);
    let loaded: Vec<bool> = list(&svc).iter().map(|m| m.loaded).collect();
    assert_eq!(loaded, vec![true, false]);
    // Idle long enough (0 s here): unloaded; a model in use is not.
    let model = svc.model("n").unwrap();
    assert_eq!(svc.unload_idle(0.0), 1, "m unloads, n is held");
    drop(model);
    assert_eq!(svc.unload_idle(3600.0), 0, "not idle for an hour");
    assert_eq!(svc.unload_idle(0.0), 1);
    assert!(list(&svc).iter().all(|m| !m.loaded));
    // And loads back bit-identical.
    assert_eq!(rollout(&svc, "m", &req).unwrap(), before);
    assert_eq!(status(&svc, "m").unwrap().num_transitions, 120);
}
