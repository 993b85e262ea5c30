//! Run-time CPU feature detection without std (`is_x86_feature_detected!` needs std): CPUID for
//! the instruction sets and XGETBV for the OS saving the wide registers.

#[cfg(target_arch = "x86_64")]
pub fn has_avx2_fma() -> bool {
    use core::arch::x86_64::{__cpuid, __cpuid_count};
    let leaf1 = __cpuid(1);
    let (fma, osxsave, avx) = (leaf1.ecx & (1 << 12) != 0, leaf1.ecx & (1 << 27) != 0, leaf1.ecx & (1 << 28) != 0);
    if !(fma && osxsave && avx) || __cpuid(0).eax < 7 {
        return false;
    }
    let avx2 = __cpuid_count(7, 0).ebx & (1 << 5) != 0;
    // SAFETY: OSXSAVE is set, so XGETBV is available.
    let xcr0 = unsafe { xgetbv0() };
    avx2 && xcr0 & 0b110 == 0b110
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "xsave")]
unsafe fn xgetbv0() -> u64 {
    // SAFETY: the caller checked OSXSAVE.
    unsafe { core::arch::x86_64::_xgetbv(0) }
}

#[cfg(not(target_arch = "x86_64"))]
pub fn has_avx2_fma() -> bool {
    false
}
