//! Key expressions of one rig, all under `teleop/@v<version>/<rig>/`.
//!
//! A chunk that starts with `@` only matches itself (DESIGN §8), so a
//! wildcard subscriber of another protocol version can never pick up these
//! streams by accident, and `teleop/@v6/**` names exactly this version.

use std::fmt;

/// Version of this protocol; it is also the `@v<N>` chunk of every key.
pub const PROTOCOL_VERSION: u16 = 6;

/// Longest rig name or client id accepted [bytes].
pub const MAX_NAME_LEN: usize = 64;

/// Why a rig name or client id cannot be used as a key-expression chunk.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum NameError {
    Empty {
        what: &'static str,
    },
    TooLong {
        what: &'static str,
        len: usize,
    },
    /// A character that has a meaning in key expressions (`*`, `$`, `/`, `#`,
    /// `?`, a leading `@`) or any other outside `[A-Za-z0-9_.-]`.
    BadChar {
        what: &'static str,
        name: String,
        ch: char,
    },
}

impl fmt::Display for NameError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            NameError::Empty { what } => write!(f, "the {what} is empty"),
            NameError::TooLong { what, len } => {
                write!(
                    f,
                    "the {what} is {len} bytes long, at most {MAX_NAME_LEN} allowed"
                )
            }
            NameError::BadChar { what, name, ch } => {
                let why = match ch {
                    '*' | '$' => "a wildcard in key expressions",
                    '/' => "the key-expression separator",
                    '#' | '?' => "reserved in key expressions and selectors",
                    '@' => "a verbatim-chunk marker in key expressions",
                    _ => "not one of A-Z a-z 0-9 _ . -",
                };
                write!(f, "the {what} {name:?} contains {ch:?}, which is {why}")
            }
        }
    }
}

impl std::error::Error for NameError {}

/// Check that `name` is usable as one key-expression chunk: 1 to
/// [`MAX_NAME_LEN`] characters from `[A-Za-z0-9_.-]`.
pub fn validate_name(what: &'static str, name: &str) -> Result<(), NameError> {
    if name.is_empty() {
        return Err(NameError::Empty { what });
    }
    if name.len() > MAX_NAME_LEN {
        return Err(NameError::TooLong {
            what,
            len: name.len(),
        });
    }
    if let Some(ch) = name
        .chars()
        .find(|c| !(c.is_ascii_alphanumeric() || matches!(c, '_' | '.' | '-')))
    {
        return Err(NameError::BadChar {
            what,
            name: name.to_string(),
            ch,
        });
    }
    Ok(())
}

/// All key expressions of one rig, computed once.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Keys {
    rig: String,
    prefix: String,
    /// Master -> slave state stream ([`super::messages::MasterState`]).
    pub master_state: String,
    /// Slave -> master state stream ([`super::messages::SlaveState`]).
    pub slave_state: String,
    /// Queryable of the server: handshake ([`super::messages::HandshakeRequest`]).
    pub session: String,
    /// Queryable of the server: round-trip probes ([`super::messages::Probe`]).
    pub probe: String,
    /// JSON [`super::messages::Status`] of the server (bulk priority).
    pub status_server: String,
    /// JSON [`super::messages::Status`] of the client (bulk priority).
    pub status_client: String,
    /// Liveliness key expression matching every server's token (a rig has
    /// one server: a second one finds the first's token here and refuses).
    pub alive_server_any: String,
    /// Liveliness key expression matching every client's token.
    pub alive_client_any: String,
    /// Queryable of the server: operator commands
    /// ([`super::messages::OperatorCommand`], e.g. hold).
    pub command: String,
}

impl Keys {
    /// Keys of rig `rig`; fails with a clear message if the name cannot be
    /// a key-expression chunk.
    pub fn new(rig: &str) -> Result<Self, NameError> {
        validate_name("rig name", rig)?;
        let prefix = format!("teleop/@v{PROTOCOL_VERSION}/{rig}");
        Ok(Self {
            rig: rig.to_string(),
            master_state: format!("{prefix}/master/state"),
            slave_state: format!("{prefix}/slave/state"),
            session: format!("{prefix}/session"),
            probe: format!("{prefix}/probe"),
            status_server: format!("{prefix}/status/server"),
            status_client: format!("{prefix}/status/client"),
            alive_server_any: format!("{prefix}/alive/server/*"),
            alive_client_any: format!("{prefix}/alive/client/*"),
            command: format!("{prefix}/command"),
            prefix,
        })
    }

    pub fn rig(&self) -> &str {
        &self.rig
    }

    /// `teleop/@v6/<rig>`: everything of this rig is below it.
    pub fn prefix(&self) -> &str {
        &self.prefix
    }

    /// Liveliness token key of the server instance `server_id` (its Zenoh
    /// id, as in [`super::messages::HandshakeAccept::server_id`]).
    pub fn alive_server(&self, server_id: &str) -> Result<String, NameError> {
        validate_name("server id", server_id)?;
        Ok(format!("{}/alive/server/{server_id}", self.prefix))
    }

    /// The server id in a liveliness key of [`Keys::alive_server`].
    pub fn server_id_of<'k>(&self, key: &'k str) -> Option<&'k str> {
        let rest = key.strip_prefix(self.prefix.as_str())?;
        let id = rest.strip_prefix("/alive/server/")?;
        validate_name("server id", id).ok()?;
        Some(id)
    }

    /// Liveliness token key of client `client_id`.
    pub fn alive_client(&self, client_id: &str) -> Result<String, NameError> {
        validate_name("client id", client_id)?;
        Ok(format!("{}/alive/client/{client_id}", self.prefix))
    }

    /// Key of client `client_id`'s probe queryable: the server measures the
    /// round trip to it at the handshake, the client declares it.
    pub fn probe_client(&self, client_id: &str) -> Result<String, NameError> {
        validate_name("client id", client_id)?;
        Ok(format!("{}/probe/client/{client_id}", self.prefix))
    }

    /// The client id in a liveliness key produced by [`Keys::alive_client`],
    /// or `None` if `key` is not one.
    pub fn client_id_of<'k>(&self, key: &'k str) -> Option<&'k str> {
        let rest = key.strip_prefix(self.prefix.as_str())?;
        let id = rest.strip_prefix("/alive/client/")?;
        validate_name("client id", id).ok()?;
        Some(id)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_are_under_versioned_verbatim_chunk() {
        let k = Keys::new("bench-1").unwrap();
        assert_eq!(k.master_state, "teleop/@v6/bench-1/master/state");
        assert_eq!(k.slave_state, "teleop/@v6/bench-1/slave/state");
        assert_eq!(k.session, "teleop/@v6/bench-1/session");
        assert_eq!(k.status_server, "teleop/@v6/bench-1/status/server");
        assert_eq!(k.status_client, "teleop/@v6/bench-1/status/client");
        assert_eq!(
            k.alive_server("5e1f").unwrap(),
            "teleop/@v6/bench-1/alive/server/5e1f"
        );
        assert_eq!(k.alive_server_any, "teleop/@v6/bench-1/alive/server/*");
        assert_eq!(
            k.server_id_of("teleop/@v6/bench-1/alive/server/5e1f"),
            Some("5e1f")
        );
        assert_eq!(
            k.alive_client("op_a").unwrap(),
            "teleop/@v6/bench-1/alive/client/op_a"
        );
        assert_eq!(k.alive_client_any, "teleop/@v6/bench-1/alive/client/*");
        assert_eq!(k.command, "teleop/@v6/bench-1/command");
        assert_eq!(k.probe, "teleop/@v6/bench-1/probe");
        assert_eq!(
            k.probe_client("op_a").unwrap(),
            "teleop/@v6/bench-1/probe/client/op_a"
        );
        assert!(k.probe_client("a*").is_err());
    }

    #[test]
    fn bad_rig_names_are_refused_with_the_character() {
        for (name, ch) in [
            ("a*b", '*'),
            ("a$", '$'),
            ("a/b", '/'),
            ("x#", '#'),
            ("q?", '?'),
            ("@v6", '@'),
            ("sp ace", ' '),
        ] {
            match Keys::new(name) {
                Err(NameError::BadChar { ch: c, .. }) => assert_eq!(c, ch, "{name}"),
                other => panic!("{name}: {other:?}"),
            }
        }
        assert_eq!(Keys::new(""), Err(NameError::Empty { what: "rig name" }));
        assert!(matches!(
            Keys::new(&"r".repeat(MAX_NAME_LEN + 1)),
            Err(NameError::TooLong { .. })
        ));
        let msg = Keys::new("a/b").unwrap_err().to_string();
        assert!(msg.contains("separator"), "{msg}");
    }

    #[test]
    fn client_id_round_trips_through_its_key() {
        let k = Keys::new("rig").unwrap();
        let key = k.alive_client("c-7").unwrap();
        assert_eq!(k.client_id_of(&key), Some("c-7"));
        assert_eq!(k.client_id_of(&k.alive_server("5e1f").unwrap()), None);
        assert_eq!(k.client_id_of("teleop/@v6/other/alive/client/c-7"), None);
        assert!(k.alive_client("bad/id").is_err());
    }
}
