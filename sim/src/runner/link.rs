//! One direction of the link on virtual time: sample-and-hold plus a pure
//! delay. Every link period the sender's latest state is put on the line;
//! it arrives `delay` later; the receiver holds the latest arrival.
//!
//! Times are integer nanoseconds so that event order (and therefore the
//! run) is exact and reproducible.

use std::collections::VecDeque;

/// A constant-delay channel carrying copies of `T`.
#[derive(Debug, Clone)]
pub struct DelayChannel<T: Copy> {
    delay_ns: u64,
    queue: VecDeque<(u64, T)>,
    latest: Option<T>,
    latest_arrival_ns: Option<u64>,
}

impl<T: Copy> DelayChannel<T> {
    /// `delay_ns` after sending, a value arrives. `send_period_ns` sizes the
    /// queue once (delay / period + 2 values are ever in flight), so sending
    /// never allocates.
    pub fn new(delay_ns: u64, send_period_ns: u64) -> Self {
        let in_flight = (delay_ns / send_period_ns.max(1)) as usize + 2;
        DelayChannel {
            delay_ns,
            queue: VecDeque::with_capacity(in_flight),
            latest: None,
            latest_arrival_ns: None,
        }
    }

    /// Put `value` on the line at `now_ns`.
    #[inline]
    pub fn send(&mut self, now_ns: u64, value: T) {
        self.queue.push_back((now_ns + self.delay_ns, value));
    }

    /// Take everything that has arrived by `now_ns`; returns the latest
    /// value received so far (held between arrivals), None before the first.
    #[inline]
    pub fn receive(&mut self, now_ns: u64) -> Option<T> {
        self.receive_each(now_ns, |_, _| {})
    }

    /// [`DelayChannel::receive`], handing `each` every value that arrived
    /// (with its arrival [ns]), in order.
    #[inline]
    pub fn receive_each(&mut self, now_ns: u64, mut each: impl FnMut(T, u64)) -> Option<T> {
        while let Some(&(at, v)) = self.queue.front() {
            if at > now_ns {
                break;
            }
            self.queue.pop_front();
            self.latest = Some(v);
            self.latest_arrival_ns = Some(at);
            each(v, at);
        }
        self.latest
    }

    /// When the latest value arrived [ns].
    pub fn latest_arrival_ns(&self) -> Option<u64> {
        self.latest_arrival_ns
    }

    pub fn delay_ns(&self) -> u64 {
        self.delay_ns
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn delivers_after_the_delay_and_holds_between_arrivals() {
        let mut c = DelayChannel::new(300, 100);
        assert_eq!(c.receive(0), None);
        for t in (0..=1000).step_by(100) {
            c.send(t, t);
            // What is received at t was sent at t - 300 (sent every 100).
            let expect = t.checked_sub(300);
            assert_eq!(c.receive(t), expect, "at {t}");
            // Between sends the value is held.
            assert_eq!(c.receive(t + 50), expect.or(None), "at {}", t + 50);
        }
        assert_eq!(c.latest_arrival_ns(), Some(1000));
    }

    #[test]
    fn zero_delay_arrives_at_once_and_never_grows() {
        let mut c = DelayChannel::new(0, 10);
        let cap = c.queue.capacity();
        for t in 0..10_000u64 {
            c.send(t * 10, t);
            assert_eq!(c.receive(t * 10), Some(t));
        }
        assert_eq!(c.queue.capacity(), cap);
    }
}
