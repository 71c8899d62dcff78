//! Tenancy: who a caller is ([`Scope`]) and the API keys that say so ([`ApiKey`]). A key is bound
//! to exactly one fleet or to the back-office role; a fleet sees only its own clips, jobs and
//! results, the back office sees everything. The secret token is shown once, at creation, and
//! only its SHA-256 is stored.
//!
//! Why plain SHA-256 and not a password hash (argon2, bcrypt): tokens are 256 random bits from the
//! operating system's CSPRNG, not human-chosen passwords, so there is no dictionary to slow down;
//! a preimage search over 2^256 is out of reach whatever the hash costs. A fast hash also keeps the
//! per-request key lookup cheap (one indexed equality match on the digest).

use std::fmt;

use rand::RngCore;
use sha2::{Digest, Sha256};

use super::{KeyId, UnixMillis};

/// Random bytes in a token (256 bits).
pub const TOKEN_BYTES: usize = 32;
/// Prefix of every token, so a leaked one is recognisable in logs and secret scanners.
pub const TOKEN_PREFIX: &str = "dpk_";

/// What a caller may see and do.
#[derive(Debug, Clone, PartialEq, Eq, Hash)]
pub enum Scope {
    /// One fleet's clips, jobs and results; its uploads are stored under this fleet.
    Fleet(String),
    /// Everything, across fleets (map-update back office, dashboards, operators).
    BackOffice,
}

impl Scope {
    /// The fleet the store filters by; `None` means no filter (back office).
    pub fn fleet(&self) -> Option<&str> {
        match self {
            Scope::Fleet(fleet) => Some(fleet),
            Scope::BackOffice => None,
        }
    }

    /// Whether this scope may see a row belonging to `fleet` (`None`: a back-office upload).
    pub fn can_see(&self, fleet: Option<&str>) -> bool {
        match self {
            Scope::BackOffice => true,
            Scope::Fleet(mine) => fleet == Some(mine.as_str()),
        }
    }

    /// `fleet` or `back_office`, as stored in `api_keys.role`.
    pub fn role(&self) -> &'static str {
        match self {
            Scope::Fleet(_) => "fleet",
            Scope::BackOffice => "back_office",
        }
    }
}

impl fmt::Display for Scope {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Scope::Fleet(fleet) => write!(f, "fleet {fleet}"),
            Scope::BackOffice => f.write_str("back office"),
        }
    }
}

/// A stored API key (its digest stays in the store).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ApiKey {
    pub id: KeyId,
    pub scope: Scope,
    pub label: Option<String>,
    pub created_at: UnixMillis,
    pub revoked_at: Option<UnixMillis>,
}

impl ApiKey {
    pub fn is_active(&self) -> bool {
        self.revoked_at.is_none()
    }
}

/// A fresh secret token: the prefix and 64 hex digits of OS randomness.
pub fn new_token() -> String {
    let mut bytes = [0u8; TOKEN_BYTES];
    rand::rngs::OsRng.fill_bytes(&mut bytes);
    format!("{TOKEN_PREFIX}{}", hex(&bytes))
}

/// The stored form of a token: lowercase hex SHA-256 (see the module doc for why SHA-256).
pub fn token_sha256(token: &str) -> String {
    hex(&Sha256::digest(token.as_bytes()))
}

/// Lowercase hex of `bytes`.
pub fn hex(bytes: &[u8]) -> String {
    use std::fmt::Write as _;
    let mut out = String::with_capacity(bytes.len() * 2);
    for b in bytes {
        let _ = write!(out, "{b:02x}");
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_are_fresh_prefixed_and_hash_to_a_stable_digest() {
        let (a, b) = (new_token(), new_token());
        assert_ne!(a, b);
        assert!(a.starts_with(TOKEN_PREFIX) && a.len() == TOKEN_PREFIX.len() + 2 * TOKEN_BYTES);
        assert_eq!(token_sha256(&a), token_sha256(&a));
        assert_ne!(token_sha256(&a), token_sha256(&b));
        // The SHA-256 test vector of "abc".
        assert_eq!(
            token_sha256("abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }

    #[test]
    fn a_fleet_sees_only_its_own_rows_and_the_back_office_sees_all() {
        let a = Scope::Fleet("a".into());
        assert!(a.can_see(Some("a")));
        assert!(!a.can_see(Some("b")));
        assert!(!a.can_see(None));
        assert!(Scope::BackOffice.can_see(Some("b")) && Scope::BackOffice.can_see(None));
    }
}
