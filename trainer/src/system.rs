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

/// Whether bfloat16 matrix products are faster than f32 ones here: a CPU with AVX512-BF16
/// (every AMX CPU has it; oneDNN then uses AMX tiles). Measured on a 2-core Sapphire Rapids-class
/// Xeon: a 2560x256 by 256x256 product takes 0.25x the time of f32's.
pub fn fast_bf16(device: Device) -> bool {
    #[cfg(target_arch = "x86_64")]
    let cpu = std::arch::is_x86_feature_detected!("avx512bf16");
    #[cfg(not(target_arch = "x86_64"))]
    let cpu = false;
    device == Device::Cpu && cpu
}
