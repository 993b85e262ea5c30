//! Printing that fails as an error: `println!` panics when standard output is full or fails
//! (`ilq-eval --json > /dev/full` exited 101 with a panic message). [`say!`] returns an error
//! that says so from the function it is used in.

/// `println!` that propagates a failed write with `?` as an `anyhow::Error`.
#[macro_export]
macro_rules! say {
    ($($arg:tt)*) => {{
        use std::io::Write as _;
        writeln!(std::io::stdout().lock(), $($arg)*).map_err(|e| anyhow::anyhow!("cannot write to standard output: {e}"))?
    }};
}
