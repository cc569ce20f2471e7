//! Soak: hundreds of back-to-back short lockstep runs in one supervisor (an experiment of 300
//! cases of 0.2 s, two at a time) leave nothing behind and do not grow: no file of their
//! iceoryx2 prefixes in `/dev/shm` (where iceoryx2's folder is) or iceoryx2's default folder,
//! no new file in the temporary directory, and the supervisor's open files and resident memory
//! as they were early on.
#![allow(clippy::unwrap_used, clippy::panic)] // test code: a failed unwrap is a failed test

use std::collections::BTreeSet;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use e2e::{binary, repo_root, scratch};

/// Names in `dir` (one level) whose name contains `needle`.
fn names_with(dir: &Path, needle: &str) -> BTreeSet<String> {
    let mut out = BTreeSet::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.contains(needle) {
                out.insert(e.path().display().to_string());
            }
            if e.path().is_dir() {
                stack.push(e.path());
            }
        }
    }
    out
}

/// Entries of the temporary directory (one level), but ours and the test harness's.
fn tmp_entries() -> BTreeSet<String> {
    std::fs::read_dir(std::env::temp_dir())
        .unwrap()
        .flatten()
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| !n.starts_with("quadrig-e2e-"))
        .collect()
}

/// `(open file descriptors, resident set in KiB)` of process `pid`, if it is still there.
fn usage(pid: u32) -> Option<(usize, u64)> {
    let fds = std::fs::read_dir(format!("/proc/{pid}/fd")).ok()?.count();
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let rss = status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))?
        .trim()
        .trim_end_matches("kB")
        .trim()
        .parse()
        .ok()?;
    Some((fds, rss))
}

#[test]
fn three_hundred_short_runs_leave_nothing_and_do_not_grow() {
    let dir = scratch("soak");
    let base = repo_root().join("configs").join("helix-wind.toml");
    let file = dir.join("soak.toml");
    std::fs::write(
        &file,
        format!(
            "name = \"soak\"\nduration_s = 0.2\nparams = [\"tuned\"]\n\
             [[scenarios]]\nname = \"wind\"\nbase = {:?}\n\
             [monte_carlo]\nruns = 150\nrng = \"pcg64\"\nseed = 1\ndraw = \"wind-phases\"\n\
             [[pairs]]\nlabel = \"PD\"\nouter = \"pd\"\ninner = \"pd\"\n\
             [[pairs]]\nlabel = \"MPC–LQR\"\nouter = \"mpc\"\ninner = \"lqr\"\n",
            base.display().to_string()
        ),
    )
    .unwrap();
    let tmp_before = tmp_entries();
    let mut child = Command::new(binary("rig"))
        .args(["experiment", file.to_str().unwrap(), "--jobs", "2", "--out"])
        .arg(dir.join("out"))
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let pid = child.id();
    // the supervisor's usage, sampled while the cases run, against how many are done
    let cases = dir.join("out").join("cases");
    let done = || {
        std::fs::read_dir(&cases).map_or(0, |d| {
            d.flatten()
                .filter(|e| e.path().join("summary.json").is_file())
                .count()
        })
    };
    let (mut early, mut late) = (Vec::new(), Vec::new());
    let t0 = Instant::now();
    while child.try_wait().unwrap().is_none() {
        assert!(t0.elapsed() < Duration::from_secs(900), "the soak hangs");
        let n = done();
        if let Some(u) = usage(pid) {
            match n {
                10..=100 => early.push(u),
                200..=290 => late.push(u),
                _ => {}
            }
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let out = child.wait_with_output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{stderr}");
    assert_eq!(done(), 300, "{stderr}");
    assert!(
        early.len() > 3 && late.len() > 3,
        "too few samples: {early:?} {late:?}"
    );

    // nothing of the runs' prefixes (`qr<pid>_…`) is left, nor anything new in /tmp
    let prefix = format!("qr{pid}_");
    assert_eq!(names_with(Path::new("/dev/shm"), &prefix), BTreeSet::new());
    assert_eq!(
        names_with(&std::env::temp_dir().join("iceoryx2"), &prefix),
        BTreeSet::new()
    );
    let new: Vec<String> = tmp_entries().difference(&tmp_before).cloned().collect();
    assert!(new.is_empty(), "new in the temporary directory: {new:?}");

    // the supervisor holds no more files late than early, and its memory stays put: what a
    // run holds depends on the moment it is sampled (two runs at once, each with its
    // children's pipes and logs), so the peaks over a hundred cases are compared, with a
    // margin well under the one file per case a leak would add over two hundred
    let max = |v: &[(usize, u64)], f: fn(&(usize, u64)) -> u64| v.iter().map(f).max().unwrap();
    let (fds_early, fds_late) = (max(&early, |u| u.0 as u64), max(&late, |u| u.0 as u64));
    let (rss_early, rss_late) = (max(&early, |u| u.1), max(&late, |u| u.1));
    eprintln!("soak: open files {fds_early} -> {fds_late}, RSS {rss_early} -> {rss_late} KiB");
    assert!(
        fds_late <= fds_early + 16,
        "open files grew: {fds_early} -> {fds_late}"
    );
    assert!(
        rss_late <= rss_early + 16 * 1024,
        "resident memory grew: {rss_early} -> {rss_late} KiB"
    );
    e2e::clean(&dir);
}
