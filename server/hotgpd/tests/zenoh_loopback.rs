//! `server::run` over a real Zenoh loopback link: a peer server on a free 127.0.0.1 port, a
//! client peer connecting to it (multicast off), exactly one reply per query, and a clean
//! shutdown through the oneshot.

use std::sync::Arc;
use std::time::Duration;

use hotgpd::array::encode;
use hotgpd::config::{Limits, Settings};
use hotgpd::pb::{self, ErrorCode};
use hotgpd::service::Service;
use prost::Message;

const TIMEOUT: Duration = Duration::from_secs(20);

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

fn client_config(port: u16) -> zenoh::Config {
    let mut c = zenoh::Config::default();
    for (k, v) in [
        ("mode", "\"peer\"".to_string()),
        ("connect/endpoints", format!("[\"tcp/127.0.0.1:{port}\"]")),
        ("listen/endpoints", "[]".to_string()),
        ("scouting/multicast/enabled", "false".to_string()),
        ("scouting/gossip/enabled", "false".to_string()),
    ] {
        c.insert_json5(k, &v).unwrap();
    }
    c
}

/// All replies to one query (payloads of ok replies; error replies as Err).
async fn get(session: &zenoh::Session, key: &str, payload: Vec<u8>) -> Vec<Result<Vec<u8>, Vec<u8>>> {
    let replies = session.get(key).payload(payload).timeout(TIMEOUT).await.unwrap();
    let mut out = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        out.push(match reply.result() {
            Ok(sample) => Ok(sample.payload().to_bytes().into_owned()),
            Err(e) => Err(e.payload().to_bytes().into_owned()),
        });
    }
    out
}

fn status_code(bytes: &[u8]) -> Option<ErrorCode> {
    match pb::StatusResponse::decode(bytes).unwrap().result {
        Some(pb::status_response::Result::Error(e)) => Some(ErrorCode::try_from(e.code).unwrap()),
        _ => None,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn serves_over_loopback_and_shuts_down() {
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let settings = Settings {
        listen: format!("tcp/127.0.0.1:{port}"),
        data_dir: dir.path().to_path_buf(),
        ..Default::default()
    };
    let limits = Limits {
        max_batch: 1000,
        ..Limits::default()
    };
    let service = Arc::new(Service::open(dir.path(), limits).unwrap());
    let server_session = zenoh::open(settings.zenoh_config().unwrap()).await.unwrap();
    let (stop_tx, stop_rx) = tokio::sync::oneshot::channel::<()>();
    let server = tokio::spawn(hotgpd::server::run(
        server_session,
        Arc::clone(&service),
        "hotgp".into(),
        Duration::from_secs(600),
        async {
            let _ = stop_rx.await;
        },
    ));

    let client = zenoh::open(client_config(port)).await.unwrap();
    // The link and the queryable declarations take a moment to propagate.
    let ready = tokio::time::timeout(TIMEOUT, async {
        loop {
            if !get(&client, "hotgp/m/status", Vec::new()).await.is_empty() {
                break;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    })
    .await;
    assert!(ready.is_ok(), "server never answered");

    let replies = get(&client, "hotgp/m/status", Vec::new()).await;
    assert_eq!(replies.len(), 1, "exactly one reply");
    assert_eq!(status_code(replies[0].as_ref().unwrap()), Some(ErrorCode::UnknownModel));

    let long = format!("hotgp/{}/status", "a".repeat(65));
    let replies = get(&client, &long, Vec::new()).await;
    assert_eq!(replies.len(), 1);
    assert_eq!(status_code(replies[0].as_ref().unwrap()), Some(ErrorCode::BadKey));

    // An unknown operation is answered by the catch-all queryable.
    let replies = get(&client, "hotgp/m/explode", Vec::new()).await;
    assert_eq!(replies.len(), 1);
    assert_eq!(status_code(replies[0].as_ref().unwrap()), Some(ErrorCode::BadKey));

    // A wildcard query still gets exactly one reply (as an error reply: a reply sample
    // cannot carry a wildcard key).
    let replies = get(&client, "hotgp/*/status", Vec::new()).await;
    assert_eq!(replies.len(), 1);
    let bytes = match &replies[0] {
        Ok(b) | Err(b) => b,
    };
    assert_eq!(status_code(bytes), Some(ErrorCode::BadKey));

    let replies = get(&client, "hotgp/m/transitions", vec![0xff, 0xff, 0xff]).await;
    assert_eq!(status_code(replies[0].as_ref().unwrap()), Some(ErrorCode::Decode));

    let n = 12;
    let req = pb::TransitionsRequest {
        states: Some(encode(&vec![0.5; n * 2], &[n, 2])),
        actions: Some(encode(&vec![0.1; n], &[n, 1])),
        next_states: Some(encode(&vec![0.6; n * 2], &[n, 2])),
        rewards: Some(encode(&vec![1.0; n], &[n])),
    };
    let replies = get(&client, "hotgp/m/transitions", req.encode_to_vec()).await;
    assert_eq!(replies.len(), 1);
    let resp = pb::TransitionsResponse::decode(&replies[0].as_ref().unwrap()[..]).unwrap();
    match resp.result {
        Some(pb::transitions_response::Result::Ok(r)) => assert_eq!((r.accepted, r.created), (12, true)),
        other => panic!("{other:?}"),
    }
    let replies = get(&client, "hotgp/m/status", Vec::new()).await;
    let st = pb::StatusResponse::decode(&replies[0].as_ref().unwrap()[..]).unwrap();
    assert!(matches!(st.result, Some(pb::status_response::Result::Ok(ref s)) if s.num_transitions == 12));

    stop_tx.send(()).unwrap();
    tokio::time::timeout(TIMEOUT, server).await.unwrap().unwrap().unwrap();
    client.close().await.unwrap();
}
