//! A run stopped on request (SIGTERM, `ilq_sim::signals`) after its checkpoint, as an error the
//! command line turns into exit status 143.

/// A run that stopped on SIGTERM after writing a checkpoint of where it was (`stage`: its step,
/// or the pre-training stage's); the same command resumes it. `train` names the run folder.
#[derive(Debug, thiserror::Error)]
#[error("stopped by SIGTERM {stage} (checkpoint written); the same command resumes")]
pub struct Stopped {
    pub stage: String,
}

impl Stopped {
    /// 128 + SIGTERM, what a shell reports for a process the signal ended.
    pub const EXIT_CODE: u8 = 143;
}
