//! A C interface to the policy core, for controllers with no allocator:
//!
//! ```c
//! static uint8_t storage[ILQ_POLICY_STORAGE];     /* >= ilq_policy_storage_size() */
//! int rc = ilq_policy_load(storage, sizeof storage, file, file_len); /* file: 4-byte aligned, kept alive */
//! rc = ilq_policy_forward(storage, obs, 17, action, 6);            /* 0 on success */
//! ```
//! Return codes: 0 ok, 1 storage too small or misaligned, 2 bad file, 3 bad call.

#![no_std]

use core::mem::{MaybeUninit, align_of, size_of};

use ilq_core::{Error, Policy};

/// The widest layer this build runs.
pub const MAX_WIDTH: usize = 256;
type P = Policy<'static, MAX_WIDTH>;

#[unsafe(no_mangle)]
pub extern "C" fn ilq_policy_storage_size() -> usize {
    size_of::<P>() + align_of::<P>()
}

fn slot(storage: *mut u8, len: usize) -> Option<*mut MaybeUninit<P>> {
    let offset = storage.align_offset(align_of::<P>());
    (!storage.is_null() && offset + size_of::<P>() <= len).then(|| storage.wrapping_add(offset).cast())
}

/// # Safety
/// `storage` points to `storage_len` writable bytes; `file` to `file_len` readable bytes that
/// stay valid and unchanged while the policy is used.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ilq_policy_load(storage: *mut u8, storage_len: usize, file: *const u8, file_len: usize) -> i32 {
    let Some(dst) = slot(storage, storage_len) else { return 1 };
    if file.is_null() {
        return 2;
    }
    // SAFETY: the caller guarantees `file` is readable for `file_len` bytes for the policy's life.
    let bytes: &'static [u8] = unsafe { core::slice::from_raw_parts(file, file_len) };
    match P::load(bytes) {
        Ok(p) => {
            // SAFETY: `slot` checked bounds and alignment.
            unsafe { (*dst).write(p) };
            0
        }
        Err(_) => 2,
    }
}

/// # Safety
/// `storage` holds a policy loaded by `ilq_policy_load`; `obs`/`action` point to
/// `obs_len`/`action_len` floats.
#[unsafe(no_mangle)]
pub unsafe extern "C" fn ilq_policy_forward(storage: *const u8, obs: *const f32, obs_len: usize, action: *mut f32, action_len: usize) -> i32 {
    let offset = storage.align_offset(align_of::<P>());
    if storage.is_null() || obs.is_null() || action.is_null() {
        return 3;
    }
    // SAFETY: the caller passes the storage that ilq_policy_load filled, and valid buffers.
    let (p, o, a) =
        unsafe { (&*storage.wrapping_add(offset).cast::<P>(), core::slice::from_raw_parts(obs, obs_len), core::slice::from_raw_parts_mut(action, action_len)) };
    match p.forward(o, a) {
        Ok(()) => 0,
        Err(Error::ObsLength { .. } | Error::ActionLength { .. } | Error::ObsNotFinite { .. }) => 3,
        Err(_) => 2,
    }
}

#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    loop {}
}
