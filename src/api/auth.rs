//! Who is calling: the [`Caller`] extractor. Any handler — API or dashboard — that takes a
//! `Caller` argument is authenticated; one that does not is public (health, readiness, metrics,
//! the OpenAPI document and docs). The caller's [`Scope`] is then passed to every store read, so
//! a fleet's key only ever reads that fleet's rows.
//!
//! The token comes from `Authorization: Bearer <token>` (or `X-Api-Key: <token>`), and, for
//! `GET`/`HEAD` only, from the `dashpose_key` cookie so that back-office pages opened in a
//! browser can authenticate; state-changing requests never accept the cookie (no CSRF).
//! Missing, unknown and revoked keys are all `401 unauthorized` with a JSON body that says which.
//!
//! The result is cached in the request's extensions, so a middleware that extracted a `Caller`
//! (for logging or a per-key limit) does not cost the handler a second lookup.

use axum::extract::FromRequestParts;
use axum::http::request::Parts;
use axum::http::{header, Method};

use super::error::{ApiError, ErrorCode};
use super::AppState;
use crate::domain::{KeyId, Scope};

/// Header that carries a token when `Authorization` is taken by something else.
pub const API_KEY_HEADER: &str = "x-api-key";
/// Cookie that carries a token for browser `GET`s (back-office pages).
pub const API_KEY_COOKIE: &str = "dashpose_key";

/// An authenticated caller: the key it used and what that key may see.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Caller {
    pub key_id: KeyId,
    pub scope: Scope,
}

impl Caller {
    /// The fleet an upload by this caller is stored under (`None`: the back office's own).
    pub fn fleet(&self) -> Option<String> {
        self.scope.fleet().map(str::to_owned)
    }
}

fn unauthorized(message: impl Into<String>) -> ApiError {
    ApiError::new(ErrorCode::Unauthorized, message)
}

/// The token of a request, if it carries one.
fn token_from_parts(parts: &Parts) -> Option<String> {
    let header_value = |name| {
        parts
            .headers
            .get(name)
            .and_then(|v| v.to_str().ok())
            .map(str::trim)
    };
    if let Some(value) = header_value(header::AUTHORIZATION.as_str()) {
        let token = value
            .strip_prefix("Bearer ")
            .or_else(|| value.strip_prefix("bearer "))
            .unwrap_or("");
        return Some(token.trim().to_string());
    }
    if let Some(token) = header_value(API_KEY_HEADER) {
        return Some(token.to_string());
    }
    if parts.method == Method::GET || parts.method == Method::HEAD {
        let cookies = parts.headers.get_all(header::COOKIE);
        for value in cookies.iter().filter_map(|v| v.to_str().ok()) {
            for pair in value.split(';') {
                if let Some((name, token)) = pair.trim().split_once('=') {
                    if name == API_KEY_COOKIE {
                        return Some(token.to_string());
                    }
                }
            }
        }
    }
    None
}

/// Looks the request's key up; the error is the 401 (or 503 when the database is unavailable).
pub async fn authenticate(parts: &Parts, state: &AppState) -> Result<Caller, ApiError> {
    let Some(token) = token_from_parts(parts) else {
        return Err(unauthorized(
            "missing API key: send `Authorization: Bearer <token>` \
             (create one with `dashpose keys create`)",
        ));
    };
    if token.is_empty() {
        return Err(unauthorized(
            "malformed Authorization header: expected `Bearer <token>`",
        ));
    }
    match state.store.api_key_for_token(&token).await? {
        Some(key) if key.is_active() => Ok(Caller {
            key_id: key.id,
            scope: key.scope,
        }),
        Some(key) => Err(unauthorized(format!("API key {} has been revoked", key.id))),
        None => Err(unauthorized("unknown API key")),
    }
}

impl FromRequestParts<AppState> for Caller {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, ApiError> {
        if let Some(caller) = parts.extensions.get::<Caller>() {
            return Ok(caller.clone());
        }
        let caller = authenticate(parts, state).await?;
        parts.extensions.insert(caller.clone());
        Ok(caller)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use axum::http::Request;

    fn parts(method: &str, headers: &[(&str, &str)]) -> Parts {
        let mut request = Request::builder().method(method).uri("/jobs");
        for (k, v) in headers {
            request = request.header(*k, *v);
        }
        request.body(()).expect("request").into_parts().0
    }

    #[test]
    fn token_comes_from_bearer_api_key_header_or_a_get_cookie_only() {
        let t = |method, headers: &[(&str, &str)]| token_from_parts(&parts(method, headers));
        assert_eq!(
            t("GET", &[("authorization", "Bearer dpk_a")]),
            Some("dpk_a".into())
        );
        assert_eq!(t("POST", &[("x-api-key", "dpk_b")]), Some("dpk_b".into()));
        assert_eq!(
            t("GET", &[("cookie", "x=1; dashpose_key=dpk_c")]),
            Some("dpk_c".into())
        );
        assert_eq!(t("POST", &[("cookie", "dashpose_key=dpk_c")]), None);
        assert_eq!(
            t("GET", &[("authorization", "Basic Zm9v")]),
            Some("".into())
        );
        assert_eq!(t("GET", &[]), None);
    }
}
