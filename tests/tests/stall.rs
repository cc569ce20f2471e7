//! A stall of the plant in a realtime run: the simulated clock slips by whole outer periods
//! instead of integrating the stall on the last command. The plant is made busy for 80 ms
//! (as a stall of the machine would hold it); caught up entirely, the steps of the stall would
//! be integrated back to back on the command from before it, the command 80 ms old in
//! simulated time, and past `failsafe.command_timeout_ms` (50 ms) the plant would cut the
//! motors. Its own test binary, so that no other test of the suite competes for the cores.
#![allow(clippy::unwrap_used)] // test helpers; a failed unwrap is a failed test

use std::time::Duration;

use e2e::{f, num, run_scenario, s, scenario, scratch, summary};

/// GIVEN the calm helix in realtime, the plant busy for 80 ms at step 1000
/// THEN the run ends normally, no step flies on a command past its timeout, and the plant
/// skips 60 of the 80 periods it missed (three outer periods, so that every loop keeps its
/// phase) and catches up the other 20: the skipped steps are counted as misses.
#[test]
fn a_stall_of_the_plant_slips_its_clock_and_never_cuts_the_motors() {
    let dir = scratch("stall");
    let inject: toml::Table = r#"
        inject = [{ process = "plant", cycle = 1000, fault = "overrun", busy_us = 80000 }]
    "#
    .parse()
    .unwrap();
    let text = scenario(
        "helix-calm.toml",
        &[
            ("run.duration_s", f(2.0)),
            ("run.mode", s("realtime")),
            ("inject", Some(inject["inject"].clone())),
        ],
    );
    let (out, run) = run_scenario(&dir, "rt", &text, &[], Duration::from_secs(120));
    assert!(out.output.status.success(), "{}", out.stderr());
    let sum = summary(&run);
    let failsafe = num(&sum, "/timing/plant/failsafe_cycles");
    let skipped = num(&sum, "/timing/plant/skipped_cycles");
    let cycles = num(&sum, "/timing/plant/cycles");
    eprintln!("plant: {cycles} cycles, {skipped} skipped, {failsafe} on the failsafe");
    assert_eq!(failsafe, 0.0, "the motors were cut");
    assert!(skipped >= 60.0, "skipped {skipped}");
    // every step of the scenario was flown: the cycles due are the steps plus the skipped ones
    assert!(
        cycles - skipped >= 2000.0,
        "{cycles} cycles, {skipped} skipped"
    );
    let text = std::fs::read_to_string(run.join("misses.csv")).unwrap();
    let slipped: Vec<u64> = text
        .lines()
        .filter(|l| l.starts_with("plant,") && l.contains(",skipped,"))
        .map(|l| l.split(',').nth(1).unwrap().parse().unwrap())
        .collect();
    assert!(
        (1001..=1060).all(|c| slipped.contains(&c)),
        "plant cycles skipped: {slipped:?}"
    );
}
