//! The typed error every failed request turns into: an `ErrorCode` and a message, sent back
//! as the response's `Error`.

use hotgp_model::ModelError;

use crate::pb::{self, ErrorCode};

/// A request that failed; becomes `pb::Error` in the reply.
#[derive(Clone, Debug, PartialEq)]
pub struct ServiceError {
    /// The wire error code.
    pub code: ErrorCode,
    /// A message for humans.
    pub message: String,
}

impl ServiceError {
    pub fn new(code: ErrorCode, message: impl Into<String>) -> Self {
        Self {
            code,
            message: message.into(),
        }
    }

    pub fn decode(message: impl Into<String>) -> Self {
        Self::new(ErrorCode::Decode, message)
    }

    pub fn dimension(message: impl Into<String>) -> Self {
        Self::new(ErrorCode::Dimension, message)
    }

    pub fn invalid(message: impl Into<String>) -> Self {
        Self::new(ErrorCode::InvalidArgument, message)
    }

    pub fn storage(e: impl std::fmt::Display) -> Self {
        Self::new(ErrorCode::Storage, format!("storage: {e}; nothing was acknowledged"))
    }

    pub fn internal(message: impl Into<String>) -> Self {
        Self::new(ErrorCode::Internal, message)
    }

    pub fn unknown_model(name: &str) -> Self {
        Self::new(ErrorCode::UnknownModel, format!("no model named {name:?}"))
    }

    pub fn to_pb(&self) -> pb::Error {
        pb::Error {
            code: self.code as i32,
            message: self.message.clone(),
        }
    }
}

impl std::fmt::Display for ServiceError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.code.as_str_name(), self.message)
    }
}

impl std::error::Error for ServiceError {}

/// The model library's errors on the wire. Inputs are validated before they reach the
/// model, so a `NonFinite` or `Network` error from it is a numerical failure, not bad input.
impl From<ModelError> for ServiceError {
    fn from(e: ModelError) -> Self {
        let code = match &e {
            ModelError::NotPositiveDefinite { .. } | ModelError::NonFinite { .. } | ModelError::Network(_) => {
                ErrorCode::Numerical
            }
            ModelError::NotEnoughData { .. } => ErrorCode::NotEnoughData,
            ModelError::Dimension { .. } => ErrorCode::Dimension,
            ModelError::InvalidParameter { .. } => ErrorCode::InvalidArgument,
            ModelError::NotFitted => ErrorCode::NotFitted,
            ModelError::Snapshot(_) => ErrorCode::Internal,
        };
        Self::new(code, e.to_string())
    }
}

impl From<rusqlite::Error> for ServiceError {
    fn from(e: rusqlite::Error) -> Self {
        Self::storage(e)
    }
}

impl From<crate::storage::StoreError> for ServiceError {
    fn from(e: crate::storage::StoreError) -> Self {
        match e {
            crate::storage::StoreError::Sqlite(e) => Self::storage(e),
            crate::storage::StoreError::Gone(name) => Self::new(
                ErrorCode::UnknownModel,
                format!("model {name:?} was deleted; nothing was written"),
            ),
        }
    }
}

/// Runs `f`, turning a panic (a bug: inputs are validated first) into an INTERNAL error so
/// the request still gets its one reply.
pub fn guarded<T>(what: &str, f: impl FnOnce() -> Result<T, ServiceError>) -> Result<T, ServiceError> {
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(p) => {
            let msg = p
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| p.downcast_ref::<String>().cloned())
                .unwrap_or_default();
            tracing::error!("panic in {what}: {msg}");
            Err(ServiceError::internal(format!("{what} panicked: {msg}")))
        }
    }
}
