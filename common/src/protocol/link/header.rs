//! The header of every state message and the builder that stamps it: the
//! sequence number, the send time and the echo of the peer's last message,
//! from which each side measures the round trip on its own clock (DESIGN §8).

use super::super::validate::{finite, in_range, optional, Validate, ValidationError, MAX_DELAY_S};
use serde::{Deserialize, Serialize};

/// Sequence number, send time and echo of the peer's last message.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Header {
    /// Per-stream counter, +1 per message, restarting at 0 with each session.
    pub seq: u64,
    /// Sender's own monotonic clock when this message was sent [s].
    pub sent_at_s: f64,
    /// Sender's wall clock (UNIX time) when this message was sent [s], if it
    /// has one. The receiver's `received_unix - sent_at_unix_s` is the
    /// one-way delay when both sites' clocks agree: exact on one host, off by
    /// the clock difference between hosts (NTP: ~1 ms, PTP: ~1 us).
    pub sent_at_unix_s: Option<f64>,
    /// `sent_at_s` of the last peer message the sender received, copied
    /// verbatim: it is on the *receiver's* clock. `None` before any.
    pub echo_peer_sent_at_s: Option<f64>,
    /// Time the sender held that peer message: from its arrival to the
    /// sending of this message [s]. 0 when there is no echo.
    pub echo_hold_s: f64,
}

impl Header {
    /// Round trip seen by the receiver of this header, on its own clock:
    /// `received_at_s - echo_peer_sent_at_s - echo_hold_s` [s]. `None` if the
    /// header carries no echo or the result is negative (clock misuse).
    pub fn rtt_s(&self, received_at_s: f64) -> Option<f64> {
        let echo = self.echo_peer_sent_at_s?;
        let rtt = received_at_s - echo - self.echo_hold_s;
        (rtt.is_finite() && rtt >= 0.0).then_some(rtt)
    }
}

impl Validate for Header {
    fn validate(&self) -> Result<(), ValidationError> {
        finite("header.sent_at_s", self.sent_at_s)?;
        optional("header.sent_at_unix_s", self.sent_at_unix_s, finite)?;
        optional(
            "header.echo_peer_sent_at_s",
            self.echo_peer_sent_at_s,
            finite,
        )?;
        in_range("header.echo_hold_s", self.echo_hold_s, 0.0, MAX_DELAY_S)
    }
}

/// Builds outgoing headers: counts `seq` and echoes the last peer message.
/// Keep one per outgoing stream, on the thread that sends.
#[derive(Debug, Clone, Default)]
pub struct HeaderBuilder {
    next_seq: u64,
    echo_peer_sent_at_s: Option<f64>,
    echo_received_at_s: f64,
    /// UNIX time minus the sender's clock [s] (`Clock::unix_offset_s`).
    unix_offset_s: Option<f64>,
}

impl HeaderBuilder {
    pub fn new() -> Self {
        Self::default()
    }

    /// Stamp `sent_at_unix_s = now_s + unix_offset_s` on every header, for
    /// one-way delay measurement at the receiver; `None` leaves it out.
    pub fn with_unix_offset(mut self, unix_offset_s: Option<f64>) -> Self {
        self.unix_offset_s = unix_offset_s;
        self
    }

    /// A peer message with header `peer` arrived at `received_at_s` (own clock).
    pub fn on_peer_message(&mut self, peer: &Header, received_at_s: f64) {
        self.echo_peer_sent_at_s = Some(peer.sent_at_s);
        self.echo_received_at_s = received_at_s;
    }

    /// Header of the next outgoing message, sent at `now_s` (own clock).
    pub fn next(&mut self, now_s: f64) -> Header {
        let seq = self.next_seq;
        self.next_seq += 1;
        let (echo, hold) = match self.echo_peer_sent_at_s {
            Some(e) => (Some(e), (now_s - self.echo_received_at_s).max(0.0)),
            None => (None, 0.0),
        };
        Header {
            seq,
            sent_at_s: now_s,
            sent_at_unix_s: self.unix_offset_s.map(|o| now_s + o),
            echo_peer_sent_at_s: echo,
            echo_hold_s: hold,
        }
    }

    /// New session: sequence restarts at 0 and the echo is forgotten (the
    /// wall-clock offset is a property of the clock and is kept).
    pub fn reset(&mut self) {
        *self = Self {
            unix_offset_s: self.unix_offset_s,
            ..Self::default()
        };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_echo_gives_round_trip_on_own_clock() {
        // Client clock = server clock + 1000 s (unsynchronised).
        // T1 = 3 ms client -> server, T2 = 1 ms back, server holds 0.25 ms.
        let offset = 1000.0;
        let mut client = HeaderBuilder::new();
        let mut server = HeaderBuilder::new();
        let c_sent = client.next(5.0 + offset);
        assert_eq!(c_sent.echo_peer_sent_at_s, None);
        let s_recv = 5.003;
        server.on_peer_message(&c_sent, s_recv);
        let s_sent = server.next(s_recv + 0.25e-3);
        assert!((s_sent.echo_hold_s - 0.25e-3).abs() < 1e-12);
        let c_recv = s_recv + 0.25e-3 + 1e-3 + offset;
        let rtt = s_sent.rtt_s(c_recv).unwrap();
        assert!((rtt - 4e-3).abs() < 1e-9, "{rtt}");
        assert_eq!(client.next(6.0).seq, 1);
        client.reset();
        assert_eq!(client.next(6.0).seq, 0);
    }
}
