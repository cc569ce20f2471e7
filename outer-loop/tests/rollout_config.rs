//! `[outer.pso.rollout]` of the tuned set: its continuation and acceptance margin are
//! required, range-checked and named in the error.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use outer_loop::OuterConfig;
use outer_loop::config::RolloutContinuation;

/// `[outer]` of `configs/params/tuned.toml` with `controller = "psmc"`, as a TOML table.
fn tuned_psmc() -> toml::Table {
    let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../configs/params/tuned.toml");
    let set: toml::Table = std::fs::read_to_string(path).unwrap().parse().unwrap();
    let mut outer = set["outer"].as_table().unwrap().clone();
    outer.insert("controller".into(), toml::Value::String("psmc".into()));
    outer
}

fn rollout(outer: &mut toml::Table) -> &mut toml::Table {
    outer["pso"].as_table_mut().unwrap()["rollout"]
        .as_table_mut()
        .unwrap()
}

fn parse(outer: toml::Table) -> Result<OuterConfig, toml::de::Error> {
    toml::Value::Table(outer).try_into()
}

#[test]
fn the_tuned_set_parses_and_both_continuations_validate() {
    for (continuation, want) in [
        ("open-loop", RolloutContinuation::OpenLoop),
        ("closed-loop", RolloutContinuation::ClosedLoop),
    ] {
        let mut outer = tuned_psmc();
        rollout(&mut outer).insert("continuation".into(), continuation.into());
        rollout(&mut outer).insert("min_relative_improvement".into(), 0.1.into());
        let cfg = parse(outer).unwrap();
        cfg.validate().unwrap();
        let r = cfg.pso.unwrap().rollout.unwrap();
        assert_eq!(r.continuation, want);
        assert_eq!(r.min_relative_improvement, 0.1);
    }
}

#[test]
fn continuation_and_margin_are_required() {
    for key in ["continuation", "min_relative_improvement"] {
        let mut outer = tuned_psmc();
        rollout(&mut outer).remove(key);
        let e = parse(outer).unwrap_err().to_string();
        assert!(e.contains(key), "{key}: {e}");
    }
    let mut outer = tuned_psmc();
    rollout(&mut outer).insert("continuation".into(), "replan".into());
    let e = parse(outer).unwrap_err().to_string();
    assert!(e.contains("closed-loop"), "{e}");
}

#[test]
fn margin_outside_zero_to_one_is_refused_by_name() {
    for bad in [-0.1, 1.0, f64::NAN] {
        let mut outer = tuned_psmc();
        rollout(&mut outer).insert("min_relative_improvement".into(), bad.into());
        let e = parse(outer).unwrap().validate().unwrap_err();
        assert_eq!(e.key, "pso.rollout.min_relative_improvement", "{bad}");
    }
}
