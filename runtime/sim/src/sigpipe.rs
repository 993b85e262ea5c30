//! Command-line tools end quietly when the pipe they print into closes (`ilq-eval ... | head`),
//! as Unix tools do. Rust ignores SIGPIPE, which turns that into a panic inside `println!`.

/// Restores the default SIGPIPE action; call it first thing in `main`.
pub fn restore_default() {
    // SAFETY: setting a signal's disposition to SIG_DFL installs no handler code.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
}
