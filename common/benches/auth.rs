//! Cost of authenticating one state message (DESIGN §8.4): HMAC-SHA-256/128
//! over the encoded bytes under the session's key, against encoding alone
//! and decoding alone, for the sender (encode + tag) and the receiver
//! (check + decode) of a MasterState and a SlaveState.
//!
//!   cargo bench -p teleop-common --bench auth

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use teleop_common::protocol::auth::{Authenticator, SessionKey};
use teleop_common::protocol::codec::{decode, decode_sealed, Encoder};
use teleop_common::protocol::{
    Header, MasterState, PortEnergy, ServerState, SlaveState, StateMessage,
};

fn header(seq: u64) -> Header {
    Header {
        seq,
        sent_at_s: 1234.5678,
        sent_at_unix_s: Some(1.8e9 + 0.25),
        echo_peer_sent_at_s: Some(1234.5),
        echo_hold_s: 87e-6,
    }
}

fn master() -> MasterState {
    MasterState {
        header: header(123_456),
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
        header: header(123_456),
        session_token: 0xDEAD_BEEF_0123_4567,
        energy: PortEnergy::default(),
        position_m: 23.5e-6,
        reference_m: 24e-6,
        force_n: -1.2e-3,
        voltage_v: 61.0,
        sliding_s: 1e-4,
        pest_n: -0.3,
        server_state: ServerState::Engaged,
        hold_cause: None,
    }
}

fn one<T>(c: &mut Criterion, name: &str, msg: T)
where
    T: serde::Serialize + serde::de::DeserializeOwned + teleop_common::protocol::Validate,
    T: StateMessage + Copy,
{
    let auth = Authenticator::new(&SessionKey::from_bytes([0x5E; 32]));
    let mut enc = Encoder::new();
    c.bench_function(&format!("{name}_encode"), |b| {
        b.iter(|| black_box(enc.encode(black_box(&msg)).unwrap().len()))
    });
    c.bench_function(&format!("{name}_encode_and_tag"), |b| {
        b.iter(|| {
            black_box(
                enc.encode_sealed(black_box(&msg), &auth, T::DOMAIN)
                    .unwrap()
                    .len(),
            )
        })
    });
    let plain = enc.encode(&msg).unwrap().to_vec();
    let frame = enc.encode_sealed(&msg, &auth, T::DOMAIN).unwrap().to_vec();
    c.bench_function(&format!("{name}_decode"), |b| {
        b.iter(|| black_box(decode::<T>(black_box(&plain)).unwrap()))
    });
    c.bench_function(&format!("{name}_check_and_decode"), |b| {
        b.iter(|| black_box(decode_sealed::<T>(black_box(&frame), &auth, T::DOMAIN).unwrap()))
    });
    // What a forgery costs the receiver: the tag fails, nothing is decoded.
    let mut forged = frame.clone();
    forged[3] ^= 1;
    c.bench_function(&format!("{name}_refuse_forged"), |b| {
        b.iter(|| black_box(decode_sealed::<T>(black_box(&forged), &auth, T::DOMAIN).is_err()))
    });
}

fn benches(c: &mut Criterion) {
    one(c, "master_state", master());
    one(c, "slave_state", slave());
}

criterion_group!(auth, benches);
criterion_main!(auth);
