//! A case of `delay-effects`: the link (one-way delays, jitter, loss, the
//! transport, delay steps during the session) and, when the case names
//! them, its gains and its passivity mode; parsed from `--case`, checked
//! once, and what the certificate predicts for its handshake.

use super::super::demo::DelayStep;
use serde::Serialize;
use std::path::PathBuf;
use teleop_common::config::{Config, PassivityMode};
use teleop_sim::relay::Proto;

/// Largest one-way delay or jitter a case takes [s].
const MAX_DELAY_S: f64 = 10.0;

/// Where a case's gains come from, when it names them.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Gains {
    Preset(String),
    Config(PathBuf),
}

/// One session of the sweep.
#[derive(Debug, Clone, PartialEq)]
pub struct Case {
    pub t1_s: f64,
    pub t2_s: f64,
    pub jitter_s: f64,
    /// Drop probability per datagram, each direction (UDP only).
    pub loss: f64,
    /// None: the sweep's `--link-proto`.
    pub proto: Option<Proto>,
    /// New delays applied to the running relay.
    pub steps: Vec<DelayStep>,
    /// None: the sweep's `--preset`/`--config`.
    pub gains: Option<Gains>,
    /// None: what the config says (`passivity.mode`, `off` by default).
    pub passivity: Option<PassivityMode>,
    /// Config overrides of this case, after the sweep's `--set`s.
    pub sets: Vec<String>,
    /// The table's name for the case; None: made from the rest.
    pub label: Option<String>,
}

/// The syntax, for `--help` and the errors.
pub const SYNTAX: &str = "T1_S:T2_S[:JITTER_S][,KEY=VALUE...]";

impl Case {
    /// A link of `t1_s` and `t2_s` and nothing else.
    pub fn link(t1_s: f64, t2_s: f64) -> Case {
        Case {
            t1_s,
            t2_s,
            jitter_s: 0.0,
            loss: 0.0,
            proto: None,
            steps: Vec::new(),
            gains: None,
            passivity: None,
            sets: Vec::new(),
            label: None,
        }
    }
}

fn seconds(text: &str, what: &str, v: &str) -> Result<f64, String> {
    let x: f64 = v
        .trim()
        .parse()
        .map_err(|_| format!("{text:?}: {what} {v:?} is not a number"))?;
    if x.is_finite() && (0.0..=MAX_DELAY_S).contains(&x) {
        Ok(x)
    } else {
        Err(format!(
            "{text:?}: {what} {}: must be within 0..={MAX_DELAY_S} s",
            v.trim()
        ))
    }
}

impl std::str::FromStr for Case {
    type Err = String;
    fn from_str(text: &str) -> Result<Self, String> {
        let mut items = text.split(',');
        let link = items.next().unwrap_or_default();
        let parts: Vec<&str> = link.split(':').collect();
        let (t1, t2, j) = match parts.as_slice() {
            [t1, t2] => (*t1, *t2, "0"),
            [t1, t2, j] => (*t1, *t2, *j),
            _ => {
                return Err(format!(
                    "{text:?}: expected {SYNTAX} (T1_S:T2_S or T1_S:T2_S:JITTER_S first)"
                ))
            }
        };
        let mut c = Case::link(seconds(text, "T1_S", t1)?, seconds(text, "T2_S", t2)?);
        c.jitter_s = seconds(text, "JITTER_S", j)?;
        let mut seen: Vec<&str> = Vec::new();
        for item in items {
            let (key, value) = item.split_once('=').ok_or_else(|| {
                format!("{text:?}: {item:?}: expected KEY=VALUE after the delays ({SYNTAX})")
            })?;
            let (key, value) = (key.trim(), value.trim());
            let repeatable = matches!(key, "step" | "set");
            if !repeatable && seen.contains(&key) {
                return Err(format!("{text:?}: {key} given twice"));
            }
            seen.push(key);
            match key {
                "preset" | "config" if c.gains.is_some() => {
                    return Err(format!(
                        "{text:?}: preset and config both given: one source of gains per case"
                    ))
                }
                "preset" if !value.is_empty() => c.gains = Some(Gains::Preset(value.into())),
                "config" if !value.is_empty() => c.gains = Some(Gains::Config(value.into())),
                "passivity" => {
                    c.passivity = Some(match value {
                        "off" => PassivityMode::Off,
                        "tdpa" => PassivityMode::Tdpa,
                        _ => {
                            return Err(format!(
                                "{text:?}: passivity={value:?}: expected off or tdpa"
                            ))
                        }
                    })
                }
                "loss" => {
                    let x: f64 = value
                        .parse()
                        .map_err(|_| format!("{text:?}: loss={value:?} is not a number"))?;
                    if !(x.is_finite() && (0.0..1.0).contains(&x)) {
                        return Err(format!(
                            "{text:?}: loss={value}: a fraction of the datagrams, 0 <= loss < 1"
                        ));
                    }
                    c.loss = x;
                }
                "proto" => {
                    c.proto = Some(match value {
                        "tcp" => Proto::Tcp,
                        "udp" => Proto::Udp,
                        _ => return Err(format!("{text:?}: proto={value:?}: expected tcp or udp")),
                    })
                }
                "step" => c
                    .steps
                    .push(value.parse().map_err(|e| format!("{text:?}: step: {e}"))?),
                "set" if value.contains('=') => c.sets.push(value.into()),
                "set" => {
                    return Err(format!(
                        "{text:?}: set={value:?}: expected set=KEY=VALUE (a config override)"
                    ))
                }
                "label" if !value.is_empty() => c.label = Some(value.into()),
                "preset" | "config" | "label" => {
                    return Err(format!("{text:?}: {key}= needs a value"))
                }
                _ => {
                    return Err(format!(
                        "{text:?}: unknown key {key:?}: expected preset, config, passivity, \
                         loss, proto, step, set or label"
                    ))
                }
            }
        }
        if c.loss > 0.0 && c.proto == Some(Proto::Tcp) {
            return Err(format!(
                "{text:?}: loss={} with proto=tcp: the relay drops datagrams, it cannot drop \
                 from a TCP stream; use proto=udp",
                c.loss
            ));
        }
        Ok(c)
    }
}

/// The gains' name in a table: the preset, or the file.
pub fn gains_name(g: &Gains) -> String {
    match g {
        Gains::Preset(p) => p.clone(),
        Gains::Config(p) => p.display().to_string(),
    }
}

fn rtt_ms(t1_s: f64, t2_s: f64) -> String {
    format!("{:.0} ms", (t1_s + t2_s) * 1e3)
}

impl Case {
    /// The transport of this case in a sweep whose `--link-proto` is `default`.
    pub fn proto_or(&self, default: Proto) -> Proto {
        self.proto.unwrap_or(default)
    }

    /// The link in words: "RTT 100 ms +-50 ms jitter", "RTT 10 -> 400 ms at
    /// 5 s", "RTT 100 ms, 2 % loss", "RTT 100 ms, 2 % loss from 8 s".
    pub fn link_label(&self) -> String {
        let pct = |l: f64| teleop_common::fmt::num(l * 100.0);
        let mut delays = rtt_ms(self.t1_s, self.t2_s);
        let mut extras = Vec::new();
        if self.jitter_s > 0.0 {
            delays += &format!(" +-{:.0} ms jitter", self.jitter_s * 1e3);
        }
        if self.loss > 0.0 {
            extras.push(format!("{} % loss", pct(self.loss)));
        }
        let (mut t1, mut t2) = (self.t1_s, self.t2_s);
        for st in &self.steps {
            let at = teleop_common::fmt::num(st.at_s);
            if (st.t1_s, st.t2_s) != (t1, t2) {
                delays = format!(
                    "{} -> {} at {at} s",
                    delays.trim_end_matches(" ms"),
                    rtt_ms(st.t1_s, st.t2_s)
                );
                (t1, t2) = (st.t1_s, st.t2_s);
            }
            if let Some(l) = st.loss {
                extras.push(format!("{} % loss from {at} s", pct(l)));
            }
        }
        let mut s = format!("RTT {delays}");
        for e in extras {
            s += ", ";
            s += &e;
        }
        s
    }

    /// The table's name of the case: its label, or the link and, when the
    /// case names them, the gains and the passivity mode.
    pub fn label(&self) -> String {
        if let Some(l) = &self.label {
            return l.clone();
        }
        let tdpa = self.passivity == Some(PassivityMode::Tdpa);
        let what = match (&self.gains, self.passivity) {
            (None, None) => return self.link_label(),
            (Some(g), _) if tdpa => format!("{} + tdpa", gains_name(g)),
            (Some(g), _) => gains_name(g),
            (None, _) if tdpa => "tdpa".into(),
            (None, _) => "passivity off".into(),
        };
        format!("{}, {what}", self.link_label())
    }

    /// The `--set`s of this case's sessions: the sweep's, the case's, then
    /// its passivity mode.
    pub fn overrides(&self, sweep: &[String]) -> Vec<String> {
        let mut v = sweep.to_vec();
        v.extend(self.sets.iter().cloned());
        if let Some(p) = self.passivity {
            v.push(format!("passivity.mode={p}"));
        }
        v
    }
}

/// What the certificate predicts for a case's handshake.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Expect {
    Accept,
    Refuse,
    /// The measured round trip decides (the case is near what the gains
    /// tolerate): no verdict.
    Either,
}

/// What a loaded machine may add to the configured round trip's p99 before
/// a refusal is no longer the certificate's verdict on the link [s]. The
/// case is "either" inside this band.
pub const LOAD_ALLOWANCE_S: f64 = 5e-3;

/// The certificate's verdict on the case's starting link (the handshake is
/// made before any step): refused if the gains fail at the configured round
/// trip (the handshake measures at least that), accepted if they pass at the
/// largest the jitter allows plus [`LOAD_ALLOWANCE_S`], else either. With
/// `passivity.mode = tdpa` the check is at T_loc (DESIGN eq. 13.12).
pub fn expect(cfg: &Config, c: &Case) -> Result<Expect, String> {
    let passes = |rtt_s: f64| -> Result<bool, String> {
        cfg.certify(Some(rtt_s))
            .map(|cert| cert.passes())
            .map_err(|e| format!("the gains cannot be checked: {e}"))
    };
    let low_s = c.t1_s + c.t2_s;
    let high_s = low_s + 2.0 * c.jitter_s + LOAD_ALLOWANCE_S;
    Ok(if !passes(low_s)? {
        Expect::Refuse
    } else if passes(high_s)? {
        Expect::Accept
    } else {
        Expect::Either
    })
}

/// A step to a round trip of `to_rtt_s`, split evenly, at `at_s`.
fn step(at_s: f64, to_rtt_s: f64) -> DelayStep {
    DelayStep {
        at_s,
        t1_s: to_rtt_s / 2.0,
        t2_s: to_rtt_s / 2.0,
        loss: None,
    }
}

/// The default sweep: 0, 10, 100 and 400 ms of round trip split evenly, and
/// 100 ms with +-10 ms of jitter on each direction, with the sweep's gains.
pub fn default_cases() -> Vec<Case> {
    let mut v: Vec<Case> = [0.0, 0.01, 0.1, 0.4]
        .iter()
        .map(|rtt| Case::link(rtt / 2.0, rtt / 2.0))
        .collect();
    let mut j = Case::link(0.05, 0.05);
    j.jitter_s = 0.01;
    v.push(j);
    v
}

/// When the `--tdpa` sweep's delay step comes: seconds after the client
/// starts, in the press (the puncture comes ~5 s after engagement).
pub const TDPA_STEP_AT_S: f64 = 5.0;

/// The declared round-trip bound of the `--tdpa` sweep's `loopback + tdpa`
/// cases [s]: `wan`'s. The layer makes the gains' check independent of it
/// (DESIGN eq. 13.12); the supervisor's delay and watchdog rules still
/// count from it (9.2), and a session of a 400 ms link must declare it.
pub const TDPA_DELAY_BOUND_S: f64 = 0.5;

/// The links of the `--tdpa` sweep (issue 17): 0, 10, 100, 400 ms of round
/// trip, 100 ms +-50 ms jitter on each direction, a step 10 -> 400 ms at
/// [`TDPA_STEP_AT_S`], 100 ms with 2 % loss on UDP.
fn tdpa_links() -> Vec<Case> {
    let mut v = default_cases();
    v.truncate(4);
    let mut j = Case::link(0.05, 0.05);
    j.jitter_s = 0.05;
    v.push(j);
    let mut s = Case::link(0.005, 0.005);
    s.steps.push(step(TDPA_STEP_AT_S, 0.4));
    v.push(s);
    let mut l = Case::link(0.05, 0.05);
    l.loss = 0.02;
    l.proto = Some(Proto::Udp);
    v.push(l);
    // The same loss from after the handshake: the client's probes time a
    // reply whose query's end was lost at the whole 2 s timeout, and one
    // such probe refuses the session (docs/DELAY.md); this measures what
    // the loss does to the session itself.
    let mut l = Case::link(0.05, 0.05);
    l.steps.push(DelayStep {
        loss: Some(0.02),
        ..step(TDPA_LOSS_AT_S, 0.1)
    });
    l.proto = Some(Proto::Udp);
    v.push(l);
    v
}

/// When the `--tdpa` sweep's second loss case starts dropping: seconds
/// after the client starts, after the handshake (about 5 s at 100 ms of
/// round trip: the two sides' probes one at a time), before the press.
pub const TDPA_LOSS_AT_S: f64 = 8.0;

/// The free-motion task of the `--tdpa` sweep's tracking rows: no cell, the
/// 0.2 -> 1 Hz chirp within the travel over `duration_s` (the `free`
/// scenario's settings, sim/src/runner/scenario.rs).
fn free_motion_sets(duration_s: f64) -> Vec<String> {
    vec![
        "world.cell.enabled=false".into(),
        "world.operator.task=free_motion".into(),
        format!("world.operator.free_motion.sweep_duration_s={duration_s:e}"),
        "world.operator.free_motion.center_rad=1.2".into(),
        "world.operator.free_motion.end_frequency_hz=1.0".into(),
        "world.operator.free_motion.amplitude_rad=1.0".into(),
    ]
}

/// The `--tdpa` sweep: each link with `wan` and no layer, then with
/// `loopback` and the layer; then free motion, `loopback` without the layer
/// at no delay against `loopback + tdpa` at 400 ms (the issue's tracking
/// target).
pub fn tdpa_cases(duration_s: f64) -> Vec<Case> {
    let mut v = Vec::new();
    for link in tdpa_links() {
        let mut wan = link.clone();
        wan.gains = Some(Gains::Preset("wan".into()));
        wan.passivity = Some(PassivityMode::Off);
        v.push(wan);
        let mut stiff = link;
        stiff.gains = Some(Gains::Preset("loopback".into()));
        stiff.passivity = Some(PassivityMode::Tdpa);
        stiff
            .sets
            .push(format!("link.delay_bound_s={TDPA_DELAY_BOUND_S}"));
        v.push(stiff);
    }
    let mut free0 = Case::link(0.0, 0.0);
    free0.gains = Some(Gains::Preset("loopback".into()));
    free0.passivity = Some(PassivityMode::Off);
    free0.sets = free_motion_sets(duration_s);
    free0.label = Some("free motion, RTT 0 ms, loopback".into());
    v.push(free0);
    let mut free400 = Case::link(0.2, 0.2);
    free400.gains = Some(Gains::Preset("loopback".into()));
    free400.passivity = Some(PassivityMode::Tdpa);
    free400.sets = free_motion_sets(duration_s);
    free400
        .sets
        .push(format!("link.delay_bound_s={TDPA_DELAY_BOUND_S}"));
    free400.label = Some("free motion, RTT 400 ms, loopback + tdpa".into());
    v.push(free400);
    // The jitter link again with the playout (DESIGN eq. 13.16), J the
    // jitter's spread and a margin for a loaded machine's scheduling.
    let mut played = v
        .iter()
        .find(|c| c.jitter_s > 0.0 && c.passivity == Some(PassivityMode::Tdpa))
        .cloned()
        .expect("the sweep has a jitter link");
    let j_s = playout_for_jitter_s(played.jitter_s);
    played.sets.push(format!("passivity.playout_s={j_s}"));
    played.label = Some(format!(
        "{}, loopback + tdpa, playout {:.0} ms",
        played.link_label(),
        j_s * 1e3
    ));
    v.push(played);
    v
}

/// Margin of a playout over a link's jitter spread [s]: scheduling on a
/// loaded machine and the relay's own timing.
pub const PLAYOUT_MARGIN_S: f64 = 0.02;

/// The playout J for a link of +- `jitter_s` each way: its spread, 2
/// `jitter_s`, plus [`PLAYOUT_MARGIN_S`] (0.12 s for +- 50 ms).
pub fn playout_for_jitter_s(jitter_s: f64) -> f64 {
    2.0 * jitter_s + PLAYOUT_MARGIN_S
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_old_syntax_still_parses() {
        let c: Case = "0.1:0.05".parse().unwrap();
        assert_eq!((c.t1_s, c.t2_s, c.jitter_s), (0.1, 0.05, 0.0));
        assert_eq!(c, Case::link(0.1, 0.05));
        let c: Case = "0.1:0.05:0.002".parse().unwrap();
        assert_eq!(c.jitter_s, 0.002);
        assert!("0.1".parse::<Case>().unwrap_err().contains("expected"));
        assert!("0.1:x".parse::<Case>().unwrap_err().contains("T2_S"));
        assert!("0.1:-1".parse::<Case>().unwrap_err().contains("within"));
        let d = default_cases();
        assert_eq!(d.len(), 5);
        assert_eq!(d[3].label(), "RTT 400 ms");
        assert_eq!(d[4].label(), "RTT 100 ms +-10 ms jitter");
    }

    #[test]
    fn every_key_parses() {
        let c: Case = "0.005:0.005,preset=loopback,passivity=tdpa,proto=udp,loss=0.02,\
                       step=5:0.2:0.2,step=8:0.01:0.01,set=link.delay_bound_s=0.5,\
                       set=world.cell.enabled=false"
            .parse()
            .unwrap();
        assert_eq!(c.gains, Some(Gains::Preset("loopback".into())));
        assert_eq!(c.passivity, Some(PassivityMode::Tdpa));
        assert_eq!(c.proto, Some(Proto::Udp));
        assert_eq!(c.loss, 0.02);
        assert_eq!(
            c.steps,
            vec![
                DelayStep {
                    at_s: 5.0,
                    t1_s: 0.2,
                    t2_s: 0.2,
                    loss: None
                },
                DelayStep {
                    at_s: 8.0,
                    t1_s: 0.01,
                    t2_s: 0.01,
                    loss: None
                }
            ]
        );
        assert_eq!(
            c.overrides(&["record.batch_rows=50".into()]),
            vec![
                "record.batch_rows=50",
                "link.delay_bound_s=0.5",
                "world.cell.enabled=false",
                "passivity.mode=tdpa"
            ]
        );
        assert_eq!(
            c.label(),
            "RTT 10 -> 400 ms at 5 s -> 20 ms at 8 s, 2 % loss, loopback + tdpa"
        );
        let c: Case = "0.05:0.05,proto=udp,step=8:0.05:0.05:0.02".parse().unwrap();
        assert_eq!(c.steps[0].loss, Some(0.02));
        assert_eq!(c.label(), "RTT 100 ms, 2 % loss from 8 s");
        let c: Case = "0:0,config=my.toml,label=mine".parse().unwrap();
        assert_eq!(c.gains, Some(Gains::Config("my.toml".into())));
        assert_eq!(c.label(), "mine");
        let c: Case = " 0.05 : 0.05 : 0.05 , passivity = off ".parse().unwrap();
        assert_eq!((c.jitter_s, c.passivity), (0.05, Some(PassivityMode::Off)));
        assert_eq!(c.label(), "RTT 100 ms +-50 ms jitter, passivity off");
    }

    #[test]
    fn bad_cases_are_named() {
        for (text, want) in [
            ("0:0,passivity=on", "expected off or tdpa"),
            ("0:0,loss=2", "0 <= loss < 1"),
            ("0:0,loss=-0.1", "0 <= loss < 1"),
            ("0:0,loss=x", "loss=\"x\" is not a number"),
            ("0:0,loss=0.1,proto=tcp", "use proto=udp"),
            ("0:0,proto=sctp", "expected tcp or udp"),
            ("0:0,step=5:0.2", "expected AT_S:T1_S:T2_S[:LOSS]"),
            ("0:0,step=5:0.2:0.2:1.5", "LOSS 1.5: a fraction"),
            ("0:0,step=5:0.2:-1", "T2_S -1"),
            ("0:0,set=passivity.mode", "expected set=KEY=VALUE"),
            ("0:0,preset=wan,config=a.toml", "one source of gains"),
            ("0:0,preset=wan,preset=loopback", "preset given twice"),
            ("0:0,preset=", "preset= needs a value"),
            ("0:0,tdpa", "expected KEY=VALUE"),
            ("0:0,speed=3", "unknown key \"speed\""),
            ("0:0:11", "JITTER_S 11: must be within"),
        ] {
            let e = text.parse::<Case>().unwrap_err();
            assert!(e.contains(want), "{text}: `{e}` lacks `{want}`");
            assert!(e.contains(&format!("{text:?}")), "{text}: {e}");
        }
    }

    #[test]
    fn the_certificate_predicts_the_handshake() {
        let lb = Config::preset("loopback").unwrap();
        let tdpa = lb.with_overrides(&["passivity.mode=tdpa".into()]).unwrap();
        let wan = Config::preset("wan").unwrap();
        let at = |rtt: f64| Case::link(rtt / 2.0, rtt / 2.0);
        // loopback tolerates 48.8 ms of T: 10 ms of round trip (T = 17.2
        // ms) passes, 100 ms (T = 152 ms) does not.
        assert_eq!(expect(&lb, &at(0.01)), Ok(Expect::Accept));
        assert_eq!(expect(&lb, &at(0.1)), Ok(Expect::Refuse));
        assert_eq!(expect(&lb, &at(0.4)), Ok(Expect::Refuse));
        // Near the tolerance the measurement decides: 30 ms is T = 47.2 ms,
        // 35 ms (the allowance added) 54.7 ms.
        assert_eq!(expect(&lb, &at(0.03)), Ok(Expect::Either));
        // The layer: checked at T_loc, whatever the link.
        assert_eq!(expect(&tdpa, &at(0.4)), Ok(Expect::Accept));
        assert_eq!(expect(&wan, &at(0.4)), Ok(Expect::Accept));
        let mut j = at(0.1);
        j.jitter_s = 0.05;
        assert_eq!(expect(&wan, &j), Ok(Expect::Accept));
        assert_eq!(expect(&lb, &j), Ok(Expect::Refuse));
    }

    #[test]
    fn the_tdpa_sweep_is_the_issues_list() {
        let v = tdpa_cases(20.0);
        assert_eq!(v.len(), 19);
        let labels: Vec<String> = v.iter().map(Case::label).collect();
        for want in [
            "RTT 0 ms, wan",
            "RTT 0 ms, loopback + tdpa",
            "RTT 10 ms, wan",
            "RTT 100 ms, loopback + tdpa",
            "RTT 400 ms, wan",
            "RTT 400 ms, loopback + tdpa",
            "RTT 100 ms +-50 ms jitter, wan",
            "RTT 10 -> 400 ms at 5 s, loopback + tdpa",
            "RTT 100 ms, 2 % loss, wan",
            "RTT 100 ms, 2 % loss, loopback + tdpa",
            "RTT 100 ms, 2 % loss from 8 s, wan",
            "free motion, RTT 400 ms, loopback + tdpa",
            "RTT 100 ms +-50 ms jitter, loopback + tdpa, playout 120 ms",
        ] {
            assert!(labels.iter().any(|l| l == want), "{want}: {labels:?}");
        }
        // Every pair: the same link, wan without the layer, loopback with it.
        for pair in v[..16].chunks(2) {
            assert_eq!(pair[0].link_label(), pair[1].link_label());
            assert_eq!(pair[0].passivity, Some(PassivityMode::Off));
            assert_eq!(pair[1].passivity, Some(PassivityMode::Tdpa));
        }
        // The loss rides on UDP.
        assert!(v
            .iter()
            .filter(|c| c.loss > 0.0 || c.steps.iter().any(|s| s.loss.is_some()))
            .all(|c| c.proto == Some(Proto::Udp)));
    }
}
