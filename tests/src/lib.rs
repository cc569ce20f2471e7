//! Helpers for the end-to-end tests: locate the built binaries, write scenario variants, and
//! run the real `rig` command under a watchdog with its own iceoryx2 prefix.
//!
//! The binaries must be built first (`cargo build --release` for `cargo test --release`); the
//! tests look for them next to their own executable's profile directory.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::time::{Duration, Instant};

/// The repository root.
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// A binary of the workspace, built in the same profile as this test.
pub fn binary(name: &str) -> PathBuf {
    let exe = std::env::current_exe().unwrap();
    // target/<profile>/deps/<test> → target/<profile>/<name>
    let dir = exe.parent().and_then(Path::parent).unwrap();
    let bin = dir.join(name);
    assert!(
        bin.is_file(),
        "{} is missing: build the workspace in this profile first (e.g. `cargo build --release`)",
        bin.display()
    );
    bin
}

/// A test's scratch directory, removed when the test passes: a run writes tens of MB
/// (`trajectory.csv`, `run.mcap`), a Monte Carlo experiment hundreds, and a test suite's worth
/// left about 800 MB in the temporary directory. Dropped while the test panics (it failed), it
/// stays for inspection.
#[derive(Debug)]
pub struct Scratch(PathBuf);

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for Scratch {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}

/// A fresh scratch directory for one test (see [`Scratch`]).
pub fn scratch(test: &str) -> Scratch {
    let dir = std::env::temp_dir().join(format!("quadrig-e2e-{test}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    Scratch(dir)
}

/// Removes a passed test's scratch directory now (a [`Scratch`] also goes when dropped).
pub fn clean(dir: &Path) {
    let _ = std::fs::remove_dir_all(dir);
}

/// The default scenario with `edits` applied: each `(dotted.key, value)` replaces or adds a key
/// (tables are created as needed); a `None` value removes it.
pub fn scenario(base: &str, edits: &[(&str, Option<toml::Value>)]) -> String {
    let text = std::fs::read_to_string(repo_root().join("configs").join(base)).unwrap();
    let mut doc: toml::Table = text.parse().unwrap();
    // the text is written elsewhere: what it extends stays the shipped file
    if let Some(toml::Value::String(e)) = doc.get_mut("extends") {
        *e = repo_root().join("configs").join(&*e).display().to_string();
    }
    for (key, value) in edits {
        let parts: Vec<&str> = key.split('.').collect();
        let (last, path) = parts.split_last().unwrap();
        let mut t = &mut doc;
        for p in path {
            t = t
                .entry(p.to_string())
                .or_insert_with(|| toml::Value::Table(toml::Table::new()))
                .as_table_mut()
                .unwrap();
        }
        match value {
            Some(v) => {
                t.insert(last.to_string(), v.clone());
            }
            None => {
                t.remove(*last);
            }
        }
    }
    toml::to_string(&doc).unwrap()
}

/// Result of one `rig` invocation.
#[derive(Debug)]
pub struct RigRun {
    /// Exit status, stdout and stderr.
    pub output: Output,
    /// How long it took.
    pub wall: Duration,
}

impl RigRun {
    /// stderr as text.
    pub fn stderr(&self) -> String {
        String::from_utf8_lossy(&self.output.stderr).into_owned()
    }

    /// stdout as text.
    pub fn stdout(&self) -> String {
        String::from_utf8_lossy(&self.output.stdout).into_owned()
    }
}

/// Runs `rig <args>` and kills it if it is still running after `watchdog` (a hang is a
/// failure, never a stuck test). Speed is not asserted.
pub fn rig(args: &[&str], watchdog: Duration) -> RigRun {
    let start = Instant::now();
    let mut child = Command::new(binary("rig"))
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    loop {
        if child.try_wait().unwrap().is_some() {
            break;
        }
        if start.elapsed() > watchdog {
            let _ = child.kill();
            let out = child.wait_with_output().unwrap();
            panic!(
                "rig {args:?} still running after {watchdog:?}; killed. stderr:\n{}",
                String::from_utf8_lossy(&out.stderr)
            );
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let output = child.wait_with_output().unwrap();
    RigRun {
        output,
        wall: start.elapsed(),
    }
}

/// An iceoryx2 prefix of its own for every run a test starts: the tests of one file run in
/// parallel threads of one process, and may give their runs the same name.
pub fn iox_prefix(run: &str) -> String {
    static RUNS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = RUNS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    format!("e2e_{run}_{}_{n}_", std::process::id())
}

/// Writes `text` as a scenario in `dir` and runs it into `dir/<run>`; returns the run and the
/// run directory.
pub fn run_scenario(
    dir: &Path,
    run: &str,
    text: &str,
    extra: &[&str],
    watchdog: Duration,
) -> (RigRun, PathBuf) {
    let mut args = vec!["--quiet"];
    args.extend_from_slice(extra);
    run_scenario_printing(dir, run, text, &args, watchdog)
}

/// As [`run_scenario`] without `--quiet`: the run's printed summary is in the stdout.
pub fn run_scenario_printing(
    dir: &Path,
    run: &str,
    text: &str,
    extra: &[&str],
    watchdog: Duration,
) -> (RigRun, PathBuf) {
    let file = dir.join(format!("{run}.toml"));
    std::fs::write(&file, text).unwrap();
    let out = dir.join(run);
    let prefix = iox_prefix(run);
    let mut args = vec![
        "run",
        file.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--iox-prefix",
        &prefix,
    ];
    args.extend_from_slice(extra);
    (rig(&args, watchdog), out)
}

/// Runs `rig experiment <file> --out <out>` under the watchdog.
pub fn run_experiment(file: &Path, out: &Path, watchdog: Duration) -> RigRun {
    rig(
        &[
            "experiment",
            file.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ],
        watchdog,
    )
}

/// Parses `summary.json` of a run directory.
pub fn summary(run_dir: &Path) -> serde_json::Value {
    let text = std::fs::read_to_string(run_dir.join("summary.json")).unwrap();
    serde_json::from_str(&text).unwrap()
}

/// A number at a JSON pointer such as `/tracking/mae_m/x`.
pub fn num(v: &serde_json::Value, pointer: &str) -> f64 {
    v.pointer(pointer)
        .and_then(serde_json::Value::as_f64)
        .unwrap_or_else(|| panic!("no number at {pointer} in {v}"))
}

/// The plant steps a run flew: its cycles due less the ones its timer skipped. In realtime a
/// stall of the machine slips the plant's grid by whole loop periods (its skipped cycles, still
/// counted among the cycles due), and the run still flies every step of its duration.
pub fn plant_steps(sum: &serde_json::Value) -> f64 {
    num(sum, "/timing/plant/cycles") - num(sum, "/timing/plant/skipped_cycles")
}

/// TOML value helpers.
pub fn f(v: f64) -> Option<toml::Value> {
    Some(toml::Value::Float(v))
}
/// A TOML string.
pub fn s(v: &str) -> Option<toml::Value> {
    Some(toml::Value::String(v.to_owned()))
}
/// A TOML integer.
pub fn i(v: i64) -> Option<toml::Value> {
    Some(toml::Value::Integer(v))
}

/// Starts `rig run` on `text` without waiting for it.
pub fn start(dir: &Path, name: &str, text: &str) -> (Child, std::path::PathBuf) {
    let file = dir.join(format!("{name}.toml"));
    std::fs::write(&file, text).unwrap();
    let out = dir.join(name);
    let prefix = iox_prefix(name);
    let child = Command::new(binary("rig"))
        .args([
            "run",
            file.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--iox-prefix",
            &prefix,
            "--quiet",
        ])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    (child, out)
}

/// Waits (bounded) until `cond` holds.
pub fn wait_until(what: &str, timeout: Duration, mut cond: impl FnMut() -> bool) {
    let t0 = Instant::now();
    while !cond() {
        assert!(t0.elapsed() < timeout, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// Waits for the child with a watchdog; returns its exit code.
pub fn wait_exit(child: &mut Child, timeout: Duration) -> Option<i32> {
    let t0 = Instant::now();
    loop {
        if let Some(st) = child.try_wait().unwrap() {
            return st.code();
        }
        if t0.elapsed() > timeout {
            let _ = child.kill();
            panic!("rig did not exit within {timeout:?}");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

/// The pid of `process` from the run's `processes.json`.
pub fn pid_of(run: &Path, process: &str) -> u32 {
    let text = std::fs::read_to_string(run.join("processes.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    v[process].as_u64().unwrap() as u32
}

/// The process `pid` has ended (gone, or a zombie its new parent has not reaped yet).
pub fn ended(pid: u32) -> bool {
    match std::fs::read_to_string(format!("/proc/{pid}/stat")) {
        Err(_) => true,
        // "pid (comm) state …": the state follows the last ')'
        Ok(stat) => stat
            .rsplit_once(')')
            .is_some_and(|(_, rest)| rest.trim_start().starts_with(['Z', 'X'])),
    }
}

/// Sends a signal (`-KILL`, `-STOP`) with kill(1).
pub fn signal(pid: u32, sig: &str) {
    let ok = Command::new("kill")
        .args([sig, &pid.to_string()])
        .status()
        .unwrap()
        .success();
    assert!(ok, "kill {sig} {pid}");
}

/// Rows of `trajectory.csv` on disk so far.
pub fn recorded_rows(run: &Path) -> usize {
    std::fs::read_to_string(run.join("trajectory.csv"))
        .map_or(0, |t| t.lines().count().saturating_sub(1))
}

/// The Node.js of the JavaScript peer tests (`tests/js`), checked to have that directory's
/// packages (`scripts/test` runs `npm ci` there). Without either the test fails and says how to
/// get them: a peer test never passes without its peer.
pub fn node_peer() -> String {
    let node = std::env::var("QUADRIG_NODE").unwrap_or_else(|_| "node".into());
    let ok = Command::new(&node)
        .arg("--version")
        .output()
        .is_ok_and(|o| o.status.success());
    assert!(
        ok,
        "the JavaScript peer tests need Node.js (`{node}`): run the README's test command \
         (scripts/test installs it), or set QUADRIG_NODE"
    );
    let modules = repo_root().join("tests/js/node_modules/@foxglove/ws-protocol");
    assert!(
        modules.is_dir(),
        "tests/js has no packages: run `npm ci` there (scripts/test does)"
    );
    node
}

/// The Python interpreter of the peer tests, checked to import `module`: `QUADRIG_PYTHON`,
/// else the venv the test command makes (`scripts/test` installs `.ci/requirements.txt`
/// into `.ci/venv`). Without either, or when it lacks `module`, the test fails and says how
/// to get one: a peer test never passes without its peer.
pub fn python_peer(module: &str) -> String {
    let venv = repo_root()
        .join(".ci")
        .join("venv")
        .join("bin")
        .join("python");
    let python = match std::env::var("QUADRIG_PYTHON") {
        Ok(p) if !p.is_empty() => p,
        _ => {
            assert!(
                venv.is_file(),
                "the {module} peer test needs Python: run the README's test command \
                 (scripts/test, which installs .ci/requirements.txt into .ci/venv), or set \
                 QUADRIG_PYTHON to an interpreter that has it"
            );
            venv.display().to_string()
        }
    };
    let ok = Command::new(&python)
        .args(["-c", &format!("import {module}")])
        .status()
        .is_ok_and(|s| s.success());
    assert!(
        ok,
        "{python} cannot import {module}: install .ci/requirements.txt (scripts/test does)"
    );
    python
}

/// A UDP port free on 127.0.0.1 right now.
pub fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// Whether this machine lets a test make a mount namespace (`unshare -rm`). Where it does not,
/// the test says so and should return, except under `QUADRIG_REQUIRE_NETNS` (which the test
/// command sets), where that fails the test.
pub fn mount_namespace_permitted() -> bool {
    let ok = Command::new("unshare")
        .args(["-rm", "true"])
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if !ok {
        assert!(
            std::env::var_os("QUADRIG_REQUIRE_NETNS").is_none(),
            "mount namespaces are required here (QUADRIG_REQUIRE_NETNS), but `unshare -rm` fails"
        );
        eprintln!("skipped: this machine does not permit mount namespaces");
    }
    ok
}

/// Runs `script` with `sh` in a mount namespace of its own (`unshare -rm`: its mounts are seen
/// by it alone and go with it), stdout dropped and stderr kept, and fails the test if it runs
/// longer than `watchdog` (`what` hangs).
pub fn in_mount_namespace(script: &str, watchdog: Duration, what: &str) -> Output {
    let mut child = Command::new("unshare")
        .args(["-rm", "sh", "-c", script])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while child.try_wait().unwrap().is_none() {
        if t0.elapsed() > watchdog {
            let _ = child.kill();
            panic!("{what} hangs (watchdog {watchdog:?})");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    child.wait_with_output().unwrap()
}
