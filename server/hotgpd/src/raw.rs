//! Byte-level calls as a client makes them, in process: each request goes through
//! [`Service::handle`] (decode once, answer, encode within the reply limit) exactly as a
//! query from the server does, and the operation's response message is decoded. For the
//! tests and the fuzz targets; the server itself never decodes its own replies.

use crate::model::FitOutcome;
use crate::pb;
use crate::service::Service;
use crate::wire::{Op, Request};
use prost::Message;
use tokio::sync::oneshot;

fn call<R: Message + Default>(svc: &Service, op: Op, name: &str, payload: &[u8]) -> R {
    R::decode(&svc.handle(op, name, payload).bytes[..]).expect("a response of the operation")
}

pub fn create(svc: &Service, name: &str, payload: &[u8]) -> pb::CreateResponse {
    call(svc, Op::Create, name, payload)
}

pub fn transitions(svc: &Service, name: &str, payload: &[u8]) -> pb::TransitionsResponse {
    call(svc, Op::Transitions, name, payload)
}

pub fn rollout(svc: &Service, name: &str, payload: &[u8]) -> pb::RolloutResponse {
    call(svc, Op::Rollout, name, payload)
}

pub fn status(svc: &Service, name: &str, payload: &[u8]) -> pb::StatusResponse {
    call(svc, Op::Status, name, payload)
}

pub fn delete(svc: &Service, name: &str, payload: &[u8]) -> pb::DeleteResponse {
    call(svc, Op::Delete, name, payload)
}

pub fn list(svc: &Service, payload: &[u8]) -> pb::ListResponse {
    pb::ListResponse::decode(&svc.handle_list(payload, &|_| true).bytes[..]).expect("a ListResponse")
}

/// The encoded reply of any operation (a fit waits for its answer).
pub fn handle_sync(svc: &Service, op: Op, name: &str, payload: &[u8]) -> Vec<u8> {
    svc.handle(op, name, payload).bytes
}

/// A queued fit, answered as a `FitResponse`.
pub struct PendingFit(oneshot::Receiver<FitOutcome>);

impl PendingFit {
    pub fn blocking_recv(self) -> Result<pb::FitResponse, oneshot::error::RecvError> {
        self.0.blocking_recv().map(|o| pb::FitResponse {
            version: o.version,
            result: Some(match o.result {
                Ok(r) => pb::fit_response::Result::Ok(r),
                Err(e) => pb::fit_response::Result::Error(e.to_pb()),
            }),
        })
    }
}

/// Queues a fit as the server does (decode, then [`Service::fit`]); an immediate
/// error comes back as `Err` with its response.
pub fn fit(svc: &Service, name: &str, payload: &[u8]) -> Result<PendingFit, Box<pb::FitResponse>> {
    let queued = match Request::decode(Some(Op::Fit), payload, svc.limits()) {
        Ok(Request::Fit(req)) => svc.fit(name, &req),
        Ok(other) => panic!("a fit payload decoded as {other:?}"),
        Err(e) => Err(e),
    };
    queued.map(PendingFit).map_err(|e| {
        Box::new(pb::FitResponse {
            version: svc.version_of(name),
            result: Some(pb::fit_response::Result::Error(e.to_pb())),
        })
    })
}
