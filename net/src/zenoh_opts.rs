//! Zenoh session options shared by the server and the client.
//!
//! Without a config file the defaults suit one machine running several
//! sessions (tests, simulation): peer mode, listen on loopback only
//! (`tcp/127.0.0.1:0`, an OS-chosen port), multicast scouting off, so
//! sessions meet only through explicit `--connect` endpoints. A Zenoh JSON5
//! file (`--zenoh-config`, else the `ZENOH_CONFIG` environment variable)
//! replaces those defaults; flags given on the command line override it.
//!
//! With or without a file, the programs' own transport settings
//! ([`PROGRAM_SETTINGS`]: the real-time priority's deeper transmission
//! queue, see [`REALTIME_TX_QUEUE_BATCHES`], and the bound on message size,
//! see [`MAX_ZENOH_MESSAGE_BYTES`]) apply wherever the file leaves Zenoh's
//! default; a value the file sets is kept.
//!
//! A file whose user/password section, or the dictionary it names, still
//! holds a placeholder password of the templates in `deploy/zenoh/`
//! ([`PLACEHOLDER_PASSWORD`]) is refused: those passwords are public.

use anyhow::{anyhow, bail};
use clap::{Args, ValueEnum};
use std::path::{Path, PathBuf};
use std::str::FromStr;
use teleop_common::report::{exit, ExitError};
use zenoh::config::EndPoint;

/// Default listen endpoint without a config file: loopback, any free port.
pub const DEFAULT_LISTEN: &str = "tcp/127.0.0.1:0";

/// Batches in the transmission queue of the RealTime priority (zenoh's
/// default is 2, its maximum 16). The state streams are express (one batch
/// per message) at up to 10 kHz: with 2 batches, a transmit task that does
/// not run for ~0.2 ms + `wait_before_drop` drops messages, which a shared
/// 2-core VM does several times a minute (docs/PERFORMANCE.md, sustained).
pub const REALTIME_TX_QUEUE_BATCHES: u32 = 16;

/// How long a Drop message waits for a free batch before it is dropped [us]
/// (zenoh's default is 1000). Only the sending task waits (the loops hand
/// their messages over through a handoff and never wait).
pub const DROP_WAIT_US: u32 = 5000;

/// Largest Zenoh message either program receives [bytes] (Zenoh's default
/// is 1 GiB): `transport/link/rx/max_message_size`, which bounds a message
/// reassembled from fragments; a larger one is dropped and the link stays
/// up (tested below). The largest legitimate message is a protocol message
/// of `MAX_MESSAGE_BYTES` (4096) with its 16-byte MAC and Zenoh's ~100 bytes
/// of header and key, or a status JSON (1.2 KB measured on an engaged
/// session, 5.1 KB with its four texts at their 512-character limit, each
/// character doubled by escaping): 16 KiB leaves a margin of 3 or more.
pub const MAX_ZENOH_MESSAGE_BYTES: u32 = 16 * 1024;

/// Zenoh batch size [bytes] (`transport/link/tx/batch_size`, Zenoh's
/// default 65535). `max_message_size` bounds only fragmented messages: one
/// that fits a batch is never fragmented, so with 64 KiB batches a 60 KiB
/// message would pass a 16 KiB bound. The batch size is negotiated down to
/// the smaller of the two sides' when a link opens, and a batch longer than
/// that is a link error, so with 16 KiB batches here no peer can deliver a
/// message larger than [`MAX_ZENOH_MESSAGE_BYTES`] to this process.
pub const BATCH_SIZE_BYTES: u16 = 16 * 1024;

/// The placeholder passwords of the templates in `deploy/zenoh/` start
/// with this (`change-me-master-site`, `change-me-slave-site`); a password
/// that contains it is refused.
pub const PLACEHOLDER_PASSWORD: &str = "change-me";

/// The transport settings the programs apply to every Zenoh config (key,
/// value): without a file always, on top of a file wherever the file
/// leaves Zenoh's default.
pub const PROGRAM_SETTINGS: [(&str, u32); 4] = [
    (
        "transport/link/tx/queue/size/real_time",
        REALTIME_TX_QUEUE_BATCHES,
    ),
    (
        "transport/link/tx/queue/congestion_control/drop/wait_before_drop",
        DROP_WAIT_US,
    ),
    ("transport/link/tx/batch_size", BATCH_SIZE_BYTES as u32),
    (
        "transport/link/rx/max_message_size",
        MAX_ZENOH_MESSAGE_BYTES,
    ),
];

/// Zenoh role of this process.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum ZenohMode {
    /// Talks directly to other peers (and routers).
    Peer,
    /// Needs a router (or peer) to connect to; fails at once if none answers.
    Client,
    /// Routes for others.
    Router,
}

impl ZenohMode {
    fn as_str(self) -> &'static str {
        match self {
            ZenohMode::Peer => "peer",
            ZenohMode::Client => "client",
            ZenohMode::Router => "router",
        }
    }
}

/// Command-line options for the Zenoh session (flatten into a clap parser).
#[derive(Debug, Clone, Default, PartialEq, Args)]
pub struct ZenohArgs {
    /// Zenoh mode [default: peer, or the config file's].
    #[arg(long, value_enum)]
    pub mode: Option<ZenohMode>,
    /// Endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)
    /// [default: tcp/127.0.0.1:0, or the config file's].
    #[arg(long = "listen", value_name = "ENDPOINT")]
    pub listen: Vec<String>,
    /// Endpoint to connect to, e.g. tcp/192.168.1.20:7447 (repeatable).
    #[arg(long = "connect", value_name = "ENDPOINT")]
    pub connect: Vec<String>,
    /// Zenoh JSON5 configuration file [default: $ZENOH_CONFIG if set].
    #[arg(long, value_name = "FILE")]
    pub zenoh_config: Option<PathBuf>,
    /// Turn multicast scouting off even if the config file enables it
    /// (it is off anyway without a file).
    #[arg(long)]
    pub no_multicast_scouting: bool,
}

impl ZenohArgs {
    /// Loopback peer that listens on `listen` and connects to `connect`
    /// (for tests and simulations in one process).
    pub fn loopback(listen: &[&str], connect: &[&str]) -> Self {
        Self {
            mode: Some(ZenohMode::Peer),
            listen: listen.iter().map(|s| s.to_string()).collect(),
            connect: connect.iter().map(|s| s.to_string()).collect(),
            zenoh_config: None,
            no_multicast_scouting: true,
        }
    }
}

/// Parse endpoints, naming the flag and the endpoint that is wrong.
fn parse_endpoints(flag: &str, list: &[String]) -> anyhow::Result<Vec<String>> {
    list.iter()
        .map(|e| {
            if e.starts_with("tls/") {
                bail!(
                    "--{flag} {e:?}: Zenoh's tls/ link is not built in: in Zenoh 1.10 it reads \
                     and writes one TLS connection from two tasks at once \
                     (eclipse-zenoh/zenoh#2557) and broke within a second under the \
                     teleoperation streams; use quic/ (TLS 1.3 inside QUIC), see \
                     deploy/zenoh/*-secure.json5 and docs/DEPLOYMENT.md"
                );
            }
            EndPoint::from_str(e)
                .map(|ep| ep.to_string())
                .map_err(|err| {
                    anyhow!(
                        "bad --{flag} endpoint {e:?}: {err}; expected <protocol>/<address>, \
                         e.g. tcp/127.0.0.1:7447"
                    )
                })
        })
        .collect()
}

fn json_list(items: &[String]) -> String {
    serde_json::to_string(items).expect("a list of strings serialises")
}

/// The Zenoh configuration `args` describe; `env_config` is the value of
/// `ZENOH_CONFIG` (passed in so this is testable).
pub fn build_config(args: &ZenohArgs, env_config: Option<&str>) -> anyhow::Result<zenoh::Config> {
    let file = args
        .zenoh_config
        .clone()
        .map(|p| (p, "--zenoh-config"))
        .or_else(|| {
            env_config
                .filter(|s| !s.is_empty())
                .map(|s| (PathBuf::from(s), "ZENOH_CONFIG"))
        });
    let mut config = match &file {
        Some((path, origin)) => {
            if !path.is_file() {
                bail!(
                    "Zenoh config file {} (from {origin}) does not exist or is not a file",
                    path.display()
                );
            }
            zenoh::Config::from_file(path).map_err(|e| {
                anyhow!(
                    "cannot load Zenoh config file {} (from {origin}): {e}",
                    path.display()
                )
            })?
        }
        None => zenoh::Config::default(),
    };
    let set = |config: &mut zenoh::Config, key: &str, value: &str| {
        config
            .insert_json5(key, value)
            .map_err(|e| anyhow!("cannot set Zenoh option {key} = {value}: {e}"))
    };
    let from_file = file.is_some();
    let mode = args.mode.or((!from_file).then_some(ZenohMode::Peer));
    if let Some(mode) = mode {
        set(&mut config, "mode", &format!("\"{}\"", mode.as_str()))?;
    }
    let listen = parse_endpoints("listen", &args.listen)?;
    if !listen.is_empty() {
        set(&mut config, "listen/endpoints", &json_list(&listen))?;
    } else if !from_file {
        set(
            &mut config,
            "listen/endpoints",
            &json_list(&[DEFAULT_LISTEN.into()]),
        )?;
    }
    let connect = parse_endpoints("connect", &args.connect)?;
    if !connect.is_empty() {
        set(&mut config, "connect/endpoints", &json_list(&connect))?;
    }
    if args.no_multicast_scouting || !from_file {
        set(&mut config, "scouting/multicast/enabled", "false")?;
    }
    let zenoh_default = zenoh::Config::default();
    for (key, value) in PROGRAM_SETTINGS {
        // `get_json` of a key Zenoh knows never fails; if it did, set it.
        let left_default =
            !from_file || config.get_json(key).ok() == zenoh_default.get_json(key).ok();
        if left_default {
            set(&mut config, key, &value.to_string())?;
        }
    }
    if let Some((path, origin)) = &file {
        check_passwords(&config, path, origin)?;
    }
    Ok(config)
}

/// The string at `key` of `config`, if it is set.
fn config_string(config: &zenoh::Config, key: &str) -> Option<String> {
    let json = config.get_json(key).ok()?;
    serde_json::from_str::<Option<String>>(&json).ok().flatten()
}

/// Whether `password` is (or contains) a template's placeholder.
fn is_placeholder(password: &str) -> bool {
    password.to_ascii_lowercase().contains(PLACEHOLDER_PASSWORD)
}

const PLACEHOLDER_FIX: &str = "the templates' passwords are public; run \
     deploy/make-certs.sh <slave-site address>, which writes each site's config with a \
     random password, and start the program from inside the slave-site/ or master-site/ \
     directory it makes, with the config there (docs/DEPLOYMENT.md)";

/// Refuse the placeholder passwords of `deploy/zenoh/` in the user/password
/// section of `config` (loaded from `file`) and in the dictionary it names.
fn check_passwords(config: &zenoh::Config, file: &Path, origin: &str) -> anyhow::Result<()> {
    let what = format!("Zenoh config file {} (from {origin})", file.display());
    if let Some(pw) = config_string(config, "transport/auth/usrpwd/password") {
        if is_placeholder(&pw) {
            let user = config_string(config, "transport/auth/usrpwd/user").unwrap_or_default();
            bail!(
                "{what}: the password of user {user:?} (transport.auth.usrpwd.password) is a \
                 placeholder (it contains {PLACEHOLDER_PASSWORD:?}), refused: {PLACEHOLDER_FIX}"
            );
        }
    }
    if let Some(dict) = config_string(config, "transport/auth/usrpwd/dictionary_file") {
        let text = std::fs::read_to_string(&dict).map_err(|e| {
            anyhow!(
                "{what} names the user/password dictionary {dict} \
                 (transport.auth.usrpwd.dictionary_file), which cannot be read: {e}"
            )
        })?;
        // Read as Zenoh reads it: user:password, one a line, trimmed.
        for (n, line) in text.lines().enumerate() {
            let Some((user, pw)) = line.trim().split_once(':') else {
                continue;
            };
            if is_placeholder(pw.trim()) {
                bail!(
                    "the user/password dictionary {dict} (line {}, named by {what}) gives user \
                     {:?} a placeholder password (it contains {PLACEHOLDER_PASSWORD:?}), \
                     refused: {PLACEHOLDER_FIX}",
                    n + 1,
                    user.trim()
                );
            }
        }
    }
    Ok(())
}

/// Build the configuration `args` describe (reading `ZENOH_CONFIG` as
/// [`open_session`] does) and drop it: a missing or malformed file, a bad
/// endpoint or a placeholder password is refused before anything slow, so
/// that the programs can report it as bad input (exit 2). [`open_session`]
/// checks the same again.
pub fn check_config(args: &ZenohArgs) -> anyhow::Result<()> {
    let env = std::env::var(zenoh::Config::DEFAULT_CONFIG_PATH_ENV).ok();
    build_config(args, env.as_deref()).map(drop)
}

/// Open the session `args` describe (reads `ZENOH_CONFIG` when no
/// `--zenoh-config` is given). Must run on a multi-thread tokio runtime:
/// zenoh panics on the current-thread one (eclipse-zenoh/zenoh #835), so
/// that case is an error here.
pub async fn open_session(args: &ZenohArgs) -> anyhow::Result<zenoh::Session> {
    match tokio::runtime::Handle::try_current() {
        Ok(h) if h.runtime_flavor() == tokio::runtime::RuntimeFlavor::CurrentThread => {
            bail!(
                "Zenoh needs a multi-thread tokio runtime (#[tokio::main] or \
                 #[tokio::test(flavor = \"multi_thread\")]), not the current-thread one"
            )
        }
        Err(_) => bail!("open_session must be called inside a tokio runtime"),
        Ok(_) => {}
    }
    let env = std::env::var(zenoh::Config::DEFAULT_CONFIG_PATH_ENV).ok();
    let config = build_config(args, env.as_deref())?;
    let what = describe(args);
    zenoh::open(config).await.map_err(|e| {
        let why = without_source_paths(&e.to_string());
        let message = format!(
            "cannot open the Zenoh session ({what}): {why} (check the endpoints: is the \
             listen address one of this machine's and its port free, is the router up?)"
        );
        // A listener that cannot be bound is bad input; in client mode the
        // session fails when no router answers: no peer.
        let code = if why.to_ascii_lowercase().contains("listen") {
            exit::BAD_INPUT
        } else if args.mode == Some(ZenohMode::Client) {
            exit::NO_PEER
        } else {
            exit::FAILURE
        };
        anyhow::Error::new(ExitError { code, message })
    })
}

/// `text` without the source locations Zenoh's errors carry (` at
/// /root/.cargo/registry/src/.../unicast.rs:123.`): they name a file of a
/// dependency on the machine that built the binary, nothing a user can act on.
pub fn without_source_paths(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut rest = text;
    while let Some(i) = rest.find(" at ") {
        let after = &rest[i + 4..];
        let token_end = after.find(char::is_whitespace).unwrap_or(after.len());
        let token = &after[..token_end];
        // `<path>.rs:<line>` then what ends the sentence ("." ".;" ".]").
        let location_end = token.find(".rs:").map(|at| {
            let digits = token[at + 4..]
                .bytes()
                .take_while(u8::is_ascii_digit)
                .count();
            (at + 4 + digits, digits)
        });
        match location_end {
            Some((end, digits)) if digits > 0 && !token[..end].contains('`') => {
                out.push_str(&rest[..i]);
                let tail = &token[end..];
                // Zenoh's own full stop goes when more punctuation follows.
                let tail = match tail.strip_prefix('.') {
                    Some(t) if !t.is_empty() => t,
                    _ => tail,
                };
                out.push_str(tail);
                rest = &after[token_end..];
            }
            _ => {
                out.push_str(&rest[..i + 4]);
                rest = after;
            }
        }
    }
    out.push_str(rest);
    out
}

/// Short description of the session for errors and logs.
pub fn describe(args: &ZenohArgs) -> String {
    let mode = args.mode.map_or("peer/config", |m| m.as_str());
    format!(
        "mode {mode}, listen {:?}, connect {:?}{}",
        args.listen,
        args.connect,
        args.zenoh_config
            .as_ref()
            .map(|p| format!(", config {}", p.display()))
            .unwrap_or_default()
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[test]
    fn source_locations_are_cut_from_zenoh_errors() {
        let e = "Can not create a new TCP listener bound to tcp/10.9.9.9:7447: \
                 Cannot assign requested address (os error 99) at \
                 /root/.cargo/registry/src/index.crates.io-1949cf8c6b5b557f/zenoh-link-tcp-1.10.2/src/unicast.rs:386. \
                 - Caused by x at /a/b.rs:12.";
        let clean = without_source_paths(e);
        assert!(!clean.contains(".rs:"), "{clean}");
        assert!(!clean.contains("registry"), "{clean}");
        assert!(clean.contains("(os error 99). - Caused by x"), "{clean}");
        let e = "garbage at /r/zenoh-protocol/src/core/endpoint.rs:615.; expected tcp/";
        assert_eq!(without_source_paths(e), "garbage; expected tcp/");
        let e = "[x (os error 99) at /r/tcp.rs:61.] at /r/unicast.rs:338.";
        assert_eq!(without_source_paths(e), "[x (os error 99)].");
        // Nothing else is touched.
        let plain = "connect at tcp/127.0.0.1:7447 failed at once";
        assert_eq!(without_source_paths(plain), plain);
    }
    use std::time::Duration;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        zenoh: ZenohArgs,
    }

    #[test]
    fn flags_parse() {
        let cli = Cli::try_parse_from([
            "x",
            "--mode",
            "client",
            "--connect",
            "tcp/10.0.0.1:7447",
            "--connect",
            "tcp/10.0.0.2:7447",
            "--listen",
            "tcp/127.0.0.1:7000",
            "--no-multicast-scouting",
        ])
        .unwrap();
        assert_eq!(cli.zenoh.mode, Some(ZenohMode::Client));
        assert_eq!(cli.zenoh.connect.len(), 2);
        assert!(cli.zenoh.no_multicast_scouting);
        assert!(Cli::try_parse_from(["x", "--mode", "satellite"]).is_err());
    }

    #[test]
    fn defaults_are_loopback_peer_without_multicast() {
        let c = build_config(&ZenohArgs::default(), None).unwrap();
        assert_eq!(c.get_json("mode").unwrap(), "\"peer\"");
        assert!(c
            .get_json("listen/endpoints")
            .unwrap()
            .contains("tcp/127.0.0.1:0"));
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
        assert_eq!(
            c.get_json("transport/link/tx/queue/size/real_time")
                .unwrap(),
            "16"
        );
        assert_eq!(
            c.get_json("transport/link/tx/queue/congestion_control/drop/wait_before_drop")
                .unwrap(),
            "5000"
        );
        assert_eq!(c.get_json("transport/link/tx/batch_size").unwrap(), "16384");
        assert_eq!(
            c.get_json("transport/link/rx/max_message_size").unwrap(),
            "16384"
        );
    }

    #[test]
    fn tls_endpoints_are_refused_with_the_reason() {
        let args = ZenohArgs {
            listen: vec!["tls/127.0.0.1:7448".into()],
            ..Default::default()
        };
        let err = build_config(&args, None).unwrap_err().to_string();
        assert!(err.contains("--listen") && err.contains("quic/"), "{err}");
        let quic = ZenohArgs {
            listen: vec!["quic/127.0.0.1:7448".into()],
            ..Default::default()
        };
        assert!(build_config(&quic, None).is_ok());
    }

    #[test]
    fn bad_endpoint_is_named() {
        let args = ZenohArgs {
            connect: vec!["tcp/127.0.0.1:7447".into(), "nonsense".into()],
            ..Default::default()
        };
        let err = build_config(&args, None).unwrap_err().to_string();
        assert!(
            err.contains("--connect") && err.contains("\"nonsense\""),
            "{err}"
        );
    }

    #[test]
    fn missing_config_file_is_named_with_its_origin() {
        let err = build_config(&ZenohArgs::default(), Some("/no/such/zenoh.json5"))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("/no/such/zenoh.json5") && err.contains("ZENOH_CONFIG"),
            "{err}"
        );
    }

    #[test]
    fn config_file_is_used_and_flags_override_it() {
        let path = std::env::temp_dir().join(format!("teleop-zenoh-{}.json5", std::process::id()));
        std::fs::write(
            &path,
            r#"{ mode: "client", connect: { endpoints: ["tcp/10.1.1.1:7447"] },
                 scouting: { multicast: { enabled: true } } }"#,
        )
        .unwrap();
        // The file alone: its values, not the defaults.
        let args = ZenohArgs {
            zenoh_config: Some(path.clone()),
            ..Default::default()
        };
        let c = build_config(&args, Some("/ignored/when/flag/given")).unwrap();
        assert_eq!(c.get_json("mode").unwrap(), "\"client\"");
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "true");
        assert!(c
            .get_json("connect/endpoints")
            .unwrap()
            .contains("10.1.1.1"));
        // The environment variable when no flag names a file.
        let c = build_config(&ZenohArgs::default(), path.to_str()).unwrap();
        assert_eq!(c.get_json("mode").unwrap(), "\"client\"");
        // Flags win.
        let args = ZenohArgs {
            zenoh_config: Some(path.clone()),
            mode: Some(ZenohMode::Peer),
            connect: vec!["tcp/127.0.0.1:9".into()],
            no_multicast_scouting: true,
            ..Default::default()
        };
        let c = build_config(&args, None).unwrap();
        assert_eq!(c.get_json("mode").unwrap(), "\"peer\"");
        assert_eq!(c.get_json("scouting/multicast/enabled").unwrap(), "false");
        assert!(c
            .get_json("connect/endpoints")
            .unwrap()
            .contains("127.0.0.1:9"));
        std::fs::write(&path, "{ mode: ").unwrap();
        let err = build_config(
            &ZenohArgs {
                zenoh_config: Some(path.clone()),
                ..Default::default()
            },
            None,
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("cannot load Zenoh config file"), "{err}");
        std::fs::remove_file(path).ok();
    }

    /// A file in the temporary directory, removed on drop.
    struct TempFile(PathBuf);

    impl TempFile {
        fn new(name: &str, text: &str) -> Self {
            let p = std::env::temp_dir().join(format!("teleop-{}-{name}", std::process::id()));
            std::fs::write(&p, text).unwrap();
            Self(p)
        }
        fn args(&self) -> ZenohArgs {
            ZenohArgs {
                zenoh_config: Some(self.0.clone()),
                ..Default::default()
            }
        }
    }

    impl Drop for TempFile {
        fn drop(&mut self) {
            std::fs::remove_file(&self.0).ok();
        }
    }

    fn get(c: &zenoh::Config, key: &str) -> String {
        c.get_json(key).unwrap()
    }

    #[test]
    fn a_file_gets_the_program_settings_where_it_leaves_zenoh_defaults() {
        // A file that says nothing of the transport: the programs' values.
        let bare = TempFile::new("bare.json5", r#"{ mode: "peer" }"#);
        let c = build_config(&bare.args(), None).unwrap();
        for (key, value) in PROGRAM_SETTINGS {
            assert_eq!(get(&c, key), value.to_string(), "{key}");
        }
        // A file that sets some of them keeps its own; the others are ours.
        let own = TempFile::new(
            "own.json5",
            r#"{ transport: { link: { tx: { queue: { size: { real_time: 4 } } },
                                       rx: { max_message_size: 65536 } } } }"#,
        );
        let c = build_config(&own.args(), None).unwrap();
        assert_eq!(get(&c, "transport/link/tx/queue/size/real_time"), "4");
        assert_eq!(get(&c, "transport/link/rx/max_message_size"), "65536");
        assert_eq!(get(&c, "transport/link/tx/batch_size"), "16384");
        assert_eq!(
            get(
                &c,
                "transport/link/tx/queue/congestion_control/drop/wait_before_drop"
            ),
            "5000"
        );
    }

    fn template(name: &str) -> String {
        let p = PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("../deploy/zenoh")
            .join(name);
        std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
    }

    #[test]
    fn the_secured_templates_carry_the_program_settings_and_are_refused_as_they_are() {
        for (name, user) in [
            ("slave-site-secure.json5", "slave-site"),
            ("slave-server-via-router.json5", "slave-site"),
            ("master-site-secure.json5", "master-site"),
        ] {
            let text = template(name);
            // As shipped: the placeholder password is refused, naming the file.
            let f = TempFile::new(name, &text);
            let err = build_config(&f.args(), None).unwrap_err().to_string();
            assert!(
                err.contains(&f.0.display().to_string())
                    && err.contains(user)
                    && err.contains("make-certs.sh"),
                "{err}"
            );
            // With a real password (and, for the slave, a dictionary without
            // placeholders), it loads, and says the programs' values itself.
            let dict = TempFile::new(&format!("{name}.dict"), "master-site:0123abcd\n");
            let fixed = text
                .replace(&format!("change-me-{user}"), "0123456789abcdef")
                .replace("certs/dictionary.txt", &dict.0.display().to_string());
            let f = TempFile::new(name, &fixed);
            let raw = zenoh::Config::from_file(&f.0).unwrap();
            for (key, value) in PROGRAM_SETTINGS {
                assert_eq!(get(&raw, key), value.to_string(), "{name}: {key}");
            }
            let c = build_config(&f.args(), None).unwrap();
            assert_eq!(get(&c, "transport/link/tls/enable_mtls"), "true", "{name}");
        }
        // The slave's: access control on, default deny.
        let raw = TempFile::new(
            "acl.json5",
            &template("slave-site-secure.json5").replace("change-me-slave-site", "x"),
        );
        let c = zenoh::Config::from_file(&raw.0).unwrap();
        assert_eq!(get(&c, "access_control/enabled"), "true");
        assert_eq!(get(&c, "access_control/default_permission"), "\"deny\"");
    }

    #[test]
    fn placeholder_passwords_are_refused_in_the_file_and_in_its_dictionary() {
        let file = TempFile::new(
            "pw.json5",
            r#"{ transport: { auth: { usrpwd: { user: "u", password: "Change-Me-please" } } } }"#,
        );
        let err = build_config(&file.args(), None).unwrap_err().to_string();
        assert!(
            err.contains(&file.0.display().to_string())
                && err.contains("--zenoh-config")
                && err.contains("\"u\"")
                && err.contains("make-certs.sh")
                && !err.contains("please"),
            "{err}"
        );
        // Through ZENOH_CONFIG too, saying so.
        let err = build_config(&ZenohArgs::default(), file.0.to_str())
            .unwrap_err()
            .to_string();
        assert!(err.contains("ZENOH_CONFIG"), "{err}");

        let dict = TempFile::new(
            "dict.txt",
            "master-site:4f1c9e\n\nintruder : change-me-too\n",
        );
        let cfg = |d: &Path| {
            format!(
                r#"{{ transport: {{ auth: {{ usrpwd: {{ user: "slave-site", password: "9a8b7c",
                     dictionary_file: "{}" }} }} }} }}"#,
                d.display()
            )
        };
        let file = TempFile::new("dict.json5", &cfg(&dict.0));
        let err = build_config(&file.args(), None).unwrap_err().to_string();
        assert!(
            err.contains(&dict.0.display().to_string())
                && err.contains(&file.0.display().to_string())
                && err.contains("line 3")
                && err.contains("\"intruder\""),
            "{err}"
        );
        // A dictionary of real passwords is accepted; a missing one is named.
        std::fs::write(&dict.0, "master-site:4f1c9e\n").unwrap();
        build_config(&file.args(), None).unwrap();
        let missing = TempFile::new("missing.json5", &cfg(Path::new("/no/such/dictionary.txt")));
        let err = build_config(&missing.args(), None).unwrap_err().to_string();
        assert!(err.contains("/no/such/dictionary.txt"), "{err}");
    }

    /// A subscriber on `key` and the payload sizes it gets.
    async fn sizes_received(
        receiver: &zenoh::Session,
        key: &'static str,
    ) -> (
        zenoh::pubsub::Subscriber<()>,
        tokio::sync::mpsc::UnboundedReceiver<usize>,
    ) {
        let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
        let sub = receiver
            .declare_subscriber(key)
            .callback(move |s| {
                let _ = tx.send(s.payload().len());
            })
            .await
            .unwrap();
        (sub, rx)
    }

    /// What happens to a message above [`MAX_ZENOH_MESSAGE_BYTES`]: Zenoh
    /// drops it at the receiver and the link stays up (the next message
    /// arrives), whether the sender runs this module's settings or Zenoh's
    /// defaults (64 KiB batches, 1 GiB messages): the batch size is
    /// negotiated down to the receiver's.
    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn an_oversize_message_is_dropped_and_the_link_stays_up() {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let listen = format!("tcp/127.0.0.1:{port}");
        let receiver =
            zenoh::open(build_config(&ZenohArgs::loopback(&[listen.as_str()], &[]), None).unwrap())
                .await
                .unwrap();
        let ours = build_config(&ZenohArgs::loopback(&[], &[listen.as_str()]), None).unwrap();
        let mut stock = zenoh::Config::default();
        stock.insert_json5("mode", "\"peer\"").unwrap();
        stock.insert_json5("listen/endpoints", "[]").unwrap();
        stock
            .insert_json5("connect/endpoints", &format!("[\"{listen}\"]"))
            .unwrap();
        stock
            .insert_json5("scouting/multicast/enabled", "false")
            .unwrap();
        assert_eq!(get(&stock, "transport/link/tx/batch_size"), "65535");
        let limit = MAX_ZENOH_MESSAGE_BYTES as usize;
        // Fits one batch with Zenoh's headers; just over; far over.
        let sizes = [1000, limit - 1024, limit + 1024, 40_000, 1 << 20, 100];
        for (name, config) in [("ours", ours), ("stock", stock)] {
            let key: &'static str = if name == "ours" {
                "teleop/test/oversize/ours"
            } else {
                "teleop/test/oversize/stock"
            };
            let (_sub, mut rx) = sizes_received(&receiver, key).await;
            let sender = zenoh::open(config).await.unwrap();
            // Block: every fragment leaves the sender, so what is dropped is
            // dropped by the receiver.
            let publisher = sender
                .declare_publisher(key)
                .congestion_control(zenoh::qos::CongestionControl::Block)
                .await
                .unwrap();
            assert!(
                crate::pubsub::wait_for_subscribers(&publisher, Duration::from_secs(30))
                    .await
                    .unwrap(),
                "{name}: no subscriber matched"
            );
            for n in sizes {
                publisher.put(vec![0x5a_u8; n]).await.unwrap();
            }
            let mut got = Vec::new();
            while got.last() != Some(&100) {
                match tokio::time::timeout(Duration::from_secs(30), rx.recv()).await {
                    Ok(Some(n)) => got.push(n),
                    _ => panic!("{name}: the last message did not arrive (got {got:?})"),
                }
            }
            assert_eq!(got, vec![1000, limit - 1024, 100], "{name}");
            sender.close().await.unwrap();
        }
        receiver.close().await.unwrap();
    }
}
