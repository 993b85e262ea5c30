//! The proof that the core needs neither std nor alloc: `runtime/capi` (a `#![no_std]`
//! staticlib with its own panic handler, `panic = "abort"`, and no global allocator) must build —
//! std would bring a second `panic_impl`, alloc would need an allocator — and the archive must not
//! reference an allocator.

use std::path::PathBuf;
use std::process::Command;

#[test]
fn the_core_builds_into_a_no_std_no_alloc_staticlib() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../..");
    let target = root.join("target/capi");
    let out = Command::new(env!("CARGO"))
        .args(["build", "--release", "--quiet", "--manifest-path"])
        .arg(root.join("runtime/capi/Cargo.toml"))
        .arg("--target-dir")
        .arg(&target)
        .env_remove("CARGO_TARGET_DIR")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let lib = target.join("release/libilq_capi.a");
    let nm = Command::new("nm").args(["-u", "--format=just-symbols"]).arg(&lib).output();
    let Ok(nm) = nm else {
        eprintln!("SKIPPED: nm not found (binutils): built, but the symbol check did not run");
        assert!(std::env::var_os("CI").is_none(), "CI machines have nm");
        return;
    };
    let undefined = String::from_utf8_lossy(&nm.stdout);
    for sym in undefined.lines().map(str::trim).filter(|s| !s.is_empty() && !s.ends_with(':')) {
        let lower = sym.to_lowercase();
        assert!(!(lower.contains("malloc") || lower.contains("free") || lower.contains("rust_alloc") || lower.contains("std")), "the staticlib needs `{sym}`");
    }
    assert!(undefined.contains("memcpy"), "nm listed the archive's imports:\n{undefined}");
}
