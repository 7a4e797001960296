//! The heap policy of our binaries. glibc hands every freed block above its mmap threshold (128 KiB,
//! adapting up to 32 MiB) straight back to the kernel, so the next tensor of that size is paged in and
//! zeroed again, one fault per 4 KiB page: on the 2-core EPYC VM a 67 MB elementwise pass took 53 ms
//! that way and 8 ms with the freed memory kept for reuse, and MobileSAM's encoder ran 20–25 % faster per
//! frame. The binaries call [`keep_freed_memory`] first; the price is that the resident size stays at
//! its high-water mark, which the next frame reaches again anyway. Values are unaffected (only where
//! buffers come from changes), so tests and libraries run with the default policy.

// The policy: arenas for all threads, the largest block served from a heap, and the freed memory kept
// (bytes).
const ARENAS: i32 = 1;
const LARGEST_HEAP_BLOCK: i32 = i32::MAX;
const FREED_MEMORY_KEPT: i32 = i32::MAX;

/// The same policy as glibc tunables (`GLIBC_TUNABLES`), for a child process: the benchmarks give it to
/// the PyTorch reference, so both sides of a ratio allocate alike.
pub fn glibc_tunables() -> String {
    format!(
        "glibc.malloc.arena_max={ARENAS}:glibc.malloc.mmap_threshold={LARGEST_HEAP_BLOCK}:\
         glibc.malloc.trim_threshold={FREED_MEMORY_KEPT}"
    )
}

/// Asks glibc's allocator to serve blocks up to 2 GiB from its heaps, to keep up to 2 GiB of freed memory
/// for reuse, and to use one arena for every thread: the models run on rayon workers, and a worker's own
/// arena grows in 64 MiB heaps, so its larger tensors would still be mapped and unmapped each time (one
/// lock for every thread then; not measured apart, the frames that matter here allocate a few hundred
/// tensors of megabytes each). Returns whether the allocator
/// took all three settings (always `false` off glibc).
pub fn keep_freed_memory() -> bool {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallopt only changes allocator parameters; it is called before other threads start.
        unsafe {
            libc::mallopt(libc::M_ARENA_MAX, ARENAS) == 1
                && libc::mallopt(libc::M_MMAP_THRESHOLD, LARGEST_HEAP_BLOCK) == 1
                && libc::mallopt(libc::M_TRIM_THRESHOLD, FREED_MEMORY_KEPT) == 1
        }
    }
    #[cfg(not(all(target_os = "linux", target_env = "gnu")))]
    {
        false
    }
}

#[cfg(test)]
mod tests {
    #[test]
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    fn glibc_takes_the_policy() {
        // glibc rejects thresholds it cannot honour, so this fails if the policy is not in force.
        assert!(super::keep_freed_memory());
    }
}
