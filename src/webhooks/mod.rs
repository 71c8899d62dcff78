//! Webhooks: when a job ends (`job.succeeded`, `job.failed`, `job.canceled`), every webhook of
//! its fleet (or of that job) gets one signed `POST`, retried with exponential back-off until a
//! 2xx answer or [`MAX_ATTEMPTS`]; every attempt is in the delivery log (`webhook_deliveries`).
//! Events are found by the store from the job rows themselves
//! (`Store::queue_finished_job_events`), so a crash between a job's end and its notification loses
//! nothing. Depends on `store` and `domain`; the HTTP client is a minimal HTTP/1.1 one over tokio
//! (plain `http://`; put a TLS-terminating proxy in front for `https://` receivers).
//!
//! Signature: `Dashpose-Signature: t={unix seconds},v1={hex HMAC-SHA256(secret, "{t}.{body}")}`,
//! as Stripe does; the receiver recomputes it and rejects stale `t` to stop replays.

use std::time::Duration;

use sha2::{Digest, Sha256};
use tokio::io::{AsyncReadExt, AsyncWriteExt};

use crate::domain::{Scope, UnixMillis};
use crate::store::{AttemptOutcome, Delivery, Store, StoreError};

/// Header carrying the signature.
pub const SIGNATURE_HEADER: &str = "Dashpose-Signature";
/// Attempts before a delivery is given up (`failed`).
pub const MAX_ATTEMPTS: u32 = 8;
/// Wait before the second attempt; doubles each time up to [`MAX_BACKOFF`].
pub const BASE_BACKOFF: Duration = Duration::from_secs(10);
pub const MAX_BACKOFF: Duration = Duration::from_secs(3600);
/// Longest a receiver may take to answer.
pub const DELIVERY_TIMEOUT: Duration = Duration::from_secs(10);
/// Deliveries sent per pass.
pub const BATCH: u32 = 50;
/// Largest response head read from a receiver, bytes.
const MAX_RESPONSE_HEAD: usize = 16 << 10;
/// HMAC block size of SHA-256, bytes.
const HMAC_BLOCK: usize = 64;

#[derive(Debug, thiserror::Error)]
pub enum WebhookError {
    #[error("webhook url `{url}`: {why}")]
    Url { url: String, why: &'static str },
    #[error(transparent)]
    Store(#[from] StoreError),
}

/// HMAC-SHA256 (RFC 2104) of `message` under `key`.
pub fn hmac_sha256(key: &[u8], message: &[u8]) -> [u8; 32] {
    let mut block = [0u8; HMAC_BLOCK];
    if key.len() > HMAC_BLOCK {
        block[..32].copy_from_slice(&Sha256::digest(key));
    } else {
        block[..key.len()].copy_from_slice(key);
    }
    let pad = |byte: u8| block.map(|b| b ^ byte);
    let inner = Sha256::new()
        .chain_update(pad(0x36))
        .chain_update(message)
        .finalize();
    Sha256::new()
        .chain_update(pad(0x5c))
        .chain_update(inner)
        .finalize()
        .into()
}

/// The `Dashpose-Signature` value of `body` sent at `unix_seconds`.
pub fn signature(secret: &str, unix_seconds: i64, body: &[u8]) -> String {
    let mut message = format!("{unix_seconds}.").into_bytes();
    message.extend_from_slice(body);
    format!(
        "t={unix_seconds},v1={}",
        crate::domain::tenancy::hex(&hmac_sha256(secret.as_bytes(), &message))
    )
}

/// Wait after the `attempt`-th failed attempt (1-based).
pub fn backoff(attempt: u32) -> Duration {
    let factor = 1u32 << attempt.saturating_sub(1).min(16);
    (BASE_BACKOFF * factor).min(MAX_BACKOFF)
}

/// `http://host[:port]/path` → (host, port, path).
pub fn parse_http_url(url: &str) -> Result<(String, u16, String), WebhookError> {
    let bad = |why| WebhookError::Url {
        url: url.to_owned(),
        why,
    };
    let rest = url
        .strip_prefix("http://")
        .ok_or_else(|| bad("only http:// is supported (terminate TLS in a proxy)"))?;
    let (authority, path) = match rest.find('/') {
        Some(i) => (&rest[..i], &rest[i..]),
        None => (rest, "/"),
    };
    if authority.is_empty() || authority.contains('@') || path.chars().any(char::is_whitespace) {
        return Err(bad("needs a host, no user info and no spaces"));
    }
    let (host, port) = match authority.rsplit_once(':') {
        Some((h, p)) => (h, p.parse().map_err(|_| bad("bad port"))?),
        None => (authority, 80),
    };
    Ok((host.to_owned(), port, path.to_owned()))
}

/// POSTs `body` to `url` with the signature; the HTTP status, or why there was none.
async fn post(url: &str, secret: &str, event: &str, body: &[u8]) -> Result<u16, String> {
    let (host, port, path) = parse_http_url(url).map_err(|e| e.to_string())?;
    let now = UnixMillis::now().0 / 1000;
    let head = format!(
        "POST {path} HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\n\
         Content-Length: {}\r\nDashpose-Event: {event}\r\n{SIGNATURE_HEADER}: {}\r\n\
         Connection: close\r\n\r\n",
        body.len(),
        signature(secret, now, body)
    );
    let exchange = async {
        let mut stream = tokio::net::TcpStream::connect((host.as_str(), port)).await?;
        stream.write_all(head.as_bytes()).await?;
        stream.write_all(body).await?;
        let mut response = Vec::new();
        let mut buffer = [0u8; 1024];
        while !response.windows(2).any(|w| w == b"\r\n") && response.len() < MAX_RESPONSE_HEAD {
            let n = stream.read(&mut buffer).await?;
            if n == 0 {
                break;
            }
            response.extend_from_slice(&buffer[..n]);
        }
        Ok::<_, std::io::Error>(response)
    };
    let response = tokio::time::timeout(DELIVERY_TIMEOUT, exchange)
        .await
        .map_err(|_| format!("no answer within {} s", DELIVERY_TIMEOUT.as_secs()))?
        .map_err(|e| e.to_string())?;
    let line = String::from_utf8_lossy(&response);
    line.split_whitespace()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| {
            format!(
                "not an HTTP answer: {:?}",
                line.lines().next().unwrap_or("")
            )
        })
}

/// One pass: queue the events of newly finished jobs, then send every due delivery once.
/// Returns how many deliveries were attempted.
pub async fn deliver_due(store: &Store) -> Result<usize, WebhookError> {
    while store.queue_finished_job_events().await? > 0 {}
    let due = store
        .take_due_deliveries(DELIVERY_TIMEOUT * 3, BATCH)
        .await?;
    for delivery in &due {
        attempt(store, delivery).await?;
    }
    Ok(due.len())
}

async fn attempt(store: &Store, delivery: &Delivery) -> Result<(), WebhookError> {
    let Some(hook) = store.webhook(delivery.webhook_id).await? else {
        return Ok(());
    };
    let job = store.get_job(&Scope::BackOffice, delivery.job_id).await?;
    let body = serde_json::json!({
        "event": delivery.event,
        "job_id": delivery.job_id,
        "status": job.as_ref().map(|j| j.status.as_str()),
        "error": job.as_ref().and_then(|j| j.error.clone()),
        "delivery_id": delivery.id,
    });
    let bytes = serde_json::to_vec(&body).unwrap_or_default();
    let result = post(&hook.url, &hook.secret, &delivery.event, &bytes).await;
    let attempts = delivery.attempts + 1;
    let retry_at = || (attempts < MAX_ATTEMPTS).then(|| store.now().plus(backoff(attempts)));
    let outcome = match result {
        Ok(status) if (200..300).contains(&status) => AttemptOutcome {
            status: Some(status),
            error: None,
            retry_at: None,
        },
        Ok(status) => {
            let error = format!("receiver answered {status}");
            AttemptOutcome {
                status: Some(status),
                retry_at: retry_at(),
                error: Some(error),
            }
        }
        Err(error) => AttemptOutcome {
            status: None,
            retry_at: retry_at(),
            error: Some(error),
        },
    };
    store.record_delivery_attempt(delivery.id, &outcome).await?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// RFC 4231 test case 2.
    #[test]
    fn hmac_matches_rfc_4231() {
        let mac = hmac_sha256(b"Jefe", b"what do ya want for nothing?");
        assert_eq!(
            crate::domain::tenancy::hex(&mac),
            "5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843"
        );
    }
}
