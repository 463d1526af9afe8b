//! Link bookkeeping, pure and allocation-free per sample: sequence filtering,
//! round-trip statistics from the header echo, message rates, loop timing.
//! Time is always passed in.
//!
//! What can be measured without synchronised clocks: only the round trip
//! T1 + T2 (header echo, [`crate::protocol::messages::Header::rtt_s`]). A
//! client -> relay -> server path with T1 != T2 cannot be split: shifting
//! delay from one direction to the other changes no observable timestamp
//! difference, because every one-way difference contains the unknown clock
//! offset. `rtt / 2` is therefore only an estimate of either one-way delay.
//! Two things are observable per direction, and both are kept here: the
//! *variation* of the one-way delay (receive time minus peer send time is
//! offset + delay; its excess over a recent minimum is the delay above its
//! recent minimum, up to clock drift over the window, see [`OneWayJitter`]),
//! and loss. The stability condition of DESIGN §5 depends only on T1 + T2,
//! so the round trip is exactly the quantity the certificate needs.
//!
//! One module per job, none of which imports `messages` (the messages
//! import the summaries): [`seq`] (sequence filter), [`header`] (the state
//! header and its builder), [`percentiles`] (histogram and window),
//! [`link_stats`] (one incoming stream), [`loop_timing`] (a periodic loop),
//! [`playout`] (a stream played at a constant delay, DESIGN eq. 13.16).

pub mod header;
pub mod link_stats;
pub mod loop_timing;
pub mod percentiles;
pub mod playout;
pub mod seq;

pub use header::{Header, HeaderBuilder};
pub use link_stats::{LinkStats, LinkSummary, OneWayJitter, RateEstimator, SlidingMin};
pub use loop_timing::{LoopTiming, LoopTimingSummary};
pub use percentiles::{LogHistogram, SampleWindow};
pub use playout::{Interpolate, Playout, PlayoutCounts, PlayoutState};
pub use seq::{SeqFilter, SeqVerdict};
