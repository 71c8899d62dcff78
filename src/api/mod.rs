//! HTTP API: axum routes with utoipa annotations.
