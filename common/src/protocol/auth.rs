//! Message authentication (DESIGN §8.4): every state message and operator
//! command carries HMAC-SHA-256, truncated to 128 bits (RFC 2104, RFC 4868),
//! over its encoded bytes under the session's key. The key is drawn fresh
//! for each session by the server and handed to the client in the
//! handshake's Accept (a query reply: it reaches only the querier).
//!
//! What it buys: a party on the Zenoh network that has read every message
//! (and so knows the session token and the sequence numbers) cannot make a
//! message the other side accepts, nor turn one stream's message into the
//! other's (each stream has its own [`Domain`]). Replays carry valid tags:
//! the sequence filter drops them (`link::seq`). The cryptography is
//! RustCrypto's; nothing here is more than framing.
//!
//! The frame is `message bytes || tag`: the tag is checked over the whole
//! message before the message is decoded.

use hmac::{Hmac, Mac};
use serde::{Deserialize, Serialize};
use sha2::Sha256;
use std::fmt;

/// Length of a session key [bytes] (HMAC-SHA-256's block-size-safe 256 bits).
pub const SESSION_KEY_BYTES: usize = 32;
/// Length of the tag appended to every authenticated message [bytes].
pub const TAG_BYTES: usize = 16;

/// A session's secret. Its `Debug` never shows the bytes, so a log line or
/// a panic message cannot leak it; nothing else prints it.
#[derive(Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct SessionKey([u8; SESSION_KEY_BYTES]);

impl SessionKey {
    /// The key from bytes drawn by a CSPRNG (the server draws them: this
    /// crate does no I/O).
    pub fn from_bytes(bytes: [u8; SESSION_KEY_BYTES]) -> Self {
        Self(bytes)
    }

    pub fn as_bytes(&self) -> &[u8; SESSION_KEY_BYTES] {
        &self.0
    }

    /// Whether every byte is zero: no CSPRNG gives that, a bug or an
    /// uninitialised key does.
    pub fn is_zero(&self) -> bool {
        self.0.iter().all(|b| *b == 0)
    }
}

impl fmt::Debug for SessionKey {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("SessionKey(<secret>)")
    }
}

/// What an authenticated payload is: the tag covers this label too, so a
/// valid message of one kind is no valid message of another.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Domain {
    MasterState,
    SlaveState,
    OperatorCommand,
    /// A handshake that proves it holds the current session's key.
    HandshakeProof,
}

impl Domain {
    fn label(self) -> &'static [u8] {
        match self {
            Domain::MasterState => b"teleop/v3/master-state\0",
            Domain::SlaveState => b"teleop/v3/slave-state\0",
            Domain::OperatorCommand => b"teleop/v3/operator-command\0",
            Domain::HandshakeProof => b"teleop/v3/handshake-proof\0",
        }
    }
}

/// Why an authenticated payload was not opened.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum AuthError {
    #[error("payload of {len} bytes is too short to carry a {TAG_BYTES}-byte tag")]
    TooShort { len: usize },
    #[error("the tag does not match: not made with this session's key")]
    BadTag,
}

/// A session key ready to tag and check: the keyed HMAC state is computed
/// once, each message then costs a clone and the hash of its bytes.
#[derive(Clone)]
pub struct Authenticator {
    keyed: Hmac<Sha256>,
}

impl fmt::Debug for Authenticator {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("Authenticator(<secret>)")
    }
}

impl Authenticator {
    pub fn new(key: &SessionKey) -> Self {
        Self {
            // HMAC takes a key of any length: this cannot fail.
            keyed: Hmac::<Sha256>::new_from_slice(key.as_bytes())
                .expect("HMAC accepts a key of any length"),
        }
    }

    fn mac(&self, domain: Domain, bytes: &[u8]) -> Hmac<Sha256> {
        let mut m = self.keyed.clone();
        m.update(domain.label());
        m.update(bytes);
        m
    }

    /// The tag of `bytes` as a `domain` message.
    pub fn tag(&self, domain: Domain, bytes: &[u8]) -> [u8; TAG_BYTES] {
        let full = self.mac(domain, bytes).finalize().into_bytes();
        let mut t = [0u8; TAG_BYTES];
        t.copy_from_slice(&full[..TAG_BYTES]);
        t
    }

    /// Whether `tag` is the tag of `bytes` (constant time).
    pub fn verify(&self, domain: Domain, bytes: &[u8], tag: &[u8]) -> bool {
        tag.len() == TAG_BYTES && self.mac(domain, bytes).verify_truncated_left(tag).is_ok()
    }

    /// Append the tag of `buf[..len]` at `buf[len..]`; the frame's length,
    /// or `None` if `buf` has no room for it.
    pub fn seal_in_place(&self, domain: Domain, buf: &mut [u8], len: usize) -> Option<usize> {
        let end = len.checked_add(TAG_BYTES)?;
        if end > buf.len() {
            return None;
        }
        let t = self.tag(domain, &buf[..len]);
        buf[len..end].copy_from_slice(&t);
        Some(end)
    }

    /// `bytes || tag`, in a new vector (off the hot path).
    pub fn seal_to_vec(&self, domain: Domain, bytes: &[u8]) -> Vec<u8> {
        let mut v = Vec::with_capacity(bytes.len() + TAG_BYTES);
        v.extend_from_slice(bytes);
        v.extend_from_slice(&self.tag(domain, bytes));
        v
    }

    /// The message bytes of a `domain` frame whose tag checks out.
    pub fn open<'a>(&self, domain: Domain, frame: &'a [u8]) -> Result<&'a [u8], AuthError> {
        let (bytes, tag) = split_frame(frame)?;
        if self.verify(domain, bytes, tag) {
            Ok(bytes)
        } else {
            Err(AuthError::BadTag)
        }
    }
}

/// `frame` as (message bytes, tag), without checking the tag.
pub fn split_frame(frame: &[u8]) -> Result<(&[u8], &[u8]), AuthError> {
    if frame.len() <= TAG_BYTES {
        return Err(AuthError::TooShort { len: frame.len() });
    }
    Ok(frame.split_at(frame.len() - TAG_BYTES))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn key(b: u8) -> SessionKey {
        SessionKey::from_bytes([b; SESSION_KEY_BYTES])
    }

    #[test]
    fn hmac_sha256_matches_rfc_4231_test_case_2() {
        // RFC 4231 4.3: key "Jefe", data "what do ya want for nothing?".
        let mut m = Hmac::<Sha256>::new_from_slice(b"Jefe").unwrap();
        m.update(b"what do ya want for nothing?");
        let out = m.finalize().into_bytes();
        assert_eq!(
            out[..TAG_BYTES],
            [
                0x5b, 0xdc, 0xc1, 0x46, 0xbf, 0x60, 0x75, 0x4e, 0x6a, 0x04, 0x24, 0x26, 0x08, 0x95,
                0x75, 0xc7
            ]
        );
    }

    #[test]
    fn a_sealed_frame_opens_only_with_its_key_and_domain() {
        let a = Authenticator::new(&key(1));
        let frame = a.seal_to_vec(Domain::MasterState, b"hello");
        assert_eq!(frame.len(), 5 + TAG_BYTES);
        assert_eq!(a.open(Domain::MasterState, &frame), Ok(&b"hello"[..]));
        // Another key, another domain, a flipped bit anywhere: refused.
        let b = Authenticator::new(&key(2));
        assert_eq!(b.open(Domain::MasterState, &frame), Err(AuthError::BadTag));
        assert_eq!(a.open(Domain::SlaveState, &frame), Err(AuthError::BadTag));
        for i in 0..frame.len() {
            for bit in 0..8 {
                let mut f = frame.clone();
                f[i] ^= 1 << bit;
                assert_eq!(a.open(Domain::MasterState, &f), Err(AuthError::BadTag));
            }
        }
        // Truncations never open.
        for cut in 0..frame.len() {
            assert!(a.open(Domain::MasterState, &frame[..cut]).is_err(), "{cut}");
        }
    }

    #[test]
    fn seal_in_place_matches_seal_to_vec_and_needs_room() {
        let a = Authenticator::new(&key(7));
        let mut buf = [0u8; 64];
        buf[..3].copy_from_slice(b"abc");
        let n = a.seal_in_place(Domain::SlaveState, &mut buf, 3).unwrap();
        assert_eq!(&buf[..n], &a.seal_to_vec(Domain::SlaveState, b"abc")[..]);
        let mut small = [0u8; 10];
        assert_eq!(a.seal_in_place(Domain::SlaveState, &mut small, 3), None);
    }

    #[test]
    fn no_debug_output_shows_a_key() {
        let k = key(0xAB);
        let text = format!("{k:?} {:?}", Authenticator::new(&k));
        assert!(!text.to_lowercase().contains("ab"), "{text}");
        assert!(!text.contains("171"), "{text}");
        assert!(key(0).is_zero() && !k.is_zero());
    }
}
