//! Lockstep wake-ups between the processes of one host: one futex word per wake event, in a
//! memory file the supervisor creates and its children inherit.
//!
//! A lockstep run hands its turn from process to process twice per inner-loop cycle (the
//! plant's state to the inner loop, its command back), all on one core. iceoryx2's event on
//! Linux is a Unix datagram socket: a wait is seven system calls (the socket switched to
//! blocking and back, its timeout set, the receive and a draining receive) and a wake-up one
//! send: 13.7–15.6 µs a hop at the median on the project's 2-vCPU VM (`rig bench latency`). A
//! futex is one system call on each side, and the hop is then the context switch itself
//! (5.7–5.8 µs in the same runs).
//! iceoryx2's other event, the semaphore, polls when it waits with a timeout, which on a shared
//! core takes the peer's time; no crate offers a futex event across processes, so it is
//! written here, on `libc`.
//!
//! The board is an anonymous memory file (`memfd_create`): it has no name, so nothing of it is
//! left in `/dev/shm` whatever way a run ends; the kernel frees it when its last process exits.
//! The supervisor gives its descriptor to its children (`--wake-fd`). Processes started by a
//! remote host (`[hosts]`) have no board and keep iceoryx2's events, which its link carries
//! between hosts.
//!
//! Each event has a slot: a counter of notifications and a count of waiters. A listener keeps
//! the counter it has seen; its wait returns once the counter differs (every notification since
//! it last looked is taken at once, as an iceoryx2 listener's `timed_wait` drains its queue).
//! The notifier increments the counter and makes the wake call only when someone waits: the
//! waiter registers before it compares and the notifier increments before it looks, both
//! sequentially consistent, so one of them sees the other and no wake-up is lost; the kernel
//! compares the counter again under its own lock before the waiter sleeps.

use std::os::fd::{AsRawFd, FromRawFd, OwnedFd, RawFd};
use std::ptr::NonNull;
use std::sync::OnceLock;
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::Duration;

use crate::error::{Result, RigError};
use crate::ipc::names;

/// The events a board carries, one slot each.
pub const EVENTS: [&str; 5] = [
    names::WAKE_INNER_STATE,
    names::WAKE_OUTER_STATE,
    names::WAKE_INNER_SETPOINT,
    names::WAKE_PLANT_COMMAND,
    names::WAKE_ESTIMATOR,
];

/// Bytes per slot: a cache line, so that two events never share one.
const SLOT_BYTES: usize = 64;
/// Bytes of the board (one page).
const BOARD_BYTES: usize = 4096;
const _: () = assert!(EVENTS.len() * SLOT_BYTES <= BOARD_BYTES);

/// The slot of one of [`EVENTS`] on a board ([`WakeBoard::slot_of`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct SlotId(usize);

/// One event's words: the notifications so far, and how many listeners are in a wait.
#[repr(C)]
struct Slot {
    seq: AtomicU32,
    waiters: AtomicU32,
}

/// A run's wake-up words, mapped into this process.
#[derive(Debug)]
pub struct WakeBoard {
    fd: OwnedFd,
    base: NonNull<u8>,
}

// SAFETY: the mapping is only ever accessed through atomics (`Slot`), which are shared between
// threads and processes by design; the pointer stays valid until `drop` unmaps it.
unsafe impl Send for WakeBoard {}
// SAFETY: as above.
unsafe impl Sync for WakeBoard {}

fn os_error(what: &str) -> RigError {
    RigError::Io {
        what: format!("wake board: {what}"),
        source: std::io::Error::last_os_error(),
    }
}

impl WakeBoard {
    /// Creates a board (the supervisor, once per run). Its descriptor is closed on `exec`
    /// unless a child is given it ([`WakeBoard::inherit_in_child`]).
    pub fn create() -> Result<Self> {
        // SAFETY: a NUL-terminated name; the call returns a new descriptor or -1.
        let fd = unsafe { libc::memfd_create(c"quadrig-wake".as_ptr(), libc::MFD_CLOEXEC) };
        if fd < 0 {
            return Err(os_error("memfd_create"));
        }
        // SAFETY: `fd` was just returned to us and is owned by nothing else.
        let fd = unsafe { OwnedFd::from_raw_fd(fd) };
        // SAFETY: a valid descriptor; the size is a page.
        if unsafe { libc::ftruncate(fd.as_raw_fd(), BOARD_BYTES as libc::off_t) } != 0 {
            return Err(os_error("sizing the memory file"));
        }
        Self::map(fd)
    }

    /// Maps the board a supervisor gave this process as descriptor `fd` (`--wake-fd`).
    pub fn from_fd(fd: RawFd) -> Result<Self> {
        // SAFETY: F_GETFD only reads the descriptor's flags; -1 means it is not open.
        if fd < 0 || unsafe { libc::fcntl(fd, libc::F_GETFD) } < 0 {
            return Err(os_error(&format!("descriptor {fd} from --wake-fd")));
        }
        // SAFETY: the descriptor is open and was given to this process to own (the supervisor
        // opened it for this child alone); it is closed on exec from here on.
        let fd = unsafe { OwnedFd::from_raw_fd(fd) };
        // SAFETY: as above; F_SETFD with FD_CLOEXEC only sets a flag.
        unsafe { libc::fcntl(fd.as_raw_fd(), libc::F_SETFD, libc::FD_CLOEXEC) };
        Self::map(fd)
    }

    fn map(fd: OwnedFd) -> Result<Self> {
        // SAFETY: a shared read-write mapping of the whole file, which is BOARD_BYTES long.
        let p = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                BOARD_BYTES,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_SHARED,
                fd.as_raw_fd(),
                0,
            )
        };
        if p == libc::MAP_FAILED {
            return Err(os_error("mapping the memory file"));
        }
        let base = NonNull::new(p.cast::<u8>()).ok_or_else(|| os_error("mmap returned null"))?;
        Ok(Self { fd, base })
    }

    /// The descriptor to give a child.
    pub fn raw_fd(&self) -> RawFd {
        self.fd.as_raw_fd()
    }

    /// Keeps descriptor `fd` open across `exec` (call in a child between `fork` and `exec`:
    /// one `fcntl`, which is async-signal-safe).
    pub fn inherit_in_child(fd: RawFd) -> std::io::Result<()> {
        // SAFETY: only clears the descriptor's close-on-exec flag.
        if unsafe { libc::fcntl(fd, libc::F_SETFD, 0) } != 0 {
            return Err(std::io::Error::last_os_error());
        }
        Ok(())
    }

    /// The slot of `event`, if the board carries it.
    pub fn slot_of(event: &str) -> Option<SlotId> {
        EVENTS.iter().position(|&e| e == event).map(SlotId)
    }

    fn slot(&self, SlotId(i): SlotId) -> &Slot {
        // SAFETY: `i` indexes EVENTS (a SlotId is made only by `slot_of`), so the slot lies in
        // the mapping (the const assertion above); it is aligned (the mapping is page-aligned
        // and slots are 64 bytes apart) and only read through atomics; the mapping outlives
        // `&self`.
        unsafe { &*self.base.as_ptr().add(i * SLOT_BYTES).cast::<Slot>() }
    }

    /// The counter of `slot` now (what a new listener has seen).
    pub fn seen_now(&self, slot: SlotId) -> u32 {
        self.slot(slot).seq.load(Ordering::SeqCst)
    }

    /// Notifies the listeners of `slot`.
    pub fn notify(&self, slot: SlotId) -> Result<()> {
        let s = self.slot(slot);
        s.seq.fetch_add(1, Ordering::SeqCst);
        if s.waiters.load(Ordering::SeqCst) > 0 {
            // SAFETY: FUTEX_WAKE on a word of a shared mapping; wakes every waiter.
            let r = unsafe {
                libc::syscall(
                    libc::SYS_futex,
                    s.seq.as_ptr(),
                    libc::FUTEX_WAKE,
                    i32::MAX,
                    std::ptr::null::<libc::timespec>(),
                )
            };
            if r < 0 {
                return Err(os_error("futex wake"));
            }
        }
        Ok(())
    }

    /// Waits until `slot` is notified after `seen`, or `timeout` passes; `seen` becomes the
    /// counter seen. Returns at once if it was notified since.
    pub fn wait(&self, slot: SlotId, seen: &AtomicU32, timeout: Duration) -> Result<()> {
        let s = self.slot(slot);
        let last = seen.load(Ordering::Relaxed);
        s.waiters.fetch_add(1, Ordering::SeqCst);
        let now = s.seq.load(Ordering::SeqCst);
        let r = if now == last {
            let ts = libc::timespec {
                tv_sec: timeout.as_secs() as libc::time_t,
                tv_nsec: timeout.subsec_nanos() as libc::c_long,
            };
            // SAFETY: FUTEX_WAIT on a word of a shared mapping with a relative timeout; the
            // kernel sleeps only while the word still holds `last`.
            let r = unsafe {
                libc::syscall(
                    libc::SYS_futex,
                    s.seq.as_ptr(),
                    libc::FUTEX_WAIT,
                    last,
                    &ts as *const libc::timespec,
                )
            };
            let err = std::io::Error::last_os_error();
            match err.raw_os_error() {
                _ if r == 0 => Ok(()),
                Some(libc::EAGAIN | libc::ETIMEDOUT | libc::EINTR) => Ok(()),
                _ => Err(RigError::Io {
                    what: "wake board: futex wait".into(),
                    source: err,
                }),
            }
        } else {
            Ok(())
        };
        s.waiters.fetch_sub(1, Ordering::SeqCst);
        seen.store(s.seq.load(Ordering::SeqCst), Ordering::Relaxed);
        r
    }
}

impl Drop for WakeBoard {
    fn drop(&mut self) {
        // SAFETY: unmaps exactly the mapping made in `map`; nothing borrows it any more.
        unsafe { libc::munmap(self.base.as_ptr().cast(), BOARD_BYTES) };
    }
}

/// This process's board, if its supervisor gave it one.
static BOARD: OnceLock<WakeBoard> = OnceLock::new();

/// Maps the board of descriptor `fd` as this process's ([`board`]); a process calls it once,
/// from its command line, before it opens its ports.
pub fn use_board(fd: RawFd) -> Result<()> {
    let b = WakeBoard::from_fd(fd)?;
    BOARD.set(b).map_err(|_| RigError::System {
        what: "wake board".into(),
        detail: "set twice".into(),
    })
}

/// This process's board: its lockstep wake-ups go through it rather than iceoryx2's events.
pub fn board() -> Option<&'static WakeBoard> {
    BOARD.get()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::Arc;

    #[test]
    fn a_wait_returns_on_a_notification_since_and_times_out_without_one() {
        let b = WakeBoard::create().unwrap();
        let slot = WakeBoard::slot_of(names::WAKE_PLANT_COMMAND).unwrap();
        let seen = AtomicU32::new(b.seen_now(slot));
        let t = std::time::Instant::now();
        b.wait(slot, &seen, Duration::from_millis(30)).unwrap();
        assert!(
            t.elapsed() >= Duration::from_millis(25),
            "{:?}",
            t.elapsed()
        );
        b.notify(slot).unwrap();
        b.notify(slot).unwrap();
        let t = std::time::Instant::now();
        b.wait(slot, &seen, Duration::from_secs(10)).unwrap();
        assert!(t.elapsed() < Duration::from_secs(5));
        assert_eq!(seen.load(Ordering::Relaxed), b.seen_now(slot));
        // both notifications were taken by that one wait
        let t = std::time::Instant::now();
        b.wait(slot, &seen, Duration::from_millis(30)).unwrap();
        assert!(t.elapsed() >= Duration::from_millis(25));
        assert_eq!(WakeBoard::slot_of("quadrig/state"), None);
    }

    /// Two threads hand a turn back and forth through two slots 20 000 times, each waiting
    /// with a timeout far longer than the test: a lost wake-up would hang the test.
    #[test]
    fn a_ping_pong_loses_no_wake_up() {
        let b = Arc::new(WakeBoard::create().unwrap());
        let slot = |e| WakeBoard::slot_of(e).unwrap();
        let (ping, pong) = (
            slot(names::WAKE_INNER_STATE),
            slot(names::WAKE_PLANT_COMMAND),
        );
        let turn = Arc::new(AtomicU32::new(0));
        const N: u32 = 20_000;
        let peer = {
            let (b, turn) = (b.clone(), turn.clone());
            std::thread::spawn(move || {
                let seen = AtomicU32::new(b.seen_now(ping));
                for i in 0..N {
                    while turn.load(Ordering::SeqCst) != 2 * i + 1 {
                        b.wait(ping, &seen, Duration::from_secs(60)).unwrap();
                    }
                    turn.store(2 * i + 2, Ordering::SeqCst);
                    b.notify(pong).unwrap();
                }
            })
        };
        let seen = AtomicU32::new(b.seen_now(pong));
        let t = std::time::Instant::now();
        for i in 0..N {
            turn.store(2 * i + 1, Ordering::SeqCst);
            b.notify(ping).unwrap();
            while turn.load(Ordering::SeqCst) != 2 * i + 2 {
                b.wait(pong, &seen, Duration::from_secs(60)).unwrap();
                assert!(t.elapsed() < Duration::from_secs(50), "a wake-up was lost");
            }
        }
        peer.join().unwrap();
    }

    /// A child process maps the board by its descriptor and sees and makes the same
    /// notifications (the board is shared memory, not a copy).
    #[test]
    fn a_board_mapped_again_from_its_descriptor_is_the_same_memory() {
        let a = WakeBoard::create().unwrap();
        // SAFETY: duplicates an open descriptor; the copy is owned by `b`.
        let dup = unsafe { libc::dup(a.raw_fd()) };
        let b = WakeBoard::from_fd(dup).unwrap();
        let slot = WakeBoard::slot_of(names::WAKE_INNER_SETPOINT).unwrap();
        let seen = AtomicU32::new(b.seen_now(slot));
        a.notify(slot).unwrap();
        b.wait(slot, &seen, Duration::from_secs(10)).unwrap();
        assert_eq!(seen.load(Ordering::Relaxed), a.seen_now(slot));
        assert!(WakeBoard::from_fd(-1).is_err());
        assert!(WakeBoard::from_fd(1_000_000).is_err());
    }
}
