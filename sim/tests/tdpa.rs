//! The time-domain passivity layer (DESIGN §13) on the offline runner,
//! process-free: `loopback`'s stiff gains at 0, 100 and 400 ms of round
//! trip with `passivity.mode = tdpa`, in free motion, on the cell and in the
//! termination lab (the released handle included). Everything checked is
//! deterministic (virtual time, seeded noise); nothing is timed.

use teleop_common::config::Config;
use teleop_sim::runner::identification::ModelFit;
use teleop_sim::runner::teleop::Teleop;
use teleop_sim::runner::{PreparedRun, RunOutput, RunRequest, Scenario, Summary};
use teleop_sim::terminations::{Environment, Grid, Lab, LabRequest};

const TDPA: &str = "passivity.mode=tdpa";

fn prepared(scenario: Scenario, preset: &str, rtt_s: f64, sets: &[&str]) -> PreparedRun {
    RunRequest {
        scenario,
        config: Config::preset(preset).unwrap(),
        config_label: format!("preset {preset}"),
        preset: Some(preset.into()),
        sets: sets.iter().map(|s| s.to_string()).collect(),
        t1_s: Some(rtt_s / 2.0),
        t2_s: Some(rtt_s / 2.0),
        seed: None,
        model: None,
    }
    .prepare()
    .unwrap()
}

fn run_with(p: &PreparedRun, fit: &ModelFit) -> RunOutput {
    p.execute_with(fit).unwrap()
}

/// The channel's observed energy, both ports at the same instant, at every
/// slave sample of a session: its lowest value and the input at the end
/// [J, master units].
fn lowest_channel_energy(p: &PreparedRun, fit: &ModelFit) -> (f64, f64) {
    let mut lp = teleop(p, fit);
    let n = p.session_samples();
    let mut lowest = f64::INFINITY;
    let mut input = 0.0;
    for _ in 0..n {
        lp.step();
        let (m, s) = (
            lp.master_site().port_energy(),
            lp.slave_site().port_energy(),
        );
        input = m.in_j + s.in_j;
        lowest = lowest.min(input - m.out_j - s.out_j);
    }
    (lowest, input)
}

fn teleop(p: &PreparedRun, fit: &ModelFit) -> Teleop {
    p.teleop(&fit.model).unwrap()
}

/// The energies cross between the halves with the states: the loop split
/// on two threads (`Teleop::run_split`) makes the same samples, energies
/// and drift as stepped on one, with the layer acting (the cell at 100 ms).
#[test]
fn two_threads_carry_the_energies_as_one_does() {
    let p = prepared(Scenario::Inject, "loopback", 0.1, &[TDPA]);
    let (fit, _, _) = p.model_fit().unwrap();
    let n = 60_000; // into the press: the admittance acts
    let mut one = teleop(&p, &fit);
    let stepped: Vec<_> = (0..n).map(|_| one.step()).collect();
    let mut two = teleop(&p, &fit);
    let mut split = Vec::with_capacity(n);
    two.run_split(n, |s| split.push(*s));
    assert!(stepped == split, "the samples differ");
    for lp in [&one, &two] {
        assert!(lp.slave_site().passivity().unwrap().active_samples > 0);
    }
    assert_eq!(one.master_site().passivity(), two.master_site().passivity());
    assert_eq!(one.slave_site().passivity(), two.slave_site().passivity());
    assert_eq!(one.slave_site().drift_m(), two.slave_site().drift_m());
}

/// The termination lab on `loopback` with `sets`, at round trip `delay_s`.
fn loopback_lab(sets: Vec<String>, delay_s: f64, grid: Grid) -> Lab {
    Lab::new(LabRequest {
        config: Config::preset("loopback").unwrap(),
        config_label: "preset loopback".into(),
        preset: Some("loopback".into()),
        sets,
        delay_s: Some(delay_s),
        duration_s: None,
        grid,
    })
    .unwrap()
}

fn passivity(s: &Summary) -> &teleop_sim::runner::summary::PassivitySummary {
    s.passivity.as_ref().expect("tdpa runs report the layer")
}

#[test]
fn the_layer_is_off_by_default_and_named_by_its_key() {
    let cfg = Config::preset("loopback").unwrap();
    assert_eq!(cfg.passivity_params(), None);
    let on = cfg.with_overrides(&[TDPA.into()]).unwrap();
    let p = on.passivity_params().unwrap();
    // eq. 13.2: N = kf Lm / kp.
    let n = on.scaling.force * on.master.lever_arm / on.scaling.position;
    assert!((p.power_scale - n).abs() < 1e-9 * n);
    // eq. 13.13 for loopback: (2e-4 * 2 pi 300 / 2 - 0.1125) / 0.15^2.
    let beta = (2e-4 * std::f64::consts::TAU * 300.0 / 2.0 - 0.1125) / 0.0225;
    assert!((p.damping_max_n_s_per_m - beta).abs() < 1e-9, "{p:?}");
    let bad = cfg.with_overrides(&["passivity.mode=bogus".into()]);
    assert!(bad.is_err());
    let bad = cfg
        .with_overrides(&["passivity.drift_max_m=-1".into()])
        .unwrap_err()
        .to_string();
    assert!(bad.contains("passivity.drift_max_m"), "{bad}");
    // The playout (eq. 13.16) is off by default, and refused without the
    // layer, whose argument is what covers the delay it adds.
    assert_eq!(p.playout_s, 0.0);
    let bad = cfg
        .with_overrides(&["passivity.playout_s=0.1".into()])
        .unwrap_err()
        .to_string();
    assert!(
        bad.contains("passivity.playout_s") && bad.contains("tdpa"),
        "{bad}"
    );
    let bad = on
        .with_overrides(&["passivity.playout_s=-0.1".into()])
        .unwrap_err()
        .to_string();
    assert!(bad.contains("passivity.playout_s"), "{bad}");
    let played = on
        .with_overrides(&["passivity.playout_s=0.12".into()])
        .unwrap();
    assert_eq!(played.passivity_params().unwrap().playout_s, 0.12);
}

/// Free motion (the 0.2-1 Hz chirp) at 0, 100 and 400 ms: engaged
/// throughout, the channel's energy never below zero, the slave tracking
/// its reference as `loopback` does at no delay, and no drift (out of
/// contact the port force is 0: the layer never acts).
#[test]
fn free_motion_at_every_delay_is_passive_tracks_and_does_not_drift() {
    let base = prepared(Scenario::Free, "loopback", 0.0, &[]);
    let (fit, _, _) = base.model_fit().unwrap();
    let reference = run_with(&base, &fit).summary;
    for rtt in [0.0, 0.1, 0.4] {
        let p = prepared(Scenario::Free, "loopback", rtt, &[TDPA]);
        let out = run_with(&p, &fit);
        let s = &out.summary;
        assert!(s.hold.is_none(), "{rtt} s: {:?}", s.hold);
        // Engaged from the first master state, T1 after the start.
        let engaged = s.engaged_pct.unwrap();
        assert!(
            engaged >= 100.0 * (1.0 - rtt / s.duration_s) - 0.1,
            "{engaged} %"
        );
        let stab = s.stability.as_ref().unwrap();
        assert!(stab.certified, "{rtt} s: checked at T_loc");
        assert!((stab.checked_delay_s - 2e-4).abs() < 1e-12);
        assert!(
            s.tracking_rms_nm < 2.0 * reference.tracking_rms_nm,
            "{rtt} s: {} nm against {} nm at no delay without the layer",
            s.tracking_rms_nm,
            reference.tracking_rms_nm
        );
        let l = passivity(s);
        assert!(l.drift_peak_um.abs() < 0.01, "{rtt} s: {l:?}");
        assert!(l.deficit_j <= 1e-9 * l.input_j.max(1e-30), "{l:?}");
        let (lowest, input) = lowest_channel_energy(&p, &fit);
        assert!(
            lowest >= -1e-9 * input - 1e-15,
            "{rtt} s: channel energy down to {lowest} J, input {input} J"
        );
    }
}

/// The cell at 100 and 400 ms over a 20 s session: the channel passive at
/// every sample, the drift back under 1 um at the end, what the bounded
/// controllers could not dissipate a small share of the input, and the
/// needle going on after the puncture less than `wan`'s at the same delay.
///
/// At 400 ms the reference drifts 18 um behind the handle while the cell
/// is pressed (DESIGN §13): the hand must push the handle that much
/// further, past the scenario's 2.3 rad, so it is allowed 2.6 rad (both
/// presets; `wan` punctures long before either).
#[test]
fn pressing_the_cell_is_passive_returns_the_drift_and_beats_wan() {
    let long = "run.duration_s=20";
    let further = "world.operator.injection.max_angle_rad=2.6";
    let base = prepared(Scenario::Inject, "loopback", 0.0, &[long]);
    let (fit, _, _) = base.model_fit().unwrap();
    for (rtt, sets) in [(0.1, vec![long]), (0.4, vec![long, further])] {
        let mut ours = sets.clone();
        ours.push(TDPA);
        let p = prepared(Scenario::Inject, "loopback", rtt, &ours);
        let out = run_with(&p, &fit);
        let s = &out.summary;
        assert!(s.hold.is_none(), "{rtt} s: {:?}", s.hold);
        assert!(s.puncture_time_s.is_some(), "{rtt} s: no puncture");
        let l = passivity(s);
        // run.csv has the slave site's layer in every row, as server.csv
        // does: its drift is the summary's, its dissipation adds up to it.
        let drift_peak_um = out
            .rows
            .iter()
            .map(|r| r.drift_m.expect("a drift in every row").abs() * 1e6)
            .fold(0.0, f64::max);
        assert!(
            (drift_peak_um - l.drift_peak_um).abs() < 1e-9,
            "{drift_peak_um} um"
        );
        let last = out.rows.last().unwrap();
        assert_eq!(last.dissipated_j, Some(l.slave.dissipated_j));
        assert!(out.rows.iter().all(|r| r.energy_in_j.is_some()
            && r.energy_out_j.is_some()
            && r.peer_energy_in_j.is_some()
            && r.peer_energy_out_j.is_some()));
        assert!(
            l.drift_final_um.abs() < 1.0,
            "{rtt} s: {} um of drift left (peak {} um)",
            l.drift_final_um,
            l.drift_peak_um
        );
        assert!(
            l.deficit_pct_of_input < 1.0,
            "{rtt} s: deficit {} % of the input ({l:?})",
            l.deficit_pct_of_input
        );
        assert!(l.channel_j >= -1e-9 * l.input_j, "{l:?}");
        let (lowest, input) = lowest_channel_energy(&p, &fit);
        assert!(input > 0.0);
        // Never below zero by more than what the bounds could not
        // dissipate: 0.1 % of the input.
        assert!(
            lowest >= -1e-3 * input,
            "{rtt} s: channel energy down to {lowest} J, input {input} J"
        );
        let wan = prepared(Scenario::Inject, "wan", rtt, &sets);
        let w = run_with(&wan, &fit).summary;
        let (ours, theirs) = (
            s.needle_travel_after_puncture_um.unwrap(),
            w.needle_travel_after_puncture_um.unwrap(),
        );
        assert!(
            ours < theirs,
            "{rtt} s: needle travel {ours} um after the puncture, wan {theirs} um"
        );
    }
}

/// The termination lab at 400 ms with the layer: the released handle and a
/// firm grip against the free stage, the pressed cell and the wall, all
/// bounded and none held.
#[test]
fn the_termination_lab_at_400_ms_is_bounded_with_the_layer() {
    let lab = loopback_lab(
        vec![TDPA.into()],
        0.4,
        Grid {
            stiffness_n_per_m: vec![1000.0],
            damping_n_s_per_m: vec![2.0],
            environments: vec![Environment::Free, Environment::Cell, Environment::Wall],
        },
    );
    assert!(lab.certificate_accepts(), "checked at T_loc");
    assert_eq!(lab.delays_s().len(), 2, "no delay and the 400 ms");
    // Every case of the grid: the released hand and the grip, at each delay.
    let report = lab
        .run(|c| {
            assert!(c.bounded, "{} @ {} s: {}", c.termination, c.delay_s, c.why);
            assert!(
                c.hold.is_none(),
                "{} @ {} s: {:?}",
                c.termination,
                c.delay_s,
                c.hold
            );
        })
        .unwrap();
    assert_eq!(report.cases.len(), 12);
}

/// DESIGN eq. 13.16: 100 +- 50 ms of jitter each way on UDP, in order and
/// reordering. The soft grips against the wall: without the playout the
/// steps of the stream put the wall's force past the supervisor's limit
/// (Hold); played 0.12 s behind the fastest transit, every case is bounded
/// and none holds.
#[test]
fn under_jitter_the_playout_keeps_the_wall_cases_bounded_and_unheld() {
    let lab = |sets: &[&str]| {
        let mut all = vec![
            TDPA.to_string(),
            "run.link.jitter_s=0.05".into(),
            "run.link.proto=udp".into(),
        ];
        all.extend(sets.iter().map(|s| s.to_string()));
        loopback_lab(
            all,
            0.1022,
            Grid {
                stiffness_n_per_m: vec![100.0],
                damping_n_s_per_m: vec![0.0, 0.5, 2.0, 20.0],
                environments: vec![Environment::Wall],
            },
        )
    };
    let held = |sets: &[&str]| {
        let lab = lab(sets);
        let mut held = Vec::new();
        lab.run(|c| {
            if c.hold.is_some() || !c.bounded {
                held.push(format!("{} @ {} s: {}", c.termination, c.delay_s, c.why));
            }
        })
        .unwrap();
        held
    };
    for order in [&[][..], &["run.link.reorder=true"][..]] {
        let without = held(order);
        assert!(
            !without.is_empty(),
            "{order:?}: the stream's steps no longer reach the force limit; \
             this test no longer shows what the playout is for"
        );
        let mut with = order.to_vec();
        with.push("passivity.playout_s=0.12");
        let played = held(&with);
        assert!(played.is_empty(), "{order:?} with the playout: {played:?}");
    }
}

/// The playout counts what it could not play in time: with J = 0.12 s
/// over 100 +- 50 ms of jitter nothing is late; with J = 0.01 s most of
/// the stream arrives after its play time, and is counted.
#[test]
fn the_summary_counts_what_the_playout_played_late() {
    let sets = |j: &'static str| {
        [
            TDPA,
            "run.link.jitter_s=0.05",
            "run.link.proto=udp",
            "run.link.reorder=true",
            j,
        ]
    };
    let base = prepared(
        Scenario::Free,
        "loopback",
        0.2,
        &sets("passivity.playout_s=0.12"),
    );
    let (fit, _, _) = base.model_fit().unwrap();
    let s = run_with(&base, &fit).summary;
    let p = passivity(&s);
    for po in [p.playout_at_slave.unwrap(), p.playout_at_master.unwrap()] {
        assert_eq!(po.delay_s, 0.12);
        assert!(po.counts.played > 1000, "{po:?}");
        assert_eq!((po.counts.late, po.counts.overflow), (0, 0), "{po:?}");
    }
    let short = prepared(
        Scenario::Free,
        "loopback",
        0.2,
        &sets("passivity.playout_s=0.01"),
    );
    let s = run_with(&short, &fit).summary;
    let po = passivity(&s).playout_at_slave.unwrap();
    assert!(po.counts.late > po.counts.played / 10, "{po:?}");
    // Off: no playout reported.
    let off = prepared(Scenario::Free, "loopback", 0.2, &[TDPA]);
    let s = run_with(&off, &fit).summary;
    assert!(passivity(&s).playout_at_slave.is_none());
}
