//! The fleet capacity of this build (issue 23), the way smoltcp sizes its buffers: chosen at
//! build time, written once into `$OUT_DIR/capacity.rs`, included by `settings.rs`.
//!
//! - default: 32 USVs (the firmware's auction book; its RAM figures in docs/firmware.md);
//! - the cargo features `fleet-64`, `fleet-128`, `fleet-256`, `fleet-1024`: the largest
//!   enabled wins (features unify, so the largest any crate of the build asks for);
//! - the environment variable `ROBOCLUSTER_MAX_USVS=N` (1..=4096): overrides both.
//!
//! Every other capacity (tasks, offers, bids, active tasks) is derived from `MAX_USVS` in the
//! crate. The index type of USVs and tasks in the book (`FleetIndex`) is `u8` while every
//! index and count it carries (at most `5 * MAX_USVS` running tasks) stays below `u8::MAX`,
//! the "no such USV" sentinel, and `u16` above: the default build's layout, wire bytes and
//! RAM are those of the 32-USV model.

use std::env;
use std::fs;
use std::path::Path;

const ENV: &str = "ROBOCLUSTER_MAX_USVS";
const DEFAULT: usize = 32;
const FEATURES: [(usize, &str); 4] = [
    (64, "fleet-64"),
    (128, "fleet-128"),
    (256, "fleet-256"),
    (1024, "fleet-1024"),
];
const LIMIT: usize = 4096;

fn main() {
    println!("cargo:rerun-if-env-changed={ENV}");
    println!("cargo:rerun-if-changed=build.rs");
    let mut cap = DEFAULT;
    let mut source = String::from("the default");
    for (n, name) in FEATURES {
        let var = format!("CARGO_FEATURE_{}", name.to_uppercase().replace('-', "_"));
        if env::var_os(var).is_some() && n > cap {
            cap = n;
            source = format!("cargo feature `{name}`");
        }
    }
    if let Ok(v) = env::var(ENV) {
        match v.trim().parse::<usize>() {
            Ok(n) if (1..=LIMIT).contains(&n) => {
                cap = n;
                source = format!("{ENV}={n}");
            }
            _ => {
                eprintln!("error: {ENV}={v:?} is not a whole number in 1..={LIMIT}");
                std::process::exit(1);
            }
        }
    }
    let index = if 5 * cap < u8::MAX as usize {
        "u8"
    } else {
        "u16"
    };
    let code = format!(
        "/// Build-time capacity: the largest fleet the model (and the auction book) accepts \
         ({source}; `ROBOCLUSTER_MAX_USVS` or a `fleet-*` feature of robocluster-shared \
         raises it, docs/model.md \"Fleet capacity\").\n\
         pub const MAX_USVS: usize = {cap};\n\
         /// What set [`MAX_USVS`] in this build (named in the error for a larger `usvs`).\n\
         pub const MAX_USVS_SOURCE: &str = \"{source}\";\n\
         /// The integer type of USV and task indices (and per-type task counts) in the book: \
         `u8` while `5 * MAX_USVS < 255`, else `u16`.\n\
         pub type FleetIndex = {index};\n"
    );
    let out = env::var_os("OUT_DIR").map(|d| Path::new(&d).join("capacity.rs"));
    let Some(out) = out else {
        eprintln!("error: OUT_DIR is not set (build scripts run under cargo)");
        std::process::exit(1);
    };
    if fs::read_to_string(&out).ok().as_deref() != Some(code.as_str()) {
        if let Err(e) = fs::write(&out, code) {
            eprintln!("error: cannot write {}: {e}", out.display());
            std::process::exit(1);
        }
    }
}
