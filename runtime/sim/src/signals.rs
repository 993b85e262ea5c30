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
