//! Zenoh session options shared by the server and the client.
//!
//! Without a config file the defaults suit one machine running several
//! sessions (tests, simulation): peer mode, listen on loopback only
//! (`tcp/127.0.0.1:0`, an OS-chosen port), multicast scouting off, so
//! sessions meet only through explicit `--connect` endpoints, and the
//! real-time priority's transmission queue is deepened (see
//! [`REALTIME_TX_QUEUE_BATCHES`]). A Zenoh JSON5
//! file (`--zenoh-config`, else the `ZENOH_CONFIG` environment variable)
//! replaces those defaults; flags given on the command line override it.

use anyhow::{anyhow, bail};
use clap::{Args, ValueEnum};
use std::path::PathBuf;
use std::str::FromStr;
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
    if !from_file {
        set(
            &mut config,
            "transport/link/tx/queue/size/real_time",
            &REALTIME_TX_QUEUE_BATCHES.to_string(),
        )?;
        set(
            &mut config,
            "transport/link/tx/queue/congestion_control/drop/wait_before_drop",
            &DROP_WAIT_US.to_string(),
        )?;
    }
    Ok(config)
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
        anyhow!(
            "cannot open the Zenoh session ({what}): {e} \
                 (check the endpoints: is the listen port free, is the peer or router up?)"
        )
    })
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
}
