//! Runs the policy named by `ILQ_POLICY` (built in, 8-byte aligned) through the C functions of
//! libilq_capi.a on `OBSERVATIONS` fixed observations and prints over semihosting:
//!
//! ```text
//! storage B            bytes the policy's storage needs (ilq_policy_storage_size)
//! policy_bytes B       the size of the built-in policy file
//! action J X X ...     the f32 bits of observation J's action, in hex
//! ticks J N            SysTick ticks (core clock) of that forward pass
//! nops1000 N           SysTick ticks of 1000 nop instructions (calibrates ticks per instruction)
//! stack_load B         the stack's high-water mark in bytes during ilq_policy_load (painted stack)
//! stack_forward B      the same during the forward passes (repainted after the load)
//! done                 then qemu exits with status 0 (1 on any error)
//! ```
//!
//! Observation J's element I is `((J * obs_dim + I) * 2654435761 mod 2^32 mod 1000) / 250 - 2`,
//! exact in f32, so the host computes the same inputs (`tests/cortex_m.rs`).

#![no_std]
#![no_main]

use core::ptr::addr_of_mut;

use cortex_m::peripheral::SYST;
use cortex_m::peripheral::syst::SystClkSource;
use cortex_m_rt::entry;
use cortex_m_semihosting::{debug, hprintln};

// libilq_capi.a's functions, declared as a C controller's header declares them.
unsafe extern "C" {
    fn ilq_policy_storage_size() -> usize;
    fn ilq_policy_load(storage: *mut u8, storage_len: usize, file: *const u8, file_len: usize) -> i32;
    fn ilq_policy_forward(storage: *const u8, obs: *const f32, obs_len: usize, action: *mut f32, action_len: usize) -> i32;
}

#[repr(C, align(8))]
struct Aligned<T: ?Sized>(T);

static POLICY: &Aligned<[u8]> = &Aligned(*include_bytes!(env!("ILQ_POLICY")));
const OBSERVATIONS: usize = 8;
const STACK_PAINT: u32 = 0xa5a5_a5a5;

static mut STORAGE: Aligned<[u8; 1024]> = Aligned([0; 1024]);

unsafe extern "C" {
    /// cortex-m-rt's end of static data (the stack grows down to it) and top of the stack.
    static mut __sheap: u32;
    static _stack_start: u32;
}

fn observation(j: usize, obs_dim: usize, out: &mut [f32]) {
    for (i, o) in out.iter_mut().enumerate() {
        let k = ((j * obs_dim + i) as u32).wrapping_mul(2_654_435_761);
        *o = (k % 1000) as f32 / 250.0 - 2.0;
    }
}

fn ticks(f: impl FnOnce()) -> u32 {
    let start = SYST::get_current();
    f();
    // SysTick counts down from its 24-bit reload.
    start.wrapping_sub(SYST::get_current()) & 0x00ff_ffff
}

/// 1000 instructions, in a function of their own (a literal pool must stay within reach of the
/// code that loads from it).
#[inline(never)]
fn nops1000() {
    // SAFETY: nops.
    unsafe { core::arch::asm!(".rept 1000", "nop", ".endr") }
}

/// Fills the free stack below the current frame with `STACK_PAINT`.
fn paint_stack() {
    let bottom = addr_of_mut!(__sheap) as usize;
    let sp = cortex_m::register::msp::read() as usize;
    let mut p = bottom;
    while p + 256 < sp {
        // SAFETY: [bottom, sp - 256) is unused RAM between the static data and this frame.
        unsafe { (p as *mut u32).write_volatile(STACK_PAINT) };
        p += 4;
    }
}

/// Bytes of stack ever used: from its top down to the lowest word no longer painted.
fn stack_high_water() -> usize {
    let bottom = addr_of_mut!(__sheap) as usize;
    let top = &raw const _stack_start as usize;
    let mut p = bottom;
    // SAFETY: reads of RAM between the static data and the stack's top.
    while p < top && unsafe { (p as *const u32).read_volatile() } == STACK_PAINT {
        p += 4;
    }
    top - p
}

fn run() -> Result<(), &'static str> {
    let mut cp = cortex_m::Peripherals::take().ok_or("no core peripherals")?;
    cp.SYST.set_clock_source(SystClkSource::Core);
    cp.SYST.set_reload(0x00ff_ffff);
    cp.SYST.clear_current();
    cp.SYST.enable_counter();
    paint_stack();

    // SAFETY: a C function without arguments.
    let need = unsafe { ilq_policy_storage_size() };
    hprintln!("storage {}", need);
    hprintln!("policy_bytes {}", POLICY.0.len());
    // SAFETY: the only reference to STORAGE; POLICY is a static, valid for the program's life.
    let storage = unsafe { &mut (*addr_of_mut!(STORAGE)).0 };
    if unsafe { ilq_policy_load(storage.as_mut_ptr(), storage.len(), POLICY.0.as_ptr(), POLICY.0.len()) } != 0 {
        return Err("ilq_policy_load refused the policy");
    }
    hprintln!("stack_load {}", stack_high_water());
    paint_stack();
    for j in 0..OBSERVATIONS {
        let (mut obs, mut act) = ([0.0f32; OBS_DIM], [0.0f32; ACT_DIM]);
        observation(j, OBS_DIM, &mut obs);
        let mut rc = 0;
        // SAFETY: storage holds the loaded policy; the buffers hold OBS_DIM and ACT_DIM floats.
        let n = ticks(|| rc = unsafe { ilq_policy_forward(storage.as_ptr(), obs.as_ptr(), OBS_DIM, act.as_mut_ptr(), ACT_DIM) });
        if rc != 0 {
            return Err("ilq_policy_forward failed");
        }
        let mut line = Line { buf: [0; 160], len: 0 };
        for a in &act {
            use core::fmt::Write;
            let _ = write!(line, " {:08x}", a.to_bits());
        }
        hprintln!("action {}{}", j, line.as_str());
        hprintln!("ticks {} {}", j, n);
    }
    let n = ticks(nops1000);
    hprintln!("nops1000 {}", n);
    hprintln!("stack_forward {}", stack_high_water());
    hprintln!("done");
    Ok(())
}

/// A decimal build-time number (`ILQ_OBS_DIM`, `ILQ_ACT_DIM`: tools/cortex-m-run reads them from
/// the policy's header, as a controller's firmware knows its sensors and actuators).
const fn parse(s: &str) -> usize {
    let (b, mut i, mut n) = (s.as_bytes(), 0, 0);
    while i < b.len() {
        assert!(b[i].is_ascii_digit(), "not a number");
        n = n * 10 + (b[i] - b'0') as usize;
        i += 1;
    }
    n
}

const OBS_DIM: usize = parse(env!("ILQ_OBS_DIM"));
const ACT_DIM: usize = parse(env!("ILQ_ACT_DIM"));

/// A fixed-capacity line buffer (no allocator here).
struct Line {
    buf: [u8; 160],
    len: usize,
}

impl Line {
    fn as_str(&self) -> &str {
        core::str::from_utf8(&self.buf[..self.len]).unwrap_or("")
    }
}

impl core::fmt::Write for Line {
    fn write_str(&mut self, s: &str) -> core::fmt::Result {
        let end = self.len + s.len();
        self.buf.get_mut(self.len..end).ok_or(core::fmt::Error)?.copy_from_slice(s.as_bytes());
        self.len = end;
        Ok(())
    }
}

#[panic_handler]
fn panic(_: &core::panic::PanicInfo) -> ! {
    hprintln!("error: panic");
    debug::exit(debug::EXIT_FAILURE);
    loop {}
}

#[entry]
fn main() -> ! {
    match run() {
        Ok(()) => debug::exit(debug::EXIT_SUCCESS),
        Err(e) => {
            hprintln!("error: {}", e);
            debug::exit(debug::EXIT_FAILURE);
        }
    }
    loop {}
}
