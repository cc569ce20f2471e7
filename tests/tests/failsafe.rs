//! Failsafes in realtime mode: when the attitude setpoints stop (outer loop frozen), the inner
//! loop holds a level attitude at hover thrust; when the motor commands stop (inner loop
//! frozen), the plant holds the last command, then cuts the motors and the vehicle comes down
//! onto the ground, not through it. Both are counted in `summary.json`.
#![allow(clippy::unwrap_used)] // test helpers; a failed unwrap is a failed test

use std::time::Duration;

use e2e::{
    f, num, pid_of, recorded_rows, s, scenario, scratch, signal, start, summary, wait_exit,
    wait_until,
};

fn last_row(run: &std::path::Path) -> (Vec<String>, Vec<f64>, f64) {
    let csv = std::fs::read_to_string(run.join("trajectory.csv")).unwrap();
    let header: Vec<String> = csv
        .lines()
        .next()
        .unwrap()
        .split(',')
        .map(str::to_owned)
        .collect();
    let z = header.iter().position(|h| h == "z_m").unwrap();
    let mut min_z = f64::MAX;
    let mut last = Vec::new();
    for line in csv.lines().skip(1) {
        last = line
            .split(',')
            .map(|v| v.parse().unwrap())
            .collect::<Vec<f64>>();
        min_z = min_z.min(last[z]);
    }
    (header, last, min_z)
}

fn col(header: &[String], row: &[f64], name: &str) -> f64 {
    row[header.iter().position(|h| h == name).unwrap()]
}

#[test]
fn stale_setpoints_make_the_inner_loop_hold_level() {
    let dir = scratch("failsafe-setpoint");
    let text = scenario(
        "helix-calm.toml",
        &[("run.duration_s", f(4.0)), ("run.mode", s("realtime"))],
    );
    let (mut child, run) = start(&dir, "sp", &text);
    wait_until("processes.json", Duration::from_secs(30), || {
        run.join("processes.json").is_file()
    });
    wait_until("recorded rows", Duration::from_secs(30), || {
        recorded_rows(&run) > 1000
    });
    signal(pid_of(&run, "outer-loop"), "-STOP");
    let _ = wait_exit(&mut child, Duration::from_secs(60));
    let sum = summary(&run);
    // The inner loop ran without fresh setpoints for most of the remaining time.
    assert!(
        num(&sum, "/timing/inner-loop/failsafe_cycles") > 500.0,
        "{}",
        sum["timing"]["inner-loop"]
    );
    let (h, last, _) = last_row(&run);
    assert!(
        col(&h, &last, "roll_rad").abs() < 0.05 && col(&h, &last, "pitch_rad").abs() < 0.05,
        "not level"
    );
}

#[test]
fn stopped_motor_commands_are_held_then_cut() {
    let dir = scratch("failsafe-motor");
    let text = scenario(
        "helix-calm.toml",
        &[("run.duration_s", f(5.0)), ("run.mode", s("realtime"))],
    );
    let (mut child, run) = start(&dir, "cut", &text);
    wait_until("processes.json", Duration::from_secs(30), || {
        run.join("processes.json").is_file()
    });
    // Let it climb first (0.5 m/s), then freeze the inner loop.
    wait_until("recorded rows", Duration::from_secs(30), || {
        recorded_rows(&run) > 2000
    });
    signal(pid_of(&run, "inner-loop"), "-STOP");
    let _ = wait_exit(&mut child, Duration::from_secs(60));
    let sum = summary(&run);
    assert!(
        num(&sum, "/timing/plant/failsafe_cycles") > 500.0,
        "{}",
        sum["timing"]["plant"]
    );
    let (h, last, min_z) = last_row(&run);
    // Motors cut: the vehicle fell and rests on the ground, never below it.
    assert!(min_z >= 0.0, "went below the ground: {min_z}");
    assert_eq!(col(&h, &last, "z_m"), 0.0);
    assert_eq!(col(&h, &last, "cmd1_rad_s"), 0.0);
}
