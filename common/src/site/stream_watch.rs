//! The master's watch on the slave stream (DESIGN §10, eqs. 10.11-10.12):
//! the client's counterpart of the slave's watchdog (10.5). A session whose
//! slave states stop arriving while both processes live (a one-way outage,
//! a stalled publisher) must not leave the handle rendering the last force
//! it heard. After the session's watchdog time T_wd (the server's, from the
//! Accept) without a fresh slave state, the link gain falls linearly from 1
//! to 0 over the fade time; the master site blends its law into damping
//! only with it ([`super::master::MasterSite::step_linked`]). Lost latches
//! until a new session, as the slave's Hold does.
//!
//! Pure and clock-injected: every input carries its time.

/// The watch's parameters for one session.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StreamWatchParams {
    /// No fresh slave state for this long loses the link [s] (T_wd, 10.7).
    pub watchdog_s: f64,
    /// The link gain falls from 1 to 0 over this time [s].
    pub fade_s: f64,
}

/// What the watch says this sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StreamHealth {
    /// No session: nothing to watch (gain 1; the loop sends nothing).
    Idle,
    /// Fresh slave states within the watchdog.
    Live,
    /// Lost at `since_s`, after `silent_s` without a fresh slave state;
    /// the gain is fading (or has faded) out.
    Lost { since_s: f64, silent_s: f64 },
}

/// The watch (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StreamWatch {
    p: StreamWatchParams,
    /// The session started (its timer starts here, as the slave's does at
    /// engagement).
    started_s: Option<f64>,
    last_fresh_s: Option<f64>,
    lost: Option<(f64, f64)>,
}

impl Default for StreamWatch {
    fn default() -> Self {
        Self {
            p: StreamWatchParams {
                watchdog_s: f64::INFINITY,
                fade_s: 1.0,
            },
            started_s: None,
            last_fresh_s: None,
            lost: None,
        }
    }
}

impl StreamWatch {
    /// A new session starts at `now_s` with these parameters: the watch
    /// starts afresh (a lost link is forgotten).
    pub fn start(&mut self, now_s: f64, p: StreamWatchParams) {
        *self = Self {
            p,
            started_s: Some(now_s),
            last_fresh_s: None,
            lost: None,
        };
    }

    /// No session any more.
    pub fn stop(&mut self) {
        *self = Self::default();
    }

    /// A fresh slave state of the session arrived at `received_at_s`.
    /// After the link was lost it changes nothing: only a new session
    /// restores the gain (the slave holds meanwhile).
    pub fn on_fresh(&mut self, received_at_s: f64) {
        if self.started_s.is_some() && self.lost.is_none() {
            self.last_fresh_s = Some(
                self.last_fresh_s
                    .map_or(received_at_s, |l| l.max(received_at_s)),
            );
        }
    }

    /// One sample at `now_s`: the health (10.11) and the link gain (10.12).
    pub fn step(&mut self, now_s: f64) -> (StreamHealth, f64) {
        let Some(started) = self.started_s else {
            return (StreamHealth::Idle, 1.0);
        };
        if self.lost.is_none() {
            let last = self.last_fresh_s.unwrap_or(started).max(started);
            let silent_s = now_s - last;
            if silent_s > self.p.watchdog_s {
                self.lost = Some((now_s, silent_s));
            }
        }
        match self.lost {
            None => (StreamHealth::Live, 1.0),
            Some((since_s, silent_s)) => {
                // eq. 10.12: linear from 1 at the loss to 0 after the fade.
                let gain = (1.0 - (now_s - since_s) / self.p.fade_s).clamp(0.0, 1.0);
                (StreamHealth::Lost { since_s, silent_s }, gain)
            }
        }
    }

    pub fn params(&self) -> StreamWatchParams {
        self.p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const P: StreamWatchParams = StreamWatchParams {
        watchdog_s: 0.02,
        fade_s: 0.05,
    };

    #[test]
    fn idle_watches_nothing() {
        let mut w = StreamWatch::default();
        assert_eq!(w.step(100.0), (StreamHealth::Idle, 1.0));
        w.on_fresh(1.0);
        assert_eq!(w.step(1e6), (StreamHealth::Idle, 1.0));
    }

    #[test]
    fn fresh_states_keep_the_gain_and_silence_loses_it_after_the_watchdog() {
        let mut w = StreamWatch::default();
        w.start(10.0, P);
        for k in 0..100 {
            let t = 10.0 + k as f64 * 1e-3;
            w.on_fresh(t);
            assert_eq!(w.step(t + 1e-4), (StreamHealth::Live, 1.0));
        }
        let last = 10.099;
        // Silent: live up to the watchdog, lost just after it.
        assert_eq!(w.step(last + 0.0199).0, StreamHealth::Live);
        let (h, g) = w.step(last + 0.0201);
        let StreamHealth::Lost { since_s, silent_s } = h else {
            panic!("{h:?}");
        };
        assert!((since_s - (last + 0.0201)).abs() < 1e-12);
        assert!((silent_s - 0.0201).abs() < 1e-9);
        assert_eq!(g, 1.0);
        // The fade: linear, 0 after fade_s, and it stays there.
        let (_, g) = w.step(since_s + 0.025);
        assert!((g - 0.5).abs() < 1e-9, "{g}");
        assert_eq!(w.step(since_s + 0.05).1, 0.0);
        assert_eq!(w.step(since_s + 10.0).1, 0.0);
    }

    #[test]
    fn the_timer_starts_with_the_session_and_lost_latches_until_the_next() {
        let mut w = StreamWatch::default();
        w.start(5.0, P);
        // Nothing ever arrives: lost one watchdog after the start.
        assert_eq!(w.step(5.019).0, StreamHealth::Live);
        assert!(matches!(w.step(5.021).0, StreamHealth::Lost { .. }));
        // States coming back do not restore the gain...
        w.on_fresh(5.2);
        assert!(matches!(w.step(5.2).0, StreamHealth::Lost { .. }));
        assert_eq!(w.step(5.2).1, 0.0);
        // ...a new session does.
        w.start(6.0, P);
        w.on_fresh(6.001);
        assert_eq!(w.step(6.002), (StreamHealth::Live, 1.0));
        // A state of an earlier session's time does not count as fresh.
        w.start(7.0, P);
        w.on_fresh(6.5);
        assert_eq!(w.step(7.019).0, StreamHealth::Live);
        assert!(matches!(w.step(7.021).0, StreamHealth::Lost { .. }));
    }
}
