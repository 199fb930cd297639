//! The service-level error and its one mapping to HTTP status + JSON body and to gRPC codes.
//! Lower layers (dataset decoding, store, auth) have their own error types that convert here.

use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};

use crate::dataset::DecodeError;

/// Error codes as they appear in `{"error": {"code": …}}`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Code {
    InvalidArgument,
    Unauthenticated,
    PermissionDenied,
    NotFound,
    Conflict,
    PayloadTooLarge,
    UnsupportedMediaType,
    ResourceExhausted,
    Unavailable,
    Internal,
}

impl Code {
    pub fn as_str(self) -> &'static str {
        match self {
            Code::InvalidArgument => "invalid_argument",
            Code::Unauthenticated => "unauthenticated",
            Code::PermissionDenied => "permission_denied",
            Code::NotFound => "not_found",
            Code::Conflict => "conflict",
            Code::PayloadTooLarge => "payload_too_large",
            Code::UnsupportedMediaType => "unsupported_media_type",
            Code::ResourceExhausted => "resource_exhausted",
            Code::Unavailable => "unavailable",
            Code::Internal => "internal",
        }
    }

    /// The single table of HTTP status and gRPC code per error code.
    pub fn statuses(self) -> (StatusCode, tonic::Code) {
        match self {
            Code::InvalidArgument => (StatusCode::BAD_REQUEST, tonic::Code::InvalidArgument),
            Code::Unauthenticated => (StatusCode::UNAUTHORIZED, tonic::Code::Unauthenticated),
            Code::PermissionDenied => (StatusCode::FORBIDDEN, tonic::Code::PermissionDenied),
            Code::NotFound => (StatusCode::NOT_FOUND, tonic::Code::NotFound),
            Code::Conflict => (StatusCode::CONFLICT, tonic::Code::FailedPrecondition),
            Code::PayloadTooLarge => (StatusCode::PAYLOAD_TOO_LARGE, tonic::Code::InvalidArgument),
            Code::UnsupportedMediaType => (StatusCode::UNSUPPORTED_MEDIA_TYPE, tonic::Code::InvalidArgument),
            Code::ResourceExhausted => (StatusCode::TOO_MANY_REQUESTS, tonic::Code::ResourceExhausted),
            Code::Unavailable => (StatusCode::SERVICE_UNAVAILABLE, tonic::Code::Unavailable),
            Code::Internal => (StatusCode::INTERNAL_SERVER_ERROR, tonic::Code::Internal),
        }
    }
}

/// An error as the API reports it.
#[derive(Debug, Clone, thiserror::Error)]
#[error("{message}")]
pub struct ApiError {
    pub code: Code,
    pub message: String,
}

impl ApiError {
    pub fn new(code: Code, message: impl Into<String>) -> Self {
        Self {
            code,
            message: message.into(),
        }
    }
    pub fn invalid(m: impl Into<String>) -> Self {
        Self::new(Code::InvalidArgument, m)
    }
    pub fn not_found(m: impl Into<String>) -> Self {
        Self::new(Code::NotFound, m)
    }
    pub fn internal(m: impl Into<String>) -> Self {
        Self::new(Code::Internal, m)
    }
}

impl From<DecodeError> for ApiError {
    fn from(e: DecodeError) -> Self {
        let code = match e {
            DecodeError::NotMcap => Code::UnsupportedMediaType,
            DecodeError::TooLarge(_) => Code::PayloadTooLarge,
            DecodeError::Io(_) => Code::Internal,
            _ => Code::InvalidArgument,
        };
        ApiError::new(code, e.to_string())
    }
}

impl From<crate::store::StoreError> for ApiError {
    fn from(e: crate::store::StoreError) -> Self {
        use crate::store::StoreError as S;
        match e {
            S::NotFound(what) => ApiError::not_found(what),
            S::Conflict(what) => ApiError::new(Code::Conflict, what),
            other => {
                // Internal details go to the log, not to the client.
                tracing::error!(error = %other, "store error");
                ApiError::internal("internal storage error; see the server log")
            }
        }
    }
}

impl From<crate::auth::AuthError> for ApiError {
    fn from(e: crate::auth::AuthError) -> Self {
        use crate::auth::AuthError as A;
        let code = match e {
            A::Missing | A::Invalid => Code::Unauthenticated,
            A::Scope { .. } => Code::PermissionDenied,
            A::BadScope(_) => Code::InvalidArgument,
        };
        ApiError::new(code, e.to_string())
    }
}

/// The body of every REST error response.
#[derive(Debug, serde::Serialize, utoipa::ToSchema)]
pub struct ErrorBody {
    pub error: ErrorDetail,
}

#[derive(Debug, serde::Serialize, utoipa::ToSchema)]
pub struct ErrorDetail {
    pub code: Code,
    /// What was wrong, for a person: which record, which field, what was expected.
    pub message: String,
}

impl IntoResponse for ApiError {
    fn into_response(self) -> Response {
        let (status, _) = self.code.statuses();
        let body = ErrorBody {
            error: ErrorDetail {
                code: self.code,
                message: self.message,
            },
        };
        (status, axum::Json(body)).into_response()
    }
}

impl From<ApiError> for tonic::Status {
    fn from(e: ApiError) -> Self {
        let (_, code) = e.code.statuses();
        tonic::Status::new(code, e.message)
    }
}

#[cfg(test)]
mod tests {
    use super::Code;

    #[test]
    fn the_serialized_code_is_its_name() {
        for c in [
            Code::InvalidArgument,
            Code::Unauthenticated,
            Code::PermissionDenied,
            Code::NotFound,
            Code::Conflict,
            Code::PayloadTooLarge,
            Code::UnsupportedMediaType,
            Code::ResourceExhausted,
            Code::Unavailable,
            Code::Internal,
        ] {
            assert_eq!(serde_json::to_value(c).ok(), Some(c.as_str().into()), "{c:?}");
        }
    }
}
