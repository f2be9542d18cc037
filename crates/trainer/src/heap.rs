//! The process heap's settings for training and evaluation on the CPU (docs/performance.md,
//! "The heap's mmap threshold").
//!
//! glibc serves an allocation above its mmap threshold with a fresh `mmap` and returns it to
//! the system on `free`, and gives back the top of the heap once more than its trim threshold
//! is free there. Both thresholds start low (128 KiB) and the mmap threshold only rises as
//! such blocks are freed, so a training step, which allocates and frees the same tensors
//! every step, keeps mapping and zeroing fresh pages. [`tune`] fixes them instead: blocks up to
//! 32 MiB come from the heap, and up to 1 GiB of free heap is kept for the next step. At the synthetic benchmark's size that ran the Baseline's training step
//! 1.3× faster; the cost is that the process keeps its peak heap until it exits.

/// The mmap threshold [`tune`] sets (glibc's dynamic threshold stops at this value on 64-bit
/// targets, but only after blocks this large were freed).
pub const MMAP_THRESHOLD: usize = 32 << 20;
/// The trim threshold [`tune`] sets.
pub const TRIM_THRESHOLD: usize = 1 << 30;

/// What [`tune`] did.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Heap {
    /// The thresholds are set.
    Tuned,
    /// A `MALLOC_*_` variable of glibc's is set in the environment: the user's settings stand.
    UserSettings,
    /// Not glibc (another C library or system): nothing to set.
    Unsupported,
}

/// Sets glibc's mmap and trim thresholds ([`MMAP_THRESHOLD`], [`TRIM_THRESHOLD`]) unless the
/// environment sets any of glibc's `MALLOC_MMAP_THRESHOLD_`, `MALLOC_TRIM_THRESHOLD_`,
/// `MALLOC_TOP_PAD_` or `GLIBC_TUNABLES`, whose settings then stand. Call it once, first thing
/// in `main`; the binaries do.
pub fn tune() -> Heap {
    if user_settings(|v| std::env::var_os(v).is_some()) {
        return Heap::UserSettings;
    }
    set()
}

/// Whether any of glibc's allocator variables is set, by `is_set(name)`.
fn user_settings(is_set: impl Fn(&str) -> bool) -> bool {
    ["MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_", "GLIBC_TUNABLES"].into_iter().any(is_set)
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn set() -> Heap {
    // SAFETY: mallopt only changes the allocator's parameters; it is called before the
    // program's threads start allocating in earnest, and glibc serialises it with the arenas.
    let ok = unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD as libc::c_int) == 1
            && libc::mallopt(libc::M_TRIM_THRESHOLD, TRIM_THRESHOLD as libc::c_int) == 1
    };
    if ok { Heap::Tuned } else { Heap::Unsupported }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn set() -> Heap {
    Heap::Unsupported
}

#[cfg(test)]
mod tests {
    use super::*;

    /// After [`set`] a 16 MiB block comes from the heap; before it glibc maps it on its own
    /// (unless earlier blocks in this process raised its dynamic threshold past 16 MiB, as other
    /// tests can under `cargo test`, which runs them in one process: then only the after holds).
    #[test]
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    fn a_large_block_comes_from_the_heap_once_set() {
        // SAFETY: mallinfo2 only reads the allocator's counters.
        let mapped = || unsafe { libc::mallinfo2() }.hblkhd;
        let grows = || {
            let before = mapped();
            let block = std::hint::black_box(vec![1u8; 16 << 20]);
            let during = mapped();
            drop(block);
            during.saturating_sub(before)
        };
        let by_default = grows();
        assert!(by_default == 0 || by_default >= 16 << 20, "mapped on its own or not at all");
        assert_eq!(set(), Heap::Tuned);
        assert_eq!(grows(), 0, "with the thresholds set it comes from the heap");
    }

    /// Any one of glibc's variables leaves the allocator to the user; others do not.
    #[test]
    fn a_users_variable_wins() {
        assert!(!user_settings(|_| false));
        assert!(!user_settings(|v| v == "RUST_LOG"));
        for var in ["MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_", "GLIBC_TUNABLES"] {
            assert!(user_settings(|v| v == var), "{var}");
        }
    }
}
