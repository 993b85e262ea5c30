//! Run-time CPU feature detection without std (`is_x86_feature_detected!` needs std): CPUID for
//! the instruction sets and XGETBV for the OS saving the wide registers.

#[cfg(target_arch = "x86_64")]
mod x86 {
    use core::arch::x86_64::{__cpuid, __cpuid_count};

    /// XCR0 bits: SSE and AVX state (the ymm registers).
    const YMM_STATE: u64 = 0b110;
    /// XCR0 bits: opmask, the upper halves of zmm0-15, and zmm16-31.
    const ZMM_STATE: u64 = 0b1110_0000;

    /// CPUID leaf 7's EBX when the CPU has AVX and FMA and the OS saves the ymm registers, with
    /// XCR0 beside it.
    fn leaf7_with_avx() -> Option<(u32, u64)> {
        let leaf1 = __cpuid(1);
        let (fma, osxsave, avx) = (leaf1.ecx & (1 << 12) != 0, leaf1.ecx & (1 << 27) != 0, leaf1.ecx & (1 << 28) != 0);
        if !(fma && osxsave && avx) || __cpuid(0).eax < 7 {
            return None;
        }
        // SAFETY: OSXSAVE is set, so XGETBV is available.
        let xcr0 = unsafe { xgetbv0() };
        (xcr0 & YMM_STATE == YMM_STATE).then(|| (__cpuid_count(7, 0).ebx, xcr0))
    }

    pub fn has_avx2_fma() -> bool {
        leaf7_with_avx().is_some_and(|(ebx, _)| ebx & (1 << 5) != 0)
    }

    pub fn has_avx512f() -> bool {
        leaf7_with_avx().is_some_and(|(ebx, xcr0)| ebx & (1 << 16) != 0 && xcr0 & ZMM_STATE == ZMM_STATE)
    }

    #[target_feature(enable = "xsave")]
    unsafe fn xgetbv0() -> u64 {
        // SAFETY: the caller checked OSXSAVE.
        unsafe { core::arch::x86_64::_xgetbv(0) }
    }
}

#[cfg(target_arch = "x86_64")]
pub use x86::{has_avx2_fma, has_avx512f};

#[cfg(not(target_arch = "x86_64"))]
pub fn has_avx2_fma() -> bool {
    false
}

#[cfg(not(target_arch = "x86_64"))]
pub fn has_avx512f() -> bool {
    false
}
