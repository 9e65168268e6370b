//! The extension's thread budget.
//!
//! The server runs ONNX Runtime beside this crate on a 2-core machine, so the kernels must not spin up
//! a thread per core behind its back. The default budget is 1: all work runs on the calling thread.
//! With a budget n > 1, work that splits into independent items (views of a frame, boxes) runs on a
//! private rayon pool of n threads; rayon's global pool is never touched.

use std::sync::{Arc, RwLock};

use rayon::prelude::*;

use crate::error::{CoreError, Result};

/// Upper bound on the budget: far above any sensible core count, low enough to catch a garbage value.
pub const MAX_THREADS: usize = 256;

struct Budget {
    threads: usize,
    pool: Option<Arc<rayon::ThreadPool>>, // None when threads == 1
}

static BUDGET: RwLock<Budget> = RwLock::new(Budget {
    threads: 1,
    pool: None,
});

/// Set the number of threads the kernels may use (1 = the calling thread only).
pub fn set_num_threads(threads: usize) -> Result<()> {
    if !(1..=MAX_THREADS).contains(&threads) {
        return Err(CoreError::value(
            "n",
            threads.to_string(),
            format!("an integer in [1, {MAX_THREADS}]"),
        ));
    }
    let pool = if threads == 1 {
        None
    } else {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .thread_name(|i| format!("uss-core-{i}"))
            .build()
            .map_err(|e| {
                CoreError::value(
                    "n",
                    threads.to_string(),
                    format!("a thread count the OS grants ({e})"),
                )
            })?;
        Some(Arc::new(pool))
    };
    // A poisoned lock only means another thread panicked while swapping the pool; the value is still whole.
    let mut budget = BUDGET.write().unwrap_or_else(|e| e.into_inner());
    *budget = Budget { threads, pool };
    Ok(())
}

/// The current thread budget.
pub fn num_threads() -> usize {
    BUDGET.read().unwrap_or_else(|e| e.into_inner()).threads
}

fn current_pool() -> Option<Arc<rayon::ThreadPool>> {
    BUDGET
        .read()
        .unwrap_or_else(|e| e.into_inner())
        .pool
        .clone()
}

/// Run `f(i, chunk)` over `data.chunks_mut(chunk_len)`, on the pool when the budget allows, and return
/// the first error in chunk order.
pub(crate) fn for_each_chunk<T, F>(data: &mut [T], chunk_len: usize, f: F) -> Result<()>
where
    T: Send,
    F: Fn(usize, &mut [T]) -> Result<()> + Sync,
{
    if data.is_empty() || chunk_len == 0 {
        return Ok(()); // nothing to do (e.g. no boxes); chunks_mut(0) would panic
    }
    let items = data.len().div_ceil(chunk_len);
    match current_pool() {
        Some(pool) if items > 1 => pool.install(|| {
            let results: Vec<Result<()>> = data
                .par_chunks_mut(chunk_len)
                .enumerate()
                .map(|(i, chunk)| f(i, chunk))
                .collect();
            results.into_iter().collect()
        }),
        _ => data
            .chunks_mut(chunk_len)
            .enumerate()
            .try_for_each(|(i, chunk)| f(i, chunk)),
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use std::sync::Mutex;

    /// Tests that change the global budget take this lock so they do not see each other's setting.
    pub(crate) static BUDGET_LOCK: Mutex<()> = Mutex::new(());

    #[test]
    fn budget_round_trips_and_rejects_out_of_range() {
        let _guard = BUDGET_LOCK.lock().unwrap_or_else(|e| e.into_inner());
        set_num_threads(2).unwrap();
        assert_eq!(num_threads(), 2);
        let mut data = vec![0usize; 10];
        for_each_chunk(&mut data, 3, |i, chunk| {
            chunk.iter_mut().for_each(|x| *x = i);
            Ok(())
        })
        .unwrap();
        assert_eq!(data, [0, 0, 0, 1, 1, 1, 2, 2, 2, 3]);
        set_num_threads(1).unwrap();
        assert_eq!(num_threads(), 1);
        assert!(set_num_threads(0)
            .unwrap_err()
            .to_string()
            .contains("n: got 0"));
        assert!(set_num_threads(MAX_THREADS + 1).is_err());
    }

    #[test]
    fn first_error_in_chunk_order_wins() {
        let _guard = BUDGET_LOCK.lock().unwrap_or_else(|e| e.into_inner());
        for threads in [1, 2] {
            set_num_threads(threads).unwrap();
            let mut data = vec![0u8; 8];
            let err = for_each_chunk(&mut data, 2, |i, _| {
                if i >= 1 {
                    Err(CoreError::value(format!("frames[{i}]"), "x", "y"))
                } else {
                    Ok(())
                }
            })
            .unwrap_err();
            assert!(err.to_string().starts_with("frames[1]"));
        }
        set_num_threads(1).unwrap();
    }
}
