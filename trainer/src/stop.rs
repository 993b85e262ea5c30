//! A run stopped on request (SIGTERM, `ilq_sim::signals`) where it can resume, as an error the
//! command line turns into exit status 143.

/// A run that stopped on SIGTERM (`stage`: where, and which checkpoint the resume starts from);
/// the same command resumes it. `train` names the run folder.
#[derive(Debug, thiserror::Error)]
#[error("stopped by SIGTERM {stage}; the same command resumes")]
pub struct Stopped {
    pub stage: String,
}

impl Stopped {
    /// 128 + SIGTERM, what a shell reports for a process the signal ended.
    pub const EXIT_CODE: u8 = 143;
}
