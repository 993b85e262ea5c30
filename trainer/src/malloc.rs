//! glibc malloc tuning for libtorch.
//!
//! libtorch allocates its tensors through glibc's malloc. With glibc's default thresholds every
//! buffer above 128 KiB is an mmap that is returned to the OS when freed, so a batch-2560 MLP
//! forward pass page-faults about a million times and takes 2.5x as long (measured here:
//! 6-7 ms instead of 2.7 ms). A Rust global allocator cannot help: libtorch calls glibc directly.

/// Buffers below this size come from the heap, where freed memory is reused.
pub const MMAP_THRESHOLD: i32 = 32 << 20;

/// Applies the tuning; call it first thing in `main` of every binary that uses libtorch.
/// Returns false if glibc refused a setting (the program still works, only slower).
pub fn tune() -> bool {
    // SAFETY: mallopt only changes allocator parameters; it is safe to call at any time.
    unsafe {
        let mmap = libc::mallopt(libc::M_MMAP_THRESHOLD, MMAP_THRESHOLD);
        let trim = libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
        mmap == 1 && trim == 1
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn glibc_accepts_the_thresholds() {
        assert!(super::tune());
    }
}
