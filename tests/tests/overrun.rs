//! Injected overruns in a realtime run are found exactly where they fired: the inner loop
//! made to overrun its 2 ms period at three known cycles, and the outer loop made to run so
//! long that the timer skips its next cycle, and the plant made to start one step 0.9 ms late
//! (which must not make the step after it late as well). No assumption about the machine's
//! speed: a fault whose cycle a stall made the timer skip fires in the next cycle run, and the
//! claims a stall can disturb get three runs. Its own test binary, so that no other test of the
//! suite competes for the cores while it runs.
#![allow(clippy::unwrap_used)] // test helpers; a failed unwrap is a failed test

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::time::Duration;

use e2e::{f, num, run_scenario, s, scenario, scratch, summary};

/// One row of `misses.csv`.
struct Miss {
    kind: String,
    scheduled_ns: u64,
    ended_ns: u64,
    late_ns: u64,
}

/// `misses.csv` as `(process, cycle) → row`.
type Misses = BTreeMap<(String, u64), Miss>;

fn misses(run: &std::path::Path) -> Misses {
    let text = std::fs::read_to_string(run.join("misses.csv")).unwrap();
    let mut lines = text.lines();
    assert_eq!(
        lines.next().unwrap(),
        "process,cycle,kind,scheduled_ns,started_ns,ended_ns,late_ns,end_ns"
    );
    lines
        .map(|l| {
            let v: Vec<&str> = l.split(',').collect();
            let miss = Miss {
                kind: v[2].to_owned(),
                scheduled_ns: v[3].parse().unwrap(),
                ended_ns: v[5].parse().unwrap(),
                late_ns: v[6].parse().unwrap(),
            };
            ((v[0].to_owned(), v[1].parse().unwrap()), miss)
        })
        .collect()
}

/// The kind of miss of `process`'s cycle `cycle` ("" if it was on time).
fn kind<'a>(m: &'a Misses, process: &str, cycle: u64) -> &'a str {
    m.get(&(process.to_owned(), cycle))
        .map_or("", |r| r.kind.as_str())
}

/// The start lateness of `process`'s cycle `cycle` \[ns\] (0 if it was on time).
fn late(m: &Misses, process: &str, cycle: u64) -> u64 {
    m.get(&(process.to_owned(), cycle)).map_or(0, |r| r.late_ns)
}

/// The cycle a fault injected at `cycle` fired in: that one, or the first one run after it if
/// the timer skipped it (a stall of the machine before it).
fn fired(m: &Misses, process: &str, cycle: u64) -> u64 {
    (cycle..)
        .find(|&c| kind(m, process, c) != "skipped")
        .unwrap()
}

/// The cycle a fault injected at `process`'s cycle `cycle` fired in, asserted to have overrun.
fn overran(m: &Misses, process: &str, cycle: u64) -> u64 {
    let r = fired(m, process, cycle);
    let k = kind(m, process, r);
    assert!(k.contains("overrun"), "{process} {r}: {k}");
    r
}

/// Asserts that `process`'s cycle `cycle` was skipped, or started at least `min_ns` late.
fn assert_skipped_or_late_by(m: &Misses, process: &str, cycle: u64, min_ns: u64) {
    let (k, l) = (kind(m, process, cycle), late(m, process, cycle));
    assert!(
        k == "skipped" || (k.starts_with("late-start") && l >= min_ns),
        "{process} {cycle}: {k} {l} ns"
    );
}

/// The scenario's periods \[ns\] (helix-calm's rates) and start tolerance.
const PERIOD_NS: [(&str, u64); 3] = [
    ("plant", 1_000_000),
    ("inner-loop", 2_000_000),
    ("outer-loop", 20_000_000),
];
const START_TOLERANCE_NS: u64 = 250_000;

const INNER_INJECTED: [u64; 3] = [200, 600, 1000];

/// One realtime run of 3 s of helix-calm with the injected faults: its misses, its summary and
/// its directory.
fn injected_run(dir: &std::path::Path, attempt: u32) -> (Misses, serde_json::Value, PathBuf) {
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
    let name = format!("rt{attempt}");
    let (out, run) = run_scenario(dir, &name, &text, &[], Duration::from_secs(120));
    assert!(out.output.status.success(), "{}", out.stderr());
    (misses(&run), summary(&run), run)
}

/// What holds however the machine stalls during the run: every miss is of the kind its times
/// say, every injected overrun is found in the cycle it fired in, with its consequences.
fn assert_accounted(m: &Misses, sum: &serde_json::Value) {
    // Each miss's kind is what its times make it: a late start past the tolerance, an overrun
    // past the period's end (so a cycle that starts late and ends late is both, and a late
    // start alone is not an overrun of its own work).
    for ((p, c), r) in m.iter().filter(|(_, r)| r.kind != "skipped") {
        let period = PERIOD_NS.iter().find(|(q, _)| q == p).unwrap().1;
        let late_start = r.late_ns > START_TOLERANCE_NS;
        let overrun = r.ended_ns > r.scheduled_ns + period;
        let expected = match (late_start, overrun) {
            (true, true) => "late-start+overrun",
            (true, false) => "late-start",
            (false, true) => "overrun",
            (false, false) => "on time",
        };
        assert_eq!(r.kind, expected, "{p} cycle {c}");
    }

    // Inner loop (2 ms period): 2.5 ms of extra work overruns the cycle it fired in, and the
    // cycle after it starts at least 0.5 ms late (or is skipped, if a stall came on top).
    for c in INNER_INJECTED {
        let r = overran(m, "inner-loop", c);
        assert_skipped_or_late_by(m, "inner-loop", r + 1, 400_000);
    }

    // Outer loop (20 ms period): 45 ms overrun, the next cycle skipped, the one after it
    // starting at least ~5 ms late.
    let r = overran(m, "outer-loop", 50);
    assert_eq!(kind(m, "outer-loop", r + 1), "skipped", "outer {}", r + 1);
    assert_skipped_or_late_by(m, "outer-loop", r + 2, 4_000_000);
    assert!(num(sum, "/timing/outer-loop/skipped_cycles") >= 1.0);

    // Plant (1 ms period): 1.9 ms of extra work overruns, and the next step starts ~0.9 ms late.
    let r = overran(m, "plant", 1501);
    assert_skipped_or_late_by(m, "plant", r + 1, 500_000);
}

/// What holds in a run the machine did not disturb around the injections, and fails where the
/// rig itself is at fault, or else a stall came at the wrong moment: `None` if it held, or
/// what did not.
fn undisturbed(m: &Misses) -> Option<String> {
    // The inner loop overruns of its own work only where a fault fired (a stall before an
    // injected cycle makes it a late start as well).
    let fired_at: Vec<u64> = INNER_INJECTED
        .iter()
        .map(|&c| fired(m, "inner-loop", c))
        .collect();
    let pure: Vec<u64> = m
        .iter()
        .filter(|((p, c), r)| p == "inner-loop" && r.kind == "overrun" && !fired_at.contains(c))
        .map(|((_, c), _)| *c)
        .collect();
    if !pure.is_empty() {
        return Some(format!("inner-loop overruns at {pure:?}, no fault there"));
    }
    // Step 1501 (no command due) ends about 0.9 ms into 1502's period, so 1502 starts that
    // late. 1502 is a step the inner loop is due at, and the plant's command window is counted
    // from the step's scheduled time: already over, 1502 takes the newest command and ends at
    // once, and 1503 starts on time (a window counted from 1502's late start would have kept
    // it waiting 0.4 ms into 1503's period).
    if fired(m, "plant", 1501) != 1501 || kind(m, "plant", 1502) != "late-start" {
        return Some(format!(
            "plant 1501 {}, 1502 {}",
            kind(m, "plant", 1501),
            kind(m, "plant", 1502)
        ));
    }
    let k = kind(m, "plant", 1503);
    (!k.is_empty()).then(|| format!("plant 1503 {k} after a late 1502"))
}

#[test]
fn injected_overruns_are_counted_exactly() {
    let dir = scratch("overrun");
    // The accounting is checked on every run; the claims a stall can disturb (a natural
    // overrun, a late step 1503) on up to three runs, one of which must hold them.
    let mut disturbed = Vec::new();
    let (m, sum, run) = loop {
        let (m, sum, run) = injected_run(&dir, disturbed.len() as u32);
        assert_accounted(&m, &sum);
        match undisturbed(&m) {
            None => break (m, sum, run),
            Some(why) if disturbed.len() < 2 => {
                eprintln!("run {}: {why}; flying it again", disturbed.len());
                disturbed.push(why);
            }
            Some(why) => panic!("three runs, none as injected: {disturbed:?}, {why}"),
        }
    };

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
