//! The process's threads for the CPU backends: the calling thread joins rayon's global pool.
//!
//! A training step's Burn ops run on the thread that calls them and its host kernels
//! (`kernels`) on rayon's pool. With the main thread outside the pool, a step kept one thread
//! more busy than there are cores: the main thread's ops beside workers spinning for work
//! (12–15% of the Baseline's samples at the synthetic benchmark's size). Moving the step onto a
//! worker instead made training irreproducible: Burn keeps a batch norm's running statistics
//! per thread and averages the threads' values, so they depended on which worker ran each step.
//! Here the main thread becomes the pool's thread 0 (`use_current_thread`), so the step stays
//! on one thread and the pool has no thread beyond the cores (docs/performance.md, "Host
//! convolutions without copies or zero-fills").

/// Makes the calling thread one of the threads of rayon's global pool, of as many threads as
/// rayon would start (`RAYON_NUM_THREADS` or the CPUs). Call it first, before anything uses
/// rayon; where the global pool exists already it changes nothing, and returns false.
pub fn join_pool() -> bool {
    rayon::ThreadPoolBuilder::new().use_current_thread().build_global().is_ok()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// In a process that has not used rayon yet (each test of nextest is one), the calling
    /// thread becomes the pool's thread 0, and a second call changes nothing.
    #[test]
    fn the_calling_thread_joins_the_pool() {
        if join_pool() {
            assert_eq!(rayon::current_thread_index(), Some(0), "the caller is thread 0");
            let inside = rayon::join(rayon::current_thread_index, || ());
            assert!(inside.0.is_some(), "its rayon calls run in the pool");
            assert!(!join_pool(), "the pool exists already");
        }
    }
}
