//! Episodes in parallel on plain threads.
//!
//! Why not rayon, which everything inside an episode uses: the label models sit behind a lock, and a rayon
//! worker waiting for its share of a model's parallel loop steals whatever job is queued. Were episodes
//! rayon jobs, a worker holding a model's lock could steal another episode, reach the same lock and wait
//! on itself forever (seen with `--jobs 3` and Depth-Anything). Episodes therefore run on their own
//! threads, which are not rayon workers and never steal; the work inside them runs on rayon's global pool,
//! whose jobs never take an episode-level lock while waiting.

use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;

/// `f` of every item, `jobs` at a time, in item order.
pub(crate) fn map_in_order<T: Sync, R: Send>(
    jobs: usize,
    items: &[T],
    f: impl Fn(&T) -> R + Sync,
) -> Vec<R> {
    let next = AtomicUsize::new(0);
    let results: Vec<Mutex<Option<R>>> = items.iter().map(|_| Mutex::new(None)).collect();
    std::thread::scope(|scope| {
        for _ in 0..jobs.clamp(1, items.len().max(1)) {
            scope.spawn(|| loop {
                let i = next.fetch_add(1, Ordering::Relaxed);
                let Some(item) = items.get(i) else { break };
                let result = f(item);
                if let Ok(mut slot) = results[i].lock() {
                    *slot = Some(result);
                }
            });
        }
    });
    // Every slot is filled: a thread that panicked re-raises its panic when the scope ends.
    results
        .into_iter()
        .filter_map(|slot| slot.into_inner().ok().flatten())
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rayon::prelude::*;
    use std::time::Duration;

    #[test]
    fn results_keep_item_order_at_any_job_count() {
        let items: Vec<usize> = (0..37).collect();
        for jobs in [1, 2, 5, 64] {
            assert_eq!(
                map_in_order(jobs, &items, |&i| i * i),
                items.iter().map(|i| i * i).collect::<Vec<_>>()
            );
        }
        assert!(map_in_order(3, &[] as &[u8], |_| 0).is_empty());
    }

    #[test]
    fn a_lock_held_across_a_parallel_loop_cannot_deadlock() {
        // What every model stage does: take the model's lock, then run a rayon-parallel forward pass.
        let model = Mutex::new(0u64);
        let items: Vec<u64> = (0..12).collect();
        let (done, finished) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            let sums = map_in_order(3, &items, |&i| {
                let mut guard = model.lock().unwrap();
                let s: u64 = (0..64u64)
                    .into_par_iter()
                    .map(|k| {
                        std::thread::sleep(Duration::from_micros(200));
                        k + i
                    })
                    .sum();
                *guard += 1;
                s
            });
            done.send(sums).unwrap();
        });
        let sums = finished
            .recv_timeout(Duration::from_secs(120))
            .expect("episodes holding a model lock deadlocked");
        assert_eq!(sums, (0..12u64).map(|i| 2016 + 64 * i).collect::<Vec<_>>());
    }
}
