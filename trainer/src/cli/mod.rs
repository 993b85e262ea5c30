//! `ilq`'s command line: the flags (`args`) and what each subcommand does (`commands`);
//! `main.rs` parses and dispatches.

pub mod args;
pub mod commands;
