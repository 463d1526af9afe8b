//! `teleop-sim link`: the network impairment relay (see `teleop_sim::relay`).
//!
//! Output on stdout, one line per event: `listening` (first line: the bound
//! address, useful with port 0), `set` (a control command took effect),
//! `error` (a control line was refused; the relay goes on), `stats`
//! (periodic or on request) and `final` (at exit). With `--jsonl` each line
//! is one JSON object with an `"event"` key (a stream, for programs that
//! talk to the relay); with `--json` stdout holds one JSON document, the
//! `final` event, and the lines of text go to stderr. Control commands are read from stdin, one
//! per line (`t1 0.2`, `t2 0.05 jitter 0.001`, `loss 0.1`, `stats`, `quit`);
//! end of stdin is not a stop. The relay stops on `quit`, SIGINT, SIGTERM or
//! after `--duration`, then prints the final counters and exits 0.

use anyhow::Context;
use serde::Serialize;
use std::io::{BufRead, Write};
use std::net::{SocketAddr, ToSocketAddrs};
use std::time::Duration;
use teleop_common::fmt::num;
use teleop_sim::relay::{
    self, parse_command, ControlCommand, LinkParams, Proto, RelayConfig, RelayHandle, RelayStats,
};

#[derive(clap::Args, Debug)]
#[command(after_help = "\
Control on stdin, one command per line (several settings per line apply together):
  t1 0.2 | t2 0.05 jitter 0.001 | loss 0.1 (UDP) | loss_s2c 1 (one way) | stats | quit
End of stdin does not stop the relay; quit, SIGINT, SIGTERM or --duration do, after
printing the final counters. See docs/relay.md.")]
pub struct Args {
    /// Transport to relay (Zenoh's `tcp/` or `udp/` locators) [default: the
    /// one --listen or --target names].
    #[arg(long, value_enum)]
    pub proto: Option<Proto>,
    /// Where clients connect: tcp/HOST:PORT, udp/HOST:PORT (as teleop-server
    /// --listen takes it) or HOST:PORT (port 0: any free port, printed).
    #[arg(long, value_name = "ADDR", value_parser = parse_locator)]
    pub listen: Locator,
    /// The server to forward to: tcp/HOST:PORT, udp/HOST:PORT (as
    /// teleop-client --connect takes it) or HOST:PORT.
    #[arg(long, value_name = "ADDR", value_parser = parse_locator)]
    pub target: Locator,
    /// Delay of what arrives on the listen side, client -> server
    /// (master -> slave) [s].
    #[arg(
        long,
        value_name = "SECONDS",
        default_value_t = 0.0,
        allow_negative_numbers = true
    )]
    pub t1: f64,
    /// Delay of what the target sends back, server -> client
    /// (slave -> master) [s].
    #[arg(
        long,
        value_name = "SECONDS",
        default_value_t = 0.0,
        allow_negative_numbers = true
    )]
    pub t2: f64,
    /// Jitter, both directions: each hold is delay + U(-jitter, +jitter),
    /// never below 0 [s]. TCP order is kept whatever the jitter.
    #[arg(
        long,
        value_name = "SECONDS",
        default_value_t = 0.0,
        allow_negative_numbers = true
    )]
    pub jitter: f64,
    /// UDP only: probability that a datagram is dropped, each direction, 0..1.
    #[arg(
        long,
        value_name = "P",
        default_value_t = 0.0,
        allow_negative_numbers = true
    )]
    pub loss: f64,
    /// Seed of the loss and jitter draws.
    #[arg(long, value_name = "N", default_value_t = 0)]
    pub seed: u64,
    /// UDP only: let jitter reorder datagrams (default: arrival order kept).
    #[arg(long)]
    pub reorder: bool,
    /// Print the counters every this many seconds (0: only at exit).
    #[arg(
        long,
        value_name = "SECONDS",
        default_value_t = 0.0,
        allow_negative_numbers = true
    )]
    pub stats_interval: f64,
    /// Stop by itself after this many seconds (0: run until stopped).
    #[arg(
        long,
        value_name = "SECONDS",
        default_value_t = 0.0,
        allow_negative_numbers = true
    )]
    pub duration: f64,
    /// Print the final counters as one JSON document on stdout (the event
    /// lines go to stderr as text).
    #[arg(long, conflicts_with = "jsonl")]
    pub json: bool,
    /// Each event is one line of JSON on stdout (JSON Lines), as it happens.
    #[arg(long)]
    pub jsonl: bool,
    /// Sleep until this long before each release, then spin [us]. More: more
    /// precise under load, more CPU.
    #[arg(long, value_name = "US", default_value_t = relay::DEFAULT_SPIN_S * 1e6, allow_negative_numbers = true)]
    pub spin_us: f64,
    /// Run the relay's threads under SCHED_FIFO at this priority (1..99;
    /// needs root or an rtprio limit, else a warning). Off by default.
    #[arg(long, value_name = "N", allow_negative_numbers = true)]
    pub rt_priority: Option<i32>,
    /// UDP only: forget a client address after this long without traffic [s].
    #[arg(
        long,
        value_name = "SECONDS",
        default_value_t = 60.0,
        allow_negative_numbers = true
    )]
    pub udp_idle: f64,
}

/// An address as Zenoh's locators write it, `tcp/HOST:PORT` or
/// `udp/HOST:PORT`, or plain `HOST:PORT` (no protocol said).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Locator {
    pub proto: Option<Proto>,
    pub addr: SocketAddr,
}

fn parse_locator(s: &str) -> Result<Locator, String> {
    let (proto, host_port) = match s.split_once('/') {
        Some(("tcp", rest)) => (Some(Proto::Tcp), rest),
        Some(("udp", rest)) => (Some(Proto::Udp), rest),
        Some((other, _)) => {
            return Err(format!(
                "`{s}`: unknown protocol `{other}` (expected tcp/HOST:PORT, udp/HOST:PORT or HOST:PORT)"
            ))
        }
        None => (None, s),
    };
    let addr = host_port
        .to_socket_addrs()
        .map_err(|e| format!("`{s}`: {e} (expected tcp/HOST:PORT, udp/HOST:PORT or HOST:PORT)"))?
        .next()
        .ok_or_else(|| format!("`{s}`: no address"))?;
    Ok(Locator { proto, addr })
}

/// The protocol of the relay: --proto, or the one the addresses name;
/// every one given must agree.
fn resolve_proto(
    proto: Option<Proto>,
    listen: &Locator,
    target: &Locator,
) -> anyhow::Result<Proto> {
    let named = [
        ("--proto", proto),
        ("--listen", listen.proto),
        ("--target", target.proto),
    ];
    let mut chosen: Option<(&str, Proto)> = None;
    for (flag, p) in named {
        let Some(p) = p else { continue };
        match chosen {
            None => chosen = Some((flag, p)),
            Some((first, q)) if q != p => anyhow::bail!(
                "{flag} says {p} where {first} says {q}: the relay carries one protocol"
            ),
            Some(_) => {}
        }
    }
    chosen.map(|(_, p)| p).ok_or_else(|| {
        anyhow::anyhow!("no protocol: give --proto tcp|udp or write --listen tcp/HOST:PORT")
    })
}

fn seconds(flag: &str, v: f64) -> anyhow::Result<Option<Duration>> {
    if !(v.is_finite() && v >= 0.0) {
        anyhow::bail!("{flag} {}: must be a finite number of seconds >= 0", num(v));
    }
    Ok((v > 0.0).then(|| Duration::from_secs_f64(v)))
}

impl Args {
    fn config(&self) -> anyhow::Result<RelayConfig> {
        let proto = resolve_proto(self.proto, &self.listen, &self.target)?;
        let mut cfg = RelayConfig::new(proto, self.listen.addr, self.target.addr);
        cfg.params = LinkParams {
            t1_s: self.t1,
            t2_s: self.t2,
            jitter_s: self.jitter,
            loss: self.loss,
            ..LinkParams::default()
        };
        cfg.seed = self.seed;
        cfg.reorder = self.reorder;
        cfg.spin_s = self.spin_us * 1e-6;
        cfg.udp_idle_s = self.udp_idle;
        cfg.realtime_priority = self.rt_priority;
        cfg.validate()?;
        Ok(cfg)
    }
}

#[derive(Serialize)]
#[serde(tag = "event", rename_all = "lowercase")]
enum Event<'a> {
    Listening {
        proto: Proto,
        listen: SocketAddr,
        target: SocketAddr,
        seed: u64,
        params: LinkParams,
    },
    Set {
        params: LinkParams,
    },
    Error {
        message: &'a str,
    },
    Stats(&'a RelayStats),
    Final(&'a RelayStats),
}

/// How the events are printed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Output {
    /// Text lines on stdout.
    Text,
    /// Text lines on stderr; the final event as one JSON document on stdout.
    Json,
    /// One JSON line per event on stdout.
    JsonLines,
}

struct Printer {
    output: Output,
}

impl Printer {
    /// A reader that went away (closed pipe) must not stop the relay, so
    /// write errors are ignored rather than panicking as `println!` would.
    fn emit(&self, e: &Event) {
        let json = || match serde_json::to_string(e) {
            Ok(s) => s,
            Err(err) => {
                serde_json::json!({"event": "error", "message": err.to_string()}).to_string()
            }
        };
        let line = |to_stderr: bool, text: String| {
            if to_stderr {
                let mut out = std::io::stderr().lock();
                let _ = writeln!(out, "{text}").and_then(|_| out.flush());
            } else {
                let mut out = std::io::stdout().lock();
                let _ = writeln!(out, "{text}").and_then(|_| out.flush());
            }
        };
        match self.output {
            Output::Text => line(false, text_of(e)),
            Output::JsonLines => line(false, json()),
            Output::Json => {
                line(true, text_of(e));
                if matches!(e, Event::Final(_)) {
                    line(false, json());
                }
            }
        }
    }
}

fn text_of(e: &Event) -> String {
    match e {
        Event::Listening {
            proto,
            listen,
            target,
            seed,
            params,
        } => format!(
            "listening: {proto}/{listen} -> {proto}/{target}  {}  seed {seed}",
            fmt_params(params)
        ),
        Event::Set { params } => format!("set: {}", fmt_params(params)),
        Event::Error { message } => format!("error: {message}"),
        Event::Stats(s) => stats_text("stats", s),
        Event::Final(s) => stats_text("final", s),
    }
}

fn fmt_params(p: &LinkParams) -> String {
    use teleop_sim::relay::impair::Dir;
    let loss = if p.loss_c2s.is_some() || p.loss_s2c.is_some() {
        format!(
            "loss c2s {} s2c {}",
            num(p.loss_for(Dir::C2s)),
            num(p.loss_for(Dir::S2c))
        )
    } else {
        format!("loss {}", num(p.loss))
    };
    format!(
        "t1 {} s  t2 {} s  jitter {} s  {loss}",
        num(p.t1_s),
        num(p.t2_s),
        num(p.jitter_s)
    )
}

fn stats_text(what: &str, s: &RelayStats) -> String {
    let mut t = format!(
        "{what}: {:.3} s  sessions {} opened, {} active, {} connect failures",
        s.elapsed_s, s.sessions_opened, s.sessions_active, s.connect_failures
    );
    for (name, d) in [("c2s (t1)", &s.c2s), ("s2c (t2)", &s.s2c)] {
        let us = |v: Option<f64>| v.map_or("-".to_string(), |v| format!("{:.0}", v * 1e6));
        t += &format!(
            "\n  {name}: {} items {} bytes, forwarded {}, dropped {} loss {} overflow, \
             {} send errors, delayed {}, order-held {}, queue {} (max {}), \
             added delay p50 {} us p99 {} us max {} us",
            d.items,
            d.bytes,
            d.forwarded,
            d.dropped_loss,
            d.dropped_overflow,
            d.send_errors,
            d.delayed,
            d.order_held,
            d.queue_depth,
            d.max_queue_depth,
            us(d.added_delay_p50_s),
            us(d.added_delay_p99_s),
            us(d.added_delay_max_s),
        );
    }
    t
}

pub fn run(a: Args) -> anyhow::Result<i32> {
    let cfg = a.config()?;
    let interval = seconds("--stats-interval", a.stats_interval)?;
    let duration = seconds("--duration", a.duration)?;
    let relay = relay::start(&cfg)?;
    let out = Printer {
        output: match (a.json, a.jsonl) {
            (true, _) => Output::Json,
            (false, true) => Output::JsonLines,
            (false, false) => Output::Text,
        },
    };
    out.emit(&Event::Listening {
        proto: cfg.proto,
        listen: relay.local_addr(),
        target: cfg.target,
        seed: cfg.seed,
        params: relay.params(),
    });
    // The control plane (stdin, signals, timers) is not timing-critical:
    // tokio on one thread. The data path runs on the relay's own threads.
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("cannot start the control runtime")?;
    let ended = rt.block_on(control_loop(&relay, &out, interval, duration));
    rt.shutdown_background();
    ended?;
    let last = relay.stop();
    out.emit(&Event::Final(&last));
    Ok(0)
}

async fn control_loop(
    relay: &RelayHandle,
    out: &Printer,
    interval: Option<Duration>,
    duration: Option<Duration>,
) -> anyhow::Result<()> {
    // A plain thread reads stdin (blocking), the loop gets its lines; the
    // channel closes at end of input.
    let (tx, mut lines) = tokio::sync::mpsc::unbounded_channel::<String>();
    std::thread::Builder::new()
        .name("link-stdin".into())
        .spawn(move || {
            for line in std::io::stdin().lock().lines() {
                let Ok(line) = line else { break };
                if tx.send(line).is_err() {
                    break;
                }
            }
        })
        .context("cannot start the stdin reader")?;
    let mut stdin_open = true;
    use tokio::signal::unix::{signal, SignalKind};
    let mut term = signal(SignalKind::terminate()).context("cannot watch SIGTERM")?;
    let mut int = signal(SignalKind::interrupt()).context("cannot watch SIGINT")?;
    let far = Duration::from_secs(86400 * 365);
    let end = tokio::time::sleep(duration.unwrap_or(far));
    tokio::pin!(end);
    let mut tick = tokio::time::interval(interval.unwrap_or(far));
    tick.tick().await;
    loop {
        tokio::select! {
            _ = &mut end => return Ok(()),
            _ = int.recv() => return Ok(()),
            _ = term.recv() => return Ok(()),
            _ = tick.tick(), if interval.is_some() => out.emit(&Event::Stats(&relay.stats())),
            line = lines.recv(), if stdin_open => match line {
                Some(line) => {
                    if apply(relay, out, &line) {
                        return Ok(());
                    }
                }
                // End of input (or an unreadable stdin): keep relaying.
                None => stdin_open = false,
            },
        }
    }
}

/// Act on one control line; true means quit.
fn apply(relay: &RelayHandle, out: &Printer, line: &str) -> bool {
    match parse_command(line) {
        Ok(ControlCommand::Quit) => return true,
        Ok(ControlCommand::Stats) => out.emit(&Event::Stats(&relay.stats())),
        Ok(ControlCommand::Nothing) => {}
        Ok(cmd @ ControlCommand::Set { .. }) => {
            match relay.set_params(cmd.apply_to(relay.params())) {
                Ok(()) => out.emit(&Event::Set {
                    params: relay.params(),
                }),
                // Once, as an event: text on stdout (stderr with --json)
                // or a JSON line.
                Err(e) => {
                    let message = format!("control `{}`: {e}", line.trim());
                    out.emit(&Event::Error { message: &message });
                }
            }
        }
        Err(e) => {
            let message = format!("control: {e}");
            out.emit(&Event::Error { message: &message });
        }
    }
    false
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn locators_take_the_protocol_or_none() {
        let l = parse_locator("tcp/127.0.0.1:18401").unwrap();
        assert_eq!(l.proto, Some(Proto::Tcp));
        assert_eq!(l.addr, "127.0.0.1:18401".parse().unwrap());
        assert_eq!(
            parse_locator("udp/127.0.0.1:0").unwrap().proto,
            Some(Proto::Udp)
        );
        assert_eq!(parse_locator("127.0.0.1:7447").unwrap().proto, None);
        let e = parse_locator("quic/127.0.0.1:1").unwrap_err();
        assert!(e.contains("unknown protocol `quic`"), "{e}");
        assert!(parse_locator("tcp/nowhere").is_err());
    }

    #[test]
    fn the_protocols_given_must_agree() {
        let tcp = parse_locator("tcp/127.0.0.1:1").unwrap();
        let udp = parse_locator("udp/127.0.0.1:2").unwrap();
        let plain = parse_locator("127.0.0.1:3").unwrap();
        assert_eq!(resolve_proto(None, &tcp, &plain).unwrap(), Proto::Tcp);
        assert_eq!(
            resolve_proto(Some(Proto::Udp), &plain, &plain).unwrap(),
            Proto::Udp
        );
        let e = resolve_proto(Some(Proto::Udp), &tcp, &plain)
            .unwrap_err()
            .to_string();
        assert_eq!(
            e,
            "--listen says tcp where --proto says udp: the relay carries one protocol"
        );
        assert!(resolve_proto(None, &tcp, &udp).is_err());
        assert!(resolve_proto(None, &plain, &plain)
            .unwrap_err()
            .to_string()
            .contains("give --proto"));
    }
}
