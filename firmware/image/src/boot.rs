//! What only `unsafe` code can do on bare metal, gathered in one module (the crate is
//! `#![deny(unsafe_code)]`; this module alone has `#[allow(unsafe_code)]`):
//!
//! * aarch64-rt's macros: the entry point with its boot stack, the identity page table (the
//!   MMU and the caches on before any Rust code runs), the exception vector (every exception
//!   panics, and the panic handler reports it and exits with a failing status);
//! * the one `static` [`Model`] (half a megabyte: never on the stack), handed out once;
//! * the PMU's counters (system registers: inline assembly), for [`Counts`];
//! * stack painting: writing and reading the boot stack below the stack pointer.

use core::arch::asm;
use core::sync::atomic::{AtomicBool, Ordering};

use aarch64_rt::{
    entry, exception_handlers, initial_pagetable, ExceptionHandlers, InitialPagetable,
};
use robocluster_firmware::Model;

/// Pages (4 KiB) of the boot stack, the only stack: 64 pages, 256 KiB.
pub const STACK_PAGES: usize = 64;

entry!(crate::main, STACK_PAGES);

/// Level 1 block descriptor (1 GiB) bits: valid block, attribute index, inner shareable,
/// access flag, not global, execute never (ARM ARM D8.3).
const BLOCK: usize = 1;
const ATTR_DEVICE: usize = 0 << 2; // MAIR index 0: Device-nGnRE (aarch64-rt's DEFAULT_MAIR)
const ATTR_NORMAL: usize = 1 << 2; // MAIR index 1: Normal, write-back read/write-allocate
const INNER_SHAREABLE: usize = 3 << 8;
const ACCESSED: usize = 1 << 10;
const NON_GLOBAL: usize = 1 << 11;
const UXN: usize = 1 << 54;

initial_pagetable!({
    let mut idmap = [0; 512];
    // 0..1 GiB: the virt board's devices (flash, GIC, UART, ...).
    idmap[0] = BLOCK | ATTR_DEVICE | ACCESSED | UXN;
    // 1..2 GiB: RAM, where the image is loaded.
    idmap[1] = BLOCK | ATTR_NORMAL | INNER_SHAREABLE | ACCESSED | NON_GLOBAL | 0x4000_0000;
    InitialPagetable(idmap)
});

exception_handlers!(Exceptions);

/// Every exception is unexpected: aarch64-rt's default handlers panic, and the panic handler
/// (`crate::panic`) reports and exits with a failing status.
struct Exceptions;

impl ExceptionHandlers for Exceptions {}

static mut MODEL: Model = Model::new();
static MODEL_TAKEN: AtomicBool = AtomicBool::new(false);

/// The image's one [`Model`], the first time; `None` after.
pub fn take_model() -> Option<&'static mut Model> {
    if MODEL_TAKEN.swap(true, Ordering::AcqRel) {
        return None;
    }
    // SAFETY: MODEL_TAKEN guarantees this line runs at most once, so this is the only
    // reference to MODEL ever made; nothing else names MODEL.
    Some(unsafe { &mut *core::ptr::addr_of_mut!(MODEL) })
}

/// Retired instructions and cycles, from the PMU.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Counts {
    /// PMCCNTR_EL0, the cycle counter.
    pub cycles: u64,
    /// PMEVCNTR0_EL0 counting event 0x08, INST_RETIRED.
    pub instructions: u64,
}

/// Starts the PMU: counter 0 on INST_RETIRED (event 0x08), the cycle counter, both reset,
/// counting at EL1 (where the image runs).
pub fn pmu_start() {
    // SAFETY: writes of PMU configuration registers only (no memory access); EL1 may write
    // them. PMCR_EL0: E (enable), P and C (reset the counters), LC (64-bit cycle counter).
    unsafe {
        asm!(
            "msr pmevtyper0_el0, {ev}",
            "msr pmccfiltr_el0, xzr",
            "msr pmcr_el0, {cr}",
            "msr pmcntenset_el0, {en}",
            "isb",
            ev = in(reg) 0x08u64,
            cr = in(reg) (1u64 << 0) | (1 << 1) | (1 << 2) | (1 << 6),
            en = in(reg) (1u64 << 31) | 1,
            options(nostack, preserves_flags),
        );
    }
}

/// The counters now.
pub fn pmu_read() -> Counts {
    let (cycles, instructions): (u64, u64);
    // SAFETY: reads of two PMU counters, no memory access.
    unsafe {
        asm!(
            "isb",
            "mrs {c}, pmccntr_el0",
            "mrs {i}, pmevcntr0_el0",
            c = out(reg) cycles,
            i = out(reg) instructions,
            options(nostack, preserves_flags),
        );
    }
    Counts {
        cycles,
        instructions,
    }
}

const PAINT: u64 = 0x5a5a_5a5a_a5a5_a5a5;

extern "C" {
    static boot_stack_begin: u64;
    static boot_stack_end: u64;
}

fn stack_bounds() -> (usize, usize) {
    // Only the addresses of the linker script's symbols are taken, never their contents.
    (
        core::ptr::addr_of!(boot_stack_begin) as usize,
        core::ptr::addr_of!(boot_stack_end) as usize,
    )
}

fn stack_pointer() -> usize {
    let sp: usize;
    // SAFETY: reads the stack pointer into a register.
    unsafe { asm!("mov {}, sp", out(reg) sp, options(nomem, nostack, preserves_flags)) };
    sp
}

/// The size of the boot stack in bytes.
pub fn stack_size() -> usize {
    let (begin, end) = stack_bounds();
    end.saturating_sub(begin)
}

/// Paints the free part of the boot stack (from its bottom to 64 bytes below the stack
/// pointer) with a pattern, so that [`stack_high_water`] can tell how deep it was used since.
#[inline(never)]
pub fn paint_stack() {
    let (begin, _) = stack_bounds();
    let top = stack_pointer().saturating_sub(64) & !7;
    let mut p = begin;
    while p < top {
        // SAFETY: [begin, top) lies in the boot stack (linker symbols) below the stack
        // pointer: no live object is there, and the image runs on one core without
        // interrupts, so nothing else writes it. Aligned u64 stores.
        unsafe { core::ptr::write_volatile(p as *mut u64, PAINT) };
        p += 8;
    }
}

/// The deepest the boot stack has been used since [`paint_stack`], in bytes from its top.
#[inline(never)]
pub fn stack_high_water() -> usize {
    let (begin, end) = stack_bounds();
    let mut p = begin;
    while p < end {
        // SAFETY: an aligned read inside the boot stack (painted or written by the program);
        // u64 has no invalid bit patterns.
        if unsafe { core::ptr::read_volatile(p as *const u64) } != PAINT {
            break;
        }
        p += 8;
    }
    end.saturating_sub(p)
}
