//! Any bytes: parsing and loading must return a typed error or a policy that runs, never panic,
//! read out of bounds or hand back a non-finite action.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    // Copy into 8-byte aligned storage, as callers must (the misaligned case has its own test).
    let mut words = vec![0u64; data.len().div_ceil(8)];
    // SAFETY: the u64 buffer holds at least data.len() bytes.
    let bytes = unsafe {
        std::ptr::copy_nonoverlapping(data.as_ptr(), words.as_mut_ptr().cast::<u8>(), data.len());
        std::slice::from_raw_parts(words.as_ptr().cast::<u8>(), data.len())
    };
    if let Ok(st) = ilq_core::SafeTensors::parse(bytes) {
        for (name, _) in st.tensors() {
            let _ = st.view::<f32>(name);
        }
    }
    if let Ok(p) = ilq_core::Policy::<64>::load(bytes) {
        let obs = vec![0.5f32; p.obs_dim()];
        let mut act = vec![0.0f32; p.act_dim()];
        // Huge (finite) weights may overflow: that must be a typed error, never a NaN action.
        match p.forward(&obs, &mut act) {
            Ok(()) => assert!(act.iter().all(|a| a.is_finite())),
            Err(e) => assert!(matches!(e, ilq_core::Error::ActionNotFinite { .. }), "{e}"),
        }
    }
});
