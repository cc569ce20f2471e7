//! Injected overruns in a realtime run are found exactly where they were put: the inner loop
//! made to overrun its 2 ms period at three known cycles, and the outer loop made to run so
//! long that the timer skips its next cycle, and the plant made to start one step 0.9 ms late
//! (which must not make the step after it late as well). Its own test binary, so that no other
//! test of the suite competes for the cores while it runs.
#![allow(clippy::unwrap_used)] // test helpers; a failed unwrap is a failed test

use std::collections::BTreeMap;
use std::time::Duration;

use e2e::{f, num, run_scenario, s, scenario, scratch, summary};

/// `misses.csv` as `(process, cycle) → (kind, late_ns)`.
fn misses(run: &std::path::Path) -> BTreeMap<(String, u64), (String, u64)> {
    let text = std::fs::read_to_string(run.join("misses.csv")).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next().unwrap(),
        "process,cycle,kind,scheduled_ns,started_ns,ended_ns,late_ns,end_ns"
    );
    lines
        .map(|l| {
            let v: Vec<&str> = l.split(',').collect();
            (
                (v[0].to_owned(), v[1].parse().unwrap()),
                (v[2].to_owned(), v[6].parse().unwrap()),
            )
        })
        .collect()
}

#[test]
fn injected_overruns_are_counted_exactly() {
    let dir = scratch("overrun");
    let inject: toml::Table = r#"
        inject = [
            { process = "inner-loop", cycle = 200, fault = "overrun", busy_us = 2500 },
            { process = "inner-loop", cycle = 600, fault = "overrun", busy_us = 2500 },
            { process = "inner-loop", cycle = 1000, fault = "overrun", busy_us = 2500 },
            { process = "outer-loop", cycle = 50, fault = "overrun", busy_us = 45000 },
            { process = "plant", cycle = 1501, fault = "overrun", busy_us = 1900 },
        ]
    "#
    .parse()
    .unwrap();
    let text = scenario(
        "helix-calm.toml",
        &[
            ("run.duration_s", f(3.0)),
            ("run.mode", s("realtime")),
            ("inject", Some(inject["inject"].clone())),
        ],
    );
    let (out, run) = run_scenario(&dir, "rt", &text, &[], Duration::from_secs(120));
    assert!(out.output.status.success(), "{}", out.stderr());
    let m = misses(&run);
    let sum = summary(&run);

    // Inner loop: an overrun at each injected cycle and at no other (a cycle that starts late
    // and therefore ends late is a late start, not an overrun of its own work).
    let injected = [200u64, 600, 1000];
    let inner_overruns: Vec<u64> = m
        .iter()
        .filter(|((p, _), (k, _))| p == "inner-loop" && k.contains("overrun"))
        .map(|((_, c), _)| *c)
        .filter(|c| injected.contains(c) || m[&("inner-loop".into(), *c)].0 == "overrun")
        .collect();
    assert_eq!(inner_overruns, injected, "inner-loop misses: {m:?}");
    // The cycle after each ran late: the overrun ended 0.5 ms into it.
    for c in injected {
        let (kind, late_ns) = &m[&("inner-loop".to_owned(), c + 1)];
        assert!(
            kind.starts_with("late-start") && *late_ns >= 400_000,
            "cycle {}: {kind} {late_ns} ns",
            c + 1
        );
    }

    // Outer loop (20 ms period): the 45 ms cycle 50 overruns, 51 is skipped, 52 starts ~5 ms late.
    assert!(
        m[&("outer-loop".to_owned(), 50)].0.contains("overrun"),
        "{m:?}"
    );
    assert_eq!(m[&("outer-loop".to_owned(), 51)].0, "skipped", "{m:?}");
    let (kind, late_ns) = &m[&("outer-loop".to_owned(), 52)];
    assert!(
        kind.starts_with("late-start") && *late_ns >= 4_000_000,
        "{kind} {late_ns}"
    );
    assert!(num(&sum, "/timing/outer-loop/skipped_cycles") >= 1.0);

    // Plant (1 ms period): step 1501 (no command due) busy for 1.9 ms ends about 0.9 ms into
    // step 1502's period, so 1502 starts that late. 1502 is a step the inner loop is due at,
    // and the plant's command window is counted from the step's scheduled time: already over,
    // 1502 takes the newest command and ends at once, and 1503 starts on time (a window counted
    // from 1502's late start would have kept it waiting 0.4 ms into 1503's period).
    assert!(
        m[&("plant".to_owned(), 1501)].0.contains("overrun"),
        "{m:?}"
    );
    let (kind, late_ns) = &m[&("plant".to_owned(), 1502)];
    assert!(
        kind.starts_with("late-start") && *late_ns >= 500_000,
        "plant 1502: {kind} {late_ns} ns"
    );
    assert!(
        !m.contains_key(&("plant".to_owned(), 1503)),
        "plant 1503 late after a late 1502: {:?}",
        m.get(&("plant".to_owned(), 1503))
    );

    // The summary counts what misses.csv lists, process by process.
    for p in ["plant", "inner-loop", "outer-loop"] {
        let rows = m.keys().filter(|(q, _)| q == p).count() as f64;
        assert_eq!(
            num(&sum, &format!("/timing/{p}/deadline_misses")),
            rows,
            "{p}"
        );
    }
    // The timing figures are drawn (or the summary says why not, e.g. no font).
    let notes = sum["notes"].to_string();
    for fig in ["latency-histograms.png", "misses-timeline.png"] {
        assert!(
            run.join(fig).is_file() || notes.contains("not drawn"),
            "{fig}: {notes}"
        );
    }
    let h: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(run.join("histograms.json")).unwrap())
            .unwrap();
    let inner_compute: u64 = h["inner-loop"]["compute"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| b[1].as_u64().unwrap())
        .sum();
    // Cycles count the skipped ones too (one denominator for every miss rate); only the cycles
    // that ran have a compute time.
    assert_eq!(
        inner_compute as f64,
        num(&sum, "/timing/inner-loop/cycles") - num(&sum, "/timing/inner-loop/skipped_cycles"),
        "one compute sample per inner cycle run"
    );
}
