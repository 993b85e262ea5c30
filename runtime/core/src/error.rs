use core::fmt;

/// A tensor or metadata name inside an error, copied so errors outlive the buffer.
pub type Name = heapless::String<48>;

pub(crate) fn name(s: &str) -> Name {
    let mut n = Name::new();
    for c in s.chars() {
        if n.push(c).is_err() {
            break;
        }
    }
    n
}

/// Everything that can be wrong with an exported policy or a call to it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Error {
    /// Shorter than the 8-byte header length, or than the header it announces.
    Truncated {
        needed: usize,
        len: usize,
    },
    /// The header-length field announces more bytes than the file holds after it.
    HeaderLength {
        announced: u64,
        available: usize,
    },
    /// A header longer than this reader takes (`MAX_HEADER`): safetensors allows 100 MB, so a
    /// valid file with large metadata can hit it.
    HeaderTooLong {
        len: usize,
        max: usize,
    },
    /// The header is not the JSON safetensors writes.
    BadHeader,
    /// More tensors or metadata entries than the fixed capacity.
    TooMany {
        what: &'static str,
        capacity: usize,
    },
    /// A tensor of rank above 4.
    RankTooHigh {
        tensor: Name,
    },
    UnknownDtype {
        tensor: Name,
    },
    /// `data_offsets` outside the data section, overlapping, or not the size of the shape.
    BadOffsets {
        tensor: Name,
    },
    /// f32 data that does not start on a 4-byte boundary (align the buffer: see `Aligned`).
    Misaligned {
        tensor: Name,
    },
    MissingTensor {
        tensor: Name,
    },
    /// A tensor the format does not have (a policy file holds nothing but the actor).
    UnexpectedTensor {
        tensor: Name,
    },
    WrongDtype {
        tensor: Name,
        expected: crate::safetensors::Dtype,
    },
    WrongShape {
        tensor: Name,
        expected: [usize; 2],
        got: [usize; 2],
    },
    NotFinite {
        tensor: Name,
        index: usize,
    },
    /// A standard deviation of 0 or below (`obs_std`): the normalisation would divide by it.
    NotPositive {
        tensor: Name,
        index: usize,
    },
    MissingMetadata {
        key: Name,
    },
    /// A `format` this reader does not know (a newer `ilq export`).
    UnsupportedFormat {
        found: Name,
    },
    BadMetadata {
        key: Name,
    },
    /// A layer wider than the policy's const capacity `W`.
    TooWide {
        width: usize,
        capacity: usize,
    },
    ObsLength {
        expected: usize,
        got: usize,
    },
    ActionLength {
        expected: usize,
        got: usize,
    },
    ObsNotFinite {
        index: usize,
    },
    /// The scratch of a batched call is shorter than `Policy::scratch_len` of its batch.
    ScratchTooSmall {
        needed: usize,
        got: usize,
    },
    /// `action_low[index] >= action_high[index]`, or their range overflows f32.
    BadActionBounds {
        index: usize,
    },
    /// The network overflowed (huge weights): no action is written rather than a NaN or inf.
    ActionNotFinite {
        index: usize,
    },
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::Truncated { needed, len } => write!(f, "truncated file: {len} bytes, the header needs {needed}"),
            Error::HeaderLength { announced, available } => write!(f, "the header length field says {announced} bytes, but only {available} follow it"),
            Error::HeaderTooLong { len, max } => {
                write!(f, "the safetensors header is {len} bytes, more than the {max} this reader takes (large metadata: drop it when exporting)")
            }
            Error::BadHeader => write!(f, "the safetensors header is not valid JSON of the expected form"),
            Error::TooMany { what, capacity } => write!(f, "more than {capacity} {what}"),
            Error::RankTooHigh { tensor } => write!(f, "tensor `{tensor}` has rank above 4"),
            Error::UnknownDtype { tensor } => write!(f, "tensor `{tensor}` has an unknown dtype"),
            Error::BadOffsets { tensor } => write!(f, "tensor `{tensor}`: data_offsets do not match its shape or the file"),
            Error::Misaligned { tensor } => write!(f, "tensor `{tensor}`: data is not 4-byte aligned in memory"),
            Error::MissingTensor { tensor } => write!(f, "tensor `{tensor}` is missing"),
            Error::UnexpectedTensor { tensor } => write!(
                f,
                "tensor `{tensor}` is not part of an {} policy (expected obs_mean, obs_std, layers.<i>.kernel, layers.<i>.bias, action_low, action_high)",
                crate::policy::FORMAT
            ),
            Error::WrongDtype { tensor, expected } => write!(f, "tensor `{tensor}` is not {}", expected.name()),
            Error::WrongShape { tensor, expected, got } => write!(f, "tensor `{tensor}` has shape {got:?}, expected {expected:?}"),
            Error::NotFinite { tensor, index } => write!(f, "tensor `{tensor}` element {index} is not finite"),
            Error::NotPositive { tensor, index } => write!(f, "tensor `{tensor}`: element {index} is not positive (a standard deviation must be above 0)"),
            Error::MissingMetadata { key } => write!(f, "metadata `{key}` is missing"),
            Error::UnsupportedFormat { found } => write!(
                f,
                "metadata `format` is `{found}`; this reader takes {} (f32) and {} (bf16, int8): written by a newer ilq export?",
                crate::policy::FORMAT,
                crate::policy::FORMAT_QUANTIZED
            ),
            Error::BadMetadata { key } => write!(f, "metadata `{key}` has an unexpected value"),
            Error::TooWide { width, capacity } => write!(f, "a layer is {width} wide, this build holds at most {capacity}"),
            Error::ObsLength { expected, got } => write!(f, "observation has {got} values, the policy expects {expected}"),
            Error::ActionLength { expected, got } => write!(f, "action buffer has {got} values, the policy writes {expected}"),
            Error::ScratchTooSmall { needed, got } => write!(f, "the scratch buffer has {got} values, this batch needs {needed} (Policy::scratch_len)"),
            Error::ObsNotFinite { index } => write!(f, "observation element {index} is not finite"),
            Error::BadActionBounds { index } => write!(f, "action bound {index}: expected action_low < action_high with a finite range"),
            Error::ActionNotFinite { index } => write!(f, "action element {index} overflowed to a non-finite value; nothing was written"),
        }
    }
}

impl core::error::Error for Error {}
