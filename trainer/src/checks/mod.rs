//! Diagnostics of a finished run: where its policy goes against its data, does it see falls, how stored behavior samples differ from fresh ones, what bf16 does to the targets, what its critics predict against returns.

pub mod coverage_report;
pub mod fall_check;
pub mod limitation_check;
pub mod precision_check;
pub mod target_check;
pub mod value_check;
