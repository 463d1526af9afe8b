//! Session keys (DESIGN §8.4): agreed afresh for every session from two
//! key secrets drawn from the operating system's CSPRNG (eq. 8.6), and
//! held per site for its state publisher and subscriber: the current
//! session's key, and the previous one so that a late message of the
//! session just replaced is told apart from a forgery.

use anyhow::anyhow;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Mutex, MutexGuard};
use teleop_common::protocol::auth::{Authenticator, KeySecret, SessionKey, KEY_SHARE_BYTES};

/// One handshake's key secret (eq. 8.6), from the OS's CSPRNG (getrandom).
pub fn fresh_key_secret() -> anyhow::Result<KeySecret> {
    let mut b = [0u8; KEY_SHARE_BYTES];
    getrandom::fill(&mut b).map_err(|e| anyhow!("no random key secret: {e}"))?;
    Ok(KeySecret::from_bytes(b))
}

/// A new session's token, from the OS's CSPRNG; non-zero (0 means "no
/// session" on the wire).
pub fn fresh_token() -> anyhow::Result<u64> {
    let mut t = [0u8; 8];
    getrandom::fill(&mut t).map_err(|e| anyhow!("no random session token: {e}"))?;
    Ok(u64::from_le_bytes(t).max(1))
}

/// One session's keying: its token, its key ready to use, and how fast
/// the peer may count its messages (the sequence filter's bound).
#[derive(Debug, Clone)]
pub struct Keyed {
    pub token: u64,
    pub auth: Authenticator,
    pub peer_rate_hz: f64,
}

#[derive(Debug, Default)]
struct Slots {
    current: Option<Keyed>,
    previous: Option<Keyed>,
}

/// The keys of a site. Installing a session bumps a generation counter the
/// readers check without a lock; they take the lock only on a change.
/// No loop thread touches this: the publisher's pump task and Zenoh's
/// subscriber callback do.
#[derive(Debug, Default)]
pub struct SessionKeys {
    generation: AtomicU64,
    slots: Mutex<Slots>,
}

impl SessionKeys {
    pub fn new() -> Self {
        Self::default()
    }

    /// Keys with session `token` already installed (benches, tests, and
    /// tools that share a key by other means).
    pub fn keyed(token: u64, key: &SessionKey, peer_rate_hz: f64) -> std::sync::Arc<Self> {
        let k = std::sync::Arc::new(Self::new());
        k.install(token, key, peer_rate_hz);
        k
    }

    fn lock(&self) -> MutexGuard<'_, Slots> {
        self.slots.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Session `token` with `key` is now current; the one before becomes
    /// the previous, the one before that is forgotten.
    pub fn install(&self, token: u64, key: &SessionKey, peer_rate_hz: f64) {
        let mut s = self.lock();
        let keyed = Keyed {
            token,
            auth: Authenticator::new(key),
            peer_rate_hz,
        };
        if s.current.as_ref().is_some_and(|c| c.token == token) {
            s.current = Some(keyed);
        } else {
            s.previous = s.current.replace(keyed);
        }
        self.generation.fetch_add(1, Ordering::Release);
    }

    /// Changes with every [`SessionKeys::install`].
    pub fn generation(&self) -> u64 {
        self.generation.load(Ordering::Acquire)
    }

    /// (generation, current, previous).
    pub fn snapshot(&self) -> (u64, Option<Keyed>, Option<Keyed>) {
        let s = self.lock();
        (self.generation(), s.current.clone(), s.previous.clone())
    }

    /// The key of session `token`, if it is the current or the previous one.
    pub fn for_token(&self, token: u64) -> Option<Authenticator> {
        let s = self.lock();
        let of = |k: &Option<Keyed>| {
            k.as_ref()
                .filter(|k| k.token == token)
                .map(|k| k.auth.clone())
        };
        of(&s.current).or_else(|| of(&s.previous))
    }

    /// The current session's token and key.
    pub fn current(&self) -> Option<Keyed> {
        self.lock().current.clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use teleop_common::protocol::auth::Domain;

    /// A session as a handshake makes one: a token and the key agreed
    /// from two fresh secrets.
    fn fresh_session() -> (u64, SessionKey) {
        let (c, s) = (fresh_key_secret().unwrap(), fresh_key_secret().unwrap());
        let token = fresh_token().unwrap();
        let key = c
            .session_key(&s.share(), &c.share(), &s.share(), token)
            .unwrap();
        (token, key)
    }

    #[test]
    fn fresh_sessions_differ_and_keys_rotate_through_two_slots() {
        let (t1, k1) = fresh_session();
        let (t2, k2) = fresh_session();
        assert!(t1 != 0 && t2 != 0 && t1 != t2);
        assert!(k1 != k2 && !k1.is_zero());
        let keys = SessionKeys::new();
        let g0 = keys.generation();
        keys.install(t1, &k1, 1000.0);
        keys.install(t2, &k2, 1000.0);
        assert!(keys.generation() > g0);
        let tag = Authenticator::new(&k1).tag(Domain::MasterState, b"m");
        assert!(keys
            .for_token(t1)
            .unwrap()
            .verify(Domain::MasterState, b"m", &tag));
        assert_eq!(keys.current().unwrap().token, t2);
        let (t3, k3) = fresh_session();
        keys.install(t3, &k3, 1000.0);
        assert!(keys.for_token(t1).is_none(), "only two sessions are kept");
        assert!(keys.for_token(t2).is_some() && keys.for_token(t3).is_some());
    }
}
