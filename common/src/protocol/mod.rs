//! Wire protocol: versioned messages, key expressions, the one codec.
