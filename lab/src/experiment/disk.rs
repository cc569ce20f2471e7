//! Room on the disk for an experiment's cases. A case's run directory is tens of megabytes
//! (27 MB for the 20 s helix at the default recording), so a few hundred cases fill a disk,
//! and a case that fills it fails, as would every case after it. Instead, once a case has
//! shown how much one takes, no case starts without room for itself, the cases the other jobs
//! are running and one more for the report and its figures: the experiment stops as SIGINT
//! stops it, and its report covers the cases run so far. The first case's size also says,
//! before the disk is short, whether the rest will fit.

use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

/// The largest case so far, and whether the user was told the rest will not fit.
#[derive(Debug, Default)]
pub(super) struct Room {
    largest: AtomicU64,
    warned: AtomicBool,
}

impl Room {
    /// After a case that wrote `dir`, with `left` cases still to start: records its size, and
    /// the first time the cases left would not fit in what is free, says so.
    pub fn ran(&self, dir: &Path, left: usize) {
        let bytes = dir_bytes(dir);
        let largest = self.largest.fetch_max(bytes, Ordering::Relaxed).max(bytes);
        let need = largest.saturating_mul(left as u64);
        if let Some(free) = dir.parent().and_then(free_bytes)
            && need > free
            && !self.warned.swap(true, Ordering::Relaxed)
        {
            eprintln!(
                "rig: the {left} cases left need about {:.0} MB ({:.1} MB a case) and {:.0} MB are free: \
                 the experiment stops before a case that would not fit; `[record]` rates (`set = \
                 {{ \"record.csv_rate_hz\" = 100 }}`) make a case smaller",
                mb(need),
                mb(largest),
                mb(free)
            );
        }
    }

    /// Before a case starts in `out` with `jobs` at once: `None` if there is room for it (or
    /// no case has run yet, or the free space cannot be read), else why not.
    pub fn short(&self, out: &Path, jobs: usize) -> Option<String> {
        let largest = self.largest.load(Ordering::Relaxed);
        let free = free_bytes(out)?;
        (largest > 0 && !room_for(free, largest, jobs)).then(|| {
            format!(
                "the disk holding {} has {:.1} MB free, and a case takes up to {:.1} MB ({jobs} at \
                 once, and room for the report)",
                out.display(),
                mb(free),
                mb(largest)
            )
        })
    }
}

/// Whether `free` bytes hold one more case of `case` bytes while `jobs − 1` others, which
/// may have written nothing yet, are running, and the report after them (as much again: the
/// figures of a short case weigh about what the case does).
fn room_for(free: u64, case: u64, jobs: usize) -> bool {
    free >= case.saturating_mul(jobs.max(1) as u64 + 1)
}

/// Bytes a user may still write on the file system holding `dir` (`statvfs`); `None` where
/// it cannot be read.
fn free_bytes(dir: &Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt as _;
    let path = std::ffi::CString::new(dir.as_os_str().as_bytes()).ok()?;
    let mut st = std::mem::MaybeUninit::<libc::statvfs>::uninit();
    // SAFETY: `path` is a NUL-terminated string and `st` a buffer of the size statvfs writes.
    if unsafe { libc::statvfs(path.as_ptr(), st.as_mut_ptr()) } != 0 {
        return None;
    }
    // SAFETY: statvfs returned 0, so it filled `st`.
    let st = unsafe { st.assume_init() };
    // Both are 64-bit on the 64-bit Linux targets the rig runs on, narrower on 32-bit ones.
    #[allow(clippy::useless_conversion)]
    Some(u64::from(st.f_bavail).saturating_mul(u64::from(st.f_frsize)))
}

/// The sizes of every file under `dir`, added up.
fn dir_bytes(dir: &Path) -> u64 {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return 0;
    };
    entries
        .flatten()
        .map(|e| match e.metadata() {
            Ok(m) if m.is_dir() => dir_bytes(&e.path()),
            Ok(m) => m.len(),
            Err(_) => 0,
        })
        .sum()
}

/// Bytes in megabytes.
fn mb(bytes: u64) -> f64 {
    bytes as f64 * 1e-6
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_case_starts_only_with_room_for_it_and_the_cases_running_beside_it() {
        assert!(room_for(150, 50, 2));
        assert!(!room_for(149, 50, 2));
        assert!(room_for(100, 50, 1));
        assert!(!room_for(99, 50, 1));
        assert!(room_for(100, 50, 0), "no jobs is one");
        assert!(room_for(u64::MAX, u64::MAX, 3));
    }

    #[test]
    fn a_directorys_files_are_counted_and_the_free_space_read() {
        let dir = std::env::temp_dir().join(format!("quadrig-disk-{}", std::process::id()));
        let sub = dir.join("sub");
        std::fs::create_dir_all(&sub).expect("a scratch directory");
        std::fs::write(dir.join("a"), [0u8; 1000]).expect("written");
        std::fs::write(sub.join("b"), [0u8; 234]).expect("written");
        assert_eq!(dir_bytes(&dir), 1234);
        assert!(free_bytes(&dir).is_some_and(|f| f > 0));
        let room = Room::default();
        assert_eq!(room.short(&dir, 2), None, "before any case: no limit");
        room.ran(&dir, 0);
        assert_eq!(room.largest.load(Ordering::Relaxed), 1234);
        assert_eq!(free_bytes(&dir.join("missing")), None);
        std::fs::remove_dir_all(&dir).expect("removed");
    }
}
