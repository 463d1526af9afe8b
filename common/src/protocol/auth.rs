//! Message authentication (DESIGN §8.4): every state message and operator
//! command carries HMAC-SHA-256, truncated to 128 bits (RFC 2104, RFC 4868),
//! over its encoded bytes under the session's key. The key is agreed
//! afresh for each session and never sent: each side draws an X25519
//! secret (RFC 7748) for the handshake, sends its public share (the client
//! in the request, the server in the Accept), and both derive the key
//! from the shared secret with HKDF-SHA-256 (RFC 5869), eq. 8.6. A party
//! that has read the request and the Accept cannot derive it; so the
//! server may answer a repeated request with the same Accept (a lost one).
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

use hkdf::Hkdf;
use hmac::{Hmac, Mac};
use serde::{Deserialize, Serialize};
use sha2::Sha256;
use std::fmt;
use x25519_dalek::{PublicKey, StaticSecret};

/// Length of a key share and of the secret behind it [bytes] (X25519).
pub const KEY_SHARE_BYTES: usize = 32;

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

/// One side's public half of the key agreement: an X25519 public key.
/// It is sent in the clear; alone it gives nothing away.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub struct KeyShare(pub [u8; KEY_SHARE_BYTES]);

impl KeyShare {
    /// Whether every byte is zero: no secret has this share; a request
    /// built without one has.
    pub fn is_zero(&self) -> bool {
        self.0.iter().all(|b| *b == 0)
    }
}

/// One side's secret for one handshake: an X25519 scalar made from bytes
/// a CSPRNG drew (the caller draws them: this crate does no I/O). Zeroed
/// when dropped; its `Debug` never shows it.
pub struct KeySecret(StaticSecret);

impl fmt::Debug for KeySecret {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("KeySecret(<secret>)")
    }
}

/// Why no session key came of a key agreement.
#[derive(Debug, Clone, Copy, PartialEq, Eq, thiserror::Error)]
pub enum AgreementError {
    #[error(
        "the peer's key share is a low-order point: the shared secret would be known to anyone"
    )]
    NotContributory,
}

impl KeySecret {
    pub fn from_bytes(bytes: [u8; KEY_SHARE_BYTES]) -> Self {
        Self(StaticSecret::from(bytes))
    }

    /// The public share to send.
    pub fn share(&self) -> KeyShare {
        KeyShare(PublicKey::from(&self.0).to_bytes())
    }

    /// The session key both sides derive (eq. 8.6 in DESIGN §8.4):
    ///
    /// ```text
    /// z   = X25519(own secret, peer's share)
    /// key = HKDF-SHA-256(salt = label, ikm = z,
    ///                    info = client share || server share || token (LE))[0..32]
    /// ```
    ///
    /// The info binds the key to both shares and to the session's token:
    /// an Accept altered on the way gives the client another key, and the
    /// slave states' tags then show it. `peer` is the other side's share;
    /// `client`/`server` name the two shares in the order both use.
    pub fn session_key(
        &self,
        peer: &KeyShare,
        client: &KeyShare,
        server: &KeyShare,
        token: u64,
    ) -> Result<SessionKey, AgreementError> {
        let z = self.0.diffie_hellman(&PublicKey::from(peer.0));
        if !z.was_contributory() {
            return Err(AgreementError::NotContributory);
        }
        let hk = Hkdf::<Sha256>::new(Some(b"teleop/v6/session-key\0"), z.as_bytes());
        let mut info = [0u8; 2 * KEY_SHARE_BYTES + 8];
        info[..KEY_SHARE_BYTES].copy_from_slice(&client.0);
        info[KEY_SHARE_BYTES..2 * KEY_SHARE_BYTES].copy_from_slice(&server.0);
        info[2 * KEY_SHARE_BYTES..].copy_from_slice(&token.to_le_bytes());
        let mut key = [0u8; SESSION_KEY_BYTES];
        // 32 bytes is far below HKDF-SHA-256's 8160-byte limit.
        hk.expand(&info, &mut key)
            .expect("HKDF-SHA-256 gives 32 bytes");
        Ok(SessionKey::from_bytes(key))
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
    #[test]
    fn x25519_matches_rfc_7748_section_6_1() {
        let hex = |s: &str| -> [u8; 32] {
            let v: Vec<u8> = (0..64)
                .step_by(2)
                .map(|i| u8::from_str_radix(&s[i..i + 2], 16).unwrap())
                .collect();
            v.try_into().unwrap()
        };
        let alice = KeySecret::from_bytes(hex(
            "77076d0a7318a57d3c16c17251b26645df4c2f87ebc0992ab177fba51db92c2a",
        ));
        let bob = KeySecret::from_bytes(hex(
            "5dab087e624a8a4b79e17f8b83800ee66f3bb1292618b6fd1c2f8b27ff88e0eb",
        ));
        assert_eq!(
            alice.share().0,
            hex("8520f0098930a754748b7ddcb43ef75a0dbf3a0d26381af4eba4a98eaa9b4e6a")
        );
        assert_eq!(
            bob.share().0,
            hex("de9edb7d7b7dc1b4d35b61c2ece435373f8343c85b78674dadfc7e146f882b4f")
        );
        let z = alice.0.diffie_hellman(&PublicKey::from(bob.share().0));
        assert_eq!(
            *z.as_bytes(),
            hex("4a5d9d5ba4ce2de1728e3bf480350f25e07e21c947d19e3376f09b3c1e161742")
        );
    }

    #[test]
    fn both_sides_derive_one_key_and_no_onlooker_does() {
        let (c, s) = (
            KeySecret::from_bytes([3; 32]),
            KeySecret::from_bytes([9; 32]),
        );
        let (cs, ss) = (c.share(), s.share());
        let at_client = c.session_key(&ss, &cs, &ss, 42).unwrap();
        let at_server = s.session_key(&cs, &cs, &ss, 42).unwrap();
        assert_eq!(at_client, at_server);
        // Another token, swapped shares, or a third secret: another key.
        assert_ne!(c.session_key(&ss, &cs, &ss, 43).unwrap(), at_client);
        assert_ne!(c.session_key(&ss, &ss, &cs, 42).unwrap(), at_client);
        let onlooker = KeySecret::from_bytes([5; 32]);
        assert_ne!(onlooker.session_key(&ss, &cs, &ss, 42).unwrap(), at_client);
        assert_ne!(onlooker.session_key(&cs, &cs, &ss, 42).unwrap(), at_client);
        // A low-order share (here the identity) is refused.
        assert_eq!(
            c.session_key(&KeyShare([0; 32]), &cs, &KeyShare([0; 32]), 42),
            Err(AgreementError::NotContributory)
        );
        assert!(!format!("{c:?}").contains('3'));
    }
}
