//! Wire protocol: versioned messages, key expressions, the one codec, and
//! the pure link bookkeeping (sequence filter, round-trip and loop timing
//! statistics). No I/O here; teleop-net moves the bytes.

pub mod codec;
pub mod keys;
pub mod link;
pub mod messages;
pub mod validate;

pub use codec::{decode, encode_to_vec, CodecError, Encoder, MAX_MESSAGE_BYTES};
pub use keys::{Keys, NameError};
pub use messages::*;
pub use validate::{Validate, ValidationError};
