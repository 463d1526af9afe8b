//! Wire protocol: versioned messages, key expressions, the one codec, the
//! pure link bookkeeping (sequence filter, round-trip and loop timing
//! statistics) and the handshake model. No I/O here; teleop-net moves the
//! bytes.
//!
//! Who imports whom (no circle): `validate` and `keys` import nothing here;
//! `link` imports `validate`; `messages` imports `keys`, `link`, `validate`;
//! `codec` imports `validate`; `auth` imports nothing here; `handshake` imports `messages` (and the
//! stability check).

pub mod auth;
pub mod codec;
pub mod handshake;
pub mod keys;
pub mod link;
pub mod messages;
pub mod validate;

pub use codec::{decode, encode_to_vec, CodecError, Encoder, MAX_MESSAGE_BYTES};
pub use keys::{Keys, NameError};
pub use messages::*;
pub use validate::{Validate, ValidationError};
