//! The executor's building blocks for both timing modes: the monotonic clock, the
//! absolute-deadline cycle timer, core pinning and realtime scheduling setup.
//!
//! Realtime processes sleep on `clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME)` until the next
//! point of a fixed grid `epoch + phase + k·period`, so wake-ups never drift the way a relative
//! sleep does, and nothing busy-polls: four processes share two cores here, and a spinning
//! process would starve its neighbour. Lockstep processes block on iceoryx2 events instead
//! (see [`crate::ipc`]).

use std::sync::atomic::{AtomicI64, Ordering};

use crate::error::{Result, RigError};

/// This host's CLOCK_MONOTONIC minus the supervisor's \[ns\]: 0 on the supervisor's host; on a
/// remote host (`[hosts]`) what the supervisor measured when the run was set up. Process-wide
/// because the run's clock is: every stamp and deadline of every process is on the
/// supervisor's clock, and this is the one place that maps it to this host's.
static CLOCK_OFFSET_NS: AtomicI64 = AtomicI64::new(0);

/// Puts this process on the supervisor's clock (`offset_ns`: this host's CLOCK_MONOTONIC minus
/// the supervisor's). Call once, before the first stamp.
pub fn set_clock_offset_ns(offset_ns: i64) {
    CLOCK_OFFSET_NS.store(offset_ns, Ordering::Relaxed);
}

fn raw_monotonic_ns() -> u64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: `ts` is a valid, writable timespec; CLOCK_MONOTONIC always exists on Linux.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    (ts.tv_sec as u64) * 1_000_000_000 + ts.tv_nsec as u64
}

/// This host's own CLOCK_MONOTONIC \[ns\], whatever the run's clock (for measuring the offset).
pub fn host_monotonic_ns() -> u64 {
    raw_monotonic_ns()
}

/// Now on the run's clock \[ns\]: CLOCK_MONOTONIC of the supervisor's host, the clock every
/// stamp uses.
pub fn now_ns() -> u64 {
    raw_monotonic_ns().wrapping_sub(CLOCK_OFFSET_NS.load(Ordering::Relaxed) as u64)
}

/// Busy-waits `ns` on CLOCK_MONOTONIC: an injected overrun (`rig::config::Fault::Overrun`)
/// must occupy the CPU as real work would, not sleep.
pub fn spin_for_ns(ns: u64) {
    let end = now_ns().saturating_add(ns);
    while now_ns() < end {
        std::hint::spin_loop();
    }
}

/// Sleeps until `deadline_ns` on the run's clock (returns at once if it passed).
pub fn sleep_until_ns(deadline_ns: u64) {
    let deadline_ns = deadline_ns.wrapping_add(CLOCK_OFFSET_NS.load(Ordering::Relaxed) as u64);
    let ts = libc::timespec {
        tv_sec: (deadline_ns / 1_000_000_000) as libc::time_t,
        tv_nsec: (deadline_ns % 1_000_000_000) as libc::c_long,
    };
    loop {
        // SAFETY: `ts` is a valid timespec; a null remainder is allowed with TIMER_ABSTIME.
        let rc = unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        };
        if rc != libc::EINTR {
            return;
        }
    }
}

/// One cycle of a [`CycleTimer`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Tick {
    /// Cycle index from 0.
    pub index: u64,
    /// When the cycle was due \[ns\].
    pub scheduled_ns: u64,
    /// When the process actually woke \[ns\].
    pub woke_ns: u64,
}

impl Tick {
    /// Start lateness against the schedule \[ns\].
    pub fn lateness_ns(&self) -> u64 {
        self.woke_ns.saturating_sub(self.scheduled_ns)
    }
}

/// Absolute-deadline periodic timer on the grid `start + k · period`.
///
/// A cycle that overruns does not shift the grid: the next wake-up is the next grid point, and
/// the skipped points are reported by [`Tick::index`] jumping (and counted as misses by the
/// caller through [`crate::stats::CycleStats`]).
#[derive(Debug, Clone)]
pub struct CycleTimer {
    start_ns: u64,
    period_ns: u64,
    next: u64,
    late: Late,
}

/// What a [`CycleTimer`] does with the grid points it is late for.
#[derive(Debug, Clone, Copy)]
enum Late {
    /// Skips them all: the next tick is the grid point just passed.
    Skip,
    /// Runs up to `slip` of them back to back; beyond that, skips whole multiples of `slip`.
    CatchUp { slip: u64 },
}

impl CycleTimer {
    /// A timer whose first cycle is due at `start_ns`.
    pub fn new(start_ns: u64, period_ns: u64) -> Self {
        Self {
            start_ns,
            period_ns: period_ns.max(1),
            next: 0,
            late: Late::Skip,
        }
    }

    /// A timer that catches up: a late cycle is due at once, so the cycles run back to back,
    /// as many as `slip_periods` of them. For the plant, whose step `k` stays at `k · period`
    /// of wall time while it can (its state is simulated time). Behind by more, it skips
    /// whole multiples of `slip_periods` until at most that many are left, and the index
    /// jumps as a skipping timer's does: the simulated time falls behind wall time by the
    /// skipped periods, as if the simulated world had paused. A stall of the whole machine is
    /// then flown as one, not as the loops falling silent: caught up entirely, every step of
    /// the stall would be integrated on the last command, before the loops could answer any
    /// of them, and past the command timeout the plant would cut the motors. With
    /// `slip_periods` the loops' common period in plant periods, every loop keeps its phase
    /// against the plant's grid. At least 1.
    pub fn catching_up(start_ns: u64, period_ns: u64, slip_periods: u64) -> Self {
        Self {
            late: Late::CatchUp {
                slip: slip_periods.max(1),
            },
            ..Self::new(start_ns, period_ns)
        }
    }

    /// Period \[ns\].
    pub fn period_ns(&self) -> u64 {
        self.period_ns
    }

    /// Sleeps until the next due cycle and returns it. If the process is more than one whole
    /// period late, the cycles in between are skipped rather than run back to back (a
    /// [`Self::catching_up`] timer runs some of them first).
    pub fn wait(&mut self) -> Tick {
        let now = now_ns();
        if now > self.start_ns {
            // the grid point just passed
            let behind = (now - self.start_ns) / self.period_ns;
            match self.late {
                Late::Skip => self.next = self.next.max(behind),
                Late::CatchUp { slip } => {
                    let late = behind.saturating_sub(self.next);
                    if late > slip {
                        self.next += (late - slip).div_ceil(slip) * slip;
                    }
                }
            }
        }
        let scheduled_ns = self.start_ns + self.next * self.period_ns;
        sleep_until_ns(scheduled_ns);
        let tick = Tick {
            index: self.next,
            scheduled_ns,
            woke_ns: now_ns(),
        };
        self.next += 1;
        tick
    }
}

/// Pins the calling thread to CPU `core` (its OS number). The number is taken as is, not as
/// an index into the current affinity mask, so a process started by an already pinned parent
/// can still move to another core.
pub fn pin_to_core(core: usize) -> Result<()> {
    // SAFETY: sysconf has no preconditions.
    let online = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) };
    if online > 0 && core >= online as usize {
        return Err(RigError::System {
            what: format!("pinning to core {core}"),
            detail: format!("this machine has {online} online cores (0..{})", online - 1),
        });
    }
    if core_affinity::set_for_current(core_affinity::CoreId { id: core }) {
        Ok(())
    } else {
        Err(RigError::System {
            what: format!("pinning to core {core}"),
            detail: "sched_setaffinity refused".into(),
        })
    }
}

/// SCHED_FIFO priority of `kind` for the configured base priority, rate-monotonic: the faster
/// the loop, the higher its priority (plant and estimator 1 kHz = base + 2, inner loop and
/// bridge = base + 1,
/// outer loop = base), so a 0.5 ms MPC solve of the outer loop never delays an inner-loop
/// cycle on the same core. A base of 0 keeps SCHED_OTHER for everyone.
pub fn rate_monotonic_priority(base: i32, kind: crate::msg::ProcessKind) -> i32 {
    use crate::msg::ProcessKind;
    if base == 0 {
        return 0;
    }
    let offset = match kind {
        ProcessKind::Plant | ProcessKind::Estimator => 2,
        ProcessKind::Inner | ProcessKind::Bridge => 1,
        ProcessKind::Outer => 0,
    };
    (base + offset).min(99)
}

/// What [`setup_realtime`] achieved; each refusal is reported, never silently dropped.
#[derive(Debug, Clone, Default)]
pub struct RealtimeSetup {
    /// Lines describing what was set and what the system refused.
    pub notes: Vec<String>,
}

/// Best-effort realtime setup of the calling process: a 1 ns timer slack (Linux otherwise
/// delays every timer wake-up of a normal task by up to 50 µs), `mlockall`, and SCHED_FIFO at
/// `priority` (1–99; 0 keeps SCHED_OTHER). Refusals (no CAP_SYS_NICE, a container limit) are
/// recorded in the notes so that the run log says so.
pub fn setup_realtime(priority: i32) -> RealtimeSetup {
    let mut notes = Vec::new();
    // SAFETY: PR_SET_TIMERSLACK takes one integer argument.
    let rc = unsafe { libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong) };
    if rc == 0 {
        notes.push("timer slack 1 ns: ok".to_owned());
    } else {
        notes.push(format!(
            "timer slack refused: {}",
            std::io::Error::last_os_error()
        ));
    }
    // SAFETY: plain syscalls with valid arguments.
    let rc = unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) };
    if rc == 0 {
        notes.push("mlockall: ok".to_owned());
    } else {
        notes.push(format!(
            "mlockall refused: {}",
            std::io::Error::last_os_error()
        ));
    }
    if priority == 0 {
        notes.push(
            "SCHED_FIFO not requested (realtime.fifo_priority = 0): running SCHED_OTHER".to_owned(),
        );
        return RealtimeSetup { notes };
    }
    let param = libc::sched_param {
        sched_priority: priority,
    };
    // SAFETY: `param` is valid for the call; pid 0 is the calling thread's process.
    let rc = unsafe { libc::sched_setscheduler(0, libc::SCHED_FIFO, &param) };
    if rc == 0 {
        notes.push(format!("SCHED_FIFO priority {priority}: ok"));
    } else {
        notes.push(format!(
            "SCHED_FIFO priority {priority} refused ({}): running SCHED_OTHER",
            std::io::Error::last_os_error()
        ));
    }
    RealtimeSetup { notes }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn timer_grid_is_absolute_and_skips_when_late() {
        let start = now_ns() + 1_000_000;
        let mut t = CycleTimer::new(start, 1_000_000);
        let a = t.wait();
        assert_eq!(a.index, 0);
        assert_eq!(a.scheduled_ns, start);
        assert!(a.woke_ns >= start);
        // Fall 5 periods behind: the next tick is on the grid, not immediately after `a`.
        sleep_until_ns(start + 5_500_000);
        let b = t.wait();
        assert!(b.index >= 5);
        assert_eq!(b.scheduled_ns, start + b.index * 1_000_000);
    }

    #[test]
    fn a_catching_up_timer_runs_late_cycles_back_to_back() {
        let start = now_ns() + 1_000_000;
        let mut t = CycleTimer::catching_up(start, 1_000_000, 20);
        assert_eq!(t.wait().index, 0);
        sleep_until_ns(start + 3_500_000);
        for k in 1..=3 {
            let tick = t.wait();
            assert_eq!(tick.index, k);
            assert_eq!(tick.scheduled_ns, start + k * 1_000_000);
            assert!(tick.woke_ns >= start + 3_500_000, "ran at once, late");
        }
        let on_time = t.wait();
        assert_eq!(on_time.index, 4);
        assert!(on_time.woke_ns >= start + 4_000_000);
    }

    /// GIVEN a catching-up timer of 1 ms periods slipping by 20 (the outer loop's period)
    /// WHEN it wakes at least 35.5 periods late
    /// THEN it skips whole multiples of 20 periods (the index jumps, as a skipping timer's:
    /// 20 of them when it wakes on time for its sleep) and runs every cycle after them, none
    /// skipped. How late a loaded machine wakes it is the machine's: only the rule is asserted.
    #[test]
    fn a_catching_up_timer_slips_a_long_stall_by_whole_periods_of_its_loops() {
        let start = now_ns() + 1_000_000;
        let mut t = CycleTimer::catching_up(start, 1_000_000, 20);
        assert_eq!(t.wait().index, 0);
        sleep_until_ns(start + 35_500_000);
        let first = t.wait();
        let skipped = first.index - 1;
        assert!(
            skipped >= 20 && skipped.is_multiple_of(20),
            "{skipped} periods skipped: whole multiples of 20"
        );
        assert_eq!(first.scheduled_ns, start + first.index * 1_000_000);
        for k in first.index + 1..=first.index + 14 {
            assert_eq!(t.wait().index, k);
        }
    }
}
