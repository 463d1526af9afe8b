//! A panic in the slave loop's tick does not leave the amplifier where the
//! panic found it: the real `SlaveLoop` on the simulated stage, on its own
//! thread through `spawn_guarded_loop` as the server runs it, with a stage
//! whose `read` panics once the stage has been driven. The loop reports
//! the panic, and every voltage written after it ramps to 0 V within the
//! slew limit.
//!
//!   cargo test -p teleop-server --release --test panic_safe_stop

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use teleop_common::config::Config;
use teleop_common::device::{StageDriver, StageSensors};
use teleop_common::record::Row;
use teleop_common::site::slave::SlaveSite;
use teleop_net::handoff::{latest, queue};
use teleop_net::pubsub::STATE_QUEUE_DEPTH;
use teleop_net::record::Recorder;
use teleop_net::rt_loop::{spawn_guarded_loop, LoopConfig};
use teleop_net::MonotonicClock;
use teleop_server::drivers::{self, DriverContext, ServerStage};
use teleop_server::slave_loop::{LoopFlags, LoopIo, SlaveLoop, SlaveLoopParams};

/// The simulated stage, panicking in `read` from read number `panic_at`
/// on, and keeping every voltage written.
struct Faulty {
    inner: Box<dyn ServerStage>,
    reads: Arc<AtomicU64>,
    panic_at: u64,
    written: Arc<Mutex<Vec<f64>>>,
}

impl StageDriver for Faulty {
    fn name(&self) -> &str {
        "faulty"
    }
    fn read(&mut self, t_s: f64) -> StageSensors {
        if self.reads.fetch_add(1, Ordering::Relaxed) >= self.panic_at {
            panic!("injected fault in read");
        }
        self.inner.read(t_s)
    }
    fn write_voltage(&mut self, voltage_v: f64, dt_s: f64) -> f64 {
        let v = self.inner.write_voltage(voltage_v, dt_s);
        self.written.lock().unwrap().push(v);
        v
    }
    fn travel_m(&self) -> f64 {
        self.inner.travel_m()
    }
}

impl ServerStage for Faulty {}

#[test]
fn a_panic_in_a_tick_ramps_the_voltage_to_zero_within_the_slew_limit() {
    let cfg = Config::preset("loopback").unwrap();
    let driver = drivers::find("sim").unwrap();
    let ctx = DriverContext { cfg: &cfg };
    let (model, _) = (driver.identify.unwrap())(&ctx).unwrap();
    let written = Arc::new(Mutex::new(Vec::new()));
    let reads = Arc::new(AtomicU64::new(0));
    // 0.3 s of loop time: the stage is parking, its voltage well off 0.
    let panic_at = 3000;
    let stage = Faulty {
        inner: (driver.open)(&ctx).unwrap(),
        reads: reads.clone(),
        panic_at,
        written: written.clone(),
    };
    let site = SlaveSite::new(
        cfg.slave_site_params(cfg.certified_delay_s(None)),
        model.compensator(0.0).unwrap(),
    )
    .unwrap();
    let (_master_tx, master_rx) = latest();
    let (_cmd_tx, commands) = latest();
    let (_operator_tx, operator) = latest();
    let (slave_tx, _slave_rx) = queue(STATE_QUEUE_DEPTH);
    let (snapshot_tx, _snap_rx) = latest();
    let (final_tx, _final_rx) = latest();
    let path = std::env::temp_dir().join(format!("teleop-panic-{}.csv", std::process::id()));
    let (recorder, record) = Recorder::<Row>::create(&path, 1 << 16, &cfg.record).unwrap();
    let io = LoopIo {
        master_all: None,
        master_rx,
        commands,
        operator,
        slave_tx,
        snapshot_tx,
        final_tx,
        flags: Arc::new(LoopFlags::default()),
        record: Some(record),
    };
    let body = SlaveLoop::new(SlaveLoopParams::new(cfg.clone()), site, Box::new(stage), io);
    let period_s = 1.0 / cfg.slave.rate_hz;
    let handle = spawn_guarded_loop(
        LoopConfig::new("slave-loop", period_s).with_spin_margin_s(0.0),
        MonotonicClock::new(),
        body,
    )
    .unwrap();
    // The loop ends by itself once its safe stop is done.
    let report = handle.join().expect("the thread must not die of the panic");
    let panic = report.panic.expect("the panic is reported");
    assert!(panic.contains("injected fault in read"), "{panic}");

    let v = written.lock().unwrap().clone();
    let before = (panic_at as usize).min(v.len());
    let last_driven = v[before - 1];
    assert!(
        last_driven.abs() > 0.05,
        "the stage was at {last_driven} V: the test needs a voltage to ramp down"
    );
    let ramp = &v[before..];
    assert!(!ramp.is_empty(), "nothing was written after the panic");
    // Toward 0 V, never faster than the slew limit, ending at 0 V.
    let step = cfg.slave.amplifier.slew_v_per_s * period_s;
    let mut prev = last_driven;
    for &x in ramp {
        assert!((x - prev).abs() <= step * (1.0 + 1e-9), "{prev} -> {x} V");
        assert!(x.abs() <= prev.abs(), "{prev} -> {x} V: away from 0");
        prev = x;
    }
    assert_eq!(*ramp.last().unwrap(), 0.0);
    let needed = (last_driven.abs() / step).ceil() as usize;
    assert!(
        ramp.len() <= needed + 1,
        "{} steps for a ramp of {needed}",
        ramp.len()
    );
    // Every step of the ramp is in the record, after the last regular row.
    let info = recorder.finish();
    assert_eq!(info.rows_dropped, 0);
    let text = std::fs::read_to_string(&path).unwrap();
    let last_line = text.lines().last().unwrap();
    assert!(
        last_line.contains(",0.0,") || last_line.contains(",0,"),
        "{last_line}"
    );
    assert_eq!(
        info.rows_written as usize,
        before + ramp.len(),
        "one row per tick, the ramp's included"
    );
    std::fs::remove_file(path).ok();
}
