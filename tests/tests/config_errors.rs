//! Config errors name the file and the key: a missing key, an unknown key, an out-of-range
//! value and an impossible vehicle are each rejected by `rig check` before anything starts.
#![allow(clippy::unwrap_used)] // test helpers; a failed unwrap is a failed test

use std::time::Duration;

use e2e::{f, i, rig, s, scenario, scratch};

fn check(text: &str, name: &str) -> (bool, String) {
    let dir = scratch(&format!("config-{name}"));
    let file = dir.join(format!("{name}.toml"));
    std::fs::write(&file, text).unwrap();
    let r = rig(&["check", file.to_str().unwrap()], Duration::from_secs(30));
    (r.output.status.success(), r.stderr())
}

#[test]
fn the_shipped_scenarios_are_valid() {
    // every scenario in configs/, checked where it lies (`params` and relative paths resolve
    // against its folder)
    let dir = e2e::repo_root().join("configs");
    let mut names: Vec<_> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.extension().is_some_and(|x| x == "toml"))
        .collect();
    names.sort();
    assert!(names.len() >= 6, "{names:?}");
    for file in names {
        let r = rig(&["check", file.to_str().unwrap()], Duration::from_secs(30));
        assert!(
            r.output.status.success(),
            "{}: {}",
            file.display(),
            r.stderr()
        );
    }
}

#[test]
fn a_missing_key_is_named() {
    let (ok, err) = check(
        &scenario("helix-calm.toml", &[("vehicle.mass_kg", None)]),
        "missing",
    );
    assert!(!ok);
    assert!(
        err.contains("missing.toml") && err.contains("mass_kg"),
        "{err}"
    );
}

#[test]
fn an_unknown_key_is_named() {
    let (ok, err) = check(
        &scenario("helix-calm.toml", &[("vehicle.mass_lb", f(2.2))]),
        "unknown",
    );
    assert!(!ok);
    assert!(
        err.contains("unknown.toml") && err.contains("mass_lb"),
        "{err}"
    );
}

#[test]
fn an_out_of_range_value_is_named_with_its_range() {
    let (ok, err) = check(
        &scenario("helix-calm.toml", &[("vehicle.mass_kg", f(-1.0))]),
        "range",
    );
    assert!(!ok);
    assert!(
        err.contains("range.toml") && err.contains("vehicle.mass_kg") && err.contains("(0, 100]"),
        "{err}"
    );
}

#[test]
fn a_rate_that_does_not_divide_the_plant_rate_is_rejected() {
    let (ok, err) = check(
        &scenario("helix-calm.toml", &[("rates.inner_hz", i(300))]),
        "rate",
    );
    assert!(!ok);
    assert!(
        err.contains("rates.inner_hz") && err.contains("divides"),
        "{err}"
    );
}

#[test]
fn an_outer_period_between_inner_ticks_is_rejected() {
    // Plant 1000 / inner 500 / outer 200 Hz: every rate divides the plant's, but an outer tick
    // falls between two inner ticks, so lockstep runs were not repeatable.
    let (ok, err) = check(
        &scenario("helix-calm.toml", &[("rates.outer_hz", i(200))]),
        "outer-rate",
    );
    assert!(!ok, "rig check accepted outer 200 Hz with inner 500 Hz");
    assert!(
        err.contains("rates.outer_hz") && err.contains("divides rates.inner_hz"),
        "{err}"
    );
}

#[test]
fn a_vehicle_that_cannot_hover_is_rejected() {
    let (ok, err) = check(
        &scenario(
            "helix-calm.toml",
            &[("vehicle.max_rotor_speed_rad_s", f(250.0))],
        ),
        "hover",
    );
    assert!(!ok);
    assert!(
        err.contains("max_rotor_speed_rad_s") && err.contains("hover"),
        "{err}"
    );
}

#[test]
fn a_controller_key_is_named_with_its_section() {
    let (ok, err) = check(
        &scenario("helix-calm.toml", &[("inner.controller", s("lqg"))]),
        "variant",
    );
    assert!(!ok);
    assert!(err.contains("variant.toml") && err.contains("lqg"), "{err}");
}

#[test]
fn bridge_errors_that_need_the_rest_of_the_scenario_are_refused_by_check() {
    // Each was found only by the bridge process after `rig run` had started everything.
    type Edits<'a> = &'a [(&'a str, Option<toml::Value>)];
    let cases: [(&str, Edits, &str); 4] = [
        (
            "imu",
            &[
                ("bridge.mode", s("px4-sim")),
                ("bridge.sim.imu_rate_hz", i(200)),
            ],
            "bridge.sim.imu_rate_hz",
        ),
        (
            "budget",
            &[
                ("bridge.mode", s("px4-inner")),
                ("bridge.sim.actuator_timeout_ms", i(600_000)),
            ],
            "bridge.sim.actuator_timeout_ms",
        ),
        (
            "speeds",
            &[
                ("bridge.mode", s("px4-sim")),
                ("bridge.actuator.min_rotor_speed_rad_s", f(600.0)),
            ],
            "bridge.actuator.max_rotor_speed_rad_s",
        ),
        (
            "telemetry",
            &[
                ("run.mode", s("realtime")),
                ("rates.outer_hz", i(50)),
                ("bridge.mode", s("offboard")),
                ("bridge.offboard.telemetry_rate_hz", i(100)),
            ],
            "bridge.offboard.telemetry_rate_hz",
        ),
    ];
    for (name, edits, key) in cases {
        let (ok, err) = check(
            &scenario("helix-calm.toml", edits),
            &format!("bridge-{name}"),
        );
        assert!(!ok, "{name}: rig check accepted it");
        assert!(
            err.contains(&format!("bridge-{name}.toml")) && err.contains(key),
            "{name}: {err}"
        );
    }
}

#[test]
fn set_overrides_are_typed_and_checked_like_the_file() {
    let file = e2e::repo_root().join("configs").join("helix-calm.toml");
    let file = file.to_str().unwrap();
    let t = Duration::from_secs(30);
    // an override lands, typed, in the scenario the processes read
    let r = rig(
        &[
            "check",
            file,
            "--print",
            "--set",
            "wind.enabled=true",
            "--set",
            "outer.controller=psmc",
            "--set",
            "run.duration_s=7",
        ],
        t,
    );
    assert!(r.output.status.success(), "{}", r.stderr());
    let printed: toml::Table = r.stdout().parse().unwrap();
    assert_eq!(printed["wind"]["enabled"].as_bool(), Some(true));
    assert_eq!(printed["outer"]["controller"].as_str(), Some("psmc"));
    assert_eq!(printed["run"]["duration_s"].as_integer(), Some(7));
    // an unknown key is named, with the override that brought it
    let r = rig(&["check", file, "--set", "vehicle.mass_lb=2"], t);
    assert!(!r.output.status.success());
    assert!(
        r.stderr().contains("mass_lb") && r.stderr().contains("--set vehicle.mass_lb = 2"),
        "{}",
        r.stderr()
    );
    // a value out of range is refused as in the file, with its range
    let r = rig(&["check", file, "--set", "run.duration_s=-1"], t);
    assert!(!r.output.status.success());
    assert!(r.stderr().contains("duration_s"), "{}", r.stderr());
    // a malformed override is refused before anything is read
    let r = rig(&["check", file, "--set", "wind.enabled"], t);
    assert!(!r.output.status.success());
    assert!(r.stderr().contains("expected key=value"), "{}", r.stderr());
}

#[test]
fn a_scenario_extends_another_and_states_only_what_differs() {
    let dir = scratch("config-extends");
    let t = Duration::from_secs(30);
    let base = e2e::repo_root().join("configs").join("helix-calm.toml");
    std::fs::write(
        dir.join("base.toml"),
        format!(
            "extends = {:?}\n[wind]\nenabled = true\n",
            base.display().to_string()
        ),
    )
    .unwrap();
    // a reference of another kind replaces the base's whole table; other tables merge
    std::fs::write(
        dir.join("child.toml"),
        "extends = \"base.toml\"\n[run]\nname = \"child\"\n\
         [reference]\nkind = \"hover\"\nposition_m = [0.0, 0.0, 1.0]\nyaw_rad = 0.0\n",
    )
    .unwrap();
    let child = dir.join("child.toml");
    let r = rig(&["check", child.to_str().unwrap(), "--print"], t);
    assert!(r.output.status.success(), "{}", r.stderr());
    let merged: toml::Table = r.stdout().parse().unwrap();
    assert!(!merged.contains_key("extends"));
    assert_eq!(merged["run"]["name"].as_str(), Some("child"));
    assert_eq!(merged["run"]["duration_s"].as_float(), Some(20.0)); // helix-calm's
    assert_eq!(merged["wind"]["enabled"].as_bool(), Some(true)); // base.toml's
    assert_eq!(merged["reference"]["kind"].as_str(), Some("hover"));
    assert!(
        !merged["reference"]
            .as_table()
            .unwrap()
            .contains_key("radius_m")
    );
    // a cycle, and a missing file, are refused naming the key
    std::fs::write(dir.join("a.toml"), "extends = \"b.toml\"\n").unwrap();
    std::fs::write(dir.join("b.toml"), "extends = \"a.toml\"\n").unwrap();
    let r = rig(&["check", dir.join("a.toml").to_str().unwrap()], t);
    assert!(!r.output.status.success());
    assert!(
        r.stderr().contains("key `extends`") && r.stderr().contains("cycle"),
        "{}",
        r.stderr()
    );
    std::fs::write(dir.join("lost.toml"), "extends = \"nowhere.toml\"\n").unwrap();
    let r = rig(&["check", dir.join("lost.toml").to_str().unwrap()], t);
    assert!(!r.output.status.success());
    assert!(
        r.stderr().contains("key `extends` = \"nowhere.toml\"") && r.stderr().contains("reading"),
        "{}",
        r.stderr()
    );
}
