//! The policy core a controller links: it reads an exported actor (`ilq export`, safetensors)
//! straight from a byte slice the caller owns, checks every tensor against the header and the
//! file, and runs the forward pass in stack buffers. `#![no_std]` with no `alloc`: nothing here
//! allocates, which `tests/zero_alloc.rs` counts and `runtime/capi` proves by linking.

#![no_std]
#![deny(unsafe_op_in_unsafe_fn)]

mod cpu;
pub mod error;
mod kernels;
pub mod policy;
pub mod safetensors;

pub use error::{Error, Name};
pub use kernels::Kernel;
pub use policy::{Activation, MAX_LAYERS, Policy, WeightFormat};
pub use safetensors::{Bf16, Dtype, SafeTensors, TensorInfo};
