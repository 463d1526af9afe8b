//! The one codec of the wire protocol: bincode 2 (serde), standard
//! configuration (little endian, varint), a hard size limit, no trailing
//! bytes, and [`Validate`] after decoding and before encoding.
//!
//! This is the only file that names bincode: changing the encoding is a
//! change here plus a bump of `PROTOCOL_VERSION`.

use super::auth::{AuthError, Authenticator, Domain, TAG_BYTES};
use super::validate::{Validate, ValidationError};
use bincode::config::{Configuration, Limit, LittleEndian, Varint};
use serde::de::DeserializeOwned;
use serde::Serialize;

/// Largest encoded message accepted or produced [bytes]. State messages are
/// ~60-90 bytes; a refusal with suggestions stays well below.
pub const MAX_MESSAGE_BYTES: usize = 4096;

/// Largest authenticated frame: a message and its tag [bytes].
pub const MAX_FRAME_BYTES: usize = MAX_MESSAGE_BYTES + TAG_BYTES;

type WireConfig = Configuration<LittleEndian, Varint, Limit<MAX_MESSAGE_BYTES>>;

const fn wire_config() -> WireConfig {
    bincode::config::standard().with_limit::<MAX_MESSAGE_BYTES>()
}

/// Why a payload was not turned into a message (or a message into bytes).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CodecError {
    #[error("empty payload")]
    Empty,
    #[error("payload of {len} bytes exceeds the {max}-byte limit")]
    TooLarge { len: usize, max: usize },
    #[error("malformed payload: {0}")]
    Malformed(String),
    #[error("{trailing} unexpected bytes after a {consumed}-byte message")]
    TrailingBytes { consumed: usize, trailing: usize },
    #[error("invalid message: {0}")]
    Invalid(#[from] ValidationError),
    #[error("cannot encode: {0}")]
    Encode(String),
}

/// Decode one message of type `T` from a whole payload, then validate it.
pub fn decode<T: DeserializeOwned + Validate>(bytes: &[u8]) -> Result<T, CodecError> {
    if bytes.is_empty() {
        return Err(CodecError::Empty);
    }
    if bytes.len() > MAX_MESSAGE_BYTES {
        return Err(CodecError::TooLarge {
            len: bytes.len(),
            max: MAX_MESSAGE_BYTES,
        });
    }
    let (msg, consumed): (T, usize) = bincode::serde::decode_from_slice(bytes, wire_config())
        .map_err(|e| CodecError::Malformed(e.to_string()))?;
    if consumed != bytes.len() {
        return Err(CodecError::TrailingBytes {
            consumed,
            trailing: bytes.len() - consumed,
        });
    }
    msg.validate()?;
    Ok(msg)
}

/// Why an authenticated frame was not turned into a message.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum FrameError {
    /// Larger than [`MAX_FRAME_BYTES`]: refused before anything else.
    #[error("frame of {len} bytes exceeds the {max}-byte limit")]
    TooLarge { len: usize, max: usize },
    /// Not tagged with this session's key (checked before decoding).
    #[error("{0}")]
    Auth(#[from] AuthError),
    /// Authentic but unusable: a bug of the sender.
    #[error("{0}")]
    Codec(#[from] CodecError),
}

/// Check the tag of a `domain` frame under `auth`, then decode and
/// validate its message: nothing of an unauthenticated frame is read.
pub fn decode_sealed<T: DeserializeOwned + Validate>(
    frame: &[u8],
    auth: &Authenticator,
    domain: Domain,
) -> Result<T, FrameError> {
    if frame.len() > MAX_FRAME_BYTES {
        return Err(FrameError::TooLarge {
            len: frame.len(),
            max: MAX_FRAME_BYTES,
        });
    }
    let bytes = auth.open(domain, frame)?;
    Ok(decode(bytes)?)
}

/// The protocol version at the start of a payload whose first field is a
/// `u16` version (a [`super::messages::HandshakeRequest`]), even if the rest
/// does not decode: lets a server answer `VersionMismatch` rather than
/// `BadRequest` to a client of another version.
pub fn peek_protocol_version(bytes: &[u8]) -> Option<u16> {
    bincode::serde::decode_from_slice::<u16, _>(bytes, wire_config())
        .ok()
        .map(|(v, _)| v)
}

/// Encodes into one buffer of [`MAX_FRAME_BYTES`] allocated once, so
/// encoding (and tagging) on the hot path does not allocate.
pub struct Encoder {
    buf: Box<[u8]>,
}

impl Default for Encoder {
    fn default() -> Self {
        Self::new()
    }
}

impl Encoder {
    pub fn new() -> Self {
        Self {
            buf: vec![0; MAX_FRAME_BYTES].into_boxed_slice(),
        }
    }

    /// Validate and encode `msg`; the bytes are valid until the next call.
    pub fn encode<T: Serialize + Validate>(&mut self, msg: &T) -> Result<&[u8], CodecError> {
        let n = self.encode_len(msg)?;
        Ok(&self.buf[..n])
    }

    /// Validate, encode and tag `msg` as a `domain` frame under `auth`.
    pub fn encode_sealed<T: Serialize + Validate>(
        &mut self,
        msg: &T,
        auth: &Authenticator,
        domain: Domain,
    ) -> Result<&[u8], CodecError> {
        let n = self.encode_len(msg)?;
        // The buffer keeps TAG_BYTES beyond the largest message.
        let end = auth
            .seal_in_place(domain, &mut self.buf, n)
            .ok_or_else(|| CodecError::Encode("no room for the tag".into()))?;
        Ok(&self.buf[..end])
    }

    fn encode_len<T: Serialize + Validate>(&mut self, msg: &T) -> Result<usize, CodecError> {
        msg.validate()?;
        bincode::serde::encode_into_slice(msg, &mut self.buf[..MAX_MESSAGE_BYTES], wire_config())
            .map_err(|e| match e {
                bincode::error::EncodeError::UnexpectedEnd => CodecError::TooLarge {
                    len: MAX_MESSAGE_BYTES + 1,
                    max: MAX_MESSAGE_BYTES,
                },
                other => CodecError::Encode(other.to_string()),
            })
    }
}

/// Validate and encode `msg` into a new vector (off the hot path).
pub fn encode_to_vec<T: Serialize + Validate>(msg: &T) -> Result<Vec<u8>, CodecError> {
    Encoder::new().encode(msg).map(<[u8]>::to_vec)
}

#[cfg(test)]
mod tests {
    use super::super::link::{LinkSummary, LoopTimingSummary};
    use super::super::messages::*;
    use super::*;
    use crate::control::filter::FilterSpec;
    use rand::{Rng, RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    fn header(seq: u64) -> Header {
        Header {
            seq,
            sent_at_s: 12.345_678,
            sent_at_unix_s: Some(1.8e9 + 0.25),
            echo_peer_sent_at_s: Some(3.25),
            echo_hold_s: 87e-6,
        }
    }

    fn master() -> MasterState {
        MasterState {
            header: header(7),
            session_token: 0xDEAD_BEEF_0123_4567,
            energy: PortEnergy::default(),
            theta_rad: 0.75,
            theta_dot_rad_s: -1.5,
            theta_ddot_rad_s2: 120.0,
            operator_force_n: 2.5,
        }
    }

    fn slave() -> SlaveState {
        SlaveState {
            header: Header {
                echo_peer_sent_at_s: None,
                echo_hold_s: 0.0,
                ..header(u64::MAX)
            },
            session_token: 42,
            position_m: 23.5e-6,
            reference_m: 24e-6,
            force_n: -1.2e-3,
            voltage_v: 61.0,
            sliding_s: 1e-4,
            pest_n: -0.3,
            server_state: ServerState::Hold,
            hold_cause: Some(HoldCause::DelayAboveCertified),
            energy: PortEnergy::default(),
        }
    }

    fn request() -> HandshakeRequest {
        HandshakeRequest {
            protocol_version: PROTOCOL_VERSION,
            client_id: "op-1".into(),
            master: MasterImpedance {
                inertia_kg_m2: 2e-5,
                damping_n_m_s_per_rad: 9e-5,
                stiffness_n_m_per_rad: 0.0,
                lever_arm_m: 0.15,
            },
            plant: MasterPlant {
                inertia_kg_m2: 3.5e-5,
                damping_n_m_s_per_rad: 0.0023,
                stiffness_n_m_per_rad: 0.0,
            },
            velocity_cutoff_hz: 500.0,
            position_scale_m_per_rad: 1e-4 / std::f64::consts::PI,
            force_scale: 400.0,
            force_filter: FilterSpec {
                order: 2,
                cutoff_hz: 30.0,
            },
            link_rate_hz: 10_000.0,
            master_rate_hz: 10_000.0,
            declared_delay_bound_s: 0.4,
            measured_rtt_p99_s: Some(150e-6),
            allow_unstable: false,
            session_proof: Some(SessionProof {
                token: 7,
                counter: 3,
                tag: [0xA5; crate::protocol::auth::TAG_BYTES],
            }),
            passivity_mode: PassivityMode::Tdpa,
            key_share: crate::protocol::auth::KeyShare([0x3C; 32]),
        }
    }

    fn accept() -> HandshakeReply {
        HandshakeReply::Accept(HandshakeAccept {
            session_token: 99,
            key_share: crate::protocol::auth::KeyShare([7; 32]),
            server_id: "5e1f".into(),
            slave: SlaveImpedance {
                mass_kg: 0.8,
                damping_n_s_per_m: 5.0,
                stiffness_n_per_m: 1e5,
            },
            position_filter: FilterSpec::NONE,
            slave_rate_hz: 10_000.0,
            link_rate_hz: 10_000.0,
            certified_delay_s: 0.01,
            watchdog_s: 0.02,
            eta_min: 1.02,
            max_delay_s: Some(0.012),
            measured_rtt_p99_s: None,
            guarantee: Guarantee::PassivityLayer,
            checked_delay_s: 0.0002,
        })
    }

    fn refusals() -> Vec<HandshakeReply> {
        vec![
            HandshakeReply::Refuse(Refusal::VersionMismatch {
                server: 1,
                client: 2,
            }),
            HandshakeReply::Refuse(Refusal::Busy {
                holder: "op-2".into(),
            }),
            HandshakeReply::Refuse(Refusal::Unstable {
                eta_min: -0.98,
                omega_at_min_rad_s: Some(1.3e4),
                max_delay_s: Some(1e-5),
                certified_delay_s: 0.4,
                failed_condition: "eta(w) >= 1 for all w > 0".into(),
                suggestions: vec!["raise master damping b̄m".into(), "lower k̄s".into()],
            }),
            HandshakeReply::Refuse(Refusal::BadRequest("client_id is empty".into())),
            HandshakeReply::Refuse(Refusal::PassivityMismatch {
                client: PassivityMode::Tdpa,
                server: PassivityMode::Off,
            }),
            HandshakeReply::Refuse(Refusal::NotSeen {
                what: "the liveliness token at teleop/@v6/rig/alive/client/op".into(),
            }),
        ]
    }

    fn status() -> Status {
        Status {
            side: Side::Server,
            id: "stage-a".into(),
            time_s: 10.0,
            state: PeerState::Engaged,
            hold_cause: None,
            peer: Some("op-1".into()),
            loop_timing: LoopTimingSummary {
                nominal_period_s: 1e-4,
                ticks: 10,
                period_p50_s: Some(1e-4),
                ..Default::default()
            },
            link: LinkSummary {
                accepted: 9,
                rtt_p99_s: Some(2e-4),
                ..Default::default()
            },
            certified_delay_s: Some(0.01),
            driver: Some("sim".into()),
            message: Some("ok".into()),
            recording: None,
            passivity: None,
        }
    }

    /// Encode, decode, compare; return the bytes for the garbage tests.
    fn round_trip<T>(msg: &T) -> Vec<u8>
    where
        T: Serialize + DeserializeOwned + Validate + PartialEq + std::fmt::Debug,
    {
        let bytes = encode_to_vec(msg).unwrap();
        let back: T = decode(&bytes).unwrap();
        assert_eq!(&back, msg);
        bytes
    }

    #[test]
    fn a_status_without_the_driver_field_still_reads_as_json() {
        // The status travels as JSON: one from a sender that predates the
        // `driver` field reads as `None`; one with it keeps it.
        let mut v = serde_json::to_value(status()).unwrap();
        assert_eq!(v["driver"], "sim");
        v.as_object_mut().unwrap().remove("driver");
        let old: Status = serde_json::from_value(v).unwrap();
        assert_eq!(old.driver, None);
        assert_eq!(old.id, status().id);
        let new: Status = serde_json::from_str(&serde_json::to_string(&status()).unwrap()).unwrap();
        assert_eq!(new, status());
        // A driver name is text like any other: no control characters.
        let bad = Status {
            driver: Some("sim\n".into()),
            ..status()
        };
        assert!(bad.validate().is_err());
        // Likewise `recording`, added the same way.
        let mut v = serde_json::to_value(status()).unwrap();
        v.as_object_mut().unwrap().remove("recording");
        assert_eq!(serde_json::from_value::<Status>(v).unwrap(), status());
        let stopped = Status {
            recording: Some("recording stopped: no space left on device".into()),
            ..status()
        };
        assert!(stopped.validate().is_ok());
        let bad = Status {
            recording: Some("x".repeat(crate::protocol::messages::MAX_TEXT_LEN + 1)),
            ..status()
        };
        assert!(bad.validate().is_err());
        // And `passivity`: absent reads as None; a NaN energy is refused.
        let mut v = serde_json::to_value(status()).unwrap();
        v.as_object_mut().unwrap().remove("passivity");
        assert_eq!(serde_json::from_value::<Status>(v).unwrap(), status());
        let mut layer = PassivityState::default();
        layer.figures.dissipated_j = 1e-6;
        layer.drift_m = Some(-2e-6);
        let on = Status {
            passivity: Some(layer),
            ..status()
        };
        assert!(on.validate().is_ok());
        layer.figures.peer.in_j = f64::NAN;
        let bad = Status {
            passivity: Some(layer),
            ..status()
        };
        assert!(bad.validate().is_err());
    }

    #[test]
    fn every_message_round_trips() {
        round_trip(&master());
        round_trip(&slave());
        round_trip(&request());
        round_trip(&accept());
        for r in refusals() {
            round_trip(&r);
        }
        round_trip(&Probe {
            id: 3,
            sent_at_s: 1.5,
        });
        round_trip(&ProbeReply {
            id: 3,
            echo_sent_at_s: 1.5,
        });
        round_trip(&status());
    }

    #[test]
    fn a_sealed_state_decodes_only_with_its_key_and_stream() {
        use crate::protocol::auth::{Authenticator, Domain, SessionKey, TAG_BYTES};
        let a = Authenticator::new(&SessionKey::from_bytes([3; 32]));
        let b = Authenticator::new(&SessionKey::from_bytes([4; 32]));
        let mut enc = Encoder::new();
        let frame = enc
            .encode_sealed(&master(), &a, Domain::MasterState)
            .unwrap()
            .to_vec();
        assert_eq!(
            frame.len(),
            encode_to_vec(&master()).unwrap().len() + TAG_BYTES
        );
        assert_eq!(
            decode_sealed::<MasterState>(&frame, &a, Domain::MasterState).unwrap(),
            master()
        );
        assert!(matches!(
            decode_sealed::<MasterState>(&frame, &b, Domain::MasterState),
            Err(FrameError::Auth(_))
        ));
        assert!(matches!(
            decode_sealed::<MasterState>(&frame, &a, Domain::SlaveState),
            Err(FrameError::Auth(_))
        ));
        // An unsealed message is no frame; an oversize one is refused first.
        let plain = encode_to_vec(&master()).unwrap();
        assert!(decode_sealed::<MasterState>(&plain, &a, Domain::MasterState).is_err());
        let big = vec![0u8; MAX_FRAME_BYTES + 1];
        assert!(matches!(
            decode_sealed::<MasterState>(&big, &a, Domain::MasterState),
            Err(FrameError::TooLarge { .. })
        ));
        // Every bit flip of the frame is refused by the tag.
        for i in 0..frame.len() {
            let mut f = frame.clone();
            f[i] ^= 0x10;
            assert!(decode_sealed::<MasterState>(&f, &a, Domain::MasterState).is_err());
        }
    }

    #[test]
    fn state_messages_are_small() {
        let m = encode_to_vec(&master()).unwrap();
        let s = encode_to_vec(&slave()).unwrap();
        // Protocol 4 added the ports' two energies (16 bytes) to each.
        assert!(m.len() <= 112, "MasterState is {} bytes", m.len());
        assert!(s.len() <= 112, "SlaveState is {} bytes", s.len());
    }

    #[test]
    fn reusable_encoder_matches_encode_to_vec() {
        let mut enc = Encoder::new();
        let a = enc.encode(&master()).unwrap().to_vec();
        assert_eq!(a, encode_to_vec(&master()).unwrap());
        let b = enc.encode(&slave()).unwrap().to_vec();
        assert_eq!(b, encode_to_vec(&slave()).unwrap());
    }

    #[test]
    fn nan_and_inf_are_rejected_naming_the_field() {
        let mut m = master();
        m.theta_dot_rad_s = f64::NAN;
        // Encoding refuses it ...
        match encode_to_vec(&m) {
            Err(CodecError::Invalid(e)) => assert_eq!(e.field, "theta_dot_rad_s"),
            other => panic!("{other:?}"),
        }
        // ... and so does decoding, if a peer sends it anyway.
        let raw = bincode::serde::encode_to_vec(m, wire_config()).unwrap();
        match decode::<MasterState>(&raw) {
            Err(CodecError::Invalid(e)) => {
                assert_eq!(e.field, "theta_dot_rad_s");
                assert!(e.to_string().contains("NaN"), "{e}");
            }
            other => panic!("{other:?}"),
        }
        let mut s = slave();
        s.header.sent_at_s = f64::INFINITY;
        let raw = bincode::serde::encode_to_vec(s, wire_config()).unwrap();
        match decode::<SlaveState>(&raw) {
            Err(CodecError::Invalid(e)) => assert_eq!(e.field, "header.sent_at_s"),
            other => panic!("{other:?}"),
        }
        let mut r = request();
        r.master.inertia_kg_m2 = 0.0;
        assert!(
            matches!(encode_to_vec(&r), Err(CodecError::Invalid(e)) if e.field == "master.inertia_kg_m2")
        );
        let mut r = request();
        r.force_filter.cutoff_hz = 6000.0;
        assert!(
            matches!(encode_to_vec(&r), Err(CodecError::Invalid(e)) if e.field == "force_filter.cutoff_hz")
        );
        let mut r = request();
        r.client_id = "a/b".into();
        assert!(matches!(encode_to_vec(&r), Err(CodecError::Invalid(e)) if e.field == "client_id"));
    }

    #[test]
    fn out_of_range_values_are_rejected() {
        let mut s = slave();
        s.position_m = 3.0; // a 3 m piezo stroke is corruption
        let raw = bincode::serde::encode_to_vec(s, wire_config()).unwrap();
        assert!(
            matches!(decode::<SlaveState>(&raw), Err(CodecError::Invalid(e)) if e.field == "position_m")
        );
        let mut h = header(1);
        h.echo_hold_s = -1e-3;
        let m = MasterState {
            header: h,
            ..master()
        };
        assert!(
            matches!(encode_to_vec(&m), Err(CodecError::Invalid(e)) if e.field == "header.echo_hold_s")
        );
    }

    #[test]
    fn trailing_oversized_and_empty_payloads_are_rejected() {
        let mut bytes = encode_to_vec(&master()).unwrap();
        let n = bytes.len();
        bytes.push(0);
        assert_eq!(
            decode::<MasterState>(&bytes),
            Err(CodecError::TrailingBytes {
                consumed: n,
                trailing: 1
            })
        );
        let big = vec![0u8; MAX_MESSAGE_BYTES + 1];
        assert!(matches!(
            decode::<MasterState>(&big),
            Err(CodecError::TooLarge { .. })
        ));
        assert_eq!(decode::<MasterState>(&[]), Err(CodecError::Empty));
        // A string length prefix claiming more than the limit is refused
        // without allocating it: 0xFC = u32 varint follows.
        let mut claim = vec![1u8]; // protocol_version = 1
        claim.extend_from_slice(&[0xFC, 0xFF, 0xFF, 0xFF, 0x7F]);
        assert!(decode::<HandshakeRequest>(&claim).is_err());
        // An oversized message cannot be encoded either.
        let mut r = refusals().remove(2);
        if let HandshakeReply::Refuse(Refusal::Unstable { suggestions, .. }) = &mut r {
            *suggestions = vec!["x".repeat(MAX_TEXT_LEN); MAX_SUGGESTIONS];
        }
        assert!(matches!(
            encode_to_vec(&r),
            Err(CodecError::TooLarge { .. })
        ));
    }

    #[test]
    fn every_truncation_of_every_message_is_an_error() {
        let all: Vec<(&str, Vec<u8>)> = vec![
            ("master", encode_to_vec(&master()).unwrap()),
            ("slave", encode_to_vec(&slave()).unwrap()),
            ("request", encode_to_vec(&request()).unwrap()),
            ("accept", encode_to_vec(&accept()).unwrap()),
            ("refusal", encode_to_vec(&refusals()[2]).unwrap()),
            ("status", encode_to_vec(&status()).unwrap()),
        ];
        for (name, bytes) in &all {
            for cut in 0..bytes.len() {
                let short = &bytes[..cut];
                let ok = match *name {
                    "master" => decode::<MasterState>(short).is_ok(),
                    "slave" => decode::<SlaveState>(short).is_ok(),
                    "request" => decode::<HandshakeRequest>(short).is_ok(),
                    "accept" | "refusal" => decode::<HandshakeReply>(short).is_ok(),
                    _ => decode::<Status>(short).is_ok(),
                };
                assert!(!ok, "{name} truncated to {cut} bytes decoded");
            }
        }
    }

    #[test]
    fn random_garbage_never_panics_and_rarely_decodes() {
        let mut rng = ChaCha8Rng::seed_from_u64(2009);
        let valid = [
            encode_to_vec(&master()).unwrap(),
            encode_to_vec(&slave()).unwrap(),
            encode_to_vec(&request()).unwrap(),
            encode_to_vec(&refusals()[2]).unwrap(),
        ];
        let mut noise_decoded = 0usize;
        for i in 0..20_000 {
            let bytes: Vec<u8> = if i % 2 == 0 {
                let len = rng.random_range(0..200usize);
                let mut b = vec![0u8; len];
                rng.fill_bytes(&mut b);
                b
            } else {
                // Bit flips in a valid message: nastier than pure noise.
                let mut b = valid[rng.random_range(0..valid.len())].clone();
                for _ in 0..rng.random_range(1..4) {
                    let k = rng.random_range(0..b.len());
                    b[k] ^= 1 << rng.random_range(0..8);
                }
                b
            };
            // Each decode must return, Ok or Err; anything Ok must be valid.
            if let Ok(m) = decode::<MasterState>(&bytes) {
                assert!(m.validate().is_ok());
                noise_decoded += usize::from(i % 2 == 0);
            }
            if let Ok(s) = decode::<SlaveState>(&bytes) {
                assert!(s.validate().is_ok());
            }
            let _ = decode::<HandshakeRequest>(&bytes);
            let _ = decode::<HandshakeReply>(&bytes);
            let _ = decode::<Status>(&bytes);
        }
        // Flipped bits in f64 payloads often still decode: that is why the
        // ranges and the session token exist. Pure noise almost never does.
        assert!(
            noise_decoded <= 10,
            "{noise_decoded} of 10000 noise payloads decoded"
        );
    }

    #[test]
    fn peek_reads_the_version_of_a_foreign_request() {
        let mut r = request();
        r.protocol_version = 7;
        let mut bytes = encode_to_vec(&r).unwrap();
        bytes.truncate(bytes.len() / 2); // another layout: rest unreadable
        assert!(decode::<HandshakeRequest>(&bytes).is_err());
        assert_eq!(peek_protocol_version(&bytes), Some(7));
        assert_eq!(peek_protocol_version(&[]), None);
    }

    #[test]
    fn refusal_reads_well() {
        let text = match &refusals()[2] {
            HandshakeReply::Refuse(r) => r.to_string(),
            _ => unreachable!(),
        };
        assert!(text.contains("400.000 ms"), "{text}");
        assert!(text.contains("eta_min = -0.9800"), "{text}");
        assert!(text.contains("at most 0.010 ms"), "{text}");
        assert!(text.contains("\n  - raise master damping"), "{text}");
        let busy = Refusal::Busy {
            holder: "op-2".into(),
        }
        .to_string();
        assert!(busy.contains("\"op-2\""), "{busy}");
    }
}
