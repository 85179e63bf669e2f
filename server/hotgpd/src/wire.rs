//! The wire: keys, typed requests decoded once, and replies encoded once.
//!
//! A query's key names a model and an [`Op`] (`<prefix>/<model>/<op>`, see [`parse_key`])
//! or the listing (`<prefix>/list`). Its payload is measured against the request limit
//! before anything else ([`check_request_size`]) and decoded into one [`Request`]; a
//! handler answers it with a [`Reply`] or a [`ServiceError`], and [`encode`] turns that
//! into the operation's response message, checking its size against the reply limit
//! before it is encoded. Every response message has `version = 1` and `Error error = 3`.

use prost::Message;

use crate::config::Limits;
use crate::error::ServiceError;
use crate::pb::{self, ErrorCode};

/// The operations on one model, one queryable each: `<prefix>/<model>/<op>`. (Listing
/// is not per model: `<prefix>/list`, see [`list_key`].)
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Op {
    Create,
    Transitions,
    Fit,
    Rollout,
    Status,
    Delete,
}

impl Op {
    pub const ALL: [Op; 6] = [
        Op::Create,
        Op::Transitions,
        Op::Fit,
        Op::Rollout,
        Op::Status,
        Op::Delete,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Op::Create => "create",
            Op::Transitions => "transitions",
            Op::Fit => "fit",
            Op::Rollout => "rollout",
            Op::Status => "status",
            Op::Delete => "delete",
        }
    }

    fn parse(s: &str) -> Option<Op> {
        Op::ALL.into_iter().find(|op| op.as_str() == s)
    }
}

/// The key of the model listing: `<prefix>/list` (two chunks, so it never parses as a
/// model's `<prefix>/<model>/<op>`).
pub fn list_key(prefix: &str) -> String {
    format!("{prefix}/list")
}

/// Model names are one key-expression chunk with no wildcard or special characters.
pub fn valid_model_name(name: &str) -> bool {
    (1..=64).contains(&name.len())
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'_' | b'.' | b'-'))
}

/// BAD_KEY unless `name` is a valid model name.
pub fn check_model_name(name: &str) -> Result<(), ServiceError> {
    if valid_model_name(name) {
        Ok(())
    } else {
        Err(ServiceError::new(ErrorCode::BadKey, format!("bad model name {name:?}")))
    }
}

/// Splits `<prefix>/<model>/<op>`; anything else is BAD_KEY.
pub fn parse_key<'k>(prefix: &str, key: &'k str) -> Result<(&'k str, Op), ServiceError> {
    let bad = || {
        ServiceError::new(
            ErrorCode::BadKey,
            format!("key {key:?} is not {prefix}/<model>/<operation> or {prefix}/list"),
        )
    };
    let rest = key
        .strip_prefix(prefix)
        .and_then(|r| r.strip_prefix('/'))
        .ok_or_else(bad)?;
    let (model, op) = rest.split_once('/').ok_or_else(bad)?;
    let op = Op::parse(op).ok_or_else(bad)?;
    if !valid_model_name(model) {
        return Err(ServiceError::new(
            ErrorCode::BadKey,
            format!("model name {model:?} must match [A-Za-z0-9_.-]{{1,64}}"),
        ));
    }
    Ok((model, op))
}

/// A decoded request: one variant per operation, and the listing.
#[derive(Debug)]
pub enum Request {
    Create(pb::CreateRequest),
    Transitions(pb::TransitionsRequest),
    Fit(pb::FitRequest),
    Rollout(pb::RolloutRequest),
    Status,
    Delete,
    List,
}

impl Request {
    /// The request of `op` (`None`: the listing) in `payload`: REQUEST_TOO_LARGE past the
    /// limit (before decoding), DECODE for bytes that are not that message.
    pub fn decode(op: Option<Op>, payload: &[u8], limits: &Limits) -> Result<Self, ServiceError> {
        check_request_size(payload.len(), limits)?;
        Ok(match op {
            Some(Op::Create) => Request::Create(decode(payload, "CreateRequest")?),
            Some(Op::Transitions) => Request::Transitions(decode(payload, "TransitionsRequest")?),
            Some(Op::Fit) => Request::Fit(decode(payload, "FitRequest")?),
            Some(Op::Rollout) => Request::Rollout(decode(payload, "RolloutRequest")?),
            Some(Op::Status) => decode::<pb::StatusRequest>(payload, "StatusRequest").map(|_| Request::Status)?,
            Some(Op::Delete) => decode::<pb::DeleteRequest>(payload, "DeleteRequest").map(|_| Request::Delete)?,
            None => decode::<pb::ListRequest>(payload, "ListRequest").map(|_| Request::List)?,
        })
    }
}

/// Garbage is DECODE.
fn decode<M: Message + Default>(payload: &[u8], what: &str) -> Result<M, ServiceError> {
    M::decode(payload).map_err(|e| ServiceError::decode(format!("not a valid {what}: {e}")))
}

/// A successful answer: one variant per operation, and the listing.
#[derive(Debug)]
pub enum Reply {
    Create(pb::CreateResult),
    Transitions(pb::TransitionsResult),
    Fit(pb::FitReport),
    Rollout(pb::RolloutResult),
    Status(pb::ModelStatus),
    Delete(pb::DeleteResult),
    List(pb::ModelList),
}

/// An encoded response and, for the log, its error if it is one.
pub struct Encoded {
    pub bytes: Vec<u8>,
    pub error: Option<pb::Error>,
}

/// The response message of `op` (`None`: the listing) carrying `version` and `result`,
/// encoded; a REPLY_TOO_LARGE error in its place if its encoded size is past `limit`
/// (measured before encoding, so nothing that large is allocated).
///
/// A reply of the wrong variant for `op` is a bug; it is answered as INTERNAL.
pub fn encode(op: Option<Op>, version: u64, result: Result<Reply, ServiceError>, limit: usize) -> Encoded {
    let response = match Response::of(op, version, result) {
        Ok(r) => r,
        Err(e) => Response::error(op, &e),
    };
    let len = response.encoded_len();
    let response = if len > limit {
        Response::error(op, &reply_too_large(len, limit))
    } else {
        response
    };
    Encoded {
        error: response.error_of(),
        bytes: response.encode_to_vec(),
    }
}

/// An error response for `op` (a bad key, or a failure before a handler ran).
pub fn error_reply(op: Option<Op>, err: &ServiceError) -> Encoded {
    let response = Response::error(op, err);
    Encoded {
        error: response.error_of(),
        bytes: response.encode_to_vec(),
    }
}

/// `$body` on whichever response message `$response` holds (bound to `$m`).
macro_rules! each {
    ($response:expr, $m:ident => $body:expr) => {
        match $response {
            Response::Create($m) => $body,
            Response::Transitions($m) => $body,
            Response::Fit($m) => $body,
            Response::Rollout($m) => $body,
            Response::Status($m) => $body,
            Response::Delete($m) => $body,
            Response::List($m) => $body,
        }
    };
}

/// The response messages, one per operation (the listing's is `ListResponse`).
enum Response {
    Create(pb::CreateResponse),
    Transitions(pb::TransitionsResponse),
    Fit(pb::FitResponse),
    Rollout(pb::RolloutResponse),
    Status(pb::StatusResponse),
    Delete(pb::DeleteResponse),
    List(pb::ListResponse),
}

impl Response {
    fn of(op: Option<Op>, version: u64, result: Result<Reply, ServiceError>) -> Result<Self, ServiceError> {
        use pb::{
            create_response as c, delete_response as d, fit_response as f, list_response as l, rollout_response as r,
            status_response as s, transitions_response as t,
        };
        let reply = match result {
            Ok(reply) => reply,
            Err(e) => return Ok(Self::failed(op, version, e.to_pb())),
        };
        Ok(match (op, reply) {
            (Some(Op::Create), Reply::Create(x)) => Self::create(version, c::Result::Ok(x)),
            (Some(Op::Transitions), Reply::Transitions(x)) => Self::transitions(version, t::Result::Ok(x)),
            (Some(Op::Fit), Reply::Fit(x)) => Self::fit(version, f::Result::Ok(x)),
            (Some(Op::Rollout), Reply::Rollout(x)) => Self::rollout(version, r::Result::Ok(x)),
            (Some(Op::Status), Reply::Status(x)) => Self::status(version, s::Result::Ok(x)),
            (Some(Op::Delete), Reply::Delete(x)) => Self::delete(version, d::Result::Ok(x)),
            (None, Reply::List(x)) => Self::list(version, l::Result::Ok(x)),
            (op, reply) => {
                return Err(ServiceError::internal(format!(
                    "a {reply:?} reply to {}",
                    op.map_or("list", Op::as_str)
                )))
            }
        })
    }

    fn error(op: Option<Op>, err: &ServiceError) -> Self {
        Self::failed(op, 0, err.to_pb())
    }

    fn failed(op: Option<Op>, version: u64, e: pb::Error) -> Self {
        use pb::{
            create_response as c, delete_response as d, fit_response as f, list_response as l, rollout_response as r,
            status_response as s, transitions_response as t,
        };
        match op {
            Some(Op::Create) => Self::create(version, c::Result::Error(e)),
            Some(Op::Transitions) => Self::transitions(version, t::Result::Error(e)),
            Some(Op::Fit) => Self::fit(version, f::Result::Error(e)),
            Some(Op::Rollout) => Self::rollout(version, r::Result::Error(e)),
            Some(Op::Status) => Self::status(version, s::Result::Error(e)),
            Some(Op::Delete) => Self::delete(version, d::Result::Error(e)),
            None => Self::list(version, l::Result::Error(e)),
        }
    }

    fn create(version: u64, r: pb::create_response::Result) -> Self {
        Self::Create(pb::CreateResponse {
            version,
            result: Some(r),
        })
    }
    fn transitions(version: u64, r: pb::transitions_response::Result) -> Self {
        Self::Transitions(pb::TransitionsResponse {
            version,
            result: Some(r),
        })
    }
    fn fit(version: u64, r: pb::fit_response::Result) -> Self {
        Self::Fit(pb::FitResponse {
            version,
            result: Some(r),
        })
    }
    fn rollout(version: u64, r: pb::rollout_response::Result) -> Self {
        Self::Rollout(pb::RolloutResponse {
            version,
            result: Some(r),
        })
    }
    fn status(version: u64, r: pb::status_response::Result) -> Self {
        Self::Status(pb::StatusResponse {
            version,
            result: Some(r),
        })
    }
    fn delete(version: u64, r: pb::delete_response::Result) -> Self {
        Self::Delete(pb::DeleteResponse {
            version,
            result: Some(r),
        })
    }
    fn list(version: u64, r: pb::list_response::Result) -> Self {
        Self::List(pb::ListResponse {
            version,
            result: Some(r),
        })
    }

    fn encoded_len(&self) -> usize {
        each!(self, m => m.encoded_len())
    }

    fn encode_to_vec(&self) -> Vec<u8> {
        each!(self, m => m.encode_to_vec())
    }

    fn error_of(&self) -> Option<pb::Error> {
        use pb::{
            create_response as c, delete_response as d, fit_response as f, list_response as l, rollout_response as r,
            status_response as s, transitions_response as t,
        };
        match self {
            Self::Create(pb::CreateResponse {
                result: Some(c::Result::Error(e)),
                ..
            })
            | Self::Transitions(pb::TransitionsResponse {
                result: Some(t::Result::Error(e)),
                ..
            })
            | Self::Fit(pb::FitResponse {
                result: Some(f::Result::Error(e)),
                ..
            })
            | Self::Rollout(pb::RolloutResponse {
                result: Some(r::Result::Error(e)),
                ..
            })
            | Self::Status(pb::StatusResponse {
                result: Some(s::Result::Error(e)),
                ..
            })
            | Self::Delete(pb::DeleteResponse {
                result: Some(d::Result::Error(e)),
                ..
            })
            | Self::List(pb::ListResponse {
                result: Some(l::Result::Error(e)),
                ..
            }) => Some(e.clone()),
            _ => None,
        }
    }
}

/// REQUEST_TOO_LARGE past `limits.max_request_bytes` (checked on the raw payload, before
/// it is copied or decoded).
pub fn check_request_size(len: usize, limits: &Limits) -> Result<(), ServiceError> {
    if len > limits.max_request_bytes {
        Err(ServiceError::new(
            ErrorCode::RequestTooLarge,
            format!(
                "the request has {len} bytes, over this server's limit of {} (--max-request-bytes); \
                 send fewer rows per request",
                limits.max_request_bytes
            ),
        ))
    } else {
        Ok(())
    }
}

/// REPLY_TOO_LARGE: a reply of `bytes` past `limit`.
pub fn reply_too_large(bytes: usize, limit: usize) -> ServiceError {
    ServiceError::new(
        ErrorCode::ReplyTooLarge,
        format!(
            "the reply would have {bytes} bytes, over this server's limit of {limit} (--max-reply-bytes, \
             and Zenoh's transport/link/rx/max_message_size); ask for fewer rows or no prediction"
        ),
    )
}
