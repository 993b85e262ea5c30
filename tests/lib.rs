//! Cross-crate tests live in `tests/*.rs`; this crate has no library code.
