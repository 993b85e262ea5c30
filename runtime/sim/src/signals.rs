//! Signal dispositions the command-line tools set first thing in `main`.

/// Tools end quietly when the pipe they print into closes (`ilq-eval ... | head`), as Unix tools
/// do. Rust ignores SIGPIPE, which turns that into a panic inside `println!`: this restores the
/// default action.
pub fn restore_default_sigpipe() {
    // SAFETY: setting a signal's disposition to SIG_DFL installs no handler code.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}

/// A write past the file-size limit (`ulimit -f`) kills the process with SIGXFSZ by default,
/// before it can say which file; ignored, the write fails with EFBIG and the error names the
/// file (and the atomic writers leave the previous version in place).
pub fn ignore_sigxfsz() {
    // SAFETY: setting a signal's disposition to SIG_IGN installs no handler code.
    unsafe {
        libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
    }
}

/// The body of a tool's `main`: the dispositions above, then `run`; an error is printed as
/// `NAME: error: ...` with its causes, and exits 1.
pub fn tool_main(name: &str, run: impl FnOnce() -> anyhow::Result<()>) -> std::process::ExitCode {
    restore_default_sigpipe();
    ignore_sigxfsz();
    match run() {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("{name}: error: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}

static STOP: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

extern "C" fn request_stop(_: libc::c_int) {
    // Async-signal-safe: one atomic store.
    STOP.store(true, std::sync::atomic::Ordering::Relaxed);
}

/// SIGTERM (what Slurm and most schedulers send before a kill, at preemption or a time limit)
/// asks a long computation to checkpoint and stop instead of dying mid-step; the computation
/// polls [`stop_requested`].
pub fn stop_on_sigterm() {
    // SAFETY: the handler only stores to an atomic, which is async-signal-safe.
    unsafe {
        libc::signal(libc::SIGTERM, request_stop as *const () as libc::sighandler_t);
    }
}

/// Whether a SIGTERM has arrived since [`stop_on_sigterm`].
pub fn stop_requested() -> bool {
    STOP.load(std::sync::atomic::Ordering::Relaxed)
}
