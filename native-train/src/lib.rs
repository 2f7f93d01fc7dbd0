//! The `dynadreamer` command line: every subcommand is a function here returning its
//! machine-readable result, so integration tests call the same code the binary runs.

pub mod egodyn_cmd;
pub mod fleet_cmd;
pub mod speed_cmd;
pub mod wm_cmd;
pub mod world_cmd;

/// Keeps freed training buffers in the process: glibc returns every allocation above its
/// dynamic mmap threshold to the kernel on free, and the page faults and TLB shootdowns of
/// re-mapping them cost about 10% of a world-model update on this machine.
pub fn tune_allocator() {
    #[cfg(target_env = "gnu")]
    // SAFETY: mallopt only changes allocator thresholds; it is called before any threads start.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}
