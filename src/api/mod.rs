//! The transports: gRPC (tonic) and REST (axum) on their own ports over one [`Engine`]. Each
//! handler validates the request's shape, calls the engine, converts the reply. The engine's one
//! error type maps to gRPC codes and HTTP statuses in one exhaustive function each.

pub mod admission;
pub mod codec;
pub mod grpc;
pub mod metrics;
pub mod page;
pub mod rest;

/// Generated protobuf types and service stubs of `overlapd.v1`.
pub mod pb {
    tonic::include_proto!("overlapd.v1");
    /// The encoded file descriptor set, for server reflection.
    pub const FILE_DESCRIPTOR_SET: &[u8] = tonic::include_file_descriptor_set!("overlapd_descriptor");
}

use crate::error::Error;

pub use crate::error::shown;

/// The gRPC status for an engine error.
pub fn grpc_status(e: &Error) -> tonic::Status {
    use tonic::Code;
    let code = match e {
        Error::InvalidInput { .. } => Code::InvalidArgument,
        Error::Weights { .. } => Code::InvalidArgument,
        Error::Io { .. } => Code::Internal,
        Error::NotFound { .. } => Code::NotFound,
        Error::AlreadyExists { .. } => Code::AlreadyExists,
        Error::FailedPrecondition(_) => Code::FailedPrecondition,
        Error::FingerprintMismatch { .. } => Code::FailedPrecondition,
        Error::ResourceExhausted(_) => Code::ResourceExhausted,
        Error::Unavailable(_) => Code::Unavailable,
        Error::Store(_) => Code::Internal,
        Error::Internal(_) => Code::Internal,
    };
    if code == Code::Internal {
        tracing::error!(error = %e, "internal error");
        return tonic::Status::new(code, "internal error (see the server log)");
    }
    tonic::Status::new(code, e.to_string())
}

/// The REST `code` of an engine error: gRPC's code name, in snake case, from the variant.
pub fn error_code(e: &Error) -> &'static str {
    match e {
        Error::InvalidInput { .. } | Error::Weights { .. } => "invalid_argument",
        Error::NotFound { .. } => "not_found",
        Error::AlreadyExists { .. } => "already_exists",
        Error::FailedPrecondition(_) | Error::FingerprintMismatch { .. } => "failed_precondition",
        Error::ResourceExhausted(_) => "resource_exhausted",
        Error::Unavailable(_) => "unavailable",
        Error::Io { .. } | Error::Store(_) | Error::Internal(_) => "internal",
    }
}

/// The HTTP status for an engine error.
pub fn http_status(e: &Error) -> axum::http::StatusCode {
    use axum::http::StatusCode as S;
    match e {
        Error::InvalidInput { .. } => S::BAD_REQUEST,
        Error::Weights { .. } => S::BAD_REQUEST,
        Error::Io { .. } => S::INTERNAL_SERVER_ERROR,
        Error::NotFound { .. } => S::NOT_FOUND,
        Error::AlreadyExists { .. } => S::CONFLICT,
        Error::FailedPrecondition(_) => S::CONFLICT,
        Error::FingerprintMismatch { .. } => S::CONFLICT,
        Error::ResourceExhausted(_) => S::TOO_MANY_REQUESTS,
        Error::Unavailable(_) => S::SERVICE_UNAVAILABLE,
        Error::Store(_) => S::INTERNAL_SERVER_ERROR,
        Error::Internal(_) => S::INTERNAL_SERVER_ERROR,
    }
}
