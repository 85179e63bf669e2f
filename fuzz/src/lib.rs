//! # hotgp-fuzz
//!
//! One entry point per payload decoder and request validator of hotgpd: raw bytes in, a
//! panic out when the server breaks its contract. The fuzz targets in `fuzz_targets/` call
//! these under libFuzzer (`make fuzz`, `make fuzz-smoke`); `tests/corpus.rs` feeds them
//! the committed seed corpus and every minimized crash in `regressions/`, so `cargo test`
//! re-checks each one without the fuzzer.
//!
//! The contract checked: every request gets a typed reply; no panic (the service turns a
//! handler panic into INTERNAL, which is checked for here; under libFuzzer the panic hook
//! aborts at the panic itself); a success is consistent with its request (shapes, counts)
//! and carries no NaN or infinity.
//!
//! The per-model operations run against one [`hotgpd::service::Service`] per process, over
//! a fresh data directory under `$TMPDIR` (removed at exit), with default limits and three
//! small models: `fz` (3 × 2, fitted: the rollout target), `fit` (a few transitions: the
//! fit target) and `del` (re-created before each delete).

use std::path::PathBuf;
use std::sync::{Arc, OnceLock};

use hotgp_model::model::Dims;
use hotgpd::array;
use hotgpd::config::Limits;
use hotgpd::modelconf::{needs_full_cov, ModelSettings};
use hotgpd::pb::{self, ErrorCode};
use hotgpd::raw;
use hotgpd::rules;
use hotgpd::service::Service;
use prost::Message;

/// A target: raw input bytes; panics on a broken contract.
pub type Target = fn(&[u8]);

/// Every target by name, for the corpus and regression tests.
pub const TARGETS: &[(&str, Target)] = &[
    ("array", array),
    ("rule", rule),
    ("model_config", model_config),
    ("create", create),
    ("transitions", transitions),
    ("fit", fit),
    ("rollout", rollout),
    ("status", status),
    ("delete", delete),
    ("list", list),
];

/// The config of the fixture models: small enough that a fit takes milliseconds.
pub const TINY_CONFIG: &str = r#"{"mlp": {"hidden": 8, "layers": 1, "max_epochs": 5, "batch_size": 16},
 "gp": {"num_inducing": 4, "max_epochs": 5, "min_epochs": 1, "batch_size": 16, "noise_rank": 1},
 "gp_subsample": 32, "max_transitions": 200}"#;

/// The fitted model's dims.
pub const DIMS: Dims = Dims { state: 3, action: 2 };

/// A reply error must be a typed, expected one: never INTERNAL (a caught panic or a bug)
/// nor unset.
fn check_error(e: &pb::Error, what: &str) {
    let code = ErrorCode::try_from(e.code);
    assert!(
        !matches!(code, Ok(ErrorCode::Internal | ErrorCode::Unspecified) | Err(_)),
        "{what}: error code {} ({:?}): {}",
        e.code,
        code,
        e.message
    );
}

fn finite(values: &[f64], what: &str) {
    assert!(
        values.iter().all(|v| v.is_finite()),
        "{what}: non-finite value in a success: {values:?}"
    );
}

/// `values` of a reply array with the expected shape.
fn reply_array(a: Option<&pb::Array>, shape: &[usize], what: &str) -> Vec<f64> {
    let a = a.unwrap_or_else(|| panic!("{what}: missing in a success"));
    let want: Vec<u64> = shape.iter().map(|&s| s as u64).collect();
    assert_eq!(a.shape, want, "{what}: shape");
    assert_eq!(a.dtype, pb::DType::Float64 as i32, "{what}: dtype");
    let values = array::le_bytes_to_f64s(&a.data);
    assert_eq!(values.len() * 8, a.data.len(), "{what}: byte length");
    assert_eq!(values.len(), shape.iter().product::<usize>(), "{what}: element count");
    finite(&values, what);
    values
}

// ---- pure decoders and validators ----------------------------------------------------------

/// The array decoder: a `pb::Array` through [`array::matrix`] and [`array::vector`] (dtype,
/// shape overflow, byte length, rank), then [`array::check_finite`]. A decoded array must
/// re-encode to the same bytes and shape.
pub fn array(data: &[u8]) {
    let Ok(a) = pb::Array::decode(data) else { return };
    if let Ok(m) = array::matrix(Some(&a), "x") {
        assert_eq!(m.data.len(), m.rows * m.cols * 8, "matrix byte length");
        let values = m.to_f64s();
        assert_eq!(values.len(), m.rows * m.cols);
        let _ = array::check_finite(&values, "x");
        let back = array::encode(&values, &[m.rows, m.cols]);
        assert_eq!((&back.data, &back.shape), (&a.data, &a.shape), "matrix round trip");
    }
    if let Ok(v) = array::vector(Some(&a), "r") {
        assert_eq!((v.cols, v.data.len()), (1, v.rows * 8), "vector byte length");
        assert_eq!(v.to_f64s().len(), v.rows);
    }
}

/// Rule parameter validation: a `pb::Rule` resolved against the default and mapped by
/// [`rules::to_model`], then its cost against the default limits.
pub fn rule(data: &[u8]) {
    let Ok(r) = pb::Rule::decode(data) else { return };
    let resolved = rules::resolve(Some(&r), &rules::default_rule());
    assert!(resolved.rule.is_some(), "resolve left no rule");
    if let Ok(model_rule) = rules::to_model(&resolved) {
        let _ = needs_full_cov(&model_rule);
        let _ = rules::needs_eta(&model_rule);
        if let hotgp_model::model::RolloutRule::HucrlSearch { num_samples, .. } = model_rule {
            let _ = Limits::default().check_rule_cost(num_samples);
        }
    }
}

/// Model config JSON validation: [`ModelSettings::parse`] (unknown keys at any depth), the
/// size checks of [`Limits::check_model`] and the model library's own validation. A parsed
/// config must survive its own resolved JSON unchanged.
pub fn model_config(data: &[u8]) {
    let Ok(json) = std::str::from_utf8(data) else { return };
    let Ok(settings) = ModelSettings::parse(json) else {
        return;
    };
    let resolved = settings.to_json();
    let again = ModelSettings::parse(&resolved)
        .unwrap_or_else(|e| panic!("the resolved config {resolved} does not parse: {}", e.message));
    assert_eq!(again, settings, "config round trip through {resolved}");
    if Limits::default().check_model(DIMS, &settings).is_ok() {
        let _ = settings.model.validate(DIMS);
    }
}

// ---- the service ---------------------------------------------------------------------------

struct Fixture {
    service: Arc<Service>,
}

static FIXTURE: OnceLock<Fixture> = OnceLock::new();
static DATA_DIR: OnceLock<PathBuf> = OnceLock::new();

extern "C" fn remove_data_dir() {
    if let Some(dir) = DATA_DIR.get() {
        let _ = std::fs::remove_dir_all(dir);
    }
}

/// `n` deterministic transitions of the fixture's dims (a fixed smooth map plus a little
/// hash noise), encoded as a request.
pub fn fixture_batch(n: usize, salt: u64) -> pb::TransitionsRequest {
    let (d, m) = (DIMS.state, DIMS.action);
    let mut h = salt.wrapping_mul(0x9e37_79b9_7f4a_7c15) | 1;
    let mut next = || {
        h ^= h << 13;
        h ^= h >> 7;
        h ^= h << 17;
        (h >> 11) as f64 / (1u64 << 53) as f64 * 2.0 - 1.0
    };
    let (mut s, mut a, mut s2, mut r) = (vec![], vec![], vec![], vec![]);
    for _ in 0..n {
        let si: Vec<f64> = (0..d).map(|_| next()).collect();
        let ai: Vec<f64> = (0..m).map(|_| next()).collect();
        for (j, x) in si.iter().enumerate() {
            s2.push(x + 0.1 * ai[j % m] + 0.01 * next());
        }
        r.push(si[0] - ai[0] * ai[0] + 0.01 * next());
        s.extend(si);
        a.extend(ai);
    }
    pb::TransitionsRequest {
        states: Some(array::encode(&s, &[n, d])),
        actions: Some(array::encode(&a, &[n, m])),
        next_states: Some(array::encode(&s2, &[n, d])),
        rewards: Some(array::encode(&r, &[n])),
    }
}

/// The create request of the fixture models.
pub fn fixture_create() -> pb::CreateRequest {
    pb::CreateRequest {
        state_dim: DIMS.state as u32,
        action_dim: DIMS.action as u32,
        config_json: TINY_CONFIG.into(),
        default_rule: None,
    }
}

fn push(service: &Service, name: &str, req: &pb::TransitionsRequest) {
    match raw::transitions(service, name, &req.encode_to_vec()).result {
        Some(pb::transitions_response::Result::Ok(_)) => {}
        other => panic!("fixture push to {name}: {other:?}"),
    }
}

fn fit_now(service: &Arc<Service>, name: &str, payload: &[u8]) -> pb::FitResponse {
    match raw::fit(service, name, payload) {
        Ok(rx) => rx.blocking_recv().expect("a fit answers every request"),
        Err(resp) => *resp,
    }
}

fn fixture() -> &'static Fixture {
    FIXTURE.get_or_init(|| {
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos());
        let dir = std::env::temp_dir().join(format!("hotgp-fuzz-{}-{nanos}", std::process::id()));
        std::fs::create_dir_all(&dir).expect("fuzz data dir");
        if DATA_DIR.set(dir.clone()).is_ok() {
            // SAFETY: registers a plain extern "C" fn with no arguments.
            unsafe { libc::atexit(remove_data_dir) };
        }
        let service = Arc::new(Service::open(&dir, Limits::default()).expect("open the fuzz service"));
        let create = fixture_create().encode_to_vec();
        for name in ["fz", "fit", "del"] {
            match raw::create(&service, name, &create).result {
                Some(pb::create_response::Result::Ok(_)) => {}
                other => panic!("fixture create {name}: {other:?}"),
            }
        }
        push(&service, "fz", &fixture_batch(64, 1));
        push(&service, "fit", &fixture_batch(24, 2));
        match fit_now(&service, "fz", &[]).result {
            Some(pb::fit_response::Result::Ok(_)) => {}
            other => panic!("fixture fit: {other:?}"),
        }
        Fixture { service }
    })
}

/// The create path: `CreateRequest` decoding, the model name, `state_dim`, the config JSON
/// ([`ModelSettings::parse`]), the default rule, the size limits, then the model's
/// construction. A created model is deleted again (so the fuzzer never fills
/// `--max-models`); a success must report the dims asked for.
pub fn create(data: &[u8]) {
    let service = &fixture().service;
    match raw::create(service, "c", data).result {
        Some(pb::create_response::Result::Ok(ok)) => {
            let req = pb::CreateRequest::decode(data).expect("a created model's request decodes");
            let status = ok.status.expect("a create reports the status");
            assert_eq!(
                (status.state_dim, status.action_dim),
                (req.state_dim, req.action_dim),
                "created dims"
            );
            delete_ok(service, "c");
        }
        Some(pb::create_response::Result::Error(e)) => check_error(&e, "create"),
        None => panic!("create: no result"),
    }
}

fn delete_ok(service: &Service, name: &str) {
    match raw::delete(service, name, &[]).result {
        Some(pb::delete_response::Result::Ok(_)) => {}
        other => panic!("delete {name}: {other:?}"),
    }
}

/// The transitions path: `TransitionsRequest` decoding and the batch validation (four
/// arrays, row counts, widths, the batch limit, finiteness), appended to `fz` (a full FIFO
/// of 200 rows: every accepted batch evicts) and pushed to an unknown name (creating a
/// model from its first batch, deleted again).
pub fn transitions(data: &[u8]) {
    let service = &fixture().service;
    match raw::transitions(service, "fz", data).result {
        Some(pb::transitions_response::Result::Ok(ok)) => {
            assert!(ok.accepted >= 1, "an accepted batch has rows");
            assert!(ok.num_transitions <= 200, "fz keeps at most its max_transitions");
            assert_eq!(ok.num_received, ok.num_transitions + ok.num_evicted, "counts");
        }
        Some(pb::transitions_response::Result::Error(e)) => check_error(&e, "transitions"),
        None => panic!("transitions: no result"),
    }
    match raw::transitions(service, "tnew", data).result {
        Some(pb::transitions_response::Result::Ok(ok)) => {
            assert_eq!(ok.num_transitions, ok.accepted, "a new model holds its first batch");
            delete_ok(service, "tnew");
        }
        Some(pb::transitions_response::Result::Error(e)) => check_error(&e, "transitions (new model)"),
        None => panic!("transitions (new model): no result"),
    }
}

/// The fit path: `FitRequest` decoding, the fit queue and a real (tiny) fit of `fit`.
pub fn fit(data: &[u8]) {
    let service = &fixture().service;
    match fit_now(service, "fit", data).result {
        Some(pb::fit_response::Result::Ok(report)) => {
            assert!(report.version >= 1, "a fit makes a version");
            finite(&report.mean_train_loss, "fit: mean_train_loss");
            finite(&report.noise_std, "fit: noise_std");
        }
        Some(pb::fit_response::Result::Error(e)) => check_error(&e, "fit"),
        None => panic!("fit: no result"),
    }
}

/// The rollout path: `RolloutRequest` decoding, states/actions/eta arrays against the
/// model's dims, the rule and its parameters, the row, memory and reply limits, then the
/// rollout itself on the fitted `fz`. A success must have the request's row count, only
/// finite values, and (with `return_prediction`) covariances with positive diagonals.
pub fn rollout(data: &[u8]) {
    let service = &fixture().service;
    let resp = raw::rollout(service, "fz", data);
    let ok = match resp.result {
        Some(pb::rollout_response::Result::Ok(ok)) => ok,
        Some(pb::rollout_response::Result::Error(e)) => return check_error(&e, "rollout"),
        None => panic!("rollout: no result"),
    };
    assert!(resp.version >= 1, "a rollout names the fitted version");
    let req = pb::RolloutRequest::decode(data).expect("a served rollout's request decodes");
    let n = req
        .states
        .as_ref()
        .and_then(|s| s.shape.first())
        .map_or(0, |&r| r as usize);
    let (d, t) = (DIMS.state, DIMS.output());
    reply_array(ok.next_states.as_ref(), &[n, d], "next_states");
    reply_array(ok.rewards.as_ref(), &[n], "rewards");
    assert_eq!(ok.mean.is_some(), req.return_prediction, "mean iff asked for");
    assert_eq!(ok.cov.is_some(), req.return_prediction, "cov iff asked for");
    if req.return_prediction {
        reply_array(ok.mean.as_ref(), &[n, t], "mean");
        let cov = reply_array(ok.cov.as_ref(), &[n, t, t], "cov");
        for (i, c) in cov.chunks_exact(t * t).enumerate() {
            for j in 0..t {
                assert!(c[j * t + j] > 0.0, "row {i}: variance {j} is {}", c[j * t + j]);
            }
        }
    }
}

/// The status path: `StatusRequest` decoding and the lookup (a served model and an
/// unknown one).
pub fn status(data: &[u8]) {
    let service = &fixture().service;
    let decodes = pb::StatusRequest::decode(data).is_ok();
    for (name, known) in [("fz", true), ("absent", false)] {
        match raw::status(service, name, data).result {
            Some(pb::status_response::Result::Ok(s)) => {
                assert!(known && decodes, "status of {name} served");
                assert_eq!((s.state_dim as usize, s.action_dim as usize), (DIMS.state, DIMS.action));
            }
            Some(pb::status_response::Result::Error(e)) => {
                check_error(&e, "status");
                assert!(!(known && decodes), "status of fz refused: {}", e.message);
            }
            None => panic!("status: no result"),
        }
    }
}

/// The delete path: `DeleteRequest` decoding and the delete of `del` (created again first
/// when an earlier input deleted it).
pub fn delete(data: &[u8]) {
    let service = &fixture().service;
    match raw::create(service, "del", &fixture_create().encode_to_vec()).result {
        Some(pb::create_response::Result::Ok(_)) => {}
        other => panic!("re-create del: {other:?}"),
    }
    match raw::delete(service, "del", data).result {
        Some(pb::delete_response::Result::Ok(_)) => {
            assert!(pb::DeleteRequest::decode(data).is_ok(), "delete served a bad request");
        }
        Some(pb::delete_response::Result::Error(e)) => check_error(&e, "delete"),
        None => panic!("delete: no result"),
    }
}

/// The list path: `ListRequest` decoding; a listing is sorted and holds the fixture.
pub fn list(data: &[u8]) {
    let service = &fixture().service;
    match raw::list(service, data).result {
        Some(pb::list_response::Result::Ok(l)) => {
            let names: Vec<&str> = l.models.iter().map(|m| m.model.as_str()).collect();
            assert!(names.windows(2).all(|w| w[0] < w[1]), "listing sorted: {names:?}");
            assert!(names.contains(&"fz"), "listing holds fz: {names:?}");
        }
        Some(pb::list_response::Result::Error(e)) => check_error(&e, "list"),
        None => panic!("list: no result"),
    }
    let encoded = service.handle_list(data, &|_| true).bytes;
    assert!(
        pb::ListResponse::decode(&encoded[..]).is_ok(),
        "the encoded listing decodes"
    );
}
