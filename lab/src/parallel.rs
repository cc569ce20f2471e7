//! Independent pieces of work on up to `jobs` threads, their results in the pieces' order:
//! what `--jobs` means for the parts of an experiment other than its cases (reading the runs
//! for the plots, drawing them).
//!
//! Written on `std::thread::scope` rather than taken from a crate (rayon): the pieces are a
//! handful of files and figures at the end of an experiment, and `--jobs 1` must run them one
//! after another on the calling thread, as before.

use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use anyhow::{Result, anyhow};

/// `f` of every item, on up to `jobs` threads (the calling thread alone for one job or one
/// item): the results in the items' order. A piece that panics is an error, not a panic here.
pub fn map<T: Sync, R: Send>(
    jobs: usize,
    items: &[T],
    f: impl Fn(&T) -> R + Sync,
) -> Result<Vec<R>> {
    let threads = jobs.clamp(1, items.len().max(1));
    if threads == 1 {
        return Ok(items.iter().map(f).collect());
    }
    let next = AtomicUsize::new(0);
    let done: Mutex<Vec<Option<R>>> = Mutex::new(items.iter().map(|_| None).collect());
    let work = || {
        loop {
            let i = next.fetch_add(1, Ordering::Relaxed);
            let Some(item) = items.get(i) else {
                break;
            };
            let r = f(item);
            done.lock()
                .unwrap_or_else(std::sync::PoisonError::into_inner)[i] = Some(r);
        }
    };
    std::thread::scope(|s| {
        let handles: Vec<_> = (0..threads).map(|_| s.spawn(work)).collect();
        handles
            .into_iter()
            .map(|h| {
                h.join()
                    .map_err(|_| anyhow!("a parallel piece of work panicked"))
            })
            .collect::<Result<Vec<()>>>()
    })?;
    done.into_inner()
        .unwrap_or_else(std::sync::PoisonError::into_inner)
        .into_iter()
        .enumerate()
        .map(|(i, r)| r.ok_or_else(|| anyhow!("piece {i} of the parallel work has no result")))
        .collect()
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::map;

    #[test]
    fn results_keep_the_items_order_whatever_the_jobs() {
        let items: Vec<u64> = (0..37).collect();
        // uneven work, so that pieces finish out of order
        let f = |&i: &u64| {
            std::thread::sleep(std::time::Duration::from_micros((37 - i) * 50));
            i * i
        };
        let one = map(1, &items, f).unwrap();
        assert_eq!(one, items.iter().map(|i| i * i).collect::<Vec<_>>());
        for jobs in [2, 3, 8, 100] {
            assert_eq!(map(jobs, &items, f).unwrap(), one, "jobs {jobs}");
        }
        assert!(map(4, &[] as &[u64], f).unwrap().is_empty());
    }

    #[test]
    fn a_panicking_piece_is_an_error() {
        let items = [1, 2, 3, 4];
        let r = map(2, &items, |&i| {
            assert!(i != 3, "piece 3 fails");
            i
        });
        assert!(r.is_err());
    }
}
