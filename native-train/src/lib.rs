//! The `dynadreamer` command line: every subcommand is a function here returning its
//! machine-readable result, so integration tests call the same code the binary runs.

// Shared by the commands; none of them imports a command module.
pub mod checkpoint;
pub mod cli;
pub mod cli_choices;
pub mod config;
pub mod demonstrations;
pub mod latent_cache;
pub mod metrics;
pub mod progress;
pub mod run_dir;
pub mod spec_file;
pub mod tables;
pub mod timing;
pub mod train_updates;

// The commands.
pub mod demo_cmd;
pub mod diag_cmd;
pub mod egodyn_cmd;
pub mod eval_cmd;
pub mod export_cmd;
pub mod fleet_cmd;
pub mod report_cmd;
pub mod speed_cmd;
pub mod train_cmd;
pub mod wm_cmd;
pub mod world_cmd;

/// Fixes rayon's thread count (the gemm kernels' pool) at `default` unless the user set
/// `RAYON_NUM_THREADS`: with it unset, candle counts the physical cores again on every matmul,
/// by reading and parsing /proc/cpuinfo (15% of a demo tick natively, `bench demo` under perf).
pub fn pin_gemm_threads(default: usize) {
    if std::env::var_os("RAYON_NUM_THREADS").is_none() {
        std::env::set_var("RAYON_NUM_THREADS", default.max(1).to_string());
    }
}

/// Process settings for training speed, called first thing by the binary:
/// - glibc keeps freed training buffers instead of returning every allocation above its
///   dynamic mmap threshold to the kernel on free (the page faults and TLB shootdowns of
///   re-mapping them cost about 10% of a world-model update on this machine);
/// - candle's element-wise thread pool runs on the calling thread only (`CANDLE_NUM_THREADS=1`
///   unless set): on two cores its spinning workers compete with rayon's gemm workers and made
///   the gemm conv step vary between 78 and 115 ms; with one, 85-87 ms.
pub fn tune_runtime() {
    if std::env::var_os("CANDLE_NUM_THREADS").is_none() {
        std::env::set_var("CANDLE_NUM_THREADS", "1");
    }
    #[cfg(target_env = "gnu")]
    // SAFETY: mallopt only changes allocator thresholds; it is called before any threads start.
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        libc::mallopt(libc::M_TRIM_THRESHOLD, 1 << 30);
    }
}
