//! What libtorch sees on this machine.

use tch::Device;

/// CUDA device 0 when libtorch sees one, the CPU otherwise.
pub fn default_device() -> Device {
    Device::cuda_if_available()
}

/// Sets libtorch's intra-op threads when `threads` is given; returns the number in use.
pub fn set_threads(threads: Option<usize>) -> usize {
    if let Some(n) = threads {
        tch::set_num_threads(n.max(1) as i32);
    }
    tch::get_num_threads() as usize
}
